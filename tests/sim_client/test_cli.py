"""The `ccc` command line and the files the experiments write."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from sim.scenario import Scenario
from sim_client import experiments
from sim_client.cli import Failure, cli

PNG = b"\x89PNG\r\n\x1a\n"
CCC = [sys.executable, "-c", "from sim_client.cli import main; main()"]
SUMMARY_KEYS = (
    "merging_pair",
    "feasible",
    "t_lateral_s",
    "maneuver_time_s",
    "energy",
    "C_final",
    "c_final",
    "Mbar_final",
    "P_final",
    "solve_ms_median",
)


def ccc(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CCC, *args], capture_output=True, text=True, timeout=600, check=False, cwd=cwd
    )


def invoke(*args: str):  # type: ignore[no-untyped-def]
    """The command in this process (typer's runner): exit code and output."""
    return CliRunner().invoke(cli, list(args))


# -- refused input: one line, exit code 1, before any work ---------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "missing.toml", "--out", "x"], "no such scenario file"),
        (["run", "paper", "--out", "x", "--set", "compliance.nothing=1"], "unknown field"),
        (["run", "paper", "--out", "x", "--set", "vehicles.9.proclivity=0"], "no vehicle '9'"),
        (["run", "paper", "--out", "x", "--set", "vehicles.4.proclivity=3"], "proclivity"),
        (["run", "paper", "--out", "x", "--seed", "3"], "draws nothing at random"),
        (["run", "paper", "--out", "x", "--scenario", "other"], "two scenarios"),
        (["run", "paper", "--out", "x", "--set", "compliance.e_max=1,2"], "one value here"),
        (["sweep", "paper", "--out", "x"], "--set FIELD=V1,V2"),
        (["sweep", "paper", "--out", "x", "--set", "maneuver.solver=fast,magic"], "solver"),
        (["sweep", "paper", "--out", "x", "--set", "a=1", "--metric", "x"], "not a scenario"),
        (["experiment", "table1", "--out", "x", "--vehicle", "9"], "not a human driver"),
        (["experiment", "paper", "--out", "x", "--vehicle", "4"], "--vehicle is for table1"),
        (["sim", "sumo", "paper", "--out", "x", "--scenario", "onramp"], "two scenarios"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(args: list[str], message: str, tmp_path: Path) -> None:
    done = invoke(*args)
    assert done.exit_code == 1, done.output
    assert message in done.output and "Traceback" not in done.output
    assert not Path("x").exists()


def test_error_text_is_not_markup(tmp_path: Path, paper: Scenario) -> None:
    data = paper.model_dump(mode="json")
    data["vehicles"][0]["speed_mps"] = 50.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data), encoding="utf-8")
    done = invoke("run", str(bad), "--out", str(tmp_path / "o"))
    assert done.exit_code == 1 and "[v_min, v_max] = [15, 35] m/s" in done.output


def test_out_is_checked_before_the_run(tmp_path: Path) -> None:
    a_file = tmp_path / "taken"
    a_file.write_text("mine", encoding="utf-8")
    done = invoke("run", "paper", "--out", str(a_file))
    assert done.exit_code == 1 and "a file of that name exists" in done.output
    assert a_file.read_text(encoding="utf-8") == "mine"
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine", encoding="utf-8")
    done = invoke("run", "paper", "--out", str(busy))
    assert done.exit_code == 1 and "other files" in done.output


def test_other_inputs_in_a_folder_are_named_by_vehicle_id(tmp_path: Path, paper: Scenario) -> None:
    from sim_client.outputs import OutputError, check_out, write_provenance

    out = tmp_path / "run"
    out.mkdir()
    write_provenance(out, {"scenario": paper.model_dump(mode="json")})
    other = {"scenario": paper.with_proclivity("4", 0.5).model_dump(mode="json")}
    with pytest.raises(OutputError, match=r"differing: scenario\.vehicles\.4\.proclivity\)"):
        check_out(out, other)


def test_the_commit_is_this_checkouts_only(tmp_path: Path) -> None:
    from sim_client.outputs import git_commit

    if shutil.which("git") is None:
        pytest.skip("no git")
    here = git_commit() or {"commit": None}  # None outside a checkout (a source archive)
    other = tmp_path / "their-project"
    site = other / ".venv" / "site-packages"
    site.mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(other)], check=True)
    subprocess.run(
        [
            "git",
            "-C",
            str(other),
            "-c",
            "user.name=x",
            "-c",
            "user.email=x@x",
            "commit",
            "-q",
            "--allow-empty",
            "-m",
            "theirs",
        ],
        check=True,
    )
    assert git_commit(site) is None  # installed into another repository: not its commit
    assert git_commit(other)["commit"] != here["commit"]  # type: ignore[index]


