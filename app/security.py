"""Credentials: random bearer tokens, stored as SHA-256 digests, compared in constant time.

Vehicle credentials are 256-bit random tokens, so a fast digest is enough (there is no
password to guess); the digest is what the registry stores and looks up.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets


def new_token() -> str:
    return secrets.token_urlsafe(32)


def digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def same_secret(given: str, expected: str) -> bool:
    return hmac.compare_digest(digest(given), digest(expected))
