"""`ccc ledger checkpoint` and `ccc ledger verify`, on a database and through a service:
a full rewrite (one amount, balances fixed, every later hash recomputed) passes
verify() alone and fails against a checkpoint taken before it."""

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine
from typer.testing import CliRunner

from app.main import create_app
from ledger.checkpoints import (
    generate_signing_key,
    load_signing_key,
    public_key_hex,
    read_checkpoints,
)
from ledger.errors import InvalidInput
from ledger.service import Ledger
from sim_client import ledger_cli
from sim_client.cli import cli
from sim_client.sdk import AuditorClient, Conflict, OperatorClient
from tests.app.conftest import make_settings
from tests.tampering import rewrite_everything
from wire.schemas import TransferCreate

KEY = generate_signing_key()
PUBLIC = public_key_hex(load_signing_key({"CCC_LEDGER_SIGNING_KEY": KEY}))
OPERATOR = "operator-secret-for-the-tests-0123456789"
AUDITOR = "auditor-secret-for-the-tests-01234567890"
REWRITTEN = "the stored block's hash differs from the signed one (journal rewritten)"


def invoke(*args: str, key: str | None = KEY):  # type: ignore[no-untyped-def]
    env = {"CCC_LEDGER_SIGNING_KEY": key} if key is not None else {}
    return CliRunner().invoke(cli, list(args), env=env)


def said(done) -> str:  # type: ignore[no-untyped-def]
    """The command's output on one line (the console wraps long lines)."""
    return " ".join(done.output.split())


@pytest.fixture
def ledger(engine: Engine) -> Ledger:
    ledger = Ledger(engine)
    ledger.setup()
    for vehicle_id in ("h1", "h2"):
        ledger.create_wallet(vehicle_id)
    ledger.top_up("h1", 100, transfer_id="fund-h1")
    ledger.transfer("x-1", "wallet:h1", "wallet:h2", 10)
    return ledger


def test_a_checkpoint_on_the_database_catches_a_later_full_rewrite(
    ledger: Ledger, database_url: str, tmp_path: Path
) -> None:
    out = tmp_path / "checkpoints.jsonl"
    done = invoke("ledger", "checkpoint", "--out", str(out), "--database-url", database_url)
    assert done.exit_code == 0, done.output
    assert "checkpoint of block 1" in said(done) and len(out.read_text().splitlines()) == 1
    ledger.transfer("x-2", "wallet:h1", "wallet:h2", 10)
    assert (
        invoke(
            "ledger",
            "checkpoint",
            "-o",
            str(out),
            "--database-url",
            database_url,
        ).exit_code
        == 0
    )
    verify = (
        "ledger",
        "verify",
        "--against",
        str(out),
        "--database-url",
        database_url,
        "--trusted-key",
        PUBLIC,
    )
    clean = invoke(*verify)
    assert clean.exit_code == 0 and "the ledger is consistent" in said(clean), clean.output
    assert "2 checkpoints" in said(clean)

    with ledger.engine.begin() as conn:
        rewrite_everything(conn, "x-1", 60)
    assert ledger.verify().clean  # the attack works against verify() alone
    caught = invoke(*verify)
    assert caught.exit_code == 1, caught.output
    assert "NOT consistent" in said(caught)
    assert f"checkpoint of block 1: {REWRITTEN}" in said(caught)
    assert "Traceback" not in said(caught)


def test_an_untrusted_key_is_a_finding(ledger: Ledger, database_url: str, tmp_path: Path) -> None:
    out = tmp_path / "c.jsonl"
    assert (
        invoke(
            "ledger",
            "checkpoint",
            "-o",
            str(out),
            "--database-url",
            database_url,
        ).exit_code
        == 0
    )
    done = invoke(
        "ledger",
        "verify",
        "--against",
        str(out),
        "--database-url",
        database_url,
        "--trusted-key",
        "ab" * 32,
    )
    assert done.exit_code == 1 and "signed by an untrusted key" in said(done)


def test_a_checkpoint_is_never_trusted_under_its_own_key(
    ledger: Ledger, database_url: str, tmp_path: Path
) -> None:
    """A rewrite of the journal signed by the rewriter's own key (a forged checkpoint of
    the rewritten journal) passed verification when no key was given: now none is taken
    from the checkpoints, and without --trusted-key the command refuses."""
    out = tmp_path / "c.jsonl"
    assert (
        invoke(
            "ledger",
            "checkpoint",
            "-o",
            str(out),
            "--database-url",
            database_url,
            key=generate_signing_key(),
        ).exit_code
        == 0
    )  # the forger's own key
    done = invoke("ledger", "verify", "--against", str(out), "--database-url", database_url)
    assert done.exit_code == 1 and "give --trusted-key" in said(done), done.output
    assert "Traceback" not in said(done)
    with pytest.raises(InvalidInput, match="trusted_keys"):
        ledger.verify(against=read_checkpoints(out))


