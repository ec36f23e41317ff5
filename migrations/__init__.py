"""Alembic migrations of every table (ledger and registry); shipped with the package."""
