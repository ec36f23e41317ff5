"""Each human driver's response to the costs, learned from its own past (paper Sec. II:
"an opportunity for appropriate Machine Learning (ML) methods to learn its exact form for
each agent i"; the conclusion's "learning human reactions from past data").

The paper assumes P_i(k+1) = p(w_q q_i + w_c C(k) + w_i c_i(k)) with q_i and the weights
given. Here the SP holds, per driver, a Bayesian logistic regression of the compliance it
measured on the costs it had shown:

    P_i(C, c) = sigma(theta_0 + theta_c C + theta_i c),   theta ~ N(m, S)

theta_0 is the driver's proclivity (on the logit scale), theta_c and theta_i its
sensitivity to the global and the individual cost. The evidence of one tick is the pair
(C(k), c_i(k)) the tick published, which the driver acts on until the next, and the
compliance M_i(k+1) the next tick measured (eq. 18, or Remark 1's 0/1), at the ticks that
asked something of the driver (``evidence_of``); a fractional M_i enters the Bernoulli
likelihood as a fractional outcome. The posterior is kept Gaussian by a Laplace
approximation: after each maneuver, the MAP of (last posterior) x (the maneuver's ticks) by
Newton's method, and the inverse Hessian there (assumed-density filtering, one step per
maneuver).

It starts from the operator's prior: the logistic curve through the paper's P at zero
costs and at unit costs (``ResponsePrior.mean``), with a spread the operator chooses. Its
prediction averages that curve with eq. 5 as the operator gave it, weighed by how well
each predicted the driver so far (``ResponseModel``): learning does not make a right prior
worse.

>>> prior = ResponsePrior(proclivity=0.3, w_q=1.0, w_c=0.5, w_i=0.5)
>>> model = ResponseModel.from_prior(prior)
>>> round(model.learned_probability(0.0, 0.0), 2)  # eq. 5 says 0.3; the spread widens it
0.35
>>> model.prior_weight  # eq. 5 as given and the learned curve, even odds at the start
0.5
>>> never = ManeuverEvidence((0.5,) * 40, tuple(0.1 * k for k in range(40)), (0.0,) * 40)
>>> model.update(never).probability(0.5, 3.0) < model.probability(0.5, 3.0)
True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from planner.forecast import MergeForecast
from planner.measurement import Source
from planner.options import PairOption, argmin
from planner.record import Blocker, Phase, TickRecord

FloatArray = npt.NDArray[np.float64]

PRIOR_CLAMP = 0.02
"""CHOSEN: the paper's P is clipped to [0, 1]; the logistic prior passes through it at zero
and unit costs after clamping to [PRIOR_CLAMP, 1 - PRIOR_CLAMP] (a logit is finite)."""
MODEL_FORMAT = 1
"""The version of ``ResponseModel.as_dict``'s layout."""
PAPER_CLAMP = 1e-3
"""CHOSEN: eq. 5 predicts exactly 0 or 1 where it clips; as one of the models averaged it
is kept in [PAPER_CLAMP, 1 - PAPER_CLAMP] (one surprise must not give it -inf evidence)."""
MAX_LOG_ODDS = 50.0
"""The log odds of the two models are kept within +-MAX_LOG_ODDS (weights of 1e-22)."""
MAX_NEWTON_STEPS = 50
"""At most this many Newton steps per update (the log posterior is strictly concave: a
handful suffice)."""
NEWTON_TOL = 1e-10
"""Newton stops when the step's largest component is below this."""
Forecast = Callable[[PairOption, Mapping[str, float]], MergeForecast | None]
"""A pair's eq. 19 forecast under the drivers' P_i (planner.forecast.MergeForecaster)."""
MAX_TICKS_PER_UPDATE = 10_000
"""The evidence of one update, at most (a maneuver has T / Delta ticks; T = 4 s, Delta =
0.1 s in the paper)."""


def sigmoid(z: FloatArray) -> FloatArray:
    out: FloatArray = np.exp(-np.logaddexp(0.0, -z))
    return out


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def _check_unit(name: str, value: float) -> None:
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got {value}")


