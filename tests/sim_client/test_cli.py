"""The `ccc` command line and the files the experiments write."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.scenario import Scenario
from sim_client import experiments

pytestmark = pytest.mark.slow  # servers, subprocesses or long closed loops: `make test`

PNG = b"\x89PNG\r\n\x1a\n"
CCC = [sys.executable, "-c", "from sim_client.cli import main; main()"]


def ccc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CCC, *args], capture_output=True, text=True, timeout=600, check=False)


def test_experiment_paper_writes_summary_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    done = ccc("experiment", "paper", "--out", str(out))
    assert done.returncode == 0, done.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in (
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
    ):
        assert key in summary
    assert summary["merging_pair"] == [3, 4]
    assert set(summary["c_final"]) == {"1", "4"}
    assert {"merging_cav", "front", "rear", "keep_lane", "lateral"} <= set(
        summary["solve_ms_median"]
    )
    for name in ("x_t.png", "compliance.png", "probability.png"):
        assert (out / name).read_bytes().startswith(PNG)
    assert (out / "compliance.csv").read_text().startswith("t_s,C,")
    assert "| merging pair | [3, 4] | [3, 4] |" in (out / "summary.md").read_text()
    assert "results in" in done.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["experiment", "paper", "--out", "x", "--scenario", "missing.toml"], "no such"),
        (["experiment", "nonsense", "--out", "x"], "nonsense"),
        (["experiment", "paper"], "--out"),
        (["experiment", "paper", "--out", "x", "--solver", "magic"], "magic"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(args: list[str], message: str) -> None:
    done = ccc(*args)
    assert done.returncode == 1
    assert message in done.stderr
    assert "Traceback" not in done.stderr


def test_invalid_scenario_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[meta]\nname = 'x'\n", encoding="utf-8")
    done = ccc("experiment", "paper", "--out", str(tmp_path / "o"), "--scenario", str(bad))
    assert done.returncode == 1 and "road" in done.stderr and "Traceback" not in done.stderr


def test_ablation_json_has_every_mode(tmp_path: Path, paper: Scenario) -> None:
    data = experiments.experiment_ablation(paper, tmp_path)
    stored = json.loads((tmp_path / "ablation.json").read_text())
    assert set(stored) == {"both", "local", "global"} == set(data)
    assert stored["local"]["P_final"]["1"] == pytest.approx(0.0, abs=1e-6)
    assert (tmp_path / "ablation_probability.png").read_bytes().startswith(PNG)
    for mode in ("both", "local", "global"):
        assert (tmp_path / f"ablation_compliance_{mode}.png").read_bytes().startswith(PNG)
        assert (tmp_path / f"ablation_{mode}.csv").read_text().startswith("t_s,C,")


def test_table1_json_uses_null_for_inf(tmp_path: Path, paper: Scenario) -> None:
    experiments.experiment_table1(paper, tmp_path, proclivities=(0.0,))
    rows = json.loads((tmp_path / "table1.json").read_text())
    assert [(r["mode"], r["q"]) for r in rows] == [("ccc", 0.0), ("baseline", 0.0)]
    baseline = rows[1]
    assert baseline["maneuver_time_s"] is None and baseline["energy"] is None
    assert isinstance(rows[0]["energy"], float)
    table = (tmp_path / "table1.md").read_text()
    assert "Inf (Inf)" in table and "(214.47)" in table
