"""The stored JSON of a tick's record and of a snapshot: pydantic-core's text gives the
document json.dumps gives, and refuses what json.dumps(allow_nan=False) refuses."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import pytest

from app.sp.documents import json_text
from planner.maneuver import LaneChangeProcess
from planner.record import TickRecord
from planner.snapshot import snapshot
from sim.closed_loop import run_closed_loop
from sim.scenario import Scenario


@pytest.fixture(scope="module")
def played(paper: Scenario) -> tuple[list[TickRecord], list[dict[str, object]]]:
    states: list[dict[str, object]] = []

    def keep(process: LaneChangeProcess, record: TickRecord) -> None:
        states.append(snapshot(process))

    result = run_closed_loop(paper, on_tick=keep)
    return result.records, states


def test_every_record_and_snapshot_of_the_paper_run_is_the_document_json_dumps_gives(
    played: tuple[list[TickRecord], list[dict[str, object]]],
) -> None:
    records, states = played
    assert len(records) > 30 and any(r.assessment is not None for r in records)
    for record in records:
        text = json_text(record)
        assert json.loads(text) == json.loads(json.dumps(asdict(record)))
        assert TickRecord.from_dict(json.loads(text)) == TickRecord.from_dict(record.to_dict())
    for state in states:
        assert json.loads(json_text(state)) == json.loads(json.dumps(state))


def test_not_a_number_is_refused_and_the_word_in_a_string_is_not(
    played: tuple[list[TickRecord], list[dict[str, object]]],
) -> None:
    record = played[0][3]
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError):
            json_text(replace(record, time_s=bad))
        with pytest.raises(ValueError):
            json_text({"k": 1, "x": [0.0, bad]})
    named = replace(record, notes=["NaN and Infinity are words here"])
    assert json.loads(json_text(named))["notes"] == ["NaN and Infinity are words here"]
    assert json.loads(json_text(named)) == json.loads(json.dumps(asdict(named)))
