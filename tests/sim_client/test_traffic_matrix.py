"""The traffic matrix without SUMO: its specification refused in one line naming the field
(exit 1), its tasks, the baselines' lane changing in SUMO's files, and the cells' figures
(capacity, congestion, the SP's modes against the best baseline and LC2013) from results
made by hand."""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from typer.testing import CliRunner

from sim.scenario import ScenarioError
from sim_client.cli import cli
from sim_client.sumo.matrix import Task, load_spec, tasks_of
from sim_client.sumo.matrix_run import Store
from sim_client.sumo.matrix_stats import TOP_KEYS, summarize
from sim_client.sumo.network import demand_specs, sumo_command, write_routes
from sim_client.sumo.run import RunMode, mode_scenario
from sim_client.sumo.scenario import LaneChange, load_co_scenario

GOOD = """name = "mine"
scenarios = ["onramp"]
demands_veh_per_h = [1200.0, 2400.0]
cav_shares = [0.3]
seeds = [1, 2]
modes = ["sp", "lc2013"]
warmup_s = 30.0
measure_s = 30.0
capacity_demand_veh_per_h = 4800.0
"""


def spec_file(tmp_path: Path, **changes: str) -> Path:
    """GOOD with some lines replaced (``field="value as TOML"``; an empty value drops it)."""
    lines = []
    for line in GOOD.splitlines():
        key = line.split(" = ")[0]
        if key in changes:
            if changes[key]:
                lines.append(f"{key} = {changes[key]}")
        else:
            lines.append(line)
    lines += [f"{k} = {v}" for k, v in changes.items() if k not in GOOD and v]
    path = tmp_path / "matrix.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_shipped_matrices_load_and_the_full_one_is_the_issues_grid() -> None:
    full = load_spec("full")
    assert full.scenarios == ["highway", "onramp"]
    assert full.demands_veh_per_h == [1200.0, 2400.0, 3600.0]
    assert full.cav_shares == [0.1, 0.3, 0.5] and len(full.seeds) == 5
    assert {m.value for m in full.modes} >= {"sp", "lc2013", "lc2013_tuned", "sl2015"}
    assert load_spec("quick").measure_s > 0 and load_spec("tiny").modes == [RunMode.LC2013]
    congested = load_spec("congested")  # the highway's congested cell, for its verdict
    assert congested.demands_veh_per_h == [3600.0] and len(congested.seeds) == 3


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"cav_shares": "[0.3, 1.5]"}, "cav_shares.1: Input should be less than or equal to 1"),
        ({"modes": '["sp", "warp"]'}, "modes.1: Input should be 'sp', 'sp_fixed_p'"),
        ({"seeds": "[1, 1]"}, "seeds: a value is given twice"),
        ({"demands_veh_per_h": "[]"}, "demands_veh_per_h: List should have at least 1 item"),
        ({"warmup_s": ""}, "warmup_s: Field required"),
        ({"capacity_demand_veh_per_h": "2000.0"}, "capacity_demand_veh_per_h must exceed"),
        ({"scenarios": '["paper"]'}, r"matrix.toml: scenarios.0: paper has no \[demand\] to vary"),
        ({"scenarios": '["nowhere"]'}, "scenarios.0: nowhere: no such scenario"),
        ({"colour": '"red"'}, "colour: Extra inputs are not permitted"),
    ],
)
def test_a_bad_specification_is_refused_naming_the_field(
    tmp_path: Path, changes: dict[str, str], message: str
) -> None:
    path = spec_file(tmp_path, **changes)
    with pytest.raises(ScenarioError, match=message):
        load_spec(path)
    result = CliRunner().invoke(
        cli, ["sim", "sumo-matrix", "--spec", str(path), "--json", str(tmp_path / "m.json")]
    )
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "matrix.toml: " in lines[0], result.output
    assert not (tmp_path / "m.json").exists() and not (tmp_path / "m").exists()


def test_an_unknown_mode_on_the_command_line_is_one_line(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli,
        [
            "sim",
            "sumo-matrix",
            "--spec",
            str(spec_file(tmp_path)),
            "--modes",
            "lc2013,sp_x",
            "--json",
            str(tmp_path / "m.json"),
        ],
    )
    assert result.exit_code == 1
    assert "modes.1: Input should be" in result.output and "'sl2015'" in result.output
    assert len([line for line in result.output.splitlines() if line.strip()]) == 1


