"""`ccc ledger`: signed checkpoints of the ledger's journal, and the ledger checked
against them.

ccc ledger checkpoint --out FILE [--server URL | --database-url URL]
ccc ledger verify --against FILE --trusted-key HEX [--trusted-key HEX ...]
    [--server URL | --database-url URL]
ccc ledger public-key [--server URL]

With ``--server`` the commands ask a running service (the auditor's token, from
``--auditor-token`` or ``CCC_AUDITOR_TOKEN``): the service signs with its own key and
verifies against the checkpoints sent to it. Without it they open the ledger's database
themselves (``--database-url``, else ``DATABASE_URL``, else the service's default SQLite
file) and sign with ``CCC_LEDGER_SIGNING_KEY``: an auditor with a copy or a read replica
of the database then trusts neither the service's code nor its answers. This module is
the one part of ``sim_client`` that opens a database (tests/test_architecture.py lets it).

Checkpoints are appended to FILE as JSON lines, one per call, in the same format either
way; keep the file where the database's administrators cannot rewrite it. ``verify``
exits 0 when the ledger is consistent (every row hash, block, balance and conservation
sum recomputes, and every checkpoint's block is still stored with the signed hash) and 1
with each finding otherwise.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from sim_client.failures import guarded

if TYPE_CHECKING:
    from ledger.checkpoints import Checkpoint
    from ledger.service import Ledger
    from sim_client.sdk import AuditorClient

DEFAULT_DATABASE_URL = "sqlite:///social-planner.sqlite3"
"""The service's default database (``app.settings.Settings.database_url``)."""
MAX_FINDINGS_SHOWN = 20

ledger_cli = typer.Typer(
    no_args_is_help=True,
    help="Signed checkpoints of the ledger's journal, and verification against them.",
)


class LedgerFailure(Exception):
    """A refused input or an unusable ledger: one line on stderr, exit code 1."""


ServerOption = Annotated[
    str | None,
    typer.Option(
        help="Ask the running service at this URL (auditor token) instead of opening the database."
    ),
]
AuditorOption = Annotated[
    str | None, typer.Option(envvar="CCC_AUDITOR_TOKEN", help="With --server: auditor token.")
]
DatabaseOption = Annotated[
    str | None,
    typer.Option(
        envvar="DATABASE_URL",
        help="Without --server: the ledger's database "
        f"(sqlite:///FILE or postgresql+psycopg://...); default {DEFAULT_DATABASE_URL}.",
    ),
]


def _guarded() -> AbstractContextManager[None]:
    """``guarded``, with the ledger's own refusals (imported only when a command runs)."""
    from ledger.errors import StoreError

    return guarded(LedgerFailure, StoreError)


def auditor_client(server: str, token: str | None) -> AuditorClient:
    """The auditor's client of the service at ``server`` (tests replace this)."""
    from sim_client.sdk import AuditorClient

    if not token:
        raise LedgerFailure(
            "--server needs the auditor token (--auditor-token or CCC_AUDITOR_TOKEN)"
        )
    return AuditorClient(server, token)


@contextmanager
def open_ledger(database_url: str | None) -> Iterator[Ledger]:
    """The ledger of a database that exists (nothing is created), closed afterwards."""
    from db.engine import make_engine
    from ledger.service import Ledger

    url = database_url or DEFAULT_DATABASE_URL
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if not path.is_file():
            raise LedgerFailure(f"no such database file: {path}")
    elif not url.startswith("postgresql"):
        raise LedgerFailure(
            f"--database-url must be sqlite:///FILE or postgresql+psycopg://..., got {url!r}"
        )
    ledger = Ledger(make_engine(url, pool_size=2))
    try:
        yield ledger
    finally:
        ledger.engine.dispose()


def _checkpoint_of(answer: Any) -> Checkpoint:
    from ledger.checkpoints import Checkpoint

    checkpoint = Checkpoint(**answer.model_dump())
    if not checkpoint.signature_valid():
        raise LedgerFailure(
            f"the service's checkpoint of block {checkpoint.block} does not verify: not appended"
        )
    return checkpoint


