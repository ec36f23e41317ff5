"""What the SP believes of each participant at t_k: its own report, checked against what
the CAVs around it observe and against its own kinematics (``planner.measurement``).

Trust model (docs/security.md): as in the paper, the SP measures the human drivers
through its compliant agents. CAVs are the SP's own sensors and believed. A human driver
the CAVs observe near t_k is measured from their fused observations, whatever it says of
itself, and only by what lies beyond their stated uncertainty (its error is reduced by
``ALLOWANCE_SIGMAS`` standard deviations of the fused estimate: sensing noise charges
nobody); a self-report that disagrees with them is flagged. A driver no CAV observes is
measured from its own report when that is near t_k and kinematically possible, and is
non-compliant when nothing credible says where it is.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from app.errors import Conflict
from app.settings import Settings
from planner.measurement import (
    Sample,
    Seen,
    Source,
    consistent,
    fuse,
    kinematically_consistent,
    nearest_sample,
    state_at,
)
from planner.vehicles import VehicleLimits, VehicleState
from registry import Around, ObservationRecord, Registry, StateReport


def sample_of(report: StateReport) -> Sample:
    state = VehicleState(report.x_m, report.y_m, report.heading_rad, report.speed_mps)
    return Sample(report.generation_time_s, state, report.accel_mps2)


def seen_of(record: ObservationRecord) -> Seen:
    o = record.observation
    return Seen(
        record.generation_time_s, o.x_m, o.y_m, o.speed_mps, o.sigma_position_m,
        o.sigma_speed_mps, record.observer_id,
    )  # fmt: skip


ALLOWANCE_SIGMAS = 2.0
"""How much of an observation-based error is forgiven as sensing noise, in standard
deviations of the fused estimate."""


@dataclass
class Measurement:
    """Every participant's state at t_k, where it came from, the part of its error that
    sensing noise explains, and what the tick notes."""

    states: dict[str, VehicleState] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    allowances: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    flagged: list[str] = field(default_factory=list)
    """Human drivers whose self-report the observations contradict."""


class Measurer:
    def __init__(self, registry: Registry, settings: Settings) -> None:
        self.registry, self.settings = registry, settings

    def measure(
        self,
        participants: Sequence[str],
        humans: Sequence[str],
        time_s: float,
        sampling_period_s: float,
        limits: VehicleLimits,
        wait: bool = True,
        read: Around | None = None,
    ) -> Measurement:
        """The participants' states at t_k. With ``wait``, every participant must have
        reported by t_k - Delta/2 (a stepped tick waits for its reports: 409). ``read``:
        the tick's reads made already (``window_s`` wide; every participant among them)."""
        window = self.window_s(sampling_period_s)
        if read is None:
            latest = self.registry.reports.latest(list(participants))
            self._check_reported(participants, latest, time_s, sampling_period_s, wait)
            history = self.registry.reports.between(participants, time_s - window, time_s + window)
            seen = self.registry.reports.observations_between(
                humans, time_s - window, time_s + window
            )
        else:
            latest, history, seen = read.latest, read.history, read.observations
            self._check_reported(participants, latest, time_s, sampling_period_s, wait)
        result = Measurement()
        for v in participants:
            samples = [sample_of(r) for r in (*history.get(v, []), latest[v])]
            if v in humans:
                self._human(v, samples, [seen_of(r) for r in seen.get(v, [])], time_s, window,
                            limits, result)  # fmt: skip
            else:
                result.states[v] = state_at(samples, time_s).state
                result.sources[v] = Source.REPORT
            self._note_offset(v, samples, time_s, sampling_period_s, result)
        return result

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
    ) -> None:
        late = sorted(
            v
            for v in participants
            if v not in latest
            or (wait and latest[v].generation_time_s < time_s - sampling_period_s / 2)
        )
        if late:
            raise Conflict(f"waiting for state reports at t = {time_s} from {late}")

    def _human(
        self,
        vehicle_id: str,
        samples: list[Sample],
        seen: list[Seen],
        time_s: float,
        window: float,
        limits: VehicleLimits,
        result: Measurement,
    ) -> None:
        measured = state_at(samples, time_s)
        credible = abs(measured.offset_s(time_s)) <= window and self._kinematic(
            samples, measured.sample, limits
        )
        estimate = fuse(seen, time_s, self.settings.observation_sigma_floor_m)
        sigma_self = self.settings.self_report_sigma_m
        if estimate is not None:
            result.states[vehicle_id] = estimate.state()
            result.sources[vehicle_id] = Source.OBSERVATION
            result.allowances[vehicle_id] = ALLOWANCE_SIGMAS * estimate.sigma_position_m
            if not (credible and consistent(measured.state, estimate, sigma_self)):
                result.flagged.append(vehicle_id)
                result.notes.append(
                    f"the report of {vehicle_id} disagrees with what "
                    f"{', '.join(estimate.observers)} observed: measured from their view"
                )
        elif credible:
            result.states[vehicle_id] = measured.state
            result.sources[vehicle_id] = Source.REPORT
        else:
            result.states[vehicle_id] = measured.state  # for planning around it only
            result.sources[vehicle_id] = Source.NONE
            result.notes.append(
                f"nothing credible says where {vehicle_id} is at t_k: measured non-compliant"
            )

    def _kinematic(self, samples: list[Sample], nearest: Sample, limits: VehicleLimits) -> bool:
        """The report the state comes from is one the vehicle could have made after the
        one before it."""
        earlier = [s for s in samples if s.time_s < nearest.time_s]
        if not earlier:
            return True
        previous = max(earlier, key=lambda s: s.time_s)
        return kinematically_consistent(
            previous,
            nearest,
            limits.accel_min_mps2,
            limits.accel_max_mps2,
            self.settings.self_report_sigma_m,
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
