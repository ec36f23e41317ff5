"""The failures the registry reports: the stores' own (``db.errors``)."""

from db.errors import (
    AlreadyExists,
    ConflictingUpdate,
    Forbidden,
    InvalidInput,
    NotFound,
    StoreError,
    Unavailable,
)

__all__ = [
    "AlreadyExists",
    "ConflictingUpdate",
    "Forbidden",
    "InvalidInput",
    "NotFound",
    "StoreError",
    "Unavailable",
]
