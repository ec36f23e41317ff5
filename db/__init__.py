"""One database layer for the ledger and the registry: the declarative base with its
naming convention, engines for SQLite and PostgreSQL, ids, and read/write transactions
with bounded retry."""
