"""Signed checkpoints of the journal's head, kept outside the database.

A hash chain inside the database proves nothing to someone who can rewrite the whole
database: change one amount, fix the balances, recompute every later hash, and
``verify()`` passes. A checkpoint is the head block's number and hash, signed with
Ed25519 by a key the database never sees, and published (a file, an auditor, a
transparency log). ``Ledger.verify(against=checkpoints)`` then fails unless the
stored chain still holds every checkpointed block with the same hash, and a rewrite
of any row sealed before a checkpoint changes that block's hash.

Usage::

    key = load_signing_key()                 # CCC_LEDGER_SIGNING_KEY, 64 hex digits
    checkpoint = ledger.checkpoint(key)      # seals, then signs the head block
    append_checkpoints(path, [checkpoint])   # one JSON object a line
    report = ledger.verify(against=read_checkpoints(path),
                           trusted_keys=[public_key_hex(key)])

The key is the 32-byte Ed25519 private key (seed) as 64 hex digits in the
environment variable ``CCC_LEDGER_SIGNING_KEY``; ``generate_signing_key()`` makes one.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
from sqlalchemy import Connection, select

from ledger.errors import InvalidInput
from ledger.models import Block
from ledger.schemas import BlockRecord, VerifyReport

SIGNING_KEY_ENV = "CCC_LEDGER_SIGNING_KEY"
CHECKPOINT_VERSION = 1
MAX_CHECKPOINTS = 100_000
"""Most checkpoints one ``verify`` call checks."""


@dataclass(frozen=True)
class Checkpoint:
    """A signed statement: the ledger's journal had this head block at this time."""

    block: int
    block_hash: str
    last_seq: int
    sealed_at_us: int
    signed_at_us: int
    public_key: str
    """The signer's Ed25519 public key, 64 hex digits."""
    signature: str
    """Ed25519 over ``message()``, 128 hex digits."""
    version: int = CHECKPOINT_VERSION

    def message(self) -> bytes:
        fields = (
            self.version,
            self.block,
            self.block_hash,
            self.last_seq,
            self.sealed_at_us,
            self.signed_at_us,
        )
        return ("ccc-ledger-checkpoint|" + "|".join(map(str, fields))).encode("ascii")

    def signature_valid(self) -> bool:
        try:
            key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(self.public_key))
            key.verify(bytes.fromhex(self.signature), self.message())
        except (ValueError, InvalidSignature):
            return False
        return True

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, line: str) -> Checkpoint:
        try:
            data = json.loads(line)
            return cls(**{name: data[name] for name in cls.__dataclass_fields__})
        except (ValueError, KeyError, TypeError) as exc:
            raise InvalidInput(f"not a ledger checkpoint: {line[:80]!r}") from exc


def generate_signing_key() -> str:
    """A new private key, as ``CCC_LEDGER_SIGNING_KEY`` takes it (64 hex digits)."""
    return Ed25519PrivateKey.generate().private_bytes_raw().hex()


def load_signing_key(environ: Mapping[str, str] = os.environ) -> Ed25519PrivateKey:
    """The signing key from ``CCC_LEDGER_SIGNING_KEY``; InvalidInput if missing or bad."""
    value = environ.get(SIGNING_KEY_ENV, "").strip()
    try:
        seed = bytes.fromhex(value)
    except ValueError:
        seed = b""
    if len(seed) != 32:
        raise InvalidInput(f"{SIGNING_KEY_ENV} must hold a 32-byte Ed25519 key as 64 hex digits")
    return Ed25519PrivateKey.from_private_bytes(seed)


def public_key_hex(key: Ed25519PrivateKey) -> str:
    return key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw).hex()


def sign_block(block: BlockRecord, key: Ed25519PrivateKey, now_us: int) -> Checkpoint:
    unsigned = Checkpoint(
        block.number,
        block.hash,
        block.last_seq,
        block.sealed_at_us,
        now_us,
        public_key_hex(key),
        "",
    )
    return dataclasses.replace(unsigned, signature=key.sign(unsigned.message()).hex())


def append_checkpoints(path: Path, checkpoints: Iterable[Checkpoint]) -> None:
    with path.open("a", encoding="utf-8") as out:
        for checkpoint in checkpoints:
            out.write(checkpoint.to_json() + "\n")


def read_checkpoints(path: Path) -> list[Checkpoint]:
    lines = [line for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    return [Checkpoint.from_json(line) for line in lines]


def require_trusted_keys(checkpoints: Sequence[Any], trusted_keys: Sequence[str]) -> None:
    """Checkpoints are checked against keys given apart from them: a checkpoint's own key
    proves nothing, since whoever rewrote the journal can sign one of the rewrite."""
    if checkpoints and not trusted_keys:
        raise InvalidInput(
            "verifying against checkpoints needs the public keys they must be signed by "
            "(trusted_keys): a checkpoint's own key proves nothing"
        )


def check_checkpoints(
    conn: Connection, report: VerifyReport, checkpoints: list[Any], trusted_keys: list[str]
) -> VerifyReport:
    """``report`` with a finding for every checkpoint the stored chain contradicts."""
    if len(checkpoints) > MAX_CHECKPOINTS:
        raise InvalidInput(f"at most {MAX_CHECKPOINTS} checkpoints per verify")
    findings: list[str] = []
    numbers = sorted({c.block for c in checkpoints if isinstance(c, Checkpoint)})
    query = select(Block.number, Block.hash).where(Block.number.in_(numbers))
    stored = {row[0]: row[1] for row in conn.execute(query)}
    for checkpoint in checkpoints:
        if not isinstance(checkpoint, Checkpoint):
            raise InvalidInput(f"not a Checkpoint: {checkpoint!r}")
        name = f"checkpoint of block {checkpoint.block}"
        if not checkpoint.signature_valid():
            findings.append(f"{name}: the signature does not verify")
        elif checkpoint.public_key not in trusted_keys:
            findings.append(f"{name}: signed by an untrusted key")
        elif checkpoint.block not in stored:
            findings.append(f"{name}: the block is no longer stored (journal rewritten)")
        elif stored[checkpoint.block] != checkpoint.block_hash:
            findings.append(
                f"{name}: the stored block's hash differs from the signed one (journal rewritten)"
            )
    mismatches = report.mismatches + findings
    return dataclasses.replace(
        report,
        clean=report.clean and not findings,
        first_mismatch=mismatches[0] if mismatches else None,
        mismatches=mismatches,
        checkpoints_checked=len(checkpoints),
    )
