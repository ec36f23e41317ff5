"""Learned models written straight into a service's registry, for the tests that read or
plan with them (the learning itself is tested in tests/planner and tests/app)."""

from __future__ import annotations

from planner.response import ManeuverEvidence, ResponseModel, ResponsePrior, StubbornRule
from registry import Learned, Registry

PAPER_PRIOR = ResponsePrior(proclivity=0.3, w_q=1.0, w_c=0.5, w_i=0.5)


def learn(registry: Registry, driver: str, complied: float, maneuvers: int = 4) -> ResponseModel:
    """``maneuvers`` maneuvers of 40 ticks each under rising c_i, in which the driver
    complied at the rate ``complied`` whatever the costs (0: stubborn)."""
    model = ResponseModel.from_prior(PAPER_PRIOR)
    for n in range(maneuvers):
        ticks = 40
        compliance = tuple(1.0 if k % 10 < round(10 * complied) else 0.0 for k in range(ticks))
        costs = tuple(0.1 * k for k in range(ticks))
        evidence = ManeuverEvidence((0.5,) * ticks, costs, compliance)
        model = model.update(evidence)
        stubborn = model.stubborn(StubbornRule())
        document = {
            "ticks": ticks,
            "global_cost": list(evidence.global_cost),
            "individual_cost": list(costs),
            "compliance": list(compliance),
        }
        learned = Learned(model.as_dict(), stubborn, model.maneuvers)
        registry.responses.learn(driver, f"seed-{n}", document, lambda _, got=learned: got)
    return model
