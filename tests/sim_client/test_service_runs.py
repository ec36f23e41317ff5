"""The simulator client against the service: in-process, and against a real uvicorn
subprocess on SQLite and on PostgreSQL. The paper's qualitative results and a clean ledger."""

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.compliance import ControllerMode
from sim.closed_loop import run_closed_loop
from sim.results import RunResult
from sim.scenario import Scenario
from sim_client.embedded import embedded_server
from sim_client.runner import Fleet, Service, play
from tests.databases import postgres_schema
from tests.sim_client.services import in_process_service

pytestmark = pytest.mark.slow  # servers, subprocesses or long closed loops: `make test`

CCC = [sys.executable, "-c", "from sim_client.cli import main; main()"]


@pytest.fixture
def in_process(tmp_path: Path) -> Iterator[Service]:
    with in_process_service(tmp_path) as service:
        yield service


def assert_paper_results(result: RunResult) -> None:
    summary = result.summary()
    assert summary["merging_pair"] == [3, 4]
    assert summary["feasible"] and summary["ledger_verified"]
    assert summary["c_final"]["1"] == pytest.approx(0.0, abs=1e-9)
    assert summary["Mbar_final"]["4"] > 0.95
    assert summary["tokens"]["1"] == {"committed": 20, "forfeited": 0, "refunded": 20}
    hdv4 = summary["tokens"]["4"]
    assert hdv4["forfeited"] > 0 and hdv4["forfeited"] + hdv4["refunded"] == 20


def test_paper_run_in_process_matches_the_closed_loop(in_process: Service, paper: Scenario) -> None:
    result = play(in_process, paper, ControllerMode.BOTH, "paper-1")
    assert_paper_results(result)
    expected = run_closed_loop(paper).summary()
    assert result.summary()["C_final"] == pytest.approx(expected["C_final"], rel=1e-9)
    assert result.summary()["t_lateral_s"] == pytest.approx(expected["t_lateral_s"])
    assert result.summary()["energy"] == pytest.approx(expected["energy"], rel=1e-9)


def test_table1_extremes_through_one_service(in_process: Service, paper: Scenario) -> None:
    fleet = Fleet()
    stubborn = paper.with_proclivity("4", 0.0)
    baseline = play(in_process, stubborn, ControllerMode.NONE, "t1-baseline", fleet)
    controlled = play(in_process, stubborn, ControllerMode.BOTH, "t1-ccc", fleet)
    assert not baseline.feasible and baseline.summary()["maneuver_time_s"] is None
    assert controlled.feasible
    # the SP was told HDV 4's new prior, so its estimate starts from q = 0
    first = controlled.records[0].assessment
    assert first is not None and first.agents["4"].compliance_probability == 0.0
    assert baseline.ledger_verified and controlled.ledger_verified


def test_paper_against_uvicorn_on_sqlite(paper: Scenario) -> None:
    with embedded_server() as server:
        with Service.connect(server.url, server.operator_token, server.auditor_token) as service:
            assert_paper_results(play(service, paper, ControllerMode.BOTH, "uv-sqlite"))


def test_paper_against_uvicorn_on_postgresql(paper: Scenario) -> None:
    with postgres_schema() as url, embedded_server(database_url=url) as server:
        with Service.connect(server.url, server.operator_token, server.auditor_token) as service:
            assert_paper_results(play(service, paper, ControllerMode.BOTH, "uv-pg"))


