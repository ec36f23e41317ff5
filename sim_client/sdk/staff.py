"""The operator's and the auditors' clients (synchronous; bearer tokens of the service's
settings, ``CCC_OPERATOR_TOKEN`` and ``CCC_AUDITOR_TOKEN``).

>>> with OperatorClient("http://127.0.0.1:8000", operator_token) as op:     # doctest: +SKIP
...     issued = op.register("hdv-4", "HDV", proclivity=0.3)   # CredentialRead, shown once
...     op.top_up("hdv-4", 100, transfer_id="hdv-4-topup-1")   # TransferRead
...     op.open_period("trip-1", {"hdv-4": 20}, "cav-1")      # PeriodRead
...     op.transfer_batch([                                    # TransferBatchRead
...         TransferCreate(id="t-1", kind="single", debit_account="issuance",
...                        credit_account="wallet:hdv-4", amount_tokens=5),
...         TransferCreate(id="t-2", kind="single", debit_account="issuance",
...                        credit_account="wallet:hdv-5", amount_tokens=5),
...     ])
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import httpx

from sim_client.sdk import calls
from sim_client.sdk.core import DEFAULT_TIMEOUT_S, SyncSession
from sim_client.sdk.retry import RetryPolicy
from wire.config import ConfigRead, ConfigUpdate
from wire.learning import DriverEvidencePage, DriverModelPage, DriverModelRead
from wire.live import (
    LiveManeuverPage,
    LiveManeuverRead,
    LiveVehiclePage,
    LiveVehicleRead,
    ManeuverState,
    MoneyRead,
)
from wire.regions import RegionCostRead, RegionRead
from wire.schemas import (
    AccountEntryRead,
    AssessmentRead,
    CheckpointItem,
    CheckpointRead,
    ControllerTickRead,
    CredentialRead,
    ManeuverRead,
    Page,
    PeriodRead,
    PublicKeyRead,
    SettlementRead,
    StationType,
    TickRead,
    TransferBatchRead,
    TransferCreate,
    TransferRead,
    VehicleRead,
    VerifyRead,
    WalletRead,
)
from wire.service import HealthRead, ReadyRead


class AuditorClient:
    """The read-only routes: vehicles, wallets, periods, maneuvers, ticks, the ledger."""

    def __init__(
        self,
        base_url: str,
        token: str,
        *,
        http: httpx.Client | None = None,
        transport: httpx.BaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.base_url = base_url
        self.session = SyncSession(
            base_url, token, http=http, transport=transport, timeout_s=timeout_s, retry=retry
        )

    def health(self) -> HealthRead:
        return self.session.run(calls.health())

    def ready(self) -> ReadyRead:
        """Raises ``Unavailable`` while the service is not ready."""
        return self.session.run(calls.ready())

    def vehicle(self, station_id: str) -> VehicleRead:
        return self.session.run(calls.vehicle(station_id))

    def wallet(self, station_id: str) -> WalletRead:
        return self.session.run(calls.wallet(station_id))

    def wallet_entries(
        self, station_id: str, after: int = 0, limit: int = 100
    ) -> Page[TransferRead]:
        return self.session.run(calls.wallet_entries(station_id, after, limit))

    def wallet_history(
        self, station_id: str, after: int = 0, limit: int = 100
    ) -> Page[AccountEntryRead]:
        """The wallet's entries, each with its running balance after it."""
        return self.session.run(calls.wallet_history(station_id, after, limit))

    def period(self, period_id: str) -> PeriodRead:
        return self.session.run(calls.period(period_id))

    def period_assessments(
        self, period_id: str, after: int = 0, limit: int = 100
    ) -> Page[AssessmentRead]:
        return self.session.run(calls.period_assessments(period_id, after, limit))

    def period_transfers(
        self, period_id: str, after: int = 0, limit: int = 100
    ) -> Page[TransferRead]:
        return self.session.run(calls.period_transfers(period_id, after, limit))

    def period_controller(
        self, period_id: str, after_k: int = -1, limit: int = 100
    ) -> Page[ControllerTickRead]:
        return self.session.run(calls.period_controller(period_id, after_k, limit))

    def maneuver(self, maneuver_id: str) -> ManeuverRead:
        return self.session.run(calls.maneuver(maneuver_id))

    def ticks(self, maneuver_id: str, after_k: int = -1, limit: int = 500) -> Page[TickRead]:
        return self.session.run(calls.ticks(maneuver_id, after_k, limit))

    def all_ticks(self, maneuver_id: str) -> Iterator[TickRead]:
        """Every tick of the maneuver, page after page."""
        after: int | None = -1
        while after is not None:
            page = self.ticks(maneuver_id, after)
            yield from page.items
            after = page.next_after

    def regions(self) -> list[RegionRead]:
        """The regions of road, the default one first, each with C after its last closed
        instant."""
        return self.session.run(calls.regions()).items

    def region_costs(
        self, region_id: str, after: int = 0, limit: int = 100
    ) -> Page[RegionCostRead]:
        return self.session.run(calls.region_costs(region_id, after, limit))

    def all_region_costs(self, region_id: str) -> Iterator[RegionCostRead]:
        """Every closed instant of the region, oldest first, page after page."""
        after: int | None = 0
        while after is not None:
            page = self.region_costs(region_id, after)
            yield from page.items
            after = page.next_after

    def driver_models(
        self, after: str | None = None, limit: int = 100, stubborn: bool | None = None
    ) -> DriverModelPage:
        """The drivers' learned response models, in id order (``stubborn``: only those)."""
        return self.session.run(calls.driver_models(after, limit, stubborn))

    def all_driver_models(self, stubborn: bool | None = None) -> Iterator[DriverModelRead]:
        """Every driver's learned model, page after page."""
        after: str | None = None
        while True:
            page = self.driver_models(after, stubborn=stubborn)
            yield from page.items
            if page.next_after is None:
                return
            after = page.next_after

    def driver_model(self, station_id: str) -> DriverModelRead:
        return self.session.run(calls.driver_model(station_id))

    def driver_evidence(
        self, station_id: str, after: int | None = None, limit: int = 100
    ) -> DriverEvidencePage:
        """The evidence of each maneuver behind the driver's model, oldest first."""
        return self.session.run(calls.driver_evidence(station_id, after, limit))

    def live_vehicles(self, after: str | None = None, limit: int = 100) -> LiveVehiclePage:
        """A page of the stations the SP knows, by id, with their latest states."""
        return self.session.run(calls.live_vehicles(after, limit))

    def all_live_vehicles(self) -> Iterator[LiveVehicleRead]:
        after = None
        while True:
            page = self.live_vehicles(after, 1000)
            yield from page.items
            if page.next_after is None:
                return
            after = page.next_after

    def live_maneuvers(
        self, state: ManeuverState | None = None, after: str | None = None, limit: int = 100
    ) -> LiveManeuverPage:
        """A page of maneuvers (under way, ended, or all) with their latest tick."""
        return self.session.run(calls.live_maneuvers(state, after, limit))

    def all_live_maneuvers(self, state: ManeuverState | None = None) -> Iterator[LiveManeuverRead]:
        after = None
        while True:
            page = self.live_maneuvers(state, after, 1000)
            yield from page.items
            if page.next_after is None:
                return
            after = page.next_after

    def live_money(self, after: str | None = None, limit: int = 100) -> MoneyRead:
        """Tokens committed, forfeited and refunded by the trips of a page of maneuvers."""
        return self.session.run(calls.live_money(after, limit))

    def config(self) -> ConfigRead:
        return self.session.run(calls.config())

    def verify(self) -> VerifyRead:
        """The ledger's hash chain, conservation sums and balances, recomputed."""
        return self.session.run(calls.verify())

    def verify_against(
        self, checkpoints: Sequence[CheckpointItem], trusted_keys: Sequence[str]
    ) -> VerifyRead:
        """``verify()``, and each checkpoint (signed by one of ``trusted_keys``)
        against the blocks the service still stores."""
        return self.session.run(calls.verify_against(checkpoints, trusted_keys))

    def checkpoint(self) -> CheckpointRead:
        """The ledger's head block, sealed and signed; ``Unavailable`` (503) when the
        service has no signing key."""
        return self.session.run(calls.checkpoint())

    def public_key(self) -> PublicKeyRead:
        return self.session.run(calls.public_key())

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> AuditorClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class OperatorClient(AuditorClient):
    """Vehicles and credentials, wallets, periods, configuration; and every read."""

    def register(
        self,
        station_id: str,
        station_type: StationType,
        proclivity: float = 1.0,
        desired_speed_mps: float | None = None,
        *,
        fleet: str | None = None,
        position: tuple[float, float] | None = None,
        sensor_range_m: float | None = None,
    ) -> CredentialRead:
        """Register a station (a vehicle, or a roadside unit with its ``position`` and
        ``sensor_range_m``); its credential and report key are in the answer, once. Not
        retried."""
        return self.session.run(
            calls.register(
                station_id,
                station_type,
                proclivity,
                desired_speed_mps,
                fleet,
                position,
                sensor_range_m,
            )
        )

    def rotate_credential(self, station_id: str) -> CredentialRead:
        """A new credential; the old one stops working. Not retried."""
        return self.session.run(calls.rotate_credential(station_id))

    def update_vehicle(
        self, station_id: str, proclivity: float, desired_speed_mps: float | None = None
    ) -> VehicleRead:
        return self.session.run(calls.update_vehicle(station_id, proclivity, desired_speed_mps))

    def top_up(self, station_id: str, amount_tokens: int, transfer_id: str) -> TransferRead:
        """New tokens into a wallet; idempotent by ``transfer_id`` (so retried)."""
        return self.session.run(calls.top_up(station_id, amount_tokens, transfer_id))

    def transfer_batch(self, transfers: Sequence[TransferCreate]) -> TransferBatchRead:
        """Apply the transfers in order, all or nothing; idempotent by each transfer's id
        (so retried). A failure is the failing transfer's error (``Conflict`` for
        ``insufficient_funds``, ...) with its ``index`` and ``cause``."""
        return self.session.run(calls.transfer_batch(transfers))

    def open_period(
        self, period_id: str, tolls_tokens: Mapping[str, int], cav_id: str | None = None
    ) -> PeriodRead:
        """Each human driver listed commits its toll for a driving period (a trip: any
        number of maneuvers assess it there); with ``cav_id``, only that CAV's lane
        changes may use it. Idempotent by ``period_id``."""
        return self.session.run(calls.open_period(period_id, tolls_tokens, cav_id))

    def close_period(self, period_id: str) -> SettlementRead:
        """Charges to the pool, the rest of each toll back; closing again returns the same."""
        return self.session.run(calls.close_period(period_id))

    def abort_maneuver(self, maneuver_id: str) -> ManeuverRead:
        """End a maneuver early (its participants are told; its period stays to close)."""
        return self.session.run(calls.abort_maneuver(maneuver_id))

    def set_config(self, config: ConfigUpdate | Mapping[str, Any]) -> ConfigRead:
        return self.session.run(calls.set_config(config))
