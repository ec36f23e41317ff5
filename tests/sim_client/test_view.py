"""A finished run's replay: the results folder's ``live.jsonl`` holds the live stream's
frames in time order (every vehicle at each sampling time, every tick with its
participants' states then) and ``ccc view`` serves it on the live page; a folder without
one is refused in one line with exit 1."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import TypeAdapter
from starlette.testclient import TestClient
from typer.testing import CliRunner

from sim.closed_loop import run_closed_loop
from sim.scenario import load_scenario
from sim_client.cli import cli
from sim_client.experiments import write_run
from sim_client.view import FRAMES, MONEY, replay_app, replay_folder
from wire.live import LiveFrame, MoneyRead

FRAME: TypeAdapter[Any] = TypeAdapter(LiveFrame)


def replay_of(folder: Path) -> list[Any]:
    """The folder's replay frames, each one of the live stream's documented frames, in
    time order (a tick after the vehicles frame of its t_k)."""
    frames = [FRAME.validate_json(line) for line in (folder / FRAMES).read_text().splitlines()]
    assert frames[0].type == "road"
    times = [f.time_s if f.type == "vehicles" else f.record.time_s for f in frames[1:]]
    assert times == sorted(times)
    MoneyRead.model_validate_json((folder / MONEY).read_text())
    return frames


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    result = run_closed_loop(load_scenario())
    folder = tmp_path_factory.mktemp("paper")
    write_run(result, folder)
    return folder, result


def test_a_runs_replay_holds_every_state_and_every_tick(paper_run: tuple[Path, Any]) -> None:
    folder, result = paper_run
    frames = replay_of(folder)
    steps = [f for f in frames if f.type == "vehicles"]
    ticks = [f for f in frames if f.type == "tick"]
    assert len(steps) == len(result.trace.times_s)
    assert [t.record for t in ticks] == result.records
    t0 = result.records[0].time_s
    for i, step in enumerate(steps):
        assert step.time_s == pytest.approx(t0 + result.trace.times_s[i])
        for v in step.vehicles:
            state = result.trace.states[v.station_id][i]
            assert (v.x_m, v.y_m, v.speed_mps) == (state.x_m, state.y_m, state.speed_mps)
    by_time = {round(s.time_s, 9): s for s in steps}
    for tick in ticks:  # the participants where the vehicles were at t_k
        step = by_time[round(tick.record.time_s, 9)]
        placed = {v.station_id: v for v in step.vehicles}
        assert set(tick.states) == {v.id for v in result.scenario.vehicles}
        for vid, state in tick.states.items():
            assert (state.x_m, state.y_m) == (placed[vid].x_m, placed[vid].y_m)
    assert {v.station_type for v in steps[0].vehicles} == {"CAV", "HDV", "obstacle"}


def test_the_replay_is_served_with_the_live_page(paper_run: tuple[Path, Any]) -> None:
    folder, _ = paper_run
    with TestClient(replay_app(folder)) as client:
        page = client.get("/live")
        assert page.status_code == 200 and 'data-mode="replay"' in page.text
        assert client.get("/live/assets/replay.js").status_code == 200
        frames = client.get(f"/replay/{FRAMES}")
        assert frames.status_code == 200
        assert frames.text == (folder / FRAMES).read_text()
        assert client.get(f"/replay/{MONEY}").json()["trips"] == []  # in-process: no tolls
        assert client.get("/replay/elsewhere.json").status_code == 404


def test_a_folder_without_a_replay_is_refused_in_one_line(tmp_path: Path) -> None:
    for args, message in (
        (["view", str(tmp_path / "missing")], "no such folder"),
        (["view", str(tmp_path)], f"no {FRAMES} here"),
    ):
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 1, result.output
        assert message in result.output and "Traceback" not in result.output


def test_a_sumo_folder_plays_its_first_mode_or_the_one_named(tmp_path: Path) -> None:
    for mode in ("lc2013", "sp"):
        (tmp_path / mode).mkdir()
        (tmp_path / mode / FRAMES).write_text("")
    assert replay_folder(tmp_path) == tmp_path / "lc2013"
    assert replay_folder(tmp_path, "sp") == tmp_path / "sp"
    with pytest.raises(ValueError, match="no live.jsonl"):
        replay_folder(tmp_path, "sp_fixed_p")


def test_view_announces_where_to_watch(capsys: pytest.CaptureFixture[str]) -> None:
    from sim_client.connect import announce

    announce("http://127.0.0.1:8000/", "tok-123")
    announce("http://sp.example:8000", None)
    shown = capsys.readouterr()
    text = shown.out + shown.err
    assert "http://127.0.0.1:8000/live" in text and "tok-123" in text
    assert "http://sp.example:8000/live" in text and "your auditor's token" in text


def sumo_replay_checks(folder: Path, maneuver_ids: set[str]) -> None:
    """A SUMO mode's replay: the road's feature, the ticks of every maneuver logged, each
    tick's vehicles named as SUMO names them (the ids the vehicles frames carry)."""
    frames = replay_of(folder)
    seen = {v.station_id for f in frames if f.type == "vehicles" for v in f.vehicles}
    ticks = [f for f in frames if f.type == "tick"]
    assert {t.maneuver_id for t in ticks} == maneuver_ids
    for tick in ticks:
        named = set(tick.record.references) | set(tick.states)
        if tick.record.assessment is not None:
            named |= set(tick.record.assessment.agents)
        assert named <= seen | {"lane_end"}, named - seen
        assert tick.cav_id in seen
    json.dumps([f.model_dump(mode="json") for f in frames[:1]])  # the road, as JSON


@pytest.mark.slow
def test_sim_run_with_view_says_where_to_watch_and_plays_on_the_wall_clock(
    tmp_path: Path,
) -> None:
    out = tmp_path / "watched"
    result = CliRunner().invoke(cli, ["sim", "run", "paper", "--out", str(out), "--view"])
    assert result.exit_code == 0, result.output
    assert "live view: open http://127.0.0.1:" in result.output and "/live" in result.output
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["inputs"]["clock"] == "wall"  # watched as it is played
    assert replay_of(out)  # and replayed afterwards
