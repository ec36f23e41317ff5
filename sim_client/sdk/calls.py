"""Every call of the API, once: its method, path, body, answer model and whether the
service makes it idempotent. The sync and async clients run these."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sim_client.sdk.core import Call
from wire.config import ConfigRead, ConfigUpdate
from wire.learning import DriverEvidencePage, DriverModelPage, DriverModelRead
from wire.live import LiveManeuverPage, LiveVehiclePage, ManeuverState, MoneyRead
from wire.regions import RegionCostRead, RegionRead
from wire.relay import RelayAck, RelayBatch, SignedReport
from wire.schemas import (
    AccountEntryRead,
    AdviceRead,
    AssessmentRead,
    CheckpointItem,
    CheckpointRead,
    ControllerTickRead,
    CredentialRead,
    ManeuverCreate,
    ManeuverRead,
    Page,
    PeriodCreate,
    PeriodRead,
    Position,
    PublicKeyRead,
    ReportAck,
    ReportBatch,
    ReportCreate,
    SettlementRead,
    StationType,
    TickCreate,
    TickRead,
    TopUpCreate,
    TransferBatchCreate,
    TransferBatchRead,
    TransferCreate,
    TransferRead,
    VehicleCreate,
    VehicleRead,
    VehicleUpdate,
    VerifyCreate,
    VerifyRead,
    WalletRead,
)
from wire.service import HealthRead, ReadyRead

V1 = "/v1"

# -- relays -------------------------------------------------------------------------------


def relay_reports(items: Sequence[SignedReport]) -> Call[RelayAck]:
    """Many vehicles' signed reports (a roadside unit's batch): a replayed one is ignored."""
    return Call(
        "POST",
        f"{V1}/relay/reports",
        RelayAck,
        f"{len(items)} relayed reports",
        RelayBatch(reports=list(items)),
        idempotent=True,
    )


# -- vehicles -----------------------------------------------------------------------------


def report(station_id: str, reports: ReportCreate | Sequence[ReportCreate]) -> Call[ReportAck]:
    """One report, or a batch (a sequence): a replayed report is ignored as stale."""
    body = reports if isinstance(reports, ReportCreate) else ReportBatch(reports=list(reports))
    return Call(
        "POST",
        f"{V1}/vehicles/{station_id}/reports",
        ReportAck,
        f"report of {station_id}",
        body,
        idempotent=True,
    )


def advice(station_id: str, maneuver_id: str) -> Call[AdviceRead]:
    return Call(
        "GET",
        f"{V1}/vehicles/{station_id}/advice/{maneuver_id}",
        AdviceRead,
        f"advice for {station_id} in {maneuver_id}",
        idempotent=True,
    )


def own_wallet(station_id: str) -> Call[WalletRead]:
    return Call(
        "GET",
        f"{V1}/vehicles/{station_id}/wallet",
        WalletRead,
        f"the wallet of {station_id}",
        idempotent=True,
    )


def request_lane_change(body: ManeuverCreate) -> Call[ManeuverRead]:
    return Call("POST", f"{V1}/maneuvers", ManeuverRead, f"lane change {body.maneuver_id}", body)


def tick(maneuver_id: str, time_s: float) -> Call[TickRead]:
    """Asked for again, a tick returns the recorded one."""
    return Call(
        "POST",
        f"{V1}/maneuvers/{maneuver_id}/ticks",
        TickRead,
        f"tick of {maneuver_id} at {time_s:g} s",
        TickCreate(time_s=time_s),
        idempotent=True,
    )


# -- the operator -------------------------------------------------------------------------


def register(
    station_id: str,
    station_type: StationType,
    proclivity: float = 1.0,
    desired_speed_mps: float | None = None,
    fleet: str | None = None,
    position: tuple[float, float] | None = None,
    sensor_range_m: float | None = None,
) -> Call[CredentialRead]:
    body = VehicleCreate(
        station_id=station_id,
        station_type=station_type,
        proclivity=proclivity,
        desired_speed_mps=desired_speed_mps,
        fleet=fleet,
        position=None if position is None else Position(x_m=position[0], y_m=position[1]),
        sensor_range_m=sensor_range_m,
    )
    return Call("POST", f"{V1}/vehicles", CredentialRead, f"registering {station_id}", body)


def rotate_credential(station_id: str) -> Call[CredentialRead]:
    return Call(
        "POST",
        f"{V1}/vehicles/{station_id}/credentials",
        CredentialRead,
        f"a new credential for {station_id}",
    )


def update_vehicle(
    station_id: str, proclivity: float, desired_speed_mps: float | None = None
) -> Call[VehicleRead]:
    body = VehicleUpdate(proclivity=proclivity, desired_speed_mps=desired_speed_mps)
    return Call(
        "PUT",
        f"{V1}/vehicles/{station_id}",
        VehicleRead,
        f"updating {station_id}",
        body,
        idempotent=True,
    )


def top_up(station_id: str, amount_tokens: int, transfer_id: str) -> Call[TransferRead]:
    """Idempotent by ``transfer_id``: the same id with the same body returns the first."""
    body = TopUpCreate(transfer_id=transfer_id, amount_tokens=amount_tokens)
    return Call(
        "POST",
        f"{V1}/wallets/{station_id}/top-ups",
        TransferRead,
        f"topping up {station_id}",
        body,
        idempotent=True,
    )


def transfer_batch(transfers: Sequence[TransferCreate]) -> Call[TransferBatchRead]:
    """All or nothing; idempotent by each transfer's id, so the batch may be sent again."""
    body = TransferBatchCreate(transfers=list(transfers))
    return Call(
        "POST",
        f"{V1}/transfers/batch",
        TransferBatchRead,
        f"a batch of {len(body.transfers)} transfers",
        body,
        idempotent=True,
    )


