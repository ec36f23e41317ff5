"""The SP's registry: what it knows besides money, split by domain.

- ``vehicles``: station type, the SP's priors (q_i, desired speed), the credential's
  SHA-256 and when it expires;
- ``reports``: each vehicle's latest state report and its reports of the last
  ``REPORT_HISTORY_S`` seconds, so a tick at t_k uses the report nearest t_k;
- ``maneuvers``: a lane change by one CAV (participants, phase, the process snapshot, a
  version for optimistic concurrency between SP processes) and its append-only ticks;
- ``periods``: the CAV a period is opened for and the fleets it admits;
- ``config``: the operator's parameter overrides, versioned;
- ``observers``: how often each observer (a CAV, a roadside unit) agreed with the others,
  and whether its observations still count;
- ``responses``: each human driver's learned response to the costs and the evidence of
  every maneuver behind it;
- ``regions``: each region of road's C(k) history, and the stepped ticks' measurements
  waiting for their instant's close.

Each domain has its rows (``models``), its typed records (``records``) and its queries
(``service``), over ``db``'s engine and transactions. Tokens live in ``ledger``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from sqlalchemy import Engine

from db.base import Base
from db.ids import ID_REGEX
from db.unit import Part
from registry.config.service import ConfigStore
from registry.maneuvers.periods import PeriodStore
from registry.maneuvers.records import ManeuverRecord, ScheduledManeuver, StoredTick, TickSave
from registry.maneuvers.service import ManeuverStore
from registry.observers.records import ObserverStanding, Verdicts
from registry.observers.service import ObserverStore
from registry.regions.records import Measure, Mover, RegionCost, Standing, instant_us
from registry.regions.service import RegionStore
from registry.reports.around import Around, Near
from registry.reports.records import (
    MAX_BATCH_REPORTS,
    MAX_OBSERVATIONS,
    REPORT_HISTORY_S,
    ClockBounds,
    Observation,
    ObservationRecord,
    Outcome,
    StateReport,
)
from registry.reports.service import ReportStore
from registry.responses.records import DriverModelRecord, EvidenceRecord, Learned
from registry.responses.service import ResponseStore
from registry.vehicles.records import STATION_TYPES, VehicleRecord
from registry.vehicles.service import Station, VehicleStore


class Registry:
    """The stores on one engine (SQLite or PostgreSQL)."""

    def __init__(
        self,
        engine: Engine,
        clock: Callable[[], float] = time.time,
        history_spacing_s: float = 0.0,
        clock_bounds: ClockBounds | None = None,
    ) -> None:
        self.engine = engine
        self.vehicles = VehicleStore(engine, clock)
        self.reports = ReportStore(engine, clock, history_spacing_s, clock_bounds)
        self.maneuvers = ManeuverStore(engine, clock)
        self.periods = PeriodStore(engine, clock)
        self.config = ConfigStore(engine, clock)
        self.observers = ObserverStore(engine, clock)
        self.responses = ResponseStore(engine, clock)
        self.regions = RegionStore(engine, clock)

    def create_schema(self) -> None:
        """Create the registry's tables (embedded use and tests; production runs
        ``alembic upgrade head``)."""
        tables = [t for name, t in Base.metadata.tables.items() if name.startswith("sp_")]
        Base.metadata.create_all(self.engine, tables=tables)


__all__ = [
    "Around",
    "ID_REGEX",
    "MAX_BATCH_REPORTS",
    "MAX_OBSERVATIONS",
    "ClockBounds",
    "DriverModelRecord",
    "EvidenceRecord",
    "Learned",
    "Observation",
    "ObservationRecord",
    "ObserverStanding",
    "Outcome",
    "REPORT_HISTORY_S",
    "STATION_TYPES",
    "ManeuverRecord",
    "Measure",
    "Mover",
    "Near",
    "Part",
    "RegionCost",
    "Registry",
    "StateReport",
    "Standing",
    "Station",
    "ScheduledManeuver",
    "StoredTick",
    "TickSave",
    "VehicleRecord",
    "Verdicts",
    "instant_us",
]
