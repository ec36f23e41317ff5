"""The one intake of state reports: whatever the transport (REST, the fast path, the
stream, a roadside unit's relay), a report becomes the stored ``StateReport``, meets the
rules, goes to the one report writer (``app.reports``) and is counted, here. Per report:
``Outcome.STORED``, ``Outcome.STALE`` (not newer than the stored one: ignored) or a
``Refusal``. The transports adapt it: ``store_reports`` is a vehicle's own call, the
relay adds only its MAC checks (``app.api.relay``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from app.metrics import Metrics
from app.reports import ReportWriter
from ledger.errors import InvalidInput
from planner.stations import OBSERVERS, StationType
from registry import Observation, Outcome, StateReport, VehicleRecord
from wire.schemas import ReportAck, ReportCreate


@dataclass(frozen=True)
class Refusal:
    """A report not taken: the answer its vehicle's own call would have had."""

    status: int
    detail: str


Item = tuple[VehicleRecord, ReportCreate] | Refusal  # or refused by its transport already
Result = Outcome | Refusal
Checked = StateReport | Refusal


def state_report(vehicle: VehicleRecord, report: ReportCreate) -> StateReport:
    """The report as stored. A CAV or a roadside unit may report what it observes; a
    roadside unit stands where it was registered, whatever its report says."""
    roadside = vehicle.station_type == StationType.RSU
    if report.observations and vehicle.station_type not in OBSERVERS:
        raise InvalidInput("only a CAV or a roadside unit reports what it observes")
    x, y = report.position.x_m, report.position.y_m
    if roadside:
        x, y = vehicle.position_x_m or 0.0, vehicle.position_y_m or 0.0
    observations = tuple(
        Observation(
            o.station_id,
            o.position.x_m,
            o.position.y_m,
            o.speed_mps,
            o.position_sigma_m,
            o.speed_sigma_mps,
        )
        for o in report.observations
        if o.station_id != vehicle.vehicle_id
    )
    return StateReport(
        vehicle.vehicle_id,
        report.generation_time_s,
        x,
        y,
        report.heading_rad,
        0.0 if roadside else report.speed_mps,
        report.acceleration_mps2,
        observations,
    )


def _checked(item: Item) -> Checked:
    if isinstance(item, Refusal):
        return item
    try:
        return state_report(*item)
    except InvalidInput as exc:
        return Refusal(422, str(exc))


def _checked_all(items: Sequence[Item], whole: bool) -> tuple[Sequence[Checked], list[StateReport]]:
    """Each item built and ruled on, and the reports for the writer (one list when none
    was refused: a waiting call holds few objects, the collector's work)."""
    checked = [_checked(item) for item in items]
    reports = [c for c in checked if isinstance(c, StateReport)]
    if len(reports) == len(checked):
        return reports, reports
    if whole:
        raise InvalidInput(next(c.detail for c in checked if isinstance(c, Refusal)))
    return checked, reports


def _results(metrics: Metrics, checked: Sequence[Checked], outcomes: list[Outcome]) -> list[Result]:
    given, results = iter(outcomes), list[Result]()
    for found in checked:
        if isinstance(found, Refusal):
            metrics.reports.labels("refused").inc()
            results.append(found)
        elif (outcome := next(given)) is Outcome.IMPLAUSIBLE:
            metrics.reports.labels("implausible").inc()
            t = found.generation_time_s
            results.append(
                Refusal(422, f"generation_time_s: {t} is too far ahead of the vehicle's clock")
            )
        else:
            results.append(outcome)
    metrics.reports.labels("stored").inc(results.count(Outcome.STORED))
    metrics.reports.labels("ignored").inc(results.count(Outcome.STALE))
    return results


async def take(writer: ReportWriter, metrics: Metrics, items: Sequence[Item]) -> list[Result]:
    """What became of each item (``Overloaded`` past capacity: nothing stored)."""
    checked, reports = _checked_all(items, whole=False)
    return _results(metrics, checked, await writer.submit(reports) if reports else [])


async def store_reports(
    writer: ReportWriter, metrics: Metrics, vehicle: VehicleRecord, reports: list[ReportCreate]
) -> ReportAck:
    """A vehicle's own call (REST, the fast path, the stream), refused whole when a report
    breaks a station's rule: its ack, else 422 naming the first refusal."""
    checked, states = _checked_all([(vehicle, r) for r in reports], whole=True)
    results = _results(metrics, checked, await writer.submit(states))
    ack = ReportAck(stored=results.count(Outcome.STORED), ignored=results.count(Outcome.STALE))
    refused = [r for r in results if isinstance(r, Refusal)]
    if refused:
        raise InvalidInput(
            f"{refused[0].detail} ({len(refused)} report(s) refused, {ack.stored} stored)"
        )
    return ack
