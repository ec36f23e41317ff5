"""Money flows the operator starts (top-ups and driving periods, kept by the ledger),
and the ones the service runs by itself (periods past their deadline expire)."""

from __future__ import annotations

from collections.abc import Sequence

from app.errors import Conflict
from app.sp.maneuvers import Maneuvers
from app.sp.parameters import Parameters
from ledger.errors import NotFound
from ledger.schemas import PeriodRecord, Settlement, TransferOrder, TransferRecord
from ledger.service import Ledger
from registry import Registry
from wire import schemas as wire


class Accounts:
    def __init__(
        self, ledger: Ledger, registry: Registry, parameters: Parameters, maneuvers: Maneuvers
    ) -> None:
        self.ledger, self.registry = ledger, registry
        self.parameters, self.maneuvers = parameters, maneuvers

    def top_up(self, vehicle_id: str, amount_tokens: int, transfer_id: str) -> TransferRecord:
        try:
            return self.ledger.top_up(vehicle_id, amount_tokens, transfer_id)
        except NotFound:
            # a vehicle registered before its wallet was: create the wallet and go on
            vehicle = self.registry.vehicles.get(vehicle_id)  # NotFound when unknown
            if vehicle.station_type == "obstacle":
                raise
            self.ledger.create_wallet(vehicle_id, is_human=vehicle.station_type == "HDV")
            return self.ledger.top_up(vehicle_id, amount_tokens, transfer_id)

    def transfer_batch(self, transfers: Sequence[wire.TransferCreate]) -> list[TransferRecord]:
        """Apply the transfers in order, all or nothing; a transfer whose id exists with the
        same body is a replay, so the whole batch may be sent again. ``BatchFailed`` names
        the failing transfer's index and cause."""
        items = [
            TransferOrder(
                t.id,
                t.kind,
                t.debit_account,
                t.credit_account,
                t.amount_tokens,
                t.pending_id,
                t.timeout_s,
            )
            for t in transfers
        ]
        return self.ledger.transfer_batch(items)

    def open_period(
        self,
        period_id: str,
        tolls: dict[str, int],
        cav_id: str | None = None,
        fleets: Sequence[str] | None = None,
    ) -> PeriodRecord:
        """Open a driving period (a trip of its drivers: any number of maneuvers assess
        them in it) under the charge rule in force (the ledger freezes it); with
        ``cav_id``, only that CAV's maneuvers may use it; with ``fleets``, only the
        maneuvers of those fleets' CAVs."""
        if cav_id is not None:
            cav = self.registry.vehicles.get(cav_id)
            if cav.station_type != "CAV":
                raise Conflict(f"{cav_id!r} is not a CAV: a period is opened for a CAV")
        _, config = self.parameters.current()
        opening = self.ledger.opening(period_id, tolls, rule=self.parameters.charge_rule(config))
        return self.registry.periods.open(period_id, cav_id, fleets or (), opening)

    def close_period(self, period_id: str) -> Settlement:
        """Settle the period: charges to the pool, the rest of every toll back (one ledger
        transaction: every tick its maneuvers stored is assessed in it already)."""
        return self.ledger.close_period(period_id)

    def expire_due(self, batch: int = 100) -> list[str]:
        """Expire the open periods (every toll back in full) and the client pending
        transfers past their deadline, then seal the journal's new rows into a block;
        the ids of the periods expired."""
        expired: list[str] = []
        while True:
            done = self.ledger.expire_due(limit=batch)
            expired += done.period_ids
            if len(done.period_ids) < batch and len(done.pending_ids) < batch:
                break
        self.ledger.seal()
        return expired
