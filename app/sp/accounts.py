"""Money flows the operator starts: top-ups and driving periods (the ledger keeps them)."""

from __future__ import annotations

from app.sp.parameters import Parameters
from ledger.schemas import PeriodRead, Settlement, TransferRead
from ledger.service import Ledger


class Accounts:
    def __init__(self, ledger: Ledger, parameters: Parameters) -> None:
        self.ledger, self.parameters = ledger, parameters

    def top_up(self, vehicle_id: str, amount_tokens: int, transfer_id: str) -> TransferRead:
        return self.ledger.top_up(vehicle_id, amount_tokens, transfer_id)

    def open_period(self, period_id: str, tolls: dict[str, int]) -> PeriodRead:
        """Open a period under the charge rule in force (the ledger freezes it)."""
        _, config = self.parameters.current()
        return self.ledger.open_period(period_id, tolls, rule=self.parameters.charge_rule(config))

    def close_period(self, period_id: str) -> Settlement:
        """Settle the period: charges to the pool, the rest of every toll back."""
        return self.ledger.close_period(period_id)