@pytest.mark.parametrize(
    ("args", "key", "message"),
    [
        (
            ["checkpoint", "-o", "{tmp}/c.jsonl", "--database-url", "{db}"],
            None,
            "CCC_LEDGER_SIGNING_KEY",
        ),
        (
            ["checkpoint", "-o", "{tmp}/c.jsonl", "--database-url", "sqlite:///{tmp}/none.db"],
            KEY,
            "no such database file",
        ),
        (["checkpoint", "-o", "{tmp}", "--database-url", "{db}"], KEY, "is a folder"),
        (
            ["checkpoint", "-o", "{tmp}/c.jsonl", "--database-url", "mysql://x"],
            KEY,
            "--database-url must be",
        ),
        (
            ["verify", "--against", "{tmp}/missing.jsonl", "--database-url", "{db}"],
            KEY,
            "missing.jsonl",
        ),
        (
            ["verify", "--against", "{tmp}/bad.jsonl", "--database-url", "{db}"],
            KEY,
            "not a ledger checkpoint",
        ),
        (
            ["verify", "--against", "{tmp}/empty.jsonl", "--database-url", "{db}"],
            KEY,
            "no checkpoint in",
        ),
        (
            ["checkpoint", "-o", "{tmp}/c.jsonl", "--server", "http://127.0.0.1:9"],
            KEY,
            "auditor token",
        ),
    ],
    ids=[
        "no-key",
        "no-database",
        "folder",
        "bad-url",
        "missing",
        "not-checkpoints",
        "empty",
        "no-auditor-token",
    ],
)
def test_bad_input_is_one_line_and_exit_1(
    tmp_path: Path, args: list[str], key: str | None, message: str
) -> None:
    db = tmp_path / "ledger.sqlite3"
    ledger = _ledger_on(db)
    ledger.create_schema()
    ledger.setup()
    (tmp_path / "bad.jsonl").write_text('{"block": 1}\n', encoding="utf-8")
    (tmp_path / "empty.jsonl").write_text("\n", encoding="utf-8")
    filled = [a.format(tmp=tmp_path, db=f"sqlite:///{db}") for a in args]
    done = CliRunner().invoke(
        cli, ["ledger", *filled], env={"CCC_LEDGER_SIGNING_KEY": key or "", "CCC_AUDITOR_TOKEN": ""}
    )
    assert done.exit_code == 1, done.output
    assert message in said(done) and "Traceback" not in said(done)


def _ledger_on(path: Path) -> Ledger:
    from db.engine import make_engine

    return Ledger(make_engine(f"sqlite:///{path}"))


# -- through the service ------------------------------------------------------------------


@pytest.fixture
def service(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    settings = make_settings(tmp_path / "sp.sqlite3", ledger_signing_key=KEY)
    with TestClient(create_app(settings)) as http:
        monkeypatch.setattr(
            ledger_cli,
            "auditor_client",
            lambda server, token: AuditorClient(server, token or "", http=http),
        )
        yield http


def test_checkpoint_and_verify_through_the_service(service: TestClient, tmp_path: Path) -> None:
    operator = OperatorClient("http://testserver", OPERATOR, http=service)
    for vehicle_id in ("h1", "h2"):
        operator.register(vehicle_id, "HDV")
    operator.transfer_batch(
        [
            TransferCreate(
                id="s-1",
                kind="single",
                debit_account="issuance",
                credit_account="wallet:h1",
                amount_tokens=100,
            ),
            TransferCreate(
                id="s-2",
                kind="single",
                debit_account="wallet:h1",
                credit_account="wallet:h2",
                amount_tokens=10,
            ),
        ]
    )
    out = tmp_path / "service.jsonl"
    server = ("--server", "http://testserver", "--auditor-token", AUDITOR)
    done = invoke("ledger", "checkpoint", "--out", str(out), *server, key=None)
    assert done.exit_code == 0 and f"by key {PUBLIC}" in said(done), done.output
    key = invoke("ledger", "public-key", *server, key=None)
    assert key.exit_code == 0 and key.output.strip() == PUBLIC
    verify = ("ledger", "verify", "--against", str(out), "--trusted-key", PUBLIC, *server)
    assert invoke(*verify, key=None).exit_code == 0

    ledger = service.app.state.planner.ledger  # type: ignore[attr-defined]
    with ledger.engine.begin() as conn:
        rewrite_everything(conn, "s-2", 50)
    assert AuditorClient("http://testserver", AUDITOR, http=service).verify().clean
    caught = invoke(*verify, key=None)
    assert caught.exit_code == 1 and REWRITTEN in said(caught), caught.output


def test_the_sdk_names_a_failing_transfer(service: TestClient) -> None:
    operator = OperatorClient("http://testserver", OPERATOR, http=service)
    operator.register("h1", "HDV")
    with pytest.raises(Conflict) as failed:
        operator.transfer_batch(
            [
                TransferCreate(
                    id="n-1",
                    kind="single",
                    debit_account="issuance",
                    credit_account="wallet:h1",
                    amount_tokens=5,
                ),
                TransferCreate(
                    id="n-2",
                    kind="single",
                    debit_account="wallet:h1",
                    credit_account="pool",
                    amount_tokens=6,
                ),
            ]
        )
    assert (failed.value.index, failed.value.cause) == (1, "insufficient_funds")
    assert operator.wallet("h1").available_tokens == 0
    operator.top_up("h1", 5, "top-1")
    with pytest.raises(Conflict) as clash:
        operator.top_up("h1", 7, "top-1")
    assert clash.value.field == "amount_tokens"
    history = operator.wallet_history("h1")
    assert [e.balance_after_tokens for e in history.items] == [5]
