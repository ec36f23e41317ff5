"""Named slots of a CasADi parameter vector (after acados' named parameters).

>>> p = ParameterVector(x0=1, v0=1, x_pred=3)
>>> p.size
5
>>> p.pack(x0=1.0, v0=2.0, x_pred=[3.0, 4.0, 5.0]).tolist()
[1.0, 2.0, 3.0, 4.0, 5.0]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from planner.vehicles import FloatArray


class ParameterVector:
    """One symbolic parameter vector cut into named slots: ``p["x0"]`` is the expression of
    slot ``x0`` when building a problem; ``p.pack(x0=..., ...)`` the numeric vector when
    solving it (every slot given, each with its size)."""

    def __init__(self, **sizes: int) -> None:
        self.slots: dict[str, slice] = {}
        offset = 0
        for name, size in sizes.items():
            assert size >= 1, name
            self.slots[name] = slice(offset, offset + size)
            offset += size
        self.size = offset
        self.symbol = ca.MX.sym("p", offset)

    def __getitem__(self, name: str) -> Any:
        slot = self.slots[name]
        if slot.stop - slot.start == 1:
            return self.symbol[slot.start]
        return self.symbol[slot]

    def pack(self, **values: float | Sequence[float] | FloatArray) -> FloatArray:
        missing, extra = set(self.slots) - set(values), set(values) - set(self.slots)
        if missing or extra:
            raise ValueError(f"parameter slots: missing {sorted(missing)}, unknown {sorted(extra)}")
        vector = np.empty(self.size)
        for name, slot in self.slots.items():
            value = np.atleast_1d(np.asarray(values[name], dtype=float))
            if value.shape != (slot.stop - slot.start,):
                raise ValueError(f"slot {name} takes {slot.stop - slot.start} values")
            vector[slot] = value
        return vector
