"""The ledger through the service: linked batches, signed checkpoints and verification
against them, account history, and the errors that name what failed."""

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from app.errors import status_of
from app.main import create_app
from ledger.checkpoints import generate_signing_key
from ledger.errors import PendingExpired, PeriodExpired
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register
from tests.databases import FakeClock
from tests.tampering import rewrite_everything

KEY = generate_signing_key()


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def api(tmp_path: Path, clock: FakeClock) -> Iterator[TestClient]:
    settings = make_settings(tmp_path / "sp.sqlite3", ledger_signing_key=KEY)
    with TestClient(create_app(settings, clock=clock)) as client:
        register(client, "h1")
        register(client, "h2")
        register(client, "c1", "CAV")
        yield client


def single(tid: str, debit: str, credit: str, amount: int) -> dict[str, Any]:
    return {
        "id": tid,
        "kind": "single",
        "debit_account": debit,
        "credit_account": credit,
        "amount_tokens": amount,
    }


def batch(client: TestClient, *transfers: dict[str, Any]) -> Any:
    return client.post("/v1/transfers/batch", json={"transfers": list(transfers)}, headers=OPERATOR)


def available(client: TestClient, station_id: str) -> int:
    r = client.get(f"/v1/wallets/{station_id}", headers=AUDITOR)
    assert r.status_code == 200, r.text
    return int(r.json()["available_tokens"])


# -- linked batches -----------------------------------------------------------------------


def test_a_batch_applies_in_order_and_a_later_transfer_posts_an_earlier_pending(
    api: TestClient,
) -> None:
    r = batch(
        api,
        single("b-1", "issuance", "wallet:h1", 100),
        {
            "id": "b-2",
            "kind": "pending",
            "debit_account": "wallet:h1",
            "credit_account": "wallet:h2",
            "amount_tokens": 30,
            "timeout_s": 60,
        },
        {"id": "b-3", "kind": "post", "pending_id": "b-2", "amount_tokens": 20},
    )
    assert r.status_code == 201, r.text
    done = r.json()["transfers"]
    assert [t["id"] for t in done] == ["b-1", "b-2", "b-3"]
    assert done[1]["expires_at_us"] == done[1]["created_at_us"] + 60_000_000
    assert done[2]["debit_balance_after_tokens"] == 80  # the partial post: 10 went back
    assert done[2]["credit_balance_after_tokens"] == 20
    assert (available(api, "h1"), available(api, "h2")) == (80, 20)
    again = batch(
        api,
        single("b-1", "issuance", "wallet:h1", 100),
        {
            "id": "b-2",
            "kind": "pending",
            "debit_account": "wallet:h1",
            "credit_account": "wallet:h2",
            "amount_tokens": 30,
            "timeout_s": 60,
        },
        {"id": "b-3", "kind": "post", "pending_id": "b-2", "amount_tokens": 20},
    )
    assert again.status_code == 201 and again.json() == r.json()  # a replay, no new effect
    assert (available(api, "h1"), available(api, "h2")) == (80, 20)


def test_a_failing_transfer_applies_none_and_is_named_by_index_and_cause(
    api: TestClient,
) -> None:
    r = batch(
        api,
        single("f-1", "issuance", "wallet:h1", 10),
        single("f-2", "wallet:h1", "wallet:h2", 5),
        single("f-3", "wallet:h1", "wallet:h2", 50),  # h1 holds 5 by then
    )
    assert r.status_code == 409, r.text
    body = r.json()
    assert (body["index"], body["cause"]) == (2, "insufficient_funds")
    assert "transfer 2 of the batch failed" in body["detail"]
    assert (available(api, "h1"), available(api, "h2")) == (0, 0)  # all or nothing
    r = batch(
        api,
        single("f-4", "issuance", "wallet:h1", 1),
        single("f-5", "issuance", "wallet:nobody", 1),
    )
    assert r.status_code == 404 and r.json()["index"] == 1 and r.json()["cause"] == "not_found"
    assert available(api, "h1") == 0


def test_a_reused_id_names_the_field_that_differs(api: TestClient) -> None:
    assert batch(api, single("i-1", "issuance", "wallet:h1", 10)).status_code == 201
    r = batch(
        api, single("i-2", "issuance", "wallet:h1", 1), single("i-1", "issuance", "wallet:h1", 11)
    )
    assert r.status_code == 409
    assert {k: r.json()[k] for k in ("index", "cause", "field")} == {
        "index": 1,
        "cause": "idempotency_conflict",
        "field": "amount_tokens",
    }
    top_up = {"transfer_id": "t-1", "amount_tokens": 5}
    assert api.post("/v1/wallets/h1/top-ups", json=top_up, headers=OPERATOR).status_code == 201
    r = api.post("/v1/wallets/h1/top-ups", json={**top_up, "amount_tokens": 6}, headers=OPERATOR)
    assert r.status_code == 409 and r.json()["field"] == "amount_tokens"
    period = {"period_id": "p-1", "cav_id": "c1", "tolls_tokens": {"h1": 5}}
    assert api.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
    r = api.post("/v1/periods", json={**period, "tolls_tokens": {"h1": 4}}, headers=OPERATOR)
    assert r.status_code == 409 and r.json()["field"] == "toll_tokens of h1"


