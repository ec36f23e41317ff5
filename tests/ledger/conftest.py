"""Fixtures of the ledger tests: a set-up ledger on the test database, funded wallets."""

from __future__ import annotations

import pytest
from sqlalchemy import Engine

from ledger.service import Ledger
from tests.databases import FakeClock, empty_tables


@pytest.fixture
def ledger(engine: Engine, clock: FakeClock) -> Ledger:
    ledger = Ledger(engine, clock=clock)
    ledger.setup()
    return ledger


@pytest.fixture
def fresh_ledger(engine: Engine, clock: FakeClock):
    """``fresh_ledger()`` empties the tables and returns a set-up ledger on them."""

    def fresh_ledger() -> Ledger:
        empty_tables(engine)
        ledger = Ledger(engine, clock=clock)
        ledger.setup()
        return ledger

    return fresh_ledger


@pytest.fixture
def fund(ledger: Ledger):
    """``fund({"h1": 100}, cavs=("c1",))``: wallets, topped up; CAV wallets stay empty."""

    def fund(tokens: dict[str, int], *, cavs: tuple[str, ...] = ()) -> None:
        for vehicle_id, amount_tokens in tokens.items():
            ledger.create_wallet(vehicle_id)
            if amount_tokens:
                ledger.top_up(vehicle_id, amount_tokens, transfer_id=f"fund-{vehicle_id}")
        for vehicle_id in cavs:
            ledger.create_wallet(vehicle_id, is_human=False)

    return fund
