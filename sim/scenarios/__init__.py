"""Scenarios shipped with the package (TOML files)."""
