"""What the SP learns of each human driver, and when (docs/learning.md).

At the end of every maneuver (completed, failed, abandoned, aborted, lost) each human
driver it measured adds the maneuver's evidence to its model (``planner.response``): the
costs each tick published and the compliance measured after them. Per maneuver and not
per tick: a maneuver's ticks are one situation (the same pair, the same neighbours, eq. 3's
window running across them), the update is a Newton solve the tick's Delta has no room for,
and it writes once per driver where the trip's c_i and M̄_i are written anyway. The
evidence row is keyed by driver and maneuver, so a replica that takes a maneuver over and
ends it again adds nothing. A failure to learn (the database gone at that instant) is
logged and fails no tick; the ticks stay stored, and the maneuver is learned from at the
next housekeeping round (``retry``; a process that dies first forgets it: its evidence is
missing from the models, though still in its ticks).

When the scenario or the operator's configuration says ``learning.mode = "plan"``, every
tick plans with the models of its drivers (``LearnedResponses``: the merge's chance
constraint, stubborn drivers planned around); ``learn`` learns and plans as the paper; ``off``
(the default) does neither.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from app.sp.parameters import Parameters
from app.sp.reform import Change
from ledger.errors import NotFound
from planner.record import TickRecord
from planner.response import (
    LearnedResponses,
    ManeuverEvidence,
    ResponseModel,
    ResponsePrior,
    evidence_of,
)
from planner.vehicles import VehicleKind
from registry import DriverModelRecord, EvidenceRecord, Learned, ManeuverRecord, Registry
from sim.learning_mode import Learning as LearningSection
from sim.learning_mode import StubbornToll

log = logging.getLogger("app")

TICKS_PER_READ = 500
"""Ticks read per query when a maneuver's evidence is gathered."""
MAX_PENDING = 10_000
"""Maneuvers whose learning failed that a process remembers to retry, at most."""


@dataclass(frozen=True)
class ModelsFound:
    """One page of the registry's driver models (the route answers it as
    ``wire.learning.DriverModelPage``)."""

    items: list[DriverModelRecord]
    next_after: str | None


@dataclass(frozen=True)
class EvidenceFound:
    """One page of a driver's evidence (answered as ``wire.learning.DriverEvidencePage``)."""

    items: list[EvidenceRecord]
    next_after: int | None


def model_of(record: DriverModelRecord) -> ResponseModel:
    return ResponseModel.from_dict(record.model)


