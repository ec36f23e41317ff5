"""Observations weighed as evidence: which observers of a vehicle count at t_k, what they
agree on, and which of them disagree with the rest.

An observation counts only from an observer whose own position at t_k is credible and
that puts the observed vehicle within its sensor range. The observations that count are
carried to t_k and grouped by agreement (two agree when their positions and speeds lie
within ``GATE_SIGMAS`` combined standard deviations of each other). The largest group is
the view when it holds a strict majority of two or more; the observers outside it are
gated out (they disagreed). With one observer there is no majority to gate by: its view
is the only one. With no majority (one against one, two against two) the evidence is
contested: every group's view is an alternative and nothing is decided between them.

Inside the agreed group no observer weighs more than ``MAX_SHARE`` of the whole (the
weights are capped, then renormalized), so a claimed precision of a centimetre does not
make one observer the view. Each view the group would give without one of its members
is kept too (``leave_one_out``): a charge is the least the views the sources agree on
support, so one member of the group cannot raise it (docs/security.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from planner.measurement import FusedView, Seen

GATE_SIGMAS = 3.0
"""How many combined standard deviations two observations may lie apart and agree."""
MAX_SHARE = 0.5
"""The largest share of the weight one observer may hold in a fused view."""
SPEED_SIGMA_FLOOR_MPS = 1e-3


@dataclass(frozen=True)
class Observer:
    """An observer as the SP knows it at t_k: where it is, how far it sees, whether its own
    position is credible and whether it is in good standing."""

    observer_id: str
    x_m: float
    y_m: float
    range_m: float
    credible: bool = True
    in_standing: bool = True


@dataclass(frozen=True)
class Evidence:
    """What the observations of one vehicle at t_k support."""

    view: FusedView | None
    """The agreed view (the largest group's under no majority); None: nothing counts."""
    leave_one_out: tuple[FusedView, ...] = ()
    """The agreed group's view without each one of its members (two or more members)."""
    alternatives: tuple[FusedView, ...] = ()
    """The other groups' views, when the evidence is contested."""
    contested: bool = False
    agreed: tuple[str, ...] = ()
    disagreed: tuple[str, ...] = ()
    """Observers gated out: they disagree with a majority of the others."""
    dropped: dict[str, str] = field(default_factory=dict)
    """Observers whose observations did not count, with the reason."""

    @property
    def single(self) -> bool:
        """The view rests on one observer alone."""
        return self.view is not None and len(self.view.observers) == 1


def _carried(s: Seen, time_s: float) -> tuple[float, float]:
    return s.x_m + s.speed_mps * (time_s - s.time_s), s.y_m


def _nearest(seen: Sequence[Seen], time_s: float) -> dict[str, Seen]:
    """Each observer's observation nearest ``time_s`` (ties: the earlier)."""
    nearest: dict[str, Seen] = {}
    for s in sorted(seen, key=lambda s: s.time_s):
        kept = nearest.get(s.observer_id)
        if kept is None or abs(s.time_s - time_s) < abs(kept.time_s - time_s):
            nearest[s.observer_id] = s
    return nearest


def _why_not(s: Seen, observer: Observer | None, time_s: float) -> str | None:
    if observer is None:
        return "not an observer the SP knows"
    if not observer.in_standing:
        return "lost its standing"
    if not observer.credible:
        return "its own position is not credible"
    x, y = _carried(s, time_s)
    if math.hypot(x - observer.x_m, y - observer.y_m) > observer.range_m:
        return "puts the vehicle beyond its sensor range"
    return None


def _agree(a: Seen, b: Seen, time_s: float, floor_m: float) -> bool:
    (xa, ya), (xb, yb) = _carried(a, time_s), _carried(b, time_s)
    sa, sb = max(a.sigma_position_m, floor_m), max(b.sigma_position_m, floor_m)
    va = max(a.sigma_speed_mps, SPEED_SIGMA_FLOOR_MPS)
    vb = max(b.sigma_speed_mps, SPEED_SIGMA_FLOOR_MPS)
    near = math.hypot(xa - xb, ya - yb) <= GATE_SIGMAS * math.hypot(sa, sb)
    return near and abs(a.speed_mps - b.speed_mps) <= GATE_SIGMAS * math.hypot(va, vb)


def _capped(weights: list[float]) -> list[float]:
    """The weights with none above ``MAX_SHARE`` of their sum (water-filling), when there
    are enough of them for the cap to be met."""
    if len(weights) * MAX_SHARE < 1.0:
        return weights
    w = list(weights)
    for _ in range(len(w)):
        total = sum(w)
        over = [i for i, x in enumerate(w) if x > MAX_SHARE * total + 1e-12]
        if not over:
            break
        rest = sum(x for i, x in enumerate(w) if i not in over)
        share = MAX_SHARE * rest / (1.0 - MAX_SHARE * len(over))
        for i in over:
            w[i] = share
    return w


def fused(group: Sequence[Seen], time_s: float, floor_m: float) -> FusedView:
    """The group's observations carried to ``time_s``, inverse-variance weighted with
    each observer's share capped."""
    sig_x = [max(s.sigma_position_m, floor_m) for s in group]
    sig_v = [max(s.sigma_speed_mps, SPEED_SIGMA_FLOOR_MPS) for s in group]
    wx = _capped([1.0 / s**2 for s in sig_x])
    wv = _capped([1.0 / s**2 for s in sig_v])
    carried = [_carried(s, time_s) for s in group]
    tx, tv = sum(wx), sum(wv)
    # the spread of a capped mean: sum(w_i^2 sigma_i^2) / (sum w)^2
    sigma_x = math.sqrt(sum(w * w * s * s for w, s in zip(wx, sig_x, strict=True))) / tx
    sigma_v = math.sqrt(sum(w * w * s * s for w, s in zip(wv, sig_v, strict=True))) / tv
    return FusedView(
        sum(w * c[0] for w, c in zip(wx, carried, strict=True)) / tx,
        sum(w * c[1] for w, c in zip(wx, carried, strict=True)) / tx,
        sum(w * s.speed_mps for w, s in zip(wv, group, strict=True)) / tv,
        sigma_x,
        sigma_v,
        tuple(sorted(s.observer_id for s in group)),
    )


def _groups(counted: list[Seen], time_s: float, floor_m: float) -> list[list[Seen]]:
    """Observations grouped by agreement, largest first: each group is the observations
    that agree with one of them (an observation joins the first group it fits)."""
    left = sorted(counted, key=lambda s: s.observer_id)
    groups: list[list[Seen]] = []
    while left:
        best = max(
            ([b for b in left if _agree(a, b, time_s, floor_m)] for a in left),
            key=len,
        )
        groups.append(best)
        left = [s for s in left if s not in best]
    return groups


def weigh(
    seen: Sequence[Seen],
    observers: Mapping[str, Observer],
    time_s: float,
    sigma_floor_m: float,
) -> Evidence:
    """What the observations of one vehicle support at ``time_s``."""
    dropped: dict[str, str] = {}
    counted: list[Seen] = []
    for s in _nearest(seen, time_s).values():
        reason = _why_not(s, observers.get(s.observer_id), time_s)
        if reason is None:
            counted.append(s)
        else:
            dropped[s.observer_id] = reason
    if not counted:
        return Evidence(None, dropped=dropped)
    groups = _groups(counted, time_s, sigma_floor_m)
    top = groups[0]
    view = fused(top, time_s, sigma_floor_m)
    loo = tuple(
        fused([s for s in top if s is not left], time_s, sigma_floor_m)
        for left in (top if len(top) > 1 else [])
    )
    others = tuple(sorted(s.observer_id for g in groups[1:] for s in g))
    names = tuple(sorted(s.observer_id for s in top))
    if len(groups) == 1 or (len(top) >= 2 and len(top) > len(others)):
        return Evidence(view, loo, agreed=names, disagreed=others, dropped=dropped)
    alternatives = tuple(fused(g, time_s, sigma_floor_m) for g in groups[1:])
    return Evidence(view, loo, alternatives, contested=True, dropped=dropped)


def everyone(evidence: Evidence) -> tuple[str, ...]:
    """The observers whose observations counted (agreed, disagreed or contested)."""
    views = (evidence.view, *evidence.alternatives)
    return tuple(sorted({o for v in views if v is not None for o in v.observers}))
