"""The two kinds of body every wire model is: an input, strict, or an output, read from
the service's records."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Input(BaseModel):
    """An input: unknown fields are refused, and nothing is coerced (``true``, ``"5"`` or
    ``1e3`` is no integer number of tokens; a float field takes JSON integers)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class Output(BaseModel):
    """An output, built from the attributes of the service's records."""

    model_config = ConfigDict(from_attributes=True)
