"""How well the SP learns each driver's compliance from its past (planner.response).

    python bench/learning.py [--quick] --json FILE [--figure PNG]

A population of simulated drivers with known responses (sim/population.py: responsive
and stubborn, their own q_i and weights) drives many maneuvers, trips of a few maneuvers
each. The SP starts every driver from the population's prior (the means: an operator
knows its population, not each person) and updates its model after each maneuver. Before
maneuver n + 1 it predicts the driver's compliance at every tick of that maneuver from the
costs it shows; the predictions are scored against what the driver did (M_i in {0, 1}):

* Brier score and log loss, learned vs the prior's eq. 5, after 1, 5, 20 and 50 maneuvers
  (``brier_ratio_vs_prior`` = learned / prior);
* the expected calibration error over every prediction after at least one maneuver, and
  a calibration figure;
* the stubborn flag's precision and recall after 10 maneuvers each;
* the same with each driver's truth as the prior: learning must not make things worse;
* the Newton-Laplace update against scipy's BFGS on the same posteriors (agreement, time).

And the effect on the road: the highway in SUMO played in rounds on one service, the same
30 human drivers coming back round after round (``[demand] drivers``), learning off
against planning with what was learned: the share of requested lane changes the SP
completed and the tokens the responsive (honest) drivers forfeited, over the rounds after
the first (``--no-sumo`` skips it; ``--sumo-mode`` sets the SP's run mode).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Run as `python bench/learning.py`, this file's folder comes first on the import path and
# bench/planner.py would shadow the `planner` package: drop that one entry.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from planner.response import (  # noqa: E402
    ResponseModel,
    ResponsePrior,
    StubbornRule,
    laplace_update,
)
from sim.population import (  # noqa: E402
    Maneuver,
    TrueDriver,
    draw_population,
    population_prior,
    simulate_driver,
)

CHECKPOINTS = (1, 5, 20, 50)
FLAG_AFTER = 10
LOG_LOSS_CLAMP = 1e-3
"""Eq. 5 predicts exactly 0 or 1 where it clips; log loss clamps every prediction to
[LOG_LOSS_CLAMP, 1 - LOG_LOSS_CLAMP] (the learned model's never reach it)."""
BINS = 10

Predictor = Callable[[float, float], float]


def brier(p: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean((p - y) ** 2))


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    q = np.clip(p, LOG_LOSS_CLAMP, 1 - LOG_LOSS_CLAMP)
    return float(-np.mean(y * np.log(q) + (1 - y) * np.log(1 - q)))


def reliability(p: np.ndarray, y: np.ndarray) -> tuple[float, list[dict[str, float]]]:
    """Expected calibration error over BINS equal-width bins, and the bins."""
    edges = np.linspace(0.0, 1.0, BINS + 1)
    index = np.clip(np.digitize(p, edges[1:-1]), 0, BINS - 1)
    ece, rows = 0.0, []
    for b in range(BINS):
        inside = index == b
        if not inside.any():
            continue
        mean_p, rate = float(p[inside].mean()), float(y[inside].mean())
        ece += inside.mean() * abs(mean_p - rate)
        rows.append({"predicted": mean_p, "observed": rate, "count": int(inside.sum())})
    return float(ece), rows


def predictions(predict: Predictor, maneuver: Maneuver) -> np.ndarray:
    e = maneuver.evidence
    return np.array([predict(c, i) for c, i in zip(e.global_cost, e.individual_cost, strict=True)])


def follow(
    driver: TrueDriver, history: Sequence[Maneuver], prior: ResponsePrior, rule: StubbornRule
) -> dict[str, Any]:
    """One driver's model through its history: at each n, the model after n maneuvers
    predicts maneuver n + 1 (and eq. 5 with the prior's values predicts it too)."""
    model = ResponseModel.from_prior(prior)
    learned, paper, outcome, seen = [], [], [], []
    flagged = None
    for n, maneuver in enumerate(history):
        learned.append(predictions(model.probability, maneuver))
        paper.append(predictions(prior.paper_probability, maneuver))
        outcome.append(np.array(maneuver.evidence.compliance))
        seen.append(n)
        model = model.update(maneuver.evidence)
        if model.maneuvers == FLAG_AFTER:
            flagged = model.stubborn(rule)
    return {
        "learned": learned,
        "paper": paper,
        "outcome": outcome,
        "stubborn": driver.stubborn,
        "flagged": flagged,
        "model": model,
    }


def score(followed: list[dict[str, Any]]) -> dict[str, Any]:
    by_n: dict[str, Any] = {}
    for n in CHECKPOINTS:
        learned = np.concatenate([f["learned"][n] for f in followed])
        paper = np.concatenate([f["paper"][n] for f in followed])
        y = np.concatenate([f["outcome"][n] for f in followed])
        by_n[str(n)] = {
            "brier_learned": brier(learned, y),
            "brier_prior": brier(paper, y),
            "log_loss_learned": log_loss(learned, y),
            "log_loss_prior": log_loss(paper, y),
        }
    after_one = np.concatenate([p for f in followed for p in f["learned"][1:]])
    outcome = np.concatenate([y for f in followed for y in f["outcome"][1:]])
    ece, bins = reliability(after_one, outcome)
    prior_ece, prior_bins = reliability(
        np.concatenate([p for f in followed for p in f["paper"][1:]]), outcome
    )
    truth = [f["stubborn"] for f in followed]
    flags = [bool(f["flagged"]) for f in followed]
    hits = sum(t and g for t, g in zip(truth, flags, strict=True))
    return {
        "by_maneuvers_seen": by_n,
        "brier_ratio_vs_prior": {n: v["brier_learned"] / v["brier_prior"] for n, v in by_n.items()},
        "log_loss_ratio_vs_prior": {
            n: v["log_loss_learned"] / v["log_loss_prior"] for n, v in by_n.items()
        },
        "expected_calibration_error": ece,
        "prior_expected_calibration_error": prior_ece,
        "calibration_bins": bins,
        "prior_calibration_bins": prior_bins,
        "stubborn_precision": hits / max(1, sum(flags)),
        "stubborn_recall": hits / max(1, sum(truth)),
        "stubborn_flagged": sum(flags),
        "stubborn_drivers": sum(truth),
    }


def solver_check(followed: list[dict[str, Any]], prior: ResponsePrior, rng_seed: int) -> dict:
    """The Newton-Laplace update against scipy's BFGS on one maneuver of each of 20
    drivers, from the prior: largest difference of the MAPs, median times."""
    rng = np.random.default_rng(rng_seed)
    m0 = ResponseModel.from_prior(prior)
    mean0, cov0 = m0.mean_array(), m0.covariance_array()
    precision = np.linalg.inv(cov0)
    diffs, newton_ms, scipy_ms = [], [], []
    for f in followed[:20]:
        y = f["outcome"][int(rng.integers(0, len(f["outcome"])))]
        x = np.column_stack([np.ones(len(y)), rng.uniform(0, 1, len(y)), rng.uniform(0, 4, len(y))])

        def negative(t: np.ndarray, x: np.ndarray = x, y: np.ndarray = y) -> float:
            z = x @ t
            ll = np.sum(y * -np.logaddexp(0, -z) + (1 - y) * -np.logaddexp(0, z))
            return float(-ll + 0.5 * (t - mean0) @ precision @ (t - mean0))

        started = time.perf_counter()
        mean, _, _ = laplace_update(mean0, cov0, x, y)
        newton_ms.append(1000 * (time.perf_counter() - started))
        started = time.perf_counter()
        reference = minimize(negative, mean0, method="BFGS", options={"gtol": 1e-9})
        scipy_ms.append(1000 * (time.perf_counter() - started))
        diffs.append(float(np.max(np.abs(mean - reference.x))))
    return {
        "largest_map_difference": max(diffs),
        "newton_update_ms_median": statistics.median(newton_ms),
        "scipy_bfgs_ms_median": statistics.median(scipy_ms),
    }


def run(size: int, maneuvers: int, per_trip: int, seed: int) -> dict[str, Any]:
    drivers = draw_population(size, stubborn_share=0.2, seed=seed)
    histories = [simulate_driver(d, maneuvers, per_trip, seed + n) for n, d in enumerate(drivers)]
    prior = population_prior(drivers)
    rule = StubbornRule()
    population = [follow(d, h, prior, rule) for d, h in zip(drivers, histories, strict=True)]
    known = [follow(d, h, d.prior(), rule) for d, h in zip(drivers, histories, strict=True)]
    result = score(population)
    own = score(known)
    result["own_truth_prior"] = {
        k: own[k]
        for k in (
            "brier_ratio_vs_prior",
            "log_loss_ratio_vs_prior",
            "expected_calibration_error",
            "by_maneuvers_seen",
        )
    }
    result["oracle_brier"] = {
        str(n): brier(
            np.concatenate([np.array(h[n].true_probability) for h in histories]),
            np.concatenate([np.array(h[n].evidence.compliance) for h in histories]),
        )
        for n in CHECKPOINTS
    }
    result["population_prior"] = {
        "proclivity": prior.proclivity,
        "w_c": prior.w_c,
        "w_i": prior.w_i,
    }
    result["solver_check"] = solver_check(population, prior, seed)
    result["_population"] = population
    return result


def plot(result: dict[str, Any], path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    ax.plot([0, 1], [0, 1], "k:", lw=1)
    for key, label in (
        ("calibration_bins", "learned"),
        ("prior_calibration_bins", "prior (eq. 5)"),
    ):
        bins = result[key]
        ax.plot([b["predicted"] for b in bins], [b["observed"] for b in bins], "o-", label=label)
    ax.set_xlabel("predicted compliance")
    ax.set_ylabel("observed rate")
    ax.set_title(f"calibration (ECE learned {result['expected_calibration_error']:.3f})")
    ax.legend()
    ax = axes[1]
    ratio = result["brier_ratio_vs_prior"]
    own = result["own_truth_prior"]["brier_ratio_vs_prior"]
    ns = [int(n) for n in ratio]
    ax.plot(ns, list(ratio.values()), "o-", label="from the population's prior")
    ax.plot(ns, list(own.values()), "s-", label="from each driver's truth")
    floor = [
        result["oracle_brier"][n] / result["by_maneuvers_seen"][n]["brier_prior"] for n in ratio
    ]
    ax.plot(ns, floor, "k^:", label="the drivers' true P_i (the floor)")
    ax.axhline(0.5, color="grey", ls="--", lw=1, label="aim after 20 (0.5)")
    ax.axhline(1.0, color="k", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("maneuvers seen")
    ax.set_ylabel("Brier learned / Brier prior")
    ax.set_title("Brier score against the prior")
    ax.legend(fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


SUMO_ROUNDS = {"full": (6, 150.0), "quick": (3, 90.0)}
"""(rounds, simulated seconds a round) of the SUMO comparison."""
SUMO_DRIVERS = 30


def sumo_comparison(quick: bool, mode: str, folder: Path) -> dict[str, Any]:
    """The highway played in rounds on one service per arm, the same 30 drivers coming
    back (sim_client.sumo.rounds), learning off against planning with what was learned;
    figures over the rounds after the first."""
    from sim_client.sumo.rounds import arm_figures, play_rounds
    from sim_client.sumo.run import RunMode
    from sim_client.sumo.scenario import CoScenario, load_co_scenario

    rounds, duration_s = SUMO_ROUNDS["quick" if quick else "full"]
    co, ccc = load_co_scenario("highway")
    data = co.model_dump()
    data["demand"] = {**data["demand"], "drivers": SUMO_DRIVERS}
    data["sumo"] = {**data["sumo"], "duration_s": duration_s}
    co = CoScenario.model_validate(data)
    seeds = list(range(101, 101 + rounds))
    arms = {}
    for learning in ("off", "plan"):
        started = time.perf_counter()
        played = play_rounds(co, ccc, folder / learning, RunMode(mode), seeds, learning)
        arms[learning] = arm_figures(co, played) | {"seconds": time.perf_counter() - started}
        print(f"SUMO {mode}, learning {learning}: {arms[learning]['seconds']:.0f} s")
    off, plan = arms["off"], arms["plan"]
    return {
        "completed_share": {
            "with_learning": plan["completed_share"]["mean"],
            "without_learning": off["completed_share"]["mean"],
        },
        "honest_forfeited_tokens": {
            "with_learning": plan["honest_forfeited_tokens"]["mean"],
            "without_learning": off["honest_forfeited_tokens"]["mean"],
        },
        "sumo": {
            "run": True,
            "scenario": "highway",
            "mode": mode,
            "drivers": SUMO_DRIVERS,
            "seeds": seeds,
            "duration_s": duration_s,
            "measured": "rounds 2 and later (per round: mean and 95 % interval)",
            "arms": arms,
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller population")
    parser.add_argument("--json", type=Path, required=True, help="write the figures here")
    parser.add_argument("--figure", type=Path, help="the calibration figure (PNG)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--no-sumo", action="store_true", help="skip the SUMO comparison")
    parser.add_argument("--sumo-mode", default="sp_traffic", help="the SP's run mode in SUMO")
    parser.add_argument(
        "--sumo-out", type=Path, default=Path("results/learning-sumo"), help="its runs"
    )
    args = parser.parse_args()
    size = 60 if args.quick else 200
    started = time.perf_counter()
    result = run(size, max(CHECKPOINTS) + 1, per_trip=2, seed=args.seed)
    result.pop("_population")
    if args.no_sumo:
        result |= {"sumo": {"run": False, "reason": "--no-sumo"}}
    else:
        result |= sumo_comparison(args.quick, args.sumo_mode, args.sumo_out)
    result["drivers"] = size
    result["maneuvers_per_driver"] = max(CHECKPOINTS) + 1
    result["seconds"] = time.perf_counter() - started
    for n, r in result["brier_ratio_vs_prior"].items():
        print(f"after {n:>2} maneuvers: Brier learned / prior = {r:.3f}")
    ece = result["expected_calibration_error"]
    prior_ece = result["prior_expected_calibration_error"]
    print(f"ECE {ece:.4f} (the prior's {prior_ece:.4f})")
    print(
        f"stubborn flag after {FLAG_AFTER}: precision {result['stubborn_precision']:.3f}, "
        f"recall {result['stubborn_recall']:.3f}"
    )
    print("own truth as the prior:", result["own_truth_prior"]["brier_ratio_vs_prior"])
    if result["sumo"]["run"]:
        for key in ("completed_share", "honest_forfeited_tokens"):
            print(f"SUMO {key}: {result[key]}")
    print(f"({result['seconds']:.0f} s)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if args.figure:
        plot(result, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
