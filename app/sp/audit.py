"""What auditors check the ledger with: signed checkpoints of its journal, the key that
signs them, and verification against checkpoints kept outside the database."""

from __future__ import annotations

from collections.abc import Sequence

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from app.errors import NotConfigured
from ledger.checkpoints import SIGNING_KEY_ENV, Checkpoint, load_signing_key, public_key_hex
from ledger.schemas import VerifyReport
from ledger.service import Ledger
from wire.schemas import CheckpointItem

NO_KEY = (
    f"this service signs no checkpoints: it was started without {SIGNING_KEY_ENV} "
    "(64 hex digits, an Ed25519 key)"
)


def signing_key_of(value: str | None) -> Ed25519PrivateKey | None:
    """The key of the settings' ``ledger_signing_key`` (None when unset)."""
    if value is None:
        return None
    return load_signing_key({SIGNING_KEY_ENV: value})


class Audit:
    def __init__(self, ledger: Ledger, signing_key: Ed25519PrivateKey | None) -> None:
        self.ledger, self.signing_key = ledger, signing_key

    def _key(self) -> Ed25519PrivateKey:
        if self.signing_key is None:
            raise NotConfigured(NO_KEY)
        return self.signing_key

    def checkpoint(self) -> Checkpoint:
        """Seal the journal's finished rows, then sign the head block."""
        return self.ledger.checkpoint(self._key())

    def public_key(self) -> str:
        return public_key_hex(self._key())

    def verify(
        self, checkpoints: Sequence[CheckpointItem], trusted_keys: Sequence[str]
    ) -> VerifyReport:
        """``verify()``, and every checkpoint against the stored blocks."""
        given = [Checkpoint(**item.model_dump()) for item in checkpoints]
        return self.ledger.verify(against=given, trusted_keys=list(trusted_keys))