def test_a_pending_transfer_past_its_deadline_cannot_be_posted(
    api: TestClient, clock: FakeClock
) -> None:
    pending = {
        "id": "d-2",
        "kind": "pending",
        "debit_account": "wallet:h1",
        "credit_account": "wallet:h2",
        "amount_tokens": 5,
        "timeout_s": 1,
    }
    assert batch(api, single("d-1", "issuance", "wallet:h1", 5), pending).status_code == 201
    clock.now += 2
    r = batch(api, {"id": "d-3", "kind": "post", "pending_id": "d-2"})
    assert r.status_code == 409 and r.json()["cause"] == "pending_expired"


@pytest.mark.parametrize(
    ("transfers", "where"),
    [
        ([single("e-1", "escrow", "wallet:h1", 1)], "transfers.0.debit_account"),
        (
            [
                single("e-1", "issuance", "wallet:h1", 1),
                {"id": "e-2", "kind": "void", "pending_id": "e-1", "amount_tokens": 1},
            ],
            "transfers.1",
        ),
        ([single("e-1", "issuance", "wallet:h1", 1)] * 2, "transfer 1 repeats the id"),
        ([single("e-1", "issuance", "wallet:h1", 0)], "transfers.0.amount_tokens"),
        ([{"id": "e-1", "kind": "single", "debit_account": "issuance"}], "credit_account"),
        ([{"id": "e-1", "kind": "post"}], "pending_id"),
        ([], "transfers"),
    ],
)
def test_a_malformed_batch_is_422_and_says_where(
    api: TestClient, transfers: list[dict[str, Any]], where: str
) -> None:
    r = batch(api, *transfers)
    assert r.status_code == 422 and where in r.json()["detail"], r.text
    assert available(api, "h1") == 0


def test_the_service_maps_deadlines_to_409() -> None:
    assert status_of(PeriodExpired("p passed its deadline")) == 409
    assert status_of(PendingExpired("t expired")) == 409


def test_an_overdue_period_closes_as_expired_with_every_toll_back(
    api: TestClient, clock: FakeClock
) -> None:
    assert batch(api, single("o-1", "issuance", "wallet:h1", 20)).status_code == 201
    period = {"period_id": "p-late", "cav_id": "c1", "tolls_tokens": {"h1": 20}}
    assert api.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
    clock.now += 3601  # past the default deadline of an hour
    r = api.post("/v1/periods/p-late/close", headers=OPERATOR)
    assert r.status_code == 200 and r.json()["status"] == "expired"
    assert r.json()["charged_tokens"] == {} or set(r.json()["charged_tokens"].values()) == {0}
    assert available(api, "h1") == 20


# -- history ------------------------------------------------------------------------------


def test_the_history_gives_the_running_balance(api: TestClient) -> None:
    assert (
        batch(
            api,
            single("r-1", "issuance", "wallet:h1", 50),
            single("r-2", "wallet:h1", "wallet:h2", 20),
            single("r-3", "issuance", "wallet:h1", 5),
        ).status_code
        == 201
    )
    r = api.get("/v1/wallets/h1/history", headers=AUDITOR, params={"limit": 2})
    assert r.status_code == 200, r.text
    first = r.json()
    assert [(e["side"], e["amount_tokens"], e["balance_after_tokens"]) for e in first["items"]] == [
        ("credit", 50, 50),
        ("debit", 20, 30),
    ]
    rest = api.get(
        "/v1/wallets/h1/history", headers=AUDITOR, params={"after": first["next_after"]}
    ).json()
    assert [e["balance_after_tokens"] for e in rest["items"]] == [35]
    assert api.get("/v1/wallets/nobody/history", headers=AUDITOR).status_code == 404


# -- checkpoints --------------------------------------------------------------------------


