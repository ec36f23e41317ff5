"""A population of human drivers with known responses, over many trips, at the level of
the compliance loop (eqs. 1-3, 5-6 and Remark 1's 0/1 compliance): the ground truth the
learned response model (``planner.response``) is scored against.

Each driver has its own q_i and weights (w_c, w_i); a *responsive* one reacts to the costs,
a *stubborn* one barely (the weights of ``ccc periods``' stubborn driver, 0.05). At every
tick of a maneuver the driver honours the request with its true probability
P_i = p(w_q q_i + w_c C(k) + w_i c_i(k)) under the costs in force (the paper's "compliance
probability" read literally: M_i(k) ~ Bernoulli(P_i)), and the SP's loop moves C and c_i by
eqs. 1-2 with the CAVs of the maneuver compliant. A trip carries c_i and M̄_i from one
maneuver to the next and starts at c_i(0), M̄_i(0) (``app.sp.trips``).

The SP's view of a maneuver (the costs it showed, what it measured) is an
``planner.response.Evidence``; the truth (the driver's P_i at each tick) is kept beside it.

>>> population = draw_population(4, stubborn_share=0.5, seed=1)
>>> [d.stubborn for d in population]
[True, False, False, True]
>>> trips = simulate_driver(population[1], maneuvers=3, maneuvers_per_trip=2, seed=1)
>>> len(trips), trips[0].evidence.ticks
(3, 40)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.compliance import (
    Agent,
    ComplianceController,
    ComplianceMeasure,
    ComplianceParams,
    compliance_probability,
)
from planner.response import ManeuverEvidence, ResponsePrior

PAPER_LOOP = ComplianceParams(
    alpha=0.2,
    beta=0.1,
    gamma=0.7,
    q_star=1.0,
    w_q=1.0,
    w_c=0.5,
    w_i=0.5,
    e_max=0.2,
    measure=ComplianceMeasure.MACROSCOPIC,
)
"""The paper's loop (sim/scenarios/paper.toml's values) with Remark 1's 0/1 measure."""
TICKS_PER_MANEUVER = 40
"""T / Delta of the paper's scenario (4 s at 0.1 s)."""
CAVS_PER_MANEUVER = 3
"""The compliant agents eq. 1 averages over with the driver (the paper's CAVs 2, 3, 5)."""
STUBBORN_WEIGHTS = (0.05, 0.05)
"""(w_c, w_i) of a stubborn driver (``sim_client.periods``)."""


@dataclass(frozen=True)
class TrueDriver:
    """A driver's true response (eq. 5 with its own values)."""

    driver_id: str
    proclivity: float
    w_c: float
    w_i: float
    stubborn: bool
    w_q: float = 1.0

    def probability(self, global_cost: float, individual_cost: float) -> float:
        return compliance_probability(
            self.proclivity, global_cost, individual_cost, self.w_q, self.w_c, self.w_i
        )

    def prior(self) -> ResponsePrior:
        """The prior of an operator who knows this driver exactly."""
        return ResponsePrior(self.proclivity, self.w_q, self.w_c, self.w_i)


@dataclass(frozen=True)
class Maneuver:
    """One maneuver of one driver: the SP's evidence and the driver's true P_i per tick."""

    evidence: ManeuverEvidence
    true_probability: tuple[float, ...]


def draw_population(size: int, stubborn_share: float, seed: int) -> list[TrueDriver]:
    """``size`` drivers; every ``1 / stubborn_share``-th one stubborn (q_i in [0, 0.1],
    weights 0.05), the others responsive (q_i in [0, 0.6], weights in [0.2, 0.8])."""
    if not 0.0 <= stubborn_share <= 1.0:
        raise ValueError("stubborn_share must lie in [0, 1]")
    rng = np.random.default_rng(seed)
    stubborn_count = round(size * stubborn_share)
    stubborn_at = set(np.linspace(0, size - 1, stubborn_count).round().astype(int).tolist())
    drivers = []
    for n in range(size):
        if n in stubborn_at:
            q = float(rng.uniform(0.0, 0.1))
            drivers.append(TrueDriver(f"hdv-{n}", q, *STUBBORN_WEIGHTS, stubborn=True))
        else:
            q = float(rng.uniform(0.0, 0.6))
            w_c, w_i = (float(w) for w in rng.uniform(0.2, 0.8, 2))
            drivers.append(TrueDriver(f"hdv-{n}", q, w_c, w_i, stubborn=False))
    return drivers


def population_prior(drivers: list[TrueDriver]) -> ResponsePrior:
    """What an operator knows of its population and not of each person: the means."""
    return ResponsePrior(
        proclivity=float(np.mean([d.proclivity for d in drivers])),
        w_q=1.0,
        w_c=float(np.mean([d.w_c for d in drivers])),
        w_i=float(np.mean([d.w_i for d in drivers])),
    )


def simulate_driver(
    driver: TrueDriver,
    maneuvers: int,
    maneuvers_per_trip: int,
    seed: int,
    params: ComplianceParams = PAPER_LOOP,
) -> list[Maneuver]:
    """The driver's maneuvers one after another, trips of ``maneuvers_per_trip``."""
    rng = np.random.default_rng(seed)
    cavs = [Agent(f"cav-{n}", False, 1.0) for n in range(CAVS_PER_MANEUVER)]
    loop = ComplianceController(params, [Agent(driver.driver_id, True, driver.proclivity), *cavs])
    out = []
    for n in range(maneuvers):
        if n % maneuvers_per_trip == 0:  # a new trip: c_i(0), M̄_i(0), C(0)
            loop = ComplianceController(
                params, [Agent(driver.driver_id, True, driver.proclivity), *cavs]
            )
        out.append(_maneuver(driver, loop, rng, params))
    return out


def _maneuver(
    driver: TrueDriver, loop: ComplianceController, rng: np.random.Generator, p: ComplianceParams
) -> Maneuver:
    vid = driver.driver_id
    shown_c, shown_i, measured, truth = [], [], [], []
    for _ in range(TICKS_PER_MANEUVER):
        state = loop.state
        probability = driver.probability(state.global_cost, state.individual_cost[vid])
        complied = bool(rng.random() < probability)
        errors = {a: 0.0 for a in loop.agents}
        errors[vid] = 0.0 if complied else 2.0 * p.e_max
        shown_c.append(state.global_cost)
        shown_i.append(state.individual_cost[vid])
        loop.step(errors)
        measured.append(loop.state.compliance[vid])
        truth.append(probability)
    return Maneuver(ManeuverEvidence(tuple(shown_c), tuple(shown_i), tuple(measured)), tuple(truth))