def test_an_unknown_matrix_names_the_shipped_ones(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such matrix .*congested, full, quick, tiny"):
        load_spec("no-such-matrix")


def test_a_mode_whose_baseline_the_scenario_lacks_is_refused(tmp_path: Path) -> None:
    co, _ = load_co_scenario("onramp")
    bare = co.model_copy(update={"baselines": co.baselines.model_copy(update={"sl2015": None})})
    with pytest.raises(ScenarioError, match=r"has no \[baselines.sl2015\] for mode sl2015"):
        mode_scenario(bare, RunMode.SL2015)
    assert mode_scenario(bare, RunMode.SP) is bare


def test_the_tasks_are_every_cell_seed_and_mode_and_the_capacity_runs(tmp_path: Path) -> None:
    spec = load_spec(spec_file(tmp_path))
    tasks = tasks_of(spec)
    cells = [t for t in tasks if not t.capacity]
    capacity = [t for t in tasks if t.capacity]
    assert len(cells) == 2 * 1 * 2 * 2  # demands x shares x seeds x modes
    assert {(t.demand_veh_per_h, t.mode) for t in capacity} == {(4800.0, "lc2013")}
    assert len(capacity) == 2  # one a seed and share
    assert len({t.key for t in tasks}) == len(tasks)
    costs = [t.cost for t in tasks]
    assert costs == sorted(costs, reverse=True) and tasks[0].mode == "sp"


def test_the_store_takes_up_a_matrix_where_it_stopped(tmp_path: Path) -> None:
    a, b = (Task("onramp", 1200.0, 0.3, seed, "lc2013", 30.0, 30.0, "relay") for seed in (1, 2))
    path = tmp_path / "tasks.jsonl"
    store = Store(path, resume=False)
    store.add({"key": a.key, "task": asdict(a), "figures": {}, "error": None, "wall_s": 1.0})
    store.add({"key": b.key, "task": asdict(b), "figures": None, "error": "boom", "wall_s": 1.0})
    again = Store(path, resume=True)
    assert again.missing([a, b]) == [b]  # a failed run is run again
    assert Store(path, resume=False).missing([a, b]) == [a, b]


def test_the_baselines_lane_changing_reaches_sumos_files(tmp_path: Path) -> None:
    co, _ = load_co_scenario("highway")
    tuned = mode_scenario(co, RunMode.LC2013_TUNED)
    routes = write_routes(tuned, demand_specs(tuned), tmp_path)
    types = {t.get("id"): t for t in ElementTree.parse(routes).iter("vType")}
    chosen = co.baselines.lc2013_tuned
    assert chosen is not None and chosen.assertive is not None
    assert float(types["hdv"].get("lcAssertive", "nan")) == chosen.assertive
    assert types["cav"].get("laneChangeModel") == "LC2013"
    assert types["truck"].get("lcSpeedGain") == "0"  # trucks never overtake
    assert types["hdv"].get("emissionClass") == "HBEFA4/PC_petrol_Euro-4"
    sublane = mode_scenario(co, RunMode.SL2015)
    files = SimpleNamespace(net=tmp_path / "n.xml", routes=tmp_path / "r.xml")
    sumo = SimpleNamespace(sumo_binary="sumo")
    command = sumo_command(sublane, sumo, files, tmp_path)  # type: ignore[arg-type]
    assert "--lateral-resolution" in command and "--lanechange.duration" not in command
    assert command[command.index("--device.emissions.probability") + 1] == "1"
    assert "--lanechange.duration" in sumo_command(co, sumo, files, tmp_path)  # type: ignore[arg-type]


def test_sl2015_and_the_sublanes_go_together() -> None:
    with pytest.raises(ValueError, match="SL2015 needs it"):
        LaneChange(model="SL2015")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lateral_resolution_m is SL2015's"):
        LaneChange(lateral_resolution_m=0.8)
    attributes = LaneChange(assertive=2.0, speed_gain=3.0).vtype_attributes()
    assert attributes == ' laneChangeModel="LC2013" lcAssertive="2" lcSpeedGain="3"'


# -- the cells' figures -------------------------------------------------------------------


def result(demand: float, seed: int, mode: str, capacity: bool = False, **figures: Any) -> dict:
    task = Task("highway", demand, 0.3, seed, mode, 120.0, 300.0, "relay", capacity=capacity)
    return {"key": task.key, "task": asdict(task), "figures": figures, "error": None, "wall_s": 1.0}


def runs(mode: str, demand: float, thr: list[float], tt: list[float], **more: list[Any]) -> list:
    return [
        result(
            demand,
            seed,
            mode,
            throughput_veh_per_h=thr[i],
            travel_time_mean_s=tt[i],
            **{k: v[i] for k, v in more.items()},
        )
        for i, seed in enumerate((1, 2))
    ]


@pytest.fixture
def doc() -> dict[str, Any]:
    results = [
        result(4800.0, 1, "lc2013", capacity=True, throughput_veh_per_h=1800.0),
        result(4800.0, 2, "lc2013", capacity=True, throughput_veh_per_h=1900.0),
        *runs("sp", 1200, [1200, 1210], [80, 81], completed_share=[1.0, 0.9], collisions=[0, 1]),
        *runs("lc2013", 1200, [1190, 1200], [79, 80], collisions=[0, 0]),
        *runs("lc2013_tuned", 1200, [1195, 1205], [79, 81], collisions=[0, 0]),
        *runs("sp", 2400, [2000, 2020], [100, 102], completed_share=[0.8, 1.0], collisions=[0, 0]),
        *runs("lc2013", 2400, [1800, 1820], [150, 152], collisions=[0, 0]),
        *runs("lc2013_tuned", 2400, [1900, 1880], [140, 144], collisions=[0, 0]),
        *runs("sp_fixed_p", 1200, [1200, 1201], [80, 80], completed_share=[1.0, 1.0]),
        *runs("sp_fixed_p", 2400, [1500, 1510], [200, 210], completed_share=[0.5, 0.6]),
    ]
    results.append({**result(2400, 3, "sp"), "figures": None, "error": "RuntimeError: x"})
    return summarize(results, ["sp", "sp_fixed_p", "lc2013", "lc2013_tuned"])


def test_a_cell_is_congested_when_its_demand_exceeds_the_measured_capacity(doc: dict) -> None:
    (capacity,) = doc["capacity"]
    assert capacity["mean"] == 1850.0 and capacity["n"] == 2
    congested = {(c["demand_veh_per_h"], c["mode"]): c["congested"] for c in doc["cells"]}
    assert congested[(2400, "sp")] and not congested[(1200, "lc2013")]


def test_each_cell_has_a_mean_and_a_95_percent_interval_over_its_seeds(doc: dict) -> None:
    cell = next(c for c in doc["cells"] if (c["demand_veh_per_h"], c["mode"]) == (2400, "sp"))
    thr = cell["metrics"]["throughput_veh_per_h"]
    assert thr["mean"] == 2010.0 and thr["values"] == [2000, 2020] and cell["seeds"] == [1, 2]
    half = 12.706204736174707 * 14.142135623730951 / 2**0.5  # t(0.975, 1) s / sqrt(2)
    assert thr["ci95"] == pytest.approx([2010 - half, 2010 + half], abs=1e-3)
    assert cell["metrics"]["fuel_g_per_veh_km"]["mean"] is None  # not measured: no value


def test_the_sp_is_compared_with_the_best_baseline_and_with_lc2013(doc: dict) -> None:
    assert set(TOP_KEYS) <= set(doc)
    assert doc["best_sp_mode"] == "sp"
    assert doc["completed_share_min"] == pytest.approx(0.9)
    # congested (2,400 veh/h): the tuned LC2013 is the best baseline, 1,890 veh/h and 142 s
    assert doc["throughput_ratio_vs_best_baseline_congested_min"] == pytest.approx(2010 / 1890)
    assert doc["travel_time_ratio_vs_best_baseline_congested_max"] == pytest.approx(101 / 142)
    assert doc["throughput_ratio_vs_lc2013_min"] == pytest.approx(1205 / 1195)
    assert doc["collisions"] == 1
    fixed = doc["sp_modes"]["sp_fixed_p"]
    assert fixed["worse_than_lc2013_beyond_ci"] == [["highway", 2400, 0.3]]
    assert doc["sp_modes"]["sp"]["worse_than_lc2013_beyond_ci"] == []
    assert doc["failed_runs"] == [{"key": result(2400, 3, "sp")["key"], "error": "RuntimeError: x"}]