def test_checkpoints_catch_a_full_rewrite_that_verify_alone_passes(api: TestClient) -> None:
    assert (
        batch(
            api,
            single("c-1", "issuance", "wallet:h1", 50),
            single("c-2", "wallet:h1", "wallet:h2", 10),
        ).status_code
        == 201
    )
    key = api.get("/v1/ledger/public-key", headers=AUDITOR).json()
    assert key["algorithm"] == "Ed25519" and len(key["public_key"]) == 64
    first = api.get("/v1/ledger/checkpoint", headers=AUDITOR)
    assert first.status_code == 200, first.text
    assert first.json()["public_key"] == key["public_key"]
    assert batch(api, single("c-3", "wallet:h1", "wallet:h2", 5)).status_code == 201
    second = api.get("/v1/ledger/checkpoint", headers=AUDITOR).json()
    assert second["block"] > first.json()["block"]
    body = {"checkpoints": [first.json(), second], "trusted_keys": [key["public_key"]]}
    r = api.post("/v1/ledger/verify", json=body, headers=AUDITOR)
    assert r.status_code == 200 and r.json()["clean"], r.text
    assert r.json()["checkpoints_checked"] == 2

    ledger = api.app.state.planner.ledger  # type: ignore[attr-defined]
    with ledger.engine.begin() as conn:
        rewrite_everything(conn, "c-2", 40)
    alone = api.get("/v1/ledger/verify", headers=AUDITOR).json()
    assert alone["clean"], alone  # the rewrite is consistent: verify() alone passes
    caught = api.post("/v1/ledger/verify", json=body, headers=AUDITOR).json()
    assert not caught["clean"]
    assert caught["mismatches"][0] == (
        f"checkpoint of block {first.json()['block']}: the stored block's hash differs from "
        "the signed one (journal rewritten)"
    )


def test_a_forged_or_untrusted_checkpoint_does_not_pass(api: TestClient) -> None:
    assert batch(api, single("g-1", "issuance", "wallet:h1", 5)).status_code == 201
    good = api.get("/v1/ledger/checkpoint", headers=AUDITOR).json()
    forged = {**good, "block_hash": "f" * 64}
    trusted = [good["public_key"]]
    body = {"checkpoints": [forged], "trusted_keys": trusted}
    r = api.post("/v1/ledger/verify", json=body, headers=AUDITOR).json()
    assert r["mismatches"] == [
        f"checkpoint of block {good['block']}: the signature does not verify"
    ]
    other = {"checkpoints": [good], "trusted_keys": ["0" * 64]}
    r = api.post("/v1/ledger/verify", json=other, headers=AUDITOR).json()
    assert not r["clean"] and "untrusted key" in r["mismatches"][0]
    bad = {"checkpoints": [{**good, "signature": "xy"}], "trusted_keys": trusted}
    r = api.post("/v1/ledger/verify", json=bad, headers=AUDITOR)
    assert r.status_code == 422 and "signature" in r.json()["detail"]
    # a checkpoint's own key proves nothing: without trusted keys the request is refused
    r = api.post("/v1/ledger/verify", json={"checkpoints": [good]}, headers=AUDITOR)
    assert r.status_code == 422 and "trusted_keys" in r.json()["detail"]
    vehicle = register(api, "h3")
    assert api.get("/v1/ledger/checkpoint", headers=vehicle).status_code == 403


def test_without_a_signing_key_the_checkpoint_routes_say_so(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        for path in ("/v1/ledger/checkpoint", "/v1/ledger/public-key"):
            r = client.get(path, headers=AUDITOR)
            assert r.status_code == 503 and "CCC_LEDGER_SIGNING_KEY" in r.json()["detail"]
            assert "retry-after" not in r.headers  # waiting does not help
        assert client.get("/v1/ledger/verify", headers=AUDITOR).json()["clean"]


@pytest.mark.parametrize("value", ["", "zz" * 32, "00" * 31])
def test_a_malformed_signing_key_stops_the_service_from_starting(
    tmp_path: Path, value: str
) -> None:
    with pytest.raises(ValidationError, match="CCC_LEDGER_SIGNING_KEY"):
        make_settings(tmp_path / "sp.sqlite3", ledger_signing_key=value)


def test_no_lane_change_starts_in_an_overdue_period(api: TestClient, clock: FakeClock) -> None:
    """Past its deadline a period takes no charge: before the scheduler expires it, a CAV
    cannot start a maneuver in it either."""
    cav = register(api, "c2", "CAV")
    register(api, "u1", "obstacle")
    assert batch(api, single("o-2", "issuance", "wallet:h1", 20)).status_code == 201
    period = {"period_id": "p-due", "cav_id": "c2", "tolls_tokens": {"h1": 20}}
    assert api.post("/v1/periods", json=period, headers=OPERATOR).status_code == 201
    clock.now += 3601
    r = api.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m-due", "obstacle_id": "u1", "period_id": "p-due"},
        headers=cav,
    )
    assert r.status_code == 409 and "deadline" in r.json()["detail"]