def open_period(
    period_id: str, tolls_tokens: Mapping[str, int], cav_id: str | None = None
) -> Call[PeriodRead]:
    body = PeriodCreate(period_id=period_id, cav_id=cav_id, tolls_tokens=dict(tolls_tokens))
    return Call("POST", f"{V1}/periods", PeriodRead, f"opening {period_id}", body, idempotent=True)


def close_period(period_id: str) -> Call[SettlementRead]:
    return Call(
        "POST",
        f"{V1}/periods/{period_id}/close",
        SettlementRead,
        f"closing {period_id}",
        idempotent=True,
    )


def abort_maneuver(maneuver_id: str) -> Call[ManeuverRead]:
    """The operator ends a maneuver (a participant left the road); an ended one is a 409,
    so a retry could not tell its own success from a refusal: not retried."""
    return Call(
        "POST",
        f"{V1}/maneuvers/{maneuver_id}/abort",
        ManeuverRead,
        f"aborting {maneuver_id}",
    )


def set_config(config: ConfigUpdate | Mapping[str, Any]) -> Call[ConfigRead]:
    body = config if isinstance(config, ConfigUpdate) else ConfigUpdate.model_validate(config)
    return Call("PUT", f"{V1}/config", ConfigRead, "configuring", body, idempotent=True)


# -- reads (auditors; the operator may read too) -----------------------------------------


def _get(path: str, model: Any, what: str, **params: Any) -> Call[Any]:
    given = {k: v for k, v in params.items() if v is not None}
    return Call("GET", f"{V1}{path}", model, what, params=given or None, idempotent=True)


def vehicle(station_id: str) -> Call[VehicleRead]:
    return _get(f"/vehicles/{station_id}", VehicleRead, f"reading {station_id}")


def wallet(station_id: str) -> Call[WalletRead]:
    return _get(f"/wallets/{station_id}", WalletRead, f"reading the wallet of {station_id}")


def wallet_entries(station_id: str, after: int = 0, limit: int = 100) -> Call[Page[TransferRead]]:
    return _get(
        f"/wallets/{station_id}/entries",
        Page[TransferRead],
        f"reading the entries of {station_id}",
        after=after,
        limit=limit,
    )


def wallet_history(
    station_id: str, after: int = 0, limit: int = 100
) -> Call[Page[AccountEntryRead]]:
    return _get(
        f"/wallets/{station_id}/history",
        Page[AccountEntryRead],
        f"reading the history of {station_id}",
        after=after,
        limit=limit,
    )


def period(period_id: str) -> Call[PeriodRead]:
    return _get(f"/periods/{period_id}", PeriodRead, f"reading {period_id}")


def period_assessments(
    period_id: str, after: int = 0, limit: int = 100
) -> Call[Page[AssessmentRead]]:
    return _get(
        f"/periods/{period_id}/assessments",
        Page[AssessmentRead],
        f"reading the assessments of {period_id}",
        after=after,
        limit=limit,
    )


def period_transfers(period_id: str, after: int = 0, limit: int = 100) -> Call[Page[TransferRead]]:
    return _get(
        f"/periods/{period_id}/transfers",
        Page[TransferRead],
        f"reading the transfers of {period_id}",
        after=after,
        limit=limit,
    )


