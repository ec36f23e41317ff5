"""Service settings, from the environment (prefix ``CCC_``) with safe defaults.

``DATABASE_URL`` (no prefix) overrides the database; the default is an SQLite file.
Placeholder secrets are refused outside ``environment = "development"``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from sim.scenario import PAPER_SCENARIO

PLACEHOLDER = "change-me"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CCC_", extra="ignore")

    environment: Literal["development", "test", "production"] = "development"
    database_url: str = Field(
        default="sqlite:///social-planner.sqlite3",
        validation_alias=AliasChoices("DATABASE_URL", "CCC_DATABASE_URL"),
    )
    scenario_path: Path = PAPER_SCENARIO
    """Planner and controller parameters (the vehicles of the file are not used)."""
    operator_token: SecretStr = SecretStr(f"{PLACEHOLDER}-operator")
    auditor_token: SecretStr = SecretStr(f"{PLACEHOLDER}-auditor")
    credential_lifetime_s: float = Field(default=24 * 3600.0, gt=0)
    max_page_size: int = Field(default=500, ge=1, le=1000)
    max_body_bytes: int = Field(default=2_000_000, ge=1024)
    ws_messages_per_s: float = Field(default=50.0, gt=0)
    """Per vehicle stream: a 10 Hz vehicle sends a report, a tick and an advice request."""
    ws_burst: float = Field(default=100.0, ge=1)
    migrate_on_start: bool = True
    """Upgrade the database to the newest migration at start."""

    @model_validator(mode="after")
    def _no_placeholders_in_production(self) -> Settings:
        if self.environment != "development":
            for name in ("operator_token", "auditor_token"):
                if getattr(self, name).get_secret_value().startswith(PLACEHOLDER):
                    raise ValueError(f"{name} is a placeholder; set CCC_{name.upper()}")
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
