"""What the SP believes of each participant at t_k: its own report, checked against what
the CAVs and roadside units around it observe and against its own kinematics
(``planner.measurement``, ``planner.evidence``).

Trust model (docs/security.md): as in the paper, the SP measures the human drivers
through its compliant agents, but an observation is evidence, weighed as such: it counts
only from an observer in good standing whose own position is credible and that puts the
driver within its sensor range; observers that disagree with a majority of the others
are gated out (and lose standing if they keep at it); no observer weighs more than half
of a view. A driver observed so is measured from the view, only by what lies beyond its
stated uncertainty (``ALLOWANCE_SIGMAS`` standard deviations: sensing noise charges
nobody), and by the least the agreed group's views support (one of its members cannot
raise a charge); a self-report a majority contradicts is flagged. Where the sources
disagree and nothing decides between them (one observer against the driver's own
kinematically consistent report, or observers split evenly), the measurement is
contested: the driver is charged only what every view agrees on (the least of their
errors). A driver no one observes is measured from its own report when that is near t_k
and kinematically possible, and is non-compliant when nothing credible says where it is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from app.errors import Conflict
from app.settings import Settings
from app.sp.observers import Observers, credible_samples, sample_of
from planner.evidence import Evidence, everyone, weigh
from planner.measurement import (
    FusedView,
    Sample,
    Seen,
    Source,
    consistent,
    nearest_sample,
    state_at,
)
from planner.vehicles import VehicleLimits, VehicleState
from registry import Around, ObservationRecord, Registry, StateReport
from registry.observers.records import Verdicts


def seen_of(record: ObservationRecord) -> Seen:
    o = record.observation
    return Seen(
        record.generation_time_s,
        o.x_m,
        o.y_m,
        o.speed_mps,
        o.sigma_position_m,
        o.sigma_speed_mps,
        record.observer_id,
    )


ALLOWANCE_SIGMAS = 2.0
"""How much of an observation-based error is forgiven as sensing noise, in standard
deviations of the fused estimate."""


View = tuple[VehicleState, float]
"""A state a driver may be measured from, with the part of its error forgiven."""


@dataclass
class Measurement:
    """Every participant's state at t_k, where it came from, the part of its error that
    sensing noise explains, and what the tick notes."""

    states: dict[str, VehicleState] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    allowances: dict[str, float] = field(default_factory=dict)
    alternatives: dict[str, list[View]] = field(default_factory=dict)
    """Other views a driver may be measured from: it is charged the least error of all."""
    notes: list[str] = field(default_factory=list)
    flagged: list[str] = field(default_factory=list)
    """Human drivers whose self-report the observations contradict."""
    verdicts: dict[str, Verdicts] = field(default_factory=dict)
    """What this tick found of each observer (agreed, disagreed, contested)."""

    def judge(self, evidence: Evidence) -> None:
        def add(observer: str, v: Verdicts) -> None:
            self.verdicts[observer] = self.verdicts.get(observer, Verdicts()) + v

        if evidence.contested:
            for o in everyone(evidence):
                add(o, Verdicts(contested=1))
            return
        if len(evidence.agreed) >= 2:  # a lone observer agrees with nobody: no credit
            for o in evidence.agreed:
                add(o, Verdicts(agreed=1))
        for o in evidence.disagreed:
            add(o, Verdicts(disagreed=1))


def _view(estimate: FusedView) -> View:
    return estimate.state(), ALLOWANCE_SIGMAS * estimate.sigma_position_m


class Measurer:
    def __init__(self, registry: Registry, settings: Settings) -> None:
        self.registry, self.settings = registry, settings
        self.observers = Observers(registry, settings)

    def measure(
        self,
        participants: Sequence[str],
        humans: Sequence[str],
        time_s: float,
        sampling_period_s: float,
        limits: VehicleLimits,
        wait: bool = True,
        read: Around | None = None,
        heard: Mapping[str, float] | None = None,
    ) -> Measurement:
        """The participants' states at t_k. With ``wait``, every participant must have
        reported by t_k - Delta/2 (a stepped tick waits for its reports: 409). ``read``:
        the tick's reads made already (``window_s`` wide; every participant among them).
        ``heard``: the latest report time of each vehicle as this process received it; a
        vehicle heard by t_k - Delta/2 whose report is not stored (acknowledged, then lost
        in a database crash) is not waited for: its state is predicted."""
        window = self.window_s(sampling_period_s)
        if read is None:
            latest = self.registry.reports.latest(list(participants))
            self._check_reported(participants, latest, time_s, sampling_period_s, wait, heard)
            history = self.registry.reports.between(participants, time_s - window, time_s + window)
            seen = self.registry.reports.observations_between(
                humans, time_s - window, time_s + window
            )
        else:
            latest, history, seen = read.latest, read.history, read.observations
            self._check_reported(participants, latest, time_s, sampling_period_s, wait, heard)
        samples = {
            v: [sample_of(r) for r in (*history.get(v, []), latest[v])] for v in participants
        }
        observed = {v: [seen_of(r) for r in seen.get(v, [])] for v in humans}
        observer_ids = [s.observer_id for obs in observed.values() for s in obs]
        observers = self.observers.of(observer_ids, time_s, window, limits, samples)
        result = Measurement()
        for v in participants:
            if v in humans:
                evidence = weigh(
                    observed[v], observers, time_s, self.settings.observation_sigma_floor_m
                )
                self._human(v, samples[v], evidence, time_s, window, limits, result)
            else:
                result.states[v] = state_at(samples[v], time_s).state
                result.sources[v] = Source.REPORT
            self._note_offset(v, samples[v], time_s, sampling_period_s, result)
        return result

    def uncorroborated(
        self, vehicle_id: str, time_s: float, sampling_period_s: float, limits: VehicleLimits
    ) -> str | None:
        """Why no other source corroborates where the vehicle says it is at ``time_s``
        (None: the observers that count agree with its own report)."""
        window = self.window_s(sampling_period_s)
        ids = [vehicle_id]
        latest = self.registry.reports.latest(ids)
        if vehicle_id not in latest:
            return "it has not reported"
        history = self.registry.reports.between(ids, time_s - window, time_s + window)
        samples = [sample_of(r) for r in (*history.get(vehicle_id, []), latest[vehicle_id])]
        seen = self.registry.reports.observations_between(ids, time_s - window, time_s + window)
        observed = [seen_of(r) for r in seen.get(vehicle_id, []) if r.observer_id != vehicle_id]
        observers = self.observers.of(
            [s.observer_id for s in observed], time_s, window, limits, {vehicle_id: samples}
        )
        evidence = weigh(observed, observers, time_s, self.settings.observation_sigma_floor_m)
        if evidence.view is None:
            return "no other observer (a CAV or a roadside unit in range) sees it near t_0"
        if evidence.contested:
            return "the observers that see it disagree on where it is"
        own = state_at(samples, time_s).state
        if not consistent(own, evidence.view, self.settings.self_report_sigma_m):
            return f"its report disagrees with what {', '.join(evidence.view.observers)} observed"
        return None

    def window_s(self, sampling_period_s: float) -> float:
        """Half the width of the window of reports and observations a tick reads."""
        return self.settings.measurement_window_periods * sampling_period_s

    @staticmethod
    def _check_reported(
        participants: Sequence[str],
        latest: Mapping[str, StateReport],
        time_s: float,
        sampling_period_s: float,
        wait: bool,
        heard: Mapping[str, float] | None = None,
    ) -> None:
        due = time_s - sampling_period_s / 2
        heard = heard or {}
        late = sorted(
            v
            for v in participants
            if v not in latest
            or (
                wait
                and latest[v].generation_time_s < due
                and heard.get(v, -math.inf) < due  # heard: stored late or lost, predicted
            )
        )
        if late:
            raise Conflict(f"waiting for state reports at t = {time_s} from {late}")

    def _human(
        self,
        vehicle_id: str,
        samples: list[Sample],
        evidence: Evidence,
        time_s: float,
        window: float,
        limits: VehicleLimits,
        result: Measurement,
    ) -> None:
        measured = state_at(samples, time_s)
        credible = abs(measured.offset_s(time_s)) <= window and credible_samples(
            samples, measured.sample, limits, self.settings.self_report_sigma_m
        )
        result.judge(evidence)
        for observer, reason in sorted(evidence.dropped.items()):
            result.notes.append(
                f"{observer}'s observation of {vehicle_id} does not count: {reason}"
            )
        view = evidence.view
        if view is None:
            result.states[vehicle_id] = measured.state  # planned around if not credible
            result.sources[vehicle_id] = Source.REPORT if credible else Source.NONE
            if not credible:
                result.notes.append(
                    f"nothing credible says where {vehicle_id} is at t_k: measured non-compliant"
                )
            return
        agrees = credible and consistent(measured.state, view, self.settings.self_report_sigma_m)
        if evidence.contested or (evidence.single and credible and not agrees):
            self._contested(vehicle_id, measured.state, credible, evidence, result)
            return
        result.states[vehicle_id], result.allowances[vehicle_id] = _view(view)
        result.sources[vehicle_id] = Source.OBSERVATION
        if evidence.leave_one_out:
            result.alternatives[vehicle_id] = [_view(e) for e in evidence.leave_one_out]
        if evidence.disagreed:
            result.notes.append(
                f"{', '.join(evidence.disagreed)} disagreed with the other observers of "
                f"{vehicle_id}: gated out"
            )
        if not agrees:
            result.flagged.append(vehicle_id)
            result.notes.append(
                f"the report of {vehicle_id} disagrees with what "
                f"{', '.join(view.observers)} observed: measured from their view"
            )

    @staticmethod
    def _contested(
        vehicle_id: str,
        reported: VehicleState,
        credible: bool,
        evidence: Evidence,
        result: Measurement,
    ) -> None:
        """The sources disagree and nothing decides: every view (and the driver's own
        credible report) may measure it, and it is charged the least of their errors. It
        is planned around where its own credible report puts it, else the largest group's
        view (one observer must not move a car the driver's own report places)."""
        assert evidence.view is not None
        views = [_view(e) for e in (evidence.view, *evidence.alternatives, *evidence.leave_one_out)]
        if credible:
            views.append((reported, 0.0))
        primary = views.pop() if credible else views.pop(0)
        result.states[vehicle_id], result.allowances[vehicle_id] = primary
        result.alternatives[vehicle_id] = views
        result.sources[vehicle_id] = Source.CONTESTED
        sides = [", ".join(e.observers) for e in (evidence.view, *evidence.alternatives)]
        if credible:
            sides.append(f"{vehicle_id}'s own report")
        result.notes.append(
            f"the sources on {vehicle_id} disagree ({' / '.join(sides)}): contested, "
            "charged only what they agree on"
        )

    @staticmethod
    def _note_offset(
        vehicle_id: str,
        samples: list[Sample],
        time_s: float,
        sampling_period_s: float,
        result: Measurement,
    ) -> None:
        nearest = nearest_sample(samples, time_s)
        if abs(time_s - nearest.time_s) > sampling_period_s / 2:
            result.notes.append(
                f"no report from {vehicle_id} within Delta/2 of t_k: its state is predicted "
                f"from its report at {nearest.time_s} s"
            )