def test_cli_run_writes_the_summary_with_the_ledger(tmp_path: Path) -> None:
    done = subprocess.run(
        [*CCC, "run", "paper", "--through-service", "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert done.returncode == 0, done.stderr
    import json

    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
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
        "ledger_verified",
        "tokens",
    ):
        assert key in summary
    assert summary["ledger_verified"] is True
    assert (tmp_path / "run" / "x_t.png").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            [
                "run",
                "paper",
                "--out",
                "x",
                "--server",
                "http://127.0.0.1:9",
                "--operator-token",
                "a",
                "--auditor-token",
                "b",
            ],
            "unreachable",
        ),
        (["run", "missing.toml", "--out", "x", "--through-service"], "no such"),
        (
            ["run", "paper", "--out", "x", "--server", "http://127.0.0.1:9"],
            "tokens",
        ),
    ],
)
def test_cli_errors_are_one_line_and_exit_1(args: list[str], message: str) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CCC_")}
    done = subprocess.run(
        [*CCC, *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=env,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert done.returncode == 1
    assert message in done.stderr and "Traceback" not in done.stderr


def test_cli_refused_credential(tmp_path: Path) -> None:
    with embedded_server() as server:
        done = subprocess.run(
            [
                *CCC,
                "run",
                "paper",
                "--out",
                str(tmp_path / "refused"),
                "--server",
                server.url,
                "--operator-token",
                "wrong",
                "--auditor-token",
                "wrong",
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
            cwd=Path(__file__).resolve().parents[2],
        )
    assert done.returncode == 1
    assert "refused a credential" in done.stderr and "Traceback" not in done.stderr


def test_periods_carry_wallets_and_costs(
    in_process: Service, paper: Scenario, tmp_path: Path
) -> None:
    from sim_client.periods import run_periods, write_periods

    rows = run_periods(in_process, paper, periods=3, seed=1)
    assert [r["period"] for r in rows] == [1, 2, 3]
    assert all(r["ledger_verified"] for r in rows)
    for driver in rows[0]["drivers"]:
        wallet = 100
        for row in rows:
            d = row["drivers"][driver]
            wallet -= d["forfeited"]
            assert d["wallet_tokens"] == wallet  # what a period forfeits is gone, the rest back
            assert d["forfeited"] + d["refunded"] == d["committed"] == 20
        # costs carry over: no driver starts a later period less likely to comply
        starts = [row["drivers"][driver]["P_start"] for row in rows]
        assert starts == sorted(starts)
    assert (
        rows[-1]["drivers"]["responsive-1"]["P_start"]
        > rows[0]["drivers"]["responsive-1"]["P_start"]
    )
    write_periods(rows, tmp_path)
    assert (tmp_path / "periods.png").exists() and (tmp_path / "periods.csv").exists()


def test_ctrl_c_closes_the_runs_period(tmp_path: Path, paper: Scenario) -> None:
    """SIGINT in the middle of a run through a service: exit code 130, no results folder,
    and no toll left committed on the service. The run is on the wall clock (its maneuver
    lasts its 6 s of real time), so that the signal comes mid-run however fast or loaded
    the machine is (a stepped run can end before it on a quiet one)."""
    import signal
    import time

    from sim_client.sdk import AuditorClient

    with embedded_server() as server:
        out = tmp_path / "stopped"
        process = subprocess.Popen(
            [*CCC, "run", "paper", "--out", str(out), "--server", server.url, "--clock", "wall"],
            env={
                **os.environ,
                "CCC_OPERATOR_TOKEN": server.operator_token,
                "CCC_AUDITOR_TOKEN": server.auditor_token,
            },
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            # a suite started in the background has SIGINT ignored, and a child would inherit
            # that: the run is given the default, as a terminal's Ctrl-C finds it
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        with AuditorClient(server.url, server.auditor_token) as auditor:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # until HDV 4's toll is committed and the
                try:  # maneuver a few ticks in
                    ticked = [m.k or 0 for m in auditor.all_live_maneuvers()]
                    if auditor.wallet("4").debits_pending_tokens > 0 and max(ticked) >= 3:
                        break
                except Exception:  # noqa: BLE001 - not registered yet, no maneuver yet
                    pass
                time.sleep(0.05)
            process.send_signal(signal.SIGINT)
            _, stderr = process.communicate(timeout=60)
            assert process.returncode == 130, stderr
            assert "interrupted" in stderr and "Traceback" not in stderr
            assert not out.exists() and list(tmp_path.iterdir()) == []
            for driver in ("1", "4"):
                assert auditor.wallet(driver).debits_pending_tokens == 0
            assert auditor.verify().clean
