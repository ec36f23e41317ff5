"""The operator's overrides of the scenario's parameters: one versioned JSON document."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from registry.config.models import ConfigRow

_CURRENT = "current"


class ConfigStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def get(self) -> tuple[int, dict[str, Any]]:
        """(version, values) of the operator's parameter overrides; (0, {}) when unset."""

        def read(conn: Connection) -> tuple[int, dict[str, Any]]:
            row = conn.execute(select(ConfigRow).where(ConfigRow.name == _CURRENT)).first()
            return (0, {}) if row is None else (row.version, json.loads(row.values_json))

        return transactions.read(self.engine, read)

    def set(self, values: dict[str, Any]) -> int:
        """Replace the overrides; returns the new version."""

        def write(conn: Connection) -> int:
            row = conn.execute(select(ConfigRow.version).where(ConfigRow.name == _CURRENT)).first()
            now = int(self._clock() * 1_000_000)
            text = json.dumps(values, allow_nan=False, sort_keys=True)
            if row is None:
                conn.execute(
                    insert(ConfigRow).values(
                        name=_CURRENT, version=1, values_json=text, updated_at_us=now
                    )
                )
                return 1
            conn.execute(
                update(ConfigRow)
                .where(ConfigRow.name == _CURRENT)
                .values(version=row.version + 1, values_json=text, updated_at_us=now)
            )
            return int(row.version) + 1

        return transactions.write(self.engine, write)
