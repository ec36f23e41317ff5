"""The charge rule and the redistribution rule, as pure functions.

Charge rule (per driver, per tick)::

    deviation   = 1 - M_i                      (clamped to [0, 1])
    fraction    = charge_fraction_per_tick * deviation ** deviation_exponent
                  * (1 + cost_weight * max(c_i, 0))
    charge      = min(floor(toll_tokens * min(fraction, 1) + 1e-9),
                      toll_tokens - charged_so_far)

so a fully compliant tick (M_i = 1) costs nothing, the charge grows with the
deviation (and, if ``cost_weight > 0``, with the individual cost c_i(k) of the
paper's feedback law), and the cumulative charge never exceeds the toll.

Redistribution rule (optional, at period close): the period's collected
charges T are shared among its human participants in proportion to the
tokens each one got back (toll - charges); share_i = floor(T * w_i / sum w).
The rounding remainder, or everything when nobody got anything back, stays in
the pool.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ledger.errors import InvalidInput

ROUNDING_TOLERANCE = 1e-9
"""Added before rounding a charge down to whole tokens."""
MAX_DEVIATION_EXPONENT = 100.0
MAX_COST_WEIGHT = 1e6
MAX_ABS_COST = 1e15
"""Largest |c_i(k)| a tick may carry: with the weight's bound, no float overflows."""


@dataclass(frozen=True)
class ChargeRule:
    """Parameters of the per-tick charge; frozen into each period when it opens."""

    charge_fraction_per_tick: float = 0.1
    """Share of the toll charged for one tick of total non-compliance (M_i = 0)."""
    deviation_exponent: float = 1.0
    """Shape of the charge in the deviation 1 - M_i (1 = linear, 2 = quadratic)."""
    cost_weight: float = 0.0
    """Weight of the individual cost c_i(k): the charge is scaled by 1 + w * max(c_i, 0)."""

    def __post_init__(self) -> None:
        values = (self.charge_fraction_per_tick, self.deviation_exponent, self.cost_weight)
        if not all(math.isfinite(v) for v in values):
            raise InvalidInput("charge rule parameters must be finite")
        if not 0.0 <= self.charge_fraction_per_tick <= 1.0:
            raise InvalidInput("charge_fraction_per_tick must be in [0, 1]")
        if not 0.0 < self.deviation_exponent <= MAX_DEVIATION_EXPONENT:
            raise InvalidInput(f"deviation_exponent must be in (0, {MAX_DEVIATION_EXPONENT}]")
        if not 0.0 <= self.cost_weight <= MAX_COST_WEIGHT:
            raise InvalidInput(f"cost_weight must be in [0, {MAX_COST_WEIGHT}]")

    def charge_tokens(
        self, toll_tokens: int, charged_tokens: int, compliance: float, individual_cost: float
    ) -> int:
        """Tokens charged for one tick; never more than what is left of the toll."""
        assert 0 <= charged_tokens <= toll_tokens
        deviation = min(max(1.0 - compliance, 0.0), 1.0)
        if deviation == 0.0 or toll_tokens == 0:
            return 0
        fraction = self.charge_fraction_per_tick * deviation**self.deviation_exponent
        fraction *= 1.0 + self.cost_weight * max(individual_cost, 0.0)
        # The tolerance keeps round-off (1 - 0.9 = 0.0999...) from losing a whole token.
        raw_tokens = math.floor(toll_tokens * min(fraction, 1.0) + ROUNDING_TOLERANCE)
        return max(0, min(raw_tokens, toll_tokens - charged_tokens))


def redistribution_shares(collected_tokens: int, kept_tokens: dict[str, int]) -> dict[str, int]:
    """Shares of ``collected_tokens`` in proportion to what each driver kept.

    >>> redistribution_shares(10, {"a": 30, "b": 10, "c": 0})
    {'a': 7, 'b': 2}
    """
    assert collected_tokens >= 0 and all(v >= 0 for v in kept_tokens.values())
    weight_total = sum(kept_tokens.values())
    if collected_tokens == 0 or weight_total == 0:
        return {}
    shares = {
        vehicle_id: collected_tokens * weight // weight_total
        for vehicle_id, weight in sorted(kept_tokens.items())
    }
    shares = {vehicle_id: share for vehicle_id, share in shares.items() if share > 0}
    assert sum(shares.values()) <= collected_tokens
    return shares