@ledger_cli.command()
def checkpoint(
    out: Annotated[Path, typer.Option("--out", "-o", help="Append the checkpoint to this file.")],
    server: ServerOption = None,
    auditor_token: AuditorOption = None,
    database_url: DatabaseOption = None,
) -> None:
    """Seal the journal and append a signed checkpoint of its head block to OUT."""
    with _guarded():
        from ledger.checkpoints import append_checkpoints, load_signing_key
        from sim_client.console import say

        if out.is_dir():
            raise LedgerFailure(f"--out {out} is a folder: give a file")
        if server is not None:
            with auditor_client(server, auditor_token) as client:
                signed = _checkpoint_of(client.checkpoint())
        else:
            key = load_signing_key()  # InvalidInput naming the variable when it is missing
            with open_ledger(database_url) as ledger:
                signed = ledger.checkpoint(key)
        append_checkpoints(out, [signed])
        say(
            f"checkpoint of block {signed.block} (rows up to seq {signed.last_seq}, hash "
            f"{signed.block_hash[:16]}...) by key {signed.public_key} appended to {out}"
        )


@ledger_cli.command()
def verify(
    against: Annotated[Path, typer.Option(help="A file of checkpoints (ccc ledger checkpoint).")],
    trusted_key: Annotated[
        list[str] | None,
        typer.Option(
            help="Public key (64 hex digits) a checkpoint must be signed by (ccc ledger "
            "public-key prints the service's: keep it apart from the checkpoints). "
            "Repeatable; required."
        ),
    ] = None,
    server: ServerOption = None,
    auditor_token: AuditorOption = None,
    database_url: DatabaseOption = None,
) -> None:
    """Check the ledger (hashes, blocks, balances, conservation) and that every checkpoint
    of AGAINST is still what the stored journal says: exit 0 when consistent, else 1."""
    with _guarded():
        from ledger.checkpoints import read_checkpoints
        from sim_client.console import error, say

        checkpoints = read_checkpoints(against)
        if not checkpoints:
            raise LedgerFailure(f"no checkpoint in {against}")
        trusted = [key.strip().lower() for key in trusted_key or []]
        if not trusted:
            raise LedgerFailure(
                "give --trusted-key: the public key the checkpoints must be signed by "
                "(ccc ledger public-key), kept apart from the checkpoint file; a "
                "checkpoint's own key proves nothing"
            )
        if server is not None:
            report = _verify_on_server(server, auditor_token, checkpoints, trusted)
        else:
            with open_ledger(database_url) as ledger:
                report = ledger.verify(against=checkpoints, trusted_keys=trusted)
        summary = (
            f"{report.journal_rows} journal rows, {report.blocks} blocks "
            f"({report.unsealed_rows} rows unsealed), {report.checkpoints_checked} "
            f"checkpoints of {against} checked"
        )
        if not report.clean:
            findings = report.mismatches
            error(f"the ledger is NOT consistent ({summary}); {len(findings)} findings:")
            for finding in findings[:MAX_FINDINGS_SHOWN]:
                error(f"  {finding}")
            if len(findings) > MAX_FINDINGS_SHOWN:
                error(f"  ... and {len(findings) - MAX_FINDINGS_SHOWN} more")
            raise typer.Exit(code=1)
        say(f"the ledger is consistent: {summary}")


def _verify_on_server(
    server: str, token: str | None, checkpoints: list[Checkpoint], trusted: list[str]
) -> Any:
    """The service's verdict. Each checkpoint pins every block before it (a block's hash
    covers the one before), so past the request's limit the newest ones are sent."""
    import dataclasses

    from wire.limits import MAX_VERIFY_CHECKPOINTS
    from wire.schemas import CheckpointItem

    newest = sorted(checkpoints, key=lambda c: (c.block, c.signed_at_us))[-MAX_VERIFY_CHECKPOINTS:]
    if len(newest) < len(checkpoints):
        from sim_client.console import progress

        progress(f"sending the newest {len(newest)} of {len(checkpoints)} checkpoints")
    try:
        items = [CheckpointItem.model_validate(dataclasses.asdict(c)) for c in newest]
    except ValueError as exc:  # pydantic's ValidationError
        first = str(exc).splitlines()[:3]
        raise LedgerFailure(f"a malformed checkpoint: {' '.join(first)}") from None
    with auditor_client(server, token) as client:
        return client.verify_against(items, trusted)


@ledger_cli.command("public-key")
def public_key(
    server: ServerOption = None,
    auditor_token: AuditorOption = None,
) -> None:
    """The public key checkpoints are signed with (the service's with --server, else the
    one of CCC_LEDGER_SIGNING_KEY): what --trusted-key takes."""
    with _guarded():
        from ledger.checkpoints import load_signing_key, public_key_hex

        if server is not None:
            with auditor_client(server, auditor_token) as client:
                typer.echo(client.public_key().public_key)
        else:
            typer.echo(public_key_hex(load_signing_key()))