def test_version_and_help() -> None:
    assert invoke("--version").output.startswith("ccc ")
    helped = invoke("--help")
    assert helped.exit_code == 0
    for command in ("run", "sweep", "experiment", "demo", "periods", "serve", "scenarios"):
        assert command in helped.output
    for command in ("run", "sweep", "experiment", "demo", "periods", "sim run", "sim sumo"):
        assert "--scenario" in invoke(*command.split(), "--help").output


def test_the_choices_are_the_planners(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--mode is the planner's ControllerMode itself; --solver states SolverKind's values
    (so that ``ccc`` starts without numba) and must stay equal to them."""
    from planner.compliance import ControllerMode
    from planner.problems import SolverKind
    from sim_client import cli as module

    assert {s.value for s in module.Solver} == {s.value for s in SolverKind}
    given: list[object] = []

    def runner(_: object, mode: object) -> None:
        given.append(mode)
        raise Failure("stopped before the run")

    monkeypatch.setattr(module, "_runner", lambda *_: runner)
    done = invoke("run", "paper", "--out", str(tmp_path / "run"), "--mode", "global")
    assert done.exit_code == 1 and "stopped before the run" in done.output
    assert given == [ControllerMode.GLOBAL]


def test_usage_errors_exit_1_not_2() -> None:
    done = ccc("experiment", "nonsense", "--out", "x")
    assert done.returncode == 1 and "nonsense" in done.stderr
    assert "Traceback" not in done.stderr


# -- runs: provenance, atomic folders ---------------------------------------------------


@pytest.mark.slow
def test_run_writes_results_provenance_and_a_gif(tmp_path: Path) -> None:
    out = tmp_path / "run"
    done = invoke("run", "paper", "--out", str(out), "--animate")
    assert done.exit_code == 0, done.output
    summary = json.loads((out / "summary.json").read_text())
    assert all(key in summary for key in SUMMARY_KEYS)
    assert summary["merging_pair"] == [3, 4] and set(summary["c_final"]) == {"1", "4"}
    assert summary["t_lateral_s"] == 3.8  # on the grid, no float noise
    for name in ("x_t.png", "compliance.png", "probability.png"):
        assert (out / name).read_bytes().startswith(PNG)
    assert (out / "maneuver.gif").read_bytes()[:6] == b"GIF89a"
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["inputs"]["scenario"]["compliance"]["e_max"] == 0.2
    assert provenance["inputs"]["scenario"]["maneuver"]["solver"] == "fast"
    assert isinstance(provenance["command"], list)  # this process's (see the sweep's)
    assert provenance["version"] and "git" in provenance
    # t on the grid: no float noise in the time columns
    times = [row.split(",")[0] for row in (out / "compliance.csv").read_text().splitlines()[1:]]
    assert times[:4] == ["0.0", "0.1", "0.2", "0.3"] and all(len(t) <= 5 for t in times)
    assert [p[0] for p in json.loads((out / "series.json").read_text())["positions"]["C"]][3] == 0.3
    # the same inputs again: fine; other inputs into the same folder: said, refused
    assert invoke("run", "paper", "--out", str(out)).exit_code == 0
    other = invoke("run", "paper", "--out", str(out), "--set", "compliance.e_max=0.5")
    assert other.exit_code == 1 and "compliance.e_max" in other.output
    again = invoke(
        "run", "paper", "--out", str(out), "--set", "compliance.e_max=0.5", "--overwrite"
    )
    assert again.exit_code == 0
    resolved = json.loads((out / "scenario.json").read_text())
    assert resolved["compliance"]["e_max"] == 0.5
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no partial folder left


def test_a_failed_run_leaves_no_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sim_client import experiments as module

    def broken(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(module, "write_run", broken)
    done = invoke(
        "run", "paper", "--out", str(tmp_path / "run"), "--set", "maneuver.maneuver_time_max_s=0.3"
    )
    assert done.exit_code == 1 and "No space left" in done.output
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_an_infeasible_run_is_said_plainly(tmp_path: Path) -> None:
    out = tmp_path / "baseline"
    done = invoke(
        "run", "paper", "--out", str(out), "--mode", "none", "--set", "vehicles.4.proclivity=0"
    )
    assert done.exit_code == 0, done.output
    assert "infeasible" in done.output and "Inf" not in done.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["feasible"] is False and summary["maneuver_time_s"] is None
    assert "infeasible" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_sweep_runs_a_grid_in_processes(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    done = ccc(
        "sweep",
        "paper",
        "--out",
        str(out),
        "--workers",
        "2",
        "--set",
        "compliance.e_max=0.1,0.5",
        "--set",
        "vehicles.4.proclivity=0,0.5",
        "--metric",
        "C_final",
        "--metric",
        "c_final.4",
        "--metric",
        "feasible",
    )
    assert done.returncode == 0, done.stderr
    rows = (out / "sweep.csv").read_text().splitlines()
    assert rows[0] == "compliance.e_max,vehicles.4.proclivity,C_final,c_final.4,feasible"
    assert len(rows) == 5
    points = json.loads((out / "sweep.json").read_text())
    assert [p["point"] for p in points][1] == {
        "compliance.e_max": 0.1,
        "vehicles.4.proclivity": 0.5,
    }
    assert all(p["summary"]["feasible"] for p in points)
    # a larger e_max scales the costs down (docs/reproduction.md)
    c = {
        (p["point"]["compliance.e_max"], p["point"]["vehicles.4.proclivity"]): p["summary"][
            "C_final"
        ]
        for p in points
    }
    assert c[(0.5, 0)] < c[(0.1, 0)]
    assert (out / "sweep.png").read_bytes().startswith(PNG)
    assert "| compliance.e_max |" in (out / "sweep.md").read_text()
    provenance = json.loads((out / "provenance.json").read_text())
    assert provenance["command"][1:3] == ["sweep", "paper"]
    assert provenance["inputs"]["axes"] == {
        "compliance.e_max": [0.1, 0.5],
        "vehicles.4.proclivity": [0, 0.5],
    }


def test_a_sweep_point_has_t_l_on_the_grid(
    paper: Scenario, monkeypatch: pytest.MonkeyPatch
) -> None:
    """sweep.csv/json say 3.8 as summary.json does, not 3.8000000000000003."""
    import sim.closed_loop
    from planner.compliance import ControllerMode
    from sim_client import sweep

    class Noisy:
        scenario = paper

        def summary(self) -> dict[str, object]:
            return {"t_lateral_s": 0.1 * 38, "feasible": True}

    monkeypatch.setattr(sim.closed_loop, "run_closed_loop", lambda *_: Noisy())
    assert 0.1 * 38 != 3.8
    assert sweep.run_point(paper, ControllerMode.BOTH)["t_lateral_s"] == 3.8


def test_a_piped_table_keeps_its_headers(capsys: pytest.CaptureFixture[str]) -> None:
    """Written to a pipe or a file, a sweep of many metrics is not cut to 80 columns."""
    from sim_client import console

    columns = [
        "compliance.e_max",
        "vehicles.4.proclivity",
        "maneuver_time_s",
        "c_final.4",
        "P_final.4",
        "energy",
        "C_final",
        "t_lateral_s",
    ]
    console.print_sweep(columns, [dict.fromkeys(columns, 0.5)])
    printed = capsys.readouterr().out
    assert all(column in printed for column in columns) and "…" not in printed


# -- the experiments' files -------------------------------------------------------------


@pytest.mark.slow
def test_ablation_json_has_every_mode(tmp_path: Path, paper: Scenario) -> None:
    data = experiments.experiment_ablation(paper, tmp_path)
    stored = json.loads((tmp_path / "ablation.json").read_text())
    assert set(stored) == {"both", "local", "global"} == set(data)
    assert stored["local"]["P_final"]["1"] == pytest.approx(0.0, abs=1e-6)
    assert (tmp_path / "ablation_probability.png").read_bytes().startswith(PNG)
    for mode in ("both", "local", "global"):
        assert (tmp_path / f"ablation_compliance_{mode}.png").read_bytes().startswith(PNG)
        assert (tmp_path / f"ablation_{mode}.csv").read_text().startswith("t_s,C,")


@pytest.mark.slow
def test_table1_says_infeasible_never_inf(tmp_path: Path, paper: Scenario) -> None:
    experiments.experiment_table1(paper, tmp_path, proclivities=(0.0,))
    rows = json.loads((tmp_path / "table1.json").read_text())
    assert [(r["mode"], r["vehicle"], r["q"]) for r in rows] == [
        ("ccc", "4", 0.0),
        ("baseline", "4", 0.0),
    ]
    baseline = rows[1]
    assert baseline["maneuver_time_s"] is None and baseline["feasible"] is False
    assert isinstance(rows[0]["energy"], float)
    table = (tmp_path / "table1.md").read_text()
    assert "infeasible (infeasible)" in table and "(214.47)" in table and "Inf" not in table


def test_table1s_vehicle_follows_the_scenario(paper: Scenario) -> None:
    assert experiments.vehicle_under_test(paper) == "4"  # the human driver behind C
    assert experiments.vehicle_under_test(paper, "1") == "1"
    other = paper.with_values({"meta.name": "mine"})
    assert not experiments.is_paper(other)
    markdown = experiments.table1_markdown(
        other,
        [
            {
                "mode": m,
                "vehicle": "1",
                "q": 0.0,
                "feasible": m == "ccc",
                "maneuver_time_s": 5.8 if m == "ccc" else None,
                "energy": 20.0 if m == "ccc" else None,
            }
            for m in ("ccc", "baseline")
        ],
    )
    assert "q_1=0" in markdown and "5.80 |" in markdown and "(3.70)" not in markdown