@dataclass(frozen=True)
class ResponsePrior:
    """What the operator believes of a driver before any evidence: today's q_i and the
    scenario's weights (eq. 5), and how sure it is of them."""

    proclivity: float
    """q_i in [0, 1]."""
    w_q: float
    w_c: float
    w_i: float
    sd_proclivity: float = 1.5
    """CHOSEN: standard deviation of theta_0 (logit scale)."""
    sd_sensitivity: float = 1.5
    """CHOSEN: standard deviation of theta_c and theta_i (logit per unit cost)."""

    def __post_init__(self) -> None:
        for name in ("proclivity", "w_q", "w_c", "w_i"):
            _check_unit(name, getattr(self, name))
        for name in ("sd_proclivity", "sd_sensitivity"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")

    def paper_probability(self, global_cost: float, individual_cost: float) -> float:
        """Eq. 5 with the prior's values: p(w_q q + w_c C + w_i c)."""
        x = self.w_q * self.proclivity + self.w_c * global_cost + self.w_i * individual_cost
        return min(1.0, max(0.0, x))

    def mean(self) -> FloatArray:
        """theta of the logistic curve through eq. 5 (clamped) at (C, c) = (0, 0), (1, 0)
        and (0, 1)."""
        at = self._clamped_logit
        zero = at(0.0, 0.0)
        return np.array([zero, at(1.0, 0.0) - zero, at(0.0, 1.0) - zero], dtype=float)

    def covariance(self) -> FloatArray:
        sd = np.array([self.sd_proclivity, self.sd_sensitivity, self.sd_sensitivity])
        cov: FloatArray = np.diag(sd**2)
        return cov

    def _clamped_logit(self, global_cost: float, individual_cost: float) -> float:
        p = self.paper_probability(global_cost, individual_cost)
        return logit(min(1.0 - PRIOR_CLAMP, max(PRIOR_CLAMP, p)))


@dataclass(frozen=True)
class ManeuverEvidence:
    """One maneuver's evidence on one driver: per tick, the costs in force C(k), c_i(k)
    and the compliance M_i(k) measured after them."""

    global_cost: tuple[float, ...]
    individual_cost: tuple[float, ...]
    compliance: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.compliance)
        if len(self.global_cost) != n or len(self.individual_cost) != n:
            raise ValueError("every tick needs C(k), c_i(k) and M_i(k)")
        if n > MAX_TICKS_PER_UPDATE:
            raise ValueError(f"at most {MAX_TICKS_PER_UPDATE} ticks per update, got {n}")
        for value in (*self.global_cost, *self.individual_cost):
            if not math.isfinite(value):
                raise ValueError("costs must be finite numbers")
        for m in self.compliance:
            _check_unit("a measured compliance M_i", m)

    @property
    def ticks(self) -> int:
        return len(self.compliance)

    def design(self) -> FloatArray:
        """The features [1, C(k), c_i(k)], one row per tick."""
        ones = np.ones(self.ticks)
        x: FloatArray = np.column_stack([ones, self.global_cost, self.individual_cost])
        return x.astype(float)


@dataclass(frozen=True)
class StubbornRule:
    """When the posterior says a driver does not respond to the costs."""

    respond_level: float = 0.7
    """CHOSEN: a driver that responds complies at least this often under costs the prior
    expected to make it comply (``prior_level``)."""
    confidence: float = 0.9
    """CHOSEN: the posterior probability that it complies less than ``respond_level`` at
    the highest costs it was shown, above which it is stubborn."""
    prior_level: float = 0.9
    """CHOSEN: the costs shown count as high when the operator's prior expected at least
    this compliance under them (a driver never pressed is never called stubborn)."""
    min_maneuvers: int = 3
    """CHOSEN: no verdict before this many maneuvers."""

    def __post_init__(self) -> None:
        for name in ("respond_level", "confidence", "prior_level"):
            value = getattr(self, name)
            if not 0.0 < value < 1.0:
                raise ValueError(f"{name} must lie in (0, 1), got {value}")
        if self.min_maneuvers < 1:
            raise ValueError("min_maneuvers must be at least 1")


