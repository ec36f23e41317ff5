"""bench/realtime.py --regions N: the option's validation, the regions it declares over
its roads (checked by the SP's own parser of a configuration), and a tiny run in which
every region's maneuvers read and move that region's C."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

from app.sp.regional import road_regions
from planner.regions import DEFAULT_REGION
from wire.config import ConfigUpdate

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load(name: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    """A module of bench/ as its scripts import it (bench/ on the path, last)."""
    monkeypatch.setattr(sys, "path", [*sys.path, str(BENCH)])
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def realtime(monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    return load("realtime", monkeypatch)


@pytest.mark.parametrize(
    ("regions", "levels", "says"),
    [
        ("0", "4", "--regions must be at least 1 (got 0)"),
        ("-2", "4", "--regions must be at least 1 (got -2)"),
        ("1,0", "4,8", "--regions must be at least 1 (got 0)"),
        ("5", "8,4", "--regions 5 leaves a region without a road (4 roads)"),
        ("two", "4", "--regions takes whole numbers, comma-separated (got 'two')"),
    ],
)
def test_a_bad_regions_option_is_refused_in_one_line(
    realtime: ModuleType, tmp_path: Path, capsys, regions: str, levels: str, says: str
) -> None:
    out = tmp_path / "bench.json"
    code = realtime.main(["--regions", regions, "--levels", levels, "--json", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert err == f"realtime: {says}\n"
    assert not out.exists()


@pytest.mark.parametrize(
    ("roads", "regions"), [(1, 1), (4, 1), (4, 4), (8, 4), (10, 4), (30, 4), (7, 3)]
)
def test_the_declared_regions_split_the_roads_in_even_blocks(
    realtime: ModuleType, roads: int, regions: int
) -> None:
    rr = sys.modules["road_regions"]
    body = rr.declared_regions(roads, regions, realtime.SPACING_M)
    config = ConfigUpdate.model_validate({"regions": body}).model_dump(exclude_none=True)
    parsed = road_regions(config)
    declared, road = parsed.regions, parsed.road  # the SP's parser: no overlap, no gap on "main"
    assert road == "main" and declared.contiguous == {"main"}
    assert declared.ids() == [DEFAULT_REGION, *(f"rg{j}" for j in range(regions))]
    held: dict[str, list[int]] = {}
    for i in range(roads):
        vehicles = realtime.Road(i, "t", advance_s=20.0)
        for x0, _, speed in vehicles.states.values():
            for t in (0.0, 60.0):  # at t_0 and a minute on at constant speed
                assert (
                    declared.locate("main", x0 + speed * t)
                    == f"rg{rr.region_of_road(i, roads, regions)}"
                )
        held.setdefault(declared.locate("main", vehicles.states[vehicles.cav][0]), []).append(i)
    sizes = [len(held[f"rg{j}"]) for j in range(regions)]  # every region holds a road
    assert max(sizes) - min(sizes) <= 1 and sum(sizes) == roads
    assert all(block == list(range(block[0], block[-1] + 1)) for block in held.values())
    order = [held[f"rg{j}"][0] for j in range(regions)]
    assert order == sorted(order)  # blocks in the roads' order


def test_one_region_holds_every_road(realtime: ModuleType) -> None:
    rr = sys.modules["road_regions"]
    body = rr.declared_regions(30, 1, realtime.SPACING_M)
    assert body["regions"] == [
        {"region_id": "rg0", "road": "main", "x_start_m": -realtime.SPACING_M / 2}
    ]


def test_the_figures_name_a_maneuver_on_the_wrong_region(realtime: ModuleType) -> None:
    rr = sys.modules["road_regions"]
    figures = rr.region_figures(
        {"m0": "rg0", "m1": "rg1", "m2": "rg1"},
        {"m0": {"rg0"}, "m1": {"rg0"}, "m2": {"rg1", None}},
        {"m2": "lost: no report from v for over 0.3 s"},
        {"default": 0, "rg0": 5, "rg1": 7},
        {"default": 0, "rg0": 105, "rg1": 90},
        {"default": set(), "rg0": {"m0", "m1"}, "rg1": {"m2"}},
    )
    assert figures["region_rows"] == {"default": 0, "rg0": 100, "rg1": 83}
    assert figures["region_mismatches"] == {
        "m1": {"named": ["rg0"], "ended": None},
        "m2": {"named": ["None", "rg1"], "ended": "lost: no report from v for over 0.3 s"},
    }
    assert figures["region_strays"] == {"rg0": ["m1"]}
    assert figures["region_maneuvers_moving"] == {"default": 0, "rg0": 2, "rg1": 1}


@pytest.mark.slow
def test_a_tiny_run_moves_each_region_by_its_own_maneuvers(
    realtime: ModuleType, tmp_path: Path
) -> None:
    """Two roads on SQLite, without regions and with 1 and 2: with regions every advice
    names its road's region and each region's rows, appended at every instant of the
    window, are moved by its maneuvers alone; without, each maneuver keeps its own C."""
    out = tmp_path / "bench.json"
    argv = ["--levels", "2", "--duration", "2", "--database-url", "sqlite", "--json", str(out)]
    assert realtime.main([*argv, "--regions", "1,2"]) == 0
    rows = json.loads(out.read_text())["levels"]
    assert [r["regions"] for r in rows] == [1, 2]
    for row in rows:
        assert row["error_count"] == 0 and row["region_mismatches"] == {}
        assert row["region_strays"] == {} and row["region_rows"]["default"] == 0
        declared = {rid: n for rid, n in row["region_rows"].items() if rid != DEFAULT_REGION}
        assert len(declared) == row["regions"]
        assert all(n >= 0.5 * row["duration_s"] / realtime.DELTA_S for n in declared.values())
        assert sum(row["region_maneuvers_moving"].values()) == 2
    assert realtime.main(argv) == 0
    alone = json.loads(out.read_text())["levels"][0]
    assert alone["regions"] is None and alone["region_rows"] == {"default": 0}
    assert alone["region_mismatches"] == {} and alone["error_count"] == 0


@pytest.mark.parametrize(
    ("n", "low", "high", "coverage"),
    [(3, 0, 2, 0.75), (8, 0, 7, 0.992), (10, 1, 8, 0.979), (12, 2, 9, 0.961)],
)
def test_the_median_interval_is_the_order_statistics_of_95_percent(
    realtime: ModuleType, n: int, low: int, high: int, coverage: float
) -> None:
    rr = sys.modules["road_regions"]
    runs = [{"x": float(v)} for v in reversed(range(n))] + [{"x": None}]
    found = rr.median_interval(runs, "x")
    assert found == {"low": float(low), "high": float(high), "coverage": coverage}
