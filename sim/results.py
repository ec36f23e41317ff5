"""One run of a scenario, in-process or through the service: every tick record the SP
decided and everything the vehicles did, with the views the figures and tables read."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

from planner.compliance import ControllerMode
from planner.record import Phase, TickRecord, finite_or_none
from sim.scenario import Scenario
from sim.world import Trace


@dataclass
class RunResult:
    """A closed-loop run. Times (the trace's, the series') count from t_0."""

    scenario: Scenario
    mode: ControllerMode
    records: list[TickRecord]
    trace: Trace
    tick_times_s: list[float] = field(default_factory=list)
    """Wall time of the SP's work per tick (in-process runs only)."""
    ledger_verified: bool | None = None
    """The ledger's verdict after the run (runs through the service only)."""
    tokens: dict[str, dict[str, int]] = field(default_factory=dict)
    """Each human driver's tokens committed, forfeited and refunded (through the service)."""
    participants: list[list[str]] = field(default_factory=list)
    """Who took part after each tick, as the service stored it: C, U and S(t_k) (runs
    through the service on the stepped clock only; empty otherwise)."""

    @property
    def last(self) -> TickRecord:
        return self.records[-1]

    @property
    def feasible(self) -> bool:
        return self.last.phase is Phase.COMPLETED

    @property
    def numbering(self) -> dict[str, int]:
        """The paper's numbering of S(t_0): 1 = front."""
        return self.last.numbering

    @property
    def t_lateral_s(self) -> float | None:
        return self.last.t_lateral_s

    @property
    def maneuver_time_s(self) -> float:
        value = self.last.maneuver_time_s
        return math.inf if value is None or not self.feasible else value

    @property
    def triplet(self) -> list[str]:
        """C, i* and i*+1 (the virtual vehicles left out)."""
        pair = self.last.pair
        ids = [self.scenario.merging.id]
        if pair is not None:
            ids += [i for i in (pair.front_id, pair.rear_id) if i is not None]
        return ids

    @property
    def energy(self) -> float:
        """Integral of u^2 over [t_0, t_f^l] summed over C, i* and i*+1 (inf if infeasible)."""
        if not self.feasible:
            return math.inf
        return sum(self.trace.energy(vid, self.maneuver_time_s) for vid in self.triplet)

    def assessed(self) -> list[TickRecord]:
        """The records that measured the agents (every tick until the maneuver ended)."""
        return [r for r in self.records if r.assessment is not None]

    def solve_times_ms(self) -> dict[str, list[float]]:
        times: dict[str, list[float]] = {}
        for record in self.records:
            for kind, values in record.solve_ms.items():
                times.setdefault(kind, []).extend(values)
        return times

    def summary(self) -> dict[str, Any]:
        """The machine-readable result (keys documented in docs/planner.md, "summary.json")."""
        assessed = self.assessed()
        last = assessed[-1].assessment if assessed else None
        pair = self.last.pair
        humans = [v.id for v in self.scenario.fast_lane if v.kind == "HDV"]
        agents = {} if last is None else last.agents
        summary: dict[str, Any] = {
            "scenario": self.scenario.meta.name,
            "mode": self.mode.value,
            "merging_pair": None if pair is None else list(pair.numbering),
            "merging_pair_ids": None if pair is None else [pair.front_id, pair.rear_id],
            "numbering": self.numbering,
            "feasible": self.feasible,
            "t_lateral_s": self.t_lateral_s,
            "maneuver_time_s": finite_or_none(self.maneuver_time_s),
            "energy": finite_or_none(self.energy),
            "C_final": None if last is None else last.global_cost,
            "c_final": {h: agents[h].individual_cost for h in humans if h in agents},
            "Mbar_final": {v: a.compliance_avg for v, a in agents.items()},
            "P_final": {h: agents[h].compliance_probability for h in humans if h in agents},
            "ticks": len(assessed),
            "solve_ms_median": {
                kind: statistics.median(values)
                for kind, values in sorted(self.solve_times_ms().items())
                if values
            },
        }
        if self.ledger_verified is not None:
            summary["ledger_verified"] = self.ledger_verified
            summary["tokens"] = self.tokens
        return summary

    def series(self) -> dict[str, Any]:
        """Per-tick time series for figures and CSV, in the paper's symbols: t, C, c_i,
        Mbar_i, M_i, P_i, e_i, and every vehicle's [t, x, y, v]."""
        rows = []
        start = self.records[0].time_s
        for record in self.assessed():
            assert record.assessment is not None
            agents = record.assessment.agents
            rows.append(
                {
                    "t_s": record.time_s - start,
                    "C": record.costs_in_force.global_cost,
                    "c": dict(record.costs_in_force.individual_cost),
                    "Mbar": {v: a.compliance_avg for v, a in agents.items()},
                    "M": {v: a.compliance for v, a in agents.items()},
                    "P": {v: a.compliance_probability for v, a in agents.items()},
                    "e": {v: a.error for v, a in agents.items()},
                    "pair": None if record.pair is None else list(record.pair.numbering),
                }
            )
        positions = {
            vid: [
                [t, s.x_m, s.y_m, s.speed_mps]
                for t, s in zip(self.trace.times_s, states, strict=True)
            ]
            for vid, states in self.trace.states.items()
        }
        return {"compliance": rows, "positions": positions}


def on_grid(t_s: float, step_s: float) -> float:
    """A time on the sampling grid, without float noise (0.30000000000000004 -> 0.3)."""
    return round(round(t_s / step_s) * step_s, 9)


def gridded_summary(result: RunResult) -> dict[str, Any]:
    """``result.summary()`` with t^l on the sampling grid (3.8, not 3.800000000000002)."""
    summary = result.summary()
    if summary["t_lateral_s"] is not None:
        step = result.scenario.maneuver.sampling_period_s
        summary["t_lateral_s"] = on_grid(summary["t_lateral_s"], step)
    return summary