@dataclass(frozen=True)
class ResponseModel:
    """One driver's posterior N(mean, covariance) over theta = (theta_0, theta_c, theta_i),
    the operator's prior it started from, and the evidence it rests on.

    Its prediction averages two models by their evidence (Bayesian model averaging): the
    operator's eq. 5 as given, and the learned curve. ``log_odds_prior`` is the log of
    their posterior odds, prior odds 1:1 plus the sum over the maneuvers seen of each
    model's log likelihood of the ticks it predicted before it saw them (the prequential
    evidence). Where eq. 5 with the operator's values is the truth, the average comes back
    to it; where it is wrong, the learned curve takes over."""

    prior: ResponsePrior
    mean: tuple[float, float, float]
    covariance: tuple[tuple[float, float, float], ...]
    maneuvers: int = 0
    ticks: int = 0
    compliance_sum: float = 0.0
    """Sum of the M_i seen (the evidence's observed compliance rate is this / ticks)."""
    highest_costs: tuple[float, float] = (0.0, 0.0)
    """(C(k), c_i(k)) of the tick that pressed the driver hardest: the largest C + c_i
    shown (a point the evidence holds, never a corner it does not)."""
    log_odds_prior: float = 0.0
    """log P(eq. 5 as given | evidence) - log P(learned curve | evidence)."""
    converged: bool = True
    """False when the last update's Newton solve hit its step limit."""

    @classmethod
    def from_prior(cls, prior: ResponsePrior) -> ResponseModel:
        return cls.of(prior, prior.mean(), prior.covariance())

    @classmethod
    def of(
        cls, prior: ResponsePrior, mean: FloatArray, covariance: FloatArray, **fields: object
    ) -> ResponseModel:
        m = tuple(float(v) for v in mean)
        s = tuple(tuple(float(v) for v in row) for row in covariance)
        assert len(m) == 3 and len(s) == 3 and all(len(row) == 3 for row in s)
        return cls(prior, m, s, **fields)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, Any]:
        """Plain values (JSON): the prior, the posterior, the counts."""
        return {
            "version": MODEL_FORMAT,
            "prior": asdict(self.prior),
            "mean": list(self.mean),
            "covariance": [list(row) for row in self.covariance],
            "maneuvers": self.maneuvers,
            "ticks": self.ticks,
            "compliance_sum": self.compliance_sum,
            "highest_costs": list(self.highest_costs),
            "log_odds_prior": self.log_odds_prior,
            "converged": self.converged,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ResponseModel:
        if data.get("version") != MODEL_FORMAT:
            raise ValueError(f"unknown response model format {data.get('version')!r}")
        c, i = data["highest_costs"]
        return cls.of(
            ResponsePrior(**data["prior"]),
            np.array(data["mean"], dtype=float),
            np.array(data["covariance"], dtype=float),
            maneuvers=int(data["maneuvers"]),
            ticks=int(data["ticks"]),
            compliance_sum=float(data["compliance_sum"]),
            highest_costs=(float(c), float(i)),
            log_odds_prior=float(data["log_odds_prior"]),
            converged=bool(data["converged"]),
        )

    def mean_array(self) -> FloatArray:
        return np.array(self.mean, dtype=float)

    def covariance_array(self) -> FloatArray:
        return np.array(self.covariance, dtype=float)

    @property
    def prior_weight(self) -> float:
        """The posterior probability of eq. 5 with the operator's values."""
        return float(sigmoid(np.array(self.log_odds_prior)))

    def logit_moments(self, global_cost: float, individual_cost: float) -> tuple[float, float]:
        """Mean and standard deviation of theta . [1, C, c] under the posterior."""
        x = np.array([1.0, global_cost, individual_cost])
        mean = float(self.mean_array() @ x)
        var = float(x @ self.covariance_array() @ x)
        return mean, math.sqrt(max(var, 0.0))

    def learned_probability(self, global_cost: float, individual_cost: float) -> float:
        """The learned curve's prediction: the posterior mean of sigma(theta . x), by the
        probit approximation sigma(mu / sqrt(1 + pi s^2 / 8)) (MacKay 1992)."""
        mu, sd = self.logit_moments(global_cost, individual_cost)
        return float(sigmoid(np.array(mu / math.sqrt(1.0 + math.pi * sd * sd / 8.0))))

    def paper_probability(self, global_cost: float, individual_cost: float) -> float:
        """Eq. 5 with the operator's values, kept off 0 and 1 by PAPER_CLAMP."""
        p = self.prior.paper_probability(global_cost, individual_cost)
        return min(1.0 - PAPER_CLAMP, max(PAPER_CLAMP, p))

    def probability(self, global_cost: float, individual_cost: float) -> float:
        """The predicted compliance under these costs (the two models averaged)."""
        w = self.prior_weight
        paper = self.paper_probability(global_cost, individual_cost)
        return w * paper + (1.0 - w) * self.learned_probability(global_cost, individual_cost)

    def observed_rate(self) -> float | None:
        return None if self.ticks == 0 else self.compliance_sum / self.ticks

    def update(self, evidence: ManeuverEvidence, tick_weight: float = 1.0) -> ResponseModel:
        """The posterior after one more maneuver (Laplace). No ticks: unchanged but for
        the count of maneuvers."""
        if not 0.0 < tick_weight <= 1.0:
            raise ValueError("tick_weight must lie in (0, 1]")
        if evidence.ticks == 0:
            return self._next(self.mean_array(), self.covariance_array(), evidence, 0.0, True)
        x, y = evidence.design(), np.array(evidence.compliance, dtype=float)
        ticks = list(zip(evidence.global_cost, evidence.individual_cost, strict=True))
        paper = np.array([self.paper_probability(c, i) for c, i in ticks])
        learned = np.array([self.learned_probability(c, i) for c, i in ticks])
        gain = tick_weight * (_log_likelihood(paper, y) - _log_likelihood(learned, y))
        mean, covariance, converged = laplace_update(
            self.mean_array(), self.covariance_array(), x, y, tick_weight
        )
        return self._next(mean, covariance, evidence, gain, converged)

    def _next(
        self,
        mean: FloatArray,
        covariance: FloatArray,
        evidence: ManeuverEvidence,
        gain: float,
        converged: bool,
    ) -> ResponseModel:
        odds = min(MAX_LOG_ODDS, max(-MAX_LOG_ODDS, self.log_odds_prior + gain))
        return ResponseModel.of(
            self.prior,
            mean,
            covariance,
            maneuvers=self.maneuvers + 1,
            ticks=self.ticks + evidence.ticks,
            compliance_sum=self.compliance_sum + float(sum(evidence.compliance)),
            highest_costs=_hardest_press(self.highest_costs, evidence),
            log_odds_prior=odds,
            converged=converged,
        )

    def stubborn(self, rule: StubbornRule) -> bool:
        """Does the posterior say the driver does not respond to the costs? At the costs
        that pressed it hardest, under which the operator's prior expected it to comply,
        it most likely complies less than ``rule.respond_level``."""
        if self.maneuvers < rule.min_maneuvers:
            return False
        high_c, high_i = self.highest_costs
        if self.prior.paper_probability(high_c, high_i) < rule.prior_level:
            return False
        return self.chance_below(high_c, high_i, rule.respond_level) >= rule.confidence

    def chance_below(self, global_cost: float, individual_cost: float, level: float) -> float:
        """Posterior probability that the driver complies less than ``level`` under these
        costs (the two models averaged)."""
        w = self.prior_weight
        paper = 1.0 if self.prior.paper_probability(global_cost, individual_cost) < level else 0.0
        mu, sd = self.logit_moments(global_cost, individual_cost)
        threshold = logit(level)
        if sd == 0.0:
            learned = 1.0 if mu < threshold else 0.0
        else:
            learned = 0.5 * (1.0 + math.erf((threshold - mu) / (sd * math.sqrt(2.0))))
        return w * paper + (1.0 - w) * learned


def _log_likelihood(p: FloatArray, y: FloatArray) -> float:
    return float(np.sum(y * np.log(p) + (1.0 - y) * np.log(1.0 - p)))


def _hardest_press(highest: tuple[float, float], evidence: ManeuverEvidence) -> tuple[float, float]:
    best = highest
    for pair in zip(evidence.global_cost, evidence.individual_cost, strict=True):
        if pair[0] + pair[1] > best[0] + best[1]:
            best = (float(pair[0]), float(pair[1]))
    return best


def laplace_update(
    prior_mean: FloatArray,
    prior_covariance: FloatArray,
    x: FloatArray,
    y: FloatArray,
    weight: float = 1.0,
    offset: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, bool]:
    """MAP of N(theta; m, S) x prod_k Bern(y_k; sigma(theta . x_k))^weight by damped
    Newton, and the inverse of the negative Hessian there (the Laplace covariance).
    Returns (mean, covariance, converged)."""
    precision = np.linalg.inv(prior_covariance)
    theta = prior_mean.copy()
    base = np.zeros(len(y)) if offset is None else offset

    def objective(t: FloatArray) -> float:
        z = x @ t + base
        loglik = weight * float(
            np.sum(y * -np.logaddexp(0.0, -z) + (1 - y) * -np.logaddexp(0.0, z))
        )
        d = t - prior_mean
        return loglik - 0.5 * float(d @ precision @ d)

    converged = False
    value = objective(theta)
    for _ in range(MAX_NEWTON_STEPS):
        p = sigmoid(x @ theta + base)
        gradient = weight * x.T @ (y - p) - precision @ (theta - prior_mean)
        hessian = weight * (x.T * (p * (1 - p))) @ x + precision
        step = np.linalg.solve(hessian, gradient)
        scale = 1.0
        while scale > 1e-6:  # the log posterior is concave: halving finds an ascent
            candidate = theta + scale * step
            new_value = objective(candidate)
            if new_value >= value - 1e-12:
                break
            scale /= 2
        theta, value = candidate, new_value
        if float(np.max(np.abs(scale * step))) < NEWTON_TOL:
            converged = True
            break
    p = sigmoid(x @ theta + base)
    hessian = weight * (x.T * (p * (1 - p))) @ x + precision
    covariance: FloatArray = np.linalg.inv(hessian)
    covariance = 0.5 * (covariance + covariance.T)
    return theta, covariance, converged


@dataclass(frozen=True)
class LearnedResponses:
    """What the SP plans a maneuver's tick with when it plans with what it learned: each
    driver's model, the drivers flagged stubborn, the merge's chance constraint."""

    models: Mapping[str, ResponseModel]
    stubborn: frozenset[str] = frozenset()
    min_success: float = 0.5
    forecast_tolerance: float = 0.1
    """A pair whose drivers eq. 19 forecasts to leave C short of eq. 20 at t_f by at most
    this share of the safe distance counts as forecast safe (the next ticks re-plan)."""

    def success(
        self, option: PairOption, global_cost: float, individual_cost: Mapping[str, float]
    ) -> float:
        """The chance that the pair's drivers all comply under the costs they will act on
        (a CAV, a virtual vehicle and a driver the SP knows nothing of: 1; a stubborn one:
        0, planned around as an unmeasured vehicle would be)."""
        chance = 1.0
        for member in (option.front_id, option.rear_id):
            if member is None:
                continue
            if member in self.stubborn:
                return 0.0
            model = self.models.get(member)
            if model is not None:
                chance *= model.probability(global_cost, individual_cost.get(member, 0.0))
        return chance

    def probabilities(
        self, global_cost: float, individual_cost: Mapping[str, float]
    ) -> dict[str, float]:
        """Each modelled driver's P_i under the costs it will act on (a stubborn one: 0)."""
        probabilities = {
            v: m.probability(global_cost, individual_cost.get(v, 0.0))
            for v, m in self.models.items()
        }
        return probabilities | dict.fromkeys(self.stubborn, 0.0)

    def choose(
        self,
        options: Sequence[PairOption],
        global_cost: float,
        individual_cost: Mapping[str, float],
        forecast: Forecast | None = None,
    ) -> PairOption | None:
        """Eq. 16's argmin among the feasible pairs that meet the chance constraint and
        whose drivers, as eq. 19 forecasts them with their learned P_i (``forecast``),
        leave C eq. 20's safe gap at t_f; among those that meet the constraint when no pair
        is forecast safe; among all feasible pairs when none meets it."""
        likely = [
            o
            for o in options
            if o.feasible and self.success(o, global_cost, individual_cost) >= self.min_success
        ]
        if forecast is not None and likely:
            p = self.probabilities(global_cost, individual_cost)
            safe = [o for o in likely if self._safe(forecast(o, p))]
            if safe:
                return argmin(safe)
        return argmin(likely) or argmin(options)

    def _safe(self, forecast: MergeForecast | None) -> bool:
        return forecast is None or forecast.short_share <= self.forecast_tolerance


PAIR_CHOSEN_BLOCKERS = frozenset(
    {Blocker.EQ20_U, Blocker.EQ20_FRONT, Blocker.EQ20_REAR, Blocker.LATERAL_INFEASIBLE}
)
"""The blockers of a tick that chose a pair (the others say no pair was chosen: the record's
pair is the last one, and its members were asked for nothing then)."""


def _asked(record: TickRecord, driver_id: str) -> bool:
    """Was the driver asked to open C's gap at this tick: a member of the pair a tick of
    the longitudinal phase chose? Once C moves laterally the gap was given: what the pair
    does while C enters its lane is measured (and charged) as every tick is, but on a road
    it is the traffic's as much as the driver's (the vehicle behind brakes for C whatever
    its driver would do), so it is no evidence of the driver's response to the costs."""
    pair = record.pair
    if pair is None or driver_id not in (pair.front_id, pair.rear_id):
        return False
    if record.phase is not Phase.LONGITUDINAL:
        return False
    return record.blocker is None or record.blocker in PAIR_CHOSEN_BLOCKERS


def evidence_of(records: Sequence[TickRecord], driver_id: str) -> ManeuverEvidence:
    """One maneuver's evidence on one driver from its tick records, in k order: the costs
    a tick published (``costs_in_force``: the driver acts on them over [t_k, t_{k+1}))
    and the compliance the next tick measured after them, at the ticks that asked
    something of it: it was a member of the merging pair a longitudinal tick chose
    (Remark 1's request: let C merge). A
    driver only asked to keep its lane at its own speed complies whatever it would do
    when asked, and says nothing of its response to the costs. A tick at which nothing
    credible said where the driver was (M_i = 0 by rule, not by what it did) is left out."""
    global_cost: list[float] = []
    individual_cost: list[float] = []
    compliance: list[float] = []
    ordered = sorted(records, key=lambda r: r.k)
    for shown, measured in zip(ordered, ordered[1:], strict=False):
        agents = measured.assessment.agents if measured.assessment else {}
        if driver_id not in agents or measured.k != shown.k + 1 or not _asked(shown, driver_id):
            continue
        if driver_id not in shown.costs_in_force.individual_cost:
            continue  # not yet in the loop when the costs went out
        if agents[driver_id].measured_from == Source.NONE:
            continue
        global_cost.append(shown.costs_in_force.global_cost)
        individual_cost.append(shown.costs_in_force.individual_cost[driver_id])
        compliance.append(agents[driver_id].compliance)
    return ManeuverEvidence(tuple(global_cost), tuple(individual_cost), tuple(compliance))
