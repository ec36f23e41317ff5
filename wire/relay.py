"""A relay's batch of reports: many vehicles' states in one request.

A roadside unit, or a simulator playing a whole road, forwards what the vehicles in its
range sent, each report with its own vehicle's credential: the relay is a transport, not
a witness. It authenticates as the operator (it is infrastructure the operator runs),
and it cannot speak for a vehicle whose credential it does not hold; every report is
checked as the vehicle's own would be (its clock, its kind, its history spacing).
"""

from __future__ import annotations

from pydantic import BaseModel, Field

from wire.base import Input
from wire.limits import ID_REGEX, MAX_BATCH_REPORTS
from wire.schemas import ReportCreate


class RelayedReport(Input):
    station_id: str = Field(pattern=ID_REGEX)
    credential: str = Field(min_length=1, max_length=512)
    """The vehicle's own credential (as on its stream or its REST calls)."""
    report: ReportCreate


class RelayBatch(Input):
    reports: list[RelayedReport] = Field(min_length=1, max_length=MAX_BATCH_REPORTS)


class RelayRefusal(BaseModel):
    index: int
    """The report's place in the batch (0-based)."""
    station_id: str
    status: int
    """What the vehicle's own call would have been answered: 401, 403 or 422."""
    detail: str


class RelayAck(BaseModel):
    stored: int
    ignored: int
    """Reports not newer than the stored one (late or duplicated): ignored, not errors."""
    refused: list[RelayRefusal]
    """Reports refused one by one, in the batch's order (the rest of it is stored)."""
