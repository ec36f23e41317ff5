"""Cooperation compliance control (paper Sec. II and eq. 18).

The feedback loop, with the indexing this module uses (k counts sampling times t_k,
t_k = t_0 + k Delta):

    M_i(k)       measured compliance at t_k              (eq. 18, or Remark 1)
    Mbar_i(k)  = gamma * Mbar_i(k-1) + (1 - gamma) * M_i(k)   (eq. 3, recursive form)
    P_i(k+1)   = p(w_q q_i + w_c C(k) + w_i c_i(k))      (eqs. 5-6: the costs in force at t_k)
    C(k+1)     = C(k)   + alpha * (Q* - mean_j M_j(k))   (eq. 1)
    c_i(k+1)   = c_i(k) + beta  * (Q* - Mbar_i(k))       (eq. 2)

Eq. 3 as printed sums ``M_i(k)`` instead of ``M_i(j)``; the intended windowed average is
``(1 - gamma) sum_j gamma^(k-j) M_i(j)``, which is the recursion above started from
``Mbar_i(0)``. Started from zero it gives a fully compliant driver ``1 - gamma^k``; the
paper's Fig. 4(a) shows compliant vehicles at 1 from the start, so the value before the
first measurement, ``Mbar_i(-1)``, is a parameter (default 1: a clean record).

The SP calls :meth:`ComplianceController.step` once per sampling time, t_0 included. At t_0
there is no earlier reference to compare with, so e_i(t_0) = 0 and M_i(0) = 1. After the
step of t_k the state holds C(k+1), c_i(k+1) and P_i(k+1), which the driver uses over
[t_k, t_{k+1}); measured compliance therefore reaches the driver's behaviour with the
one-sample lag that eq. 5 prescribes.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum


class ControllerMode(StrEnum):
    """Which cost controllers act on the compliance probability."""

    BOTH = "both"  # global C(k) and local c_i(k)
    LOCAL = "local"  # c_i(k) only; C(k) stays at its initial value
    GLOBAL = "global"  # C(k) only; every c_i(k) stays at its initial value
    NONE = "none"  # baseline: no compliance control, P_i stays at p(w_q q_i + ...) of t_0


class ComplianceMeasure(StrEnum):
    MICROSCOPIC = "microscopic"  # eq. 18: M = max(1 - e/e_max, 0)
    MACROSCOPIC = "macroscopic"  # Remark 1: M in {0, 1}, 1 when e <= e_max


class AgentAverage(StrEnum):
    """Which agents N in eq. 1 counts."""

    ALL = "all"  # every agent the SP measures (CAVs with M = 1, and HDVs)
    HUMAN = "human"  # human drivers only


def clip_probability(x: float) -> float:
    """The function p of eq. 6: the identity on [0, 1], clipped outside."""
    if math.isnan(x):
        raise ValueError("compliance argument is NaN")
    return min(1.0, max(0.0, x))


def compliance_probability(
    q: float, global_cost: float, individual_cost: float, w_q: float, w_c: float, w_i: float
) -> float:
    """Eq. 5: P = p(w_q q + w_c C + w_i c)."""
    return clip_probability(w_q * q + w_c * global_cost + w_i * individual_cost)


def microscopic_compliance(error: float, e_max: float) -> float:
    """Eq. 18: M = max(1 - e / e_max, 0)."""
    if e_max <= 0:
        raise ValueError("e_max must be positive")
    if error < 0 or math.isnan(error):
        raise ValueError("a state error is a non-negative number")
    return max(1.0 - error / e_max, 0.0)


def macroscopic_compliance(error: float, e_max: float) -> float:
    """Remark 1: M = 1 when the request was honoured (e <= e_max), else 0."""
    if e_max <= 0:
        raise ValueError("e_max must be positive")
    return 1.0 if error <= e_max else 0.0


def windowed_average(previous: float, measured: float, gamma: float) -> float:
    """Eq. 3 in recursive form: Mbar(k) = gamma Mbar(k-1) + (1 - gamma) M(k)."""
    return gamma * previous + (1.0 - gamma) * measured


def global_cost_update(
    cost: float, measured: Iterable[float], alpha: float, q_star: float
) -> float:
    """Eq. 1: C(k+1) = C(k) + alpha (Q* - mean M(k))."""
    values = list(measured)
    if not values:
        return cost
    return cost + alpha * (q_star - sum(values) / len(values))


def individual_cost_update(cost: float, compliance_avg: float, beta: float, q_star: float) -> float:
    """Eq. 2: c_i(k+1) = c_i(k) + beta (Q* - Mbar_i(k))."""
    return cost + beta * (q_star - compliance_avg)


@dataclass(frozen=True)
class ComplianceParams:
    """Parameters of the compliance controllers (paper Sec. II, IV)."""

    alpha: float
    """Gain of the global controller, eq. 1 (not given by the paper)."""
    beta: float
    """Gain of the local controllers, eq. 2."""
    gamma: float
    """Window of the average, eq. 3, in (0, 1)."""
    q_star: float
    """Desired compliance rate Q* in [0, 1]."""
    w_q: float
    w_c: float
    w_i: float
    e_max: float
    """Largest tolerated state error, eq. 18 (not given by the paper)."""
    global_cost_initial: float = 0.0
    individual_cost_initial: float = 0.0
    compliance_avg_initial: float = 1.0
    average_over: AgentAverage = AgentAverage.ALL
    measure: ComplianceMeasure = ComplianceMeasure.MICROSCOPIC

    def __post_init__(self) -> None:
        if not self.alpha > 0 or not self.beta > 0:
            raise ValueError("alpha and beta must be positive")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError("gamma must lie in (0, 1)")
        for name in ("q_star", "w_q", "w_c", "w_i", "compliance_avg_initial"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value}")
        if not self.e_max > 0:
            raise ValueError("e_max must be positive")

    def measure_compliance(self, error: float) -> float:
        if self.measure is ComplianceMeasure.MACROSCOPIC:
            return macroscopic_compliance(error, self.e_max)
        return microscopic_compliance(error, self.e_max)


@dataclass(frozen=True)
class Agent:
    """One agent of the compliance loop."""

    agent_id: str
    human: bool
    proclivity: float
    """q_i: the initial proclivity to comply (1 for CAVs)."""


@dataclass
class ComplianceState:
    """C(k), every c_i(k), Mbar_i(k), P_i and the last M_i and e_i; enough to resume the
    loop. The per-agent maps are keyed by agent id and named after the quantity they hold
    (``compliance_avg["4"]`` is M̄_4), as in ``planner.record``."""

    k: int
    global_cost: float
    individual_cost: dict[str, float]
    compliance_avg: dict[str, float]
    compliance_probability: dict[str, float]
    compliance: dict[str, float] = field(default_factory=dict)
    """M_i of the last sampling time (the agents measured then)."""
    error: dict[str, float] = field(default_factory=dict)
    """e_i of the last sampling time."""


class ComplianceController:
    """The CCC feedback loop of eqs. 1-6 over a fixed set of agents.

    >>> params = ComplianceParams(alpha=0.2, beta=0.1, gamma=0.7, q_star=1.0,
    ...                           w_q=1.0, w_c=0.5, w_i=0.5, e_max=1.0)
    >>> loop = ComplianceController(params, [Agent("4", True, 0.3)])
    >>> loop.state.compliance_probability["4"]
    0.3
    >>> _ = loop.step({"4": 0.5})  # half the tolerated error at t_1
    >>> round(loop.state.compliance_avg["4"], 2), round(loop.state.individual_cost["4"], 3)
    (0.85, 0.015)
    """

    def __init__(
        self,
        params: ComplianceParams,
        agents: Iterable[Agent],
        mode: ControllerMode = ControllerMode.BOTH,
        state: ComplianceState | None = None,
    ) -> None:
        self.params = params
        self.mode = mode
        self.agents = {agent.agent_id: agent for agent in agents}
        if state is None:
            state = self._initial_state()
        missing = set(self.agents) - set(state.compliance_avg)
        if missing:
            raise ValueError(f"state has no entry for agents {sorted(missing)}")
        self.state = state

    def _initial_state(self) -> ComplianceState:
        p = self.params
        individual = {
            a: p.individual_cost_initial if agent.human else 0.0 for a, agent in self.agents.items()
        }
        state = ComplianceState(
            k=0,
            global_cost=p.global_cost_initial,
            individual_cost=individual,
            compliance_avg={
                a: p.compliance_avg_initial if agent.human else 1.0
                for a, agent in self.agents.items()
            },
            compliance_probability={},
        )
        state.compliance_probability = {a: self._probability(a, state) for a in self.agents}
        return state

    def _probability(self, agent_id: str, state: ComplianceState) -> float:
        agent = self.agents[agent_id]
        if not agent.human:
            return 1.0  # CAVs always follow the SP (paper Sec. III-B)
        p = self.params
        return compliance_probability(
            agent.proclivity,
            state.global_cost,
            state.individual_cost[agent_id],
            p.w_q,
            p.w_c,
            p.w_i,
        )

    def step(self, errors: Mapping[str, float], unseen: Collection[str] = ()) -> ComplianceState:
        """Take the state errors e_i(t_k) of one sampling time and advance the loop by one k.

        Agents without an error this tick keep their values. CAVs are compliant by design:
        M = 1 whatever their numerical error (paper Sec. II). A human driver in ``unseen``
        (nothing credible says where it is at t_k) is non-compliant, M = 0, never compliant.
        """
        unknown = (set(errors) | set(unseen)) - set(self.agents)
        if unknown:
            raise ValueError(f"errors for unknown agents {sorted(unknown)}")
        p, old = self.params, self.state
        measured = {
            a: (p.measure_compliance(e) if self.agents[a].human else 1.0) for a, e in errors.items()
        }
        for a in unseen:
            if self.agents[a].human:
                measured[a] = 0.0
        compliance_avg = dict(old.compliance_avg)
        for a, m in measured.items():
            compliance_avg[a] = windowed_average(old.compliance_avg[a], m, p.gamma)
        # eq. 5 uses the costs in force at t_k, C(k) and c_i(k), before this tick's update
        probability = {a: self._probability(a, old) for a in self.agents}

        averaged = self._averaged(measured)
        global_cost = global_cost_update(old.global_cost, averaged.values(), p.alpha, p.q_star)
        individual = dict(old.individual_cost)
        if self.mode in (ControllerMode.BOTH, ControllerMode.LOCAL):
            for a in measured:
                if self.agents[a].human:
                    individual[a] = individual_cost_update(
                        old.individual_cost[a], compliance_avg[a], p.beta, p.q_star
                    )

        self.state = ComplianceState(
            k=old.k + 1,
            global_cost=global_cost,
            individual_cost=individual,
            compliance_avg=compliance_avg,
            compliance_probability=probability,
            compliance=measured,
            error=dict(errors),
        )
        return self.state

    def averaged(self) -> dict[str, float]:
        """The M_j(k) of the last sampling time that eq. 1 averages, in the order measured:
        every agent measured, or the human drivers only (``average_over``); none when the
        global controller does not act (``mode``). A region's C(k) is moved by these
        (``planner.regions.step``)."""
        return self._averaged(self.state.compliance)

    def _averaged(self, measured: Mapping[str, float]) -> dict[str, float]:
        if self.mode not in (ControllerMode.BOTH, ControllerMode.GLOBAL):
            return {}
        human_only = self.params.average_over is AgentAverage.HUMAN
        return {
            a: m
            for a, m in measured.items()
            if not human_only or (a in self.agents and self.agents[a].human)
        }

    def impose_global_cost(self, global_cost: float) -> None:
        """C(k) in force at the next sampling time is the region's (``planner.regions``),
        not the one this loop moved alone: eq. 5 reads it at t_k, eq. 1 moves it from
        there."""
        self.state.global_cost = float(global_cost)

    def admit(self, agent: Agent, carried: tuple[float, float] | None = None) -> None:
        """An agent that joins the loop (it came into S(t)): its own values start where a
        first tick's do (c_i(0), M̄_i(0), P_i from them), or where its driver's trip left
        them (``carried``: c_i, M̄_i), unless it took part before; C and the others keep
        theirs."""
        if agent.agent_id in self.agents:
            return
        self.agents[agent.agent_id] = agent
        p, state = self.params, self.state
        if carried is not None and agent.human and agent.agent_id not in state.individual_cost:
            state.individual_cost[agent.agent_id] = float(carried[0])
            state.compliance_avg[agent.agent_id] = float(carried[1])
        state.individual_cost.setdefault(
            agent.agent_id, p.individual_cost_initial if agent.human else 0.0
        )
        state.compliance_avg.setdefault(
            agent.agent_id, p.compliance_avg_initial if agent.human else 1.0
        )
        state.compliance_probability[agent.agent_id] = self._probability(agent.agent_id, state)

    def release(self, agent_id: str) -> None:
        """An agent that left S(t): no longer measured (its last values stay in the state)."""
        self.agents.pop(agent_id, None)

    def seed(
        self,
        global_cost: float,
        individual_cost: Mapping[str, float],
        compliance_avg: Mapping[str, float],
    ) -> ComplianceState:
        """Start from the costs and averages a previous period ended with (the paper's
        "subsequent maneuvers"): drivers keep what they earned; unknown ones start fresh."""
        state = self._initial_state()
        state.global_cost = float(global_cost)
        for agent_id, agent in self.agents.items():
            if agent.human and agent_id in individual_cost:
                state.individual_cost[agent_id] = float(individual_cost[agent_id])
            if agent.human and agent_id in compliance_avg:
                state.compliance_avg[agent_id] = float(compliance_avg[agent_id])
        state.compliance_probability = {a: self._probability(a, state) for a in self.agents}
        self.state = state
        return state