def period_controller(
    period_id: str, after_k: int = -1, limit: int = 100
) -> Call[Page[ControllerTickRead]]:
    return _get(
        f"/periods/{period_id}/controller",
        Page[ControllerTickRead],
        f"reading C(k) of {period_id}",
        after_k=after_k,
        limit=limit,
    )


def maneuver(maneuver_id: str) -> Call[ManeuverRead]:
    return _get(f"/maneuvers/{maneuver_id}", ManeuverRead, f"reading {maneuver_id}")


def ticks(maneuver_id: str, after_k: int = -1, limit: int = 500) -> Call[Page[TickRead]]:
    return _get(
        f"/maneuvers/{maneuver_id}/ticks",
        Page[TickRead],
        f"reading the ticks of {maneuver_id}",
        after_k=after_k,
        limit=limit,
    )


def regions() -> Call[Page[RegionRead]]:
    return _get("/regions", Page[RegionRead], "listing the regions of road")


def region_costs(region_id: str, after: int = 0, limit: int = 100) -> Call[Page[RegionCostRead]]:
    what = f"reading the C(k) of region {region_id}"
    return _get(f"/regions/{region_id}/costs", Page[RegionCostRead], what, after=after, limit=limit)


def live_vehicles(after: str | None = None, limit: int = 100) -> Call[LiveVehiclePage]:
    return _get("/live/vehicles", LiveVehiclePage, "listing the vehicles", after=after, limit=limit)


def live_maneuvers(
    state: ManeuverState | None = None, after: str | None = None, limit: int = 100
) -> Call[LiveManeuverPage]:
    value = None if state is None else ManeuverState(state).value
    return _get(
        "/live/maneuvers",
        LiveManeuverPage,
        "listing the maneuvers",
        state=value,
        after=after,
        limit=limit,
    )


def live_money(after: str | None = None, limit: int = 100) -> Call[MoneyRead]:
    return _get("/live/money", MoneyRead, "reading the trips' money", after=after, limit=limit)


# -- learned driver responses (docs/learning.md) ---------------------------------------


def driver_models(
    after: str | None = None, limit: int = 100, stubborn: bool | None = None
) -> Call[DriverModelPage]:
    what = "reading the drivers' learned models"
    return _get(
        "/drivers/models",
        DriverModelPage,
        what,
        after=after,
        limit=limit,
        stubborn=None if stubborn is None else str(stubborn).lower(),
    )


def driver_model(station_id: str) -> Call[DriverModelRead]:
    what = f"reading the learned model of {station_id}"
    return _get(f"/drivers/{station_id}/model", DriverModelRead, what)


def driver_evidence(
    station_id: str, after: int | None = None, limit: int = 100
) -> Call[DriverEvidencePage]:
    what = f"reading the evidence on {station_id}"
    return _get(
        f"/drivers/{station_id}/evidence", DriverEvidencePage, what, after=after, limit=limit
    )


def own_model(station_id: str) -> Call[DriverModelRead]:
    what = f"reading what the SP learned of {station_id}"
    return _get(f"/vehicles/{station_id}/model", DriverModelRead, what)


def own_evidence(
    station_id: str, after: int | None = None, limit: int = 100
) -> Call[DriverEvidencePage]:
    what = f"reading the evidence on {station_id}"
    return _get(
        f"/vehicles/{station_id}/model/evidence", DriverEvidencePage, what, after=after, limit=limit
    )


def config() -> Call[ConfigRead]:
    return _get("/config", ConfigRead, "reading the configuration")


def verify() -> Call[VerifyRead]:
    return _get("/ledger/verify", VerifyRead, "verifying the ledger")


def verify_against(
    checkpoints: Sequence[CheckpointItem], trusted_keys: Sequence[str]
) -> Call[VerifyRead]:
    """A read: sent again, it verifies again."""
    body = VerifyCreate(checkpoints=list(checkpoints), trusted_keys=list(trusted_keys))
    return Call(
        "POST",
        f"{V1}/ledger/verify",
        VerifyRead,
        f"verifying the ledger against {len(body.checkpoints)} checkpoints",
        body,
        idempotent=True,
    )


def checkpoint() -> Call[CheckpointRead]:
    return _get("/ledger/checkpoint", CheckpointRead, "a signed checkpoint of the ledger")


def public_key() -> Call[PublicKeyRead]:
    return _get("/ledger/public-key", PublicKeyRead, "the ledger's checkpoint key")


def health() -> Call[HealthRead]:
    return Call("GET", "/healthz", HealthRead, "health", idempotent=True)


def ready() -> Call[ReadyRead]:
    return Call("GET", "/readyz", ReadyRead, "readiness", idempotent=True)
