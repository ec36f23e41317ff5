"""Scenario files: the paper's loads and marks its chosen values; bad files fail clearly."""

from pathlib import Path

import pytest

from sim.scenario import (
    PAPER_SCENARIO,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    random_scenario,
)


def test_paper_scenario_has_the_papers_values(paper: Scenario) -> None:
    assert paper.limits.speed_min_mps == 15 and paper.limits.speed_max_mps == 35
    assert paper.limits.accel_min_mps2 == -7 and paper.limits.accel_max_mps2 == 3.3
    assert paper.safety.reaction_time_s == 0.6 and paper.safety.standstill_gap_m == 1.5
    assert (paper.compliance.beta, paper.compliance.gamma, paper.compliance.q_star) == (
        0.1,
        0.7,
        1.0,
    )
    assert (paper.compliance.w_q, paper.compliance.w_c, paper.compliance.w_i) == (1, 0.5, 0.5)
    assert (paper.weights.alpha_u, paper.weights.alpha_t) == (0.4, 0.6)
    lane = {v.id: (v.kind, v.x_m, v.speed_mps, v.proclivity) for v in paper.fast_lane}
    assert lane == {
        "1": ("HDV", 90, 28, 0.0),
        "2": ("CAV", 70, 27, 1.0),
        "3": ("CAV", 40, 27, 1.0),
        "4": ("HDV", 20, 26, 0.3),
        "5": ("CAV", 0, 25, 1.0),
    }
    # desired speeds: CAVs the traffic flow, HDVs their initial speed
    assert {v.id: v.desired for v in paper.fast_lane} == {
        "1": 28,
        "2": 30,
        "3": 30,
        "4": 26,
        "5": 30,
    }


def test_every_open_value_is_marked_chosen(paper: Scenario) -> None:
    chosen = set(paper.meta.chosen)
    for needed in (
        "compliance.alpha",
        "compliance.e_max",
        "maneuver.sampling_period_s",
        "weights.alpha_v",
        "maneuver.maneuver_time_max_s",
        "road.wheelbase_m",
        "maneuver.sensor_rear_m",
        "maneuver.sensor_front_m",
        "maneuver.speed_tolerance_mps",
        "compliance.global_cost_initial",
        "vehicles.C",
        "vehicles.U",
    ):
        assert needed in chosen
    text = PAPER_SCENARIO.read_text(encoding="utf-8")
    assert text.count("CHOSEN") >= len(chosen) - 2  # each chosen line is marked in the file


def broken(paper: Scenario, change) -> dict:  # type: ignore[no-untyped-def, type-arg]
    data = paper.model_dump(mode="json")
    change(data)
    return data


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["compliance"].update(gamma=1.5), "compliance.gamma"),
        (lambda d: d["road"].update(colour="red"), "road.colour"),
        (lambda d: d["vehicles"][0].update(speed_mps=50.0), "outside"),
        (lambda d: d["vehicles"].append(dict(d["vehicles"][0])), "duplicate"),
        (lambda d: d["vehicles"][5].update(role="fast_lane"), "merging"),
        (lambda d: d["meta"]["chosen"].append("road.nothing"), "unknown field"),
        (lambda d: d["maneuver"].update(sampling_period_s=float("nan")), "sampling_period_s"),
    ],
)
def test_invalid_scenarios_name_the_problem(paper: Scenario, change, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(broken(paper, change))


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no such"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[meta\nname=", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_random_scenarios_are_reproducible(paper: Scenario) -> None:
    a = random_scenario(3, 6, 0.5, paper)
    assert a == random_scenario(3, 6, 0.5, paper)
    assert a != random_scenario(4, 6, 0.5, paper)
    assert len(a.fast_lane) == 6
    assert all(v.kind == "CAV" for v in random_scenario(1, 4, 1.0, paper).fast_lane)
    assert all(v.kind == "HDV" for v in random_scenario(1, 4, 0.0, paper).fast_lane)
    with pytest.raises(ValueError):
        random_scenario(1, 0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        # HDV 1 at 90 m, CAV 2 moved to 80 m at 27 m/s: d(27) = 0.6 * 27 + 1.5 = 17.7 m
        (lambda d: d["vehicles"][1].update(x_m=80.0), "vehicles 1 and 2 start 10 m apart"),
        (lambda d: d["vehicles"][6].update(x_m=40.0), "vehicles U and C start 10 m apart"),
        (lambda d: d["vehicles"][3].update(y_m=3.0), "vehicle 4: y_m = 3 is off the lane"),
        (lambda d: d["vehicles"][2].update(speed_mps=50.0), r"\[v_min, v_max\] = \[15, 35\]"),
        (lambda d: d["vehicles"][3].update(proclivity=2.0), r"vehicles\[id=4\]\.proclivity"),
    ],
)
def test_unsafe_or_misplaced_vehicles_are_refused_by_id(
    paper: Scenario, change, message: str
) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(broken(paper, change))


def test_the_helpers_validate_like_the_file(paper: Scenario) -> None:
    with pytest.raises(ScenarioError, match=r"vehicles\[id=4\]\.proclivity"):
        paper.with_proclivity("4", 3.0)
    with pytest.raises(ScenarioError, match="no vehicle '9'"):
        paper.with_proclivity("9", 0.5)
    with pytest.raises(ScenarioError, match="unknown field 'nothing'"):
        paper.with_values({"compliance.nothing": 1.0})
    with pytest.raises(ScenarioError, match="not a scenario field"):
        paper.with_values({"colour": "red"})
    changed = paper.with_values({"compliance.e_max": 0.5, "vehicles.4.proclivity": 0.0})
    assert changed.compliance.e_max == 0.5 and changed.vehicle("4").proclivity == 0.0
    assert paper.with_proclivity("4", 0.3) == paper  # the same values, the same scenario


def test_a_results_folders_scenario_json_loads(paper: Scenario, tmp_path: Path) -> None:
    import json

    resolved = tmp_path / "scenario.json"
    resolved.write_text(json.dumps(paper.model_dump(mode="json")), encoding="utf-8")
    assert load_scenario(resolved) == paper