class Learning:
    """Learns at each maneuver's end (``Maneuvers`` calls it after the last tick's
    listeners); reads for planning and for the routes."""

    def __init__(self, registry: Registry, parameters: Parameters) -> None:
        self.registry, self.parameters = registry, parameters
        self.pending: dict[str, ManeuverRecord] = {}
        """Maneuvers whose learning failed, to retry (``retry``)."""

    def learn_safely(self, maneuver: ManeuverRecord) -> None:
        """Learn from the ended maneuver; a failure is logged, never the tick's (its ticks
        stay stored: nothing is lost)."""
        try:
            self.learn(maneuver)
        except Exception:  # noqa: BLE001 - the tick is stored and answered already
            log.warning("learning from maneuver %s failed", maneuver.maneuver_id, exc_info=True)
            if len(self.pending) < MAX_PENDING:
                self.pending[maneuver.maneuver_id] = maneuver
            return
        self.pending.pop(maneuver.maneuver_id, None)

    def retry(self) -> list[str]:
        """Learn from the maneuvers whose learning failed (a housekeeping round): the ones
        learned now."""
        done = []
        for maneuver in list(self.pending.values()):
            self.learn_safely(maneuver)
            if maneuver.maneuver_id not in self.pending:
                done.append(maneuver.maneuver_id)
        return done

    # -- learning --------------------------------------------------------------------------

    def learn(self, maneuver: ManeuverRecord) -> list[DriverModelRecord]:
        """Add the maneuver's evidence to the model of each human driver it measured."""
        section = self.section(maneuver.config)
        if not section.learns:
            return []
        records = self._records(maneuver.maneuver_id)
        measured = sorted({a for r in records if r.assessment for a in r.assessment.agents})
        drivers = {
            v: r
            for v, r in self.registry.vehicles.many(measured).items()
            if r.station_type == "HDV"
        }
        compliance = self.parameters.setup(maneuver.config).params.compliance
        learned = []
        for driver, vehicle in sorted(drivers.items()):
            prior = section.prior(
                vehicle.proclivity, compliance.w_q, compliance.w_c, compliance.w_i
            )
            evidence = evidence_of(records, driver)
            learned.append(
                self.registry.responses.learn(
                    driver,
                    maneuver.maneuver_id,
                    _evidence_document(evidence),
                    _updater(prior, evidence, section),
                )
            )
        return learned

    def _records(self, maneuver_id: str) -> list[TickRecord]:
        records: list[TickRecord] = []
        after = -1
        while True:
            page = self.registry.maneuvers.ticks(maneuver_id, after, TICKS_PER_READ)
            records += [TickRecord.from_dict(t.record) for t in page]
            if len(page) < TICKS_PER_READ:
                return records
            after = page[-1].k

    def section(self, config: dict[str, Any]) -> LearningSection:
        return self.parameters.setup(config).learning

    # -- planning --------------------------------------------------------------------------

    def for_planning(
        self, config: dict[str, Any], drivers: Sequence[str]
    ) -> LearnedResponses | None:
        """The models a tick plans with (None: the paper's planning)."""
        section = self.section(config)
        if not section.plans or not drivers:
            return None
        found = self.registry.responses.many(list(drivers))
        return LearnedResponses(
            {v: model_of(r) for v, r in found.items()},
            frozenset(v for v, r in found.items() if r.stubborn),
            section.min_success,
            section.forecast_tolerance,
        )

    def exempt(self, config: dict[str, Any], drivers: Sequence[str]) -> set[str]:
        """The drivers planned around unmeasured (no toll charged): flagged stubborn, when
        the operator's policy exempts them and the SP plans with what it learned."""
        section = self.section(config)
        if not section.plans or section.stubborn_toll is not StubbornToll.EXEMPT:
            return set()
        found = self.registry.responses.many(list(drivers))
        return {v for v, r in found.items() if r.stubborn}

    def exempt_joined(self, config: dict[str, Any], change: Change) -> Change:
        """The drivers who came into S(t) at this tick, with the exempt among them planned
        around unmeasured (and said so)."""
        drivers = [i.vehicle_id for i in change.joined if i.kind is VehicleKind.HDV and i.measured]
        exempt = self.exempt(config, drivers) if drivers else set()
        if not exempt:
            return change
        joined = [
            replace(i, measured=False) if i.vehicle_id in exempt else i for i in change.joined
        ]
        notes = [f"{v} is flagged stubborn and exempt from tolls: not measured" for v in exempt]
        trips = {v: p for v, p in change.trips.items() if v not in exempt}
        return replace(change, joined=joined, notes=[*change.notes, *notes], trips=trips)

    # -- reading -----------------------------------------------------------------------------

    def one(self, vehicle_id: str) -> DriverModelRecord:
        found = self.registry.responses.get(vehicle_id)
        if found is None:
            self._unknown(vehicle_id)
        assert found is not None
        return found

    def page(self, after: str | None, limit: int, stubborn: bool | None) -> ModelsFound:
        found = self.registry.responses.page(after, limit + 1, stubborn)
        items = found[:limit]
        return ModelsFound(items, items[-1].vehicle_id if len(found) > limit else None)

    def evidence(self, vehicle_id: str, after: int | None, limit: int) -> EvidenceFound:
        self.one(vehicle_id)
        found = self.registry.responses.evidence(vehicle_id, after, limit + 1)
        items = found[:limit]
        return EvidenceFound(items, items[-1].seq if len(found) > limit else None)

    def _unknown(self, vehicle_id: str) -> None:
        vehicle = self.registry.vehicles.many([vehicle_id]).get(vehicle_id)
        if vehicle is None:
            raise NotFound(f"no vehicle {vehicle_id!r}")
        if vehicle.station_type != "HDV":
            raise NotFound(
                f"{vehicle_id!r} is a {vehicle.station_type}: only human drivers are learned"
            )
        raise NotFound(f"nothing learned of {vehicle_id!r} yet: it has ended no maneuver")


def _updater(prior: ResponsePrior, evidence: ManeuverEvidence, section: LearningSection) -> Any:
    rule = section.rule()

    def update(current: dict[str, Any] | None) -> Learned:
        model = (
            ResponseModel.from_prior(prior) if current is None else ResponseModel.from_dict(current)
        )
        after = model.update(evidence)
        return Learned(after.as_dict(), after.stubborn(rule), after.maneuvers)

    return update


def _evidence_document(evidence: ManeuverEvidence) -> dict[str, Any]:
    return {
        "ticks": evidence.ticks,
        "global_cost": list(evidence.global_cost),
        "individual_cost": list(evidence.individual_cost),
        "compliance": list(evidence.compliance),
    }
