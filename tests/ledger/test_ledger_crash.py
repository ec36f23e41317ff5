"""Crash safety: a writer process is killed with SIGKILL at random moments.

Each of the ``KILLS`` runs forks a writer that tops up wallets, opens,
assesses and closes periods, and appends a line to an acknowledgement file
after each call has returned (that is, after its commit). The parent kills it
at a random moment. Afterwards verify() must be clean, every acknowledged
write must be there, and no write may be half done.
"""

from __future__ import annotations

import os
import random
import signal
import time
from pathlib import Path

import pytest

from db.engine import make_engine
from ledger.schemas import AssessmentRow
from ledger.service import Ledger

KILLS = 50
VEHICLES = ("h0", "h1", "h2", "h3")


def writer(url: str, run: int, ack_path: Path) -> None:
    """The child's body: write until killed, acknowledging each returned call."""
    rng = random.Random(run)
    ledger = Ledger(make_engine(url, pool_size=1))
    ack = os.open(ack_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def acknowledge(line: str) -> None:
        os.write(ack, (line + "\n").encode())

    for i in range(100_000):
        vehicle_id = rng.choice(VEHICLES)
        ledger.top_up(vehicle_id, 5, transfer_id=f"r{run}-t{i}")
        acknowledge(f"T r{run}-t{i} {vehicle_id} 5")
        period_id = f"r{run}-p{i}"
        members = rng.sample(VEHICLES, 3)
        ledger.open_period(period_id, {v: rng.randint(1, 20) for v in members})
        acknowledge(f"O {period_id}")
        for k in range(1, rng.randint(2, 4)):
            rows = [AssessmentRow(v, 0.1, rng.random(), 0.5, 0.5, 1.0) for v in members]
            ledger.record_assessments(period_id, k, 0.2, rows)
            acknowledge(f"A {period_id} {k}")
        if rng.random() < 0.8:
            ledger.close_period(period_id)
            acknowledge(f"C {period_id}")


def run_and_kill(url: str, run: int, ack_path: Path, delay_s: float) -> None:
    pid = os.fork()
    if pid == 0:  # the child never returns into the test runner
        code = 0
        try:
            writer(url, run, ack_path)
        except BaseException:
            code = 1
        finally:
            os._exit(code)
    time.sleep(delay_s)
    os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, (
        f"run {run}: the writer ended by itself (status {status}) before it was killed"
    )


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork()")
def test_sigkill_at_random_moments_loses_nothing(
    ledger: Ledger, database_url: str, tmp_path: Path
) -> None:
    for vehicle_id in VEHICLES:
        ledger.create_wallet(vehicle_id)
        ledger.top_up(vehicle_id, 10_000, transfer_id=f"seed-{vehicle_id}")
    ledger.engine.dispose()  # no pooled connection is shared with the children
    ack_path = tmp_path / "acknowledged.txt"
    rng = random.Random(7)
    for run in range(KILLS):
        run_and_kill(database_url, run, ack_path, rng.uniform(0.03, 0.25))

    report = ledger.verify()
    assert report.clean, report.mismatches
    acknowledged = [line.split() for line in ack_path.read_text().splitlines()]
    assert sum(1 for line in acknowledged if line[0] == "T") >= KILLS // 2  # writers got going
    for line in acknowledged:
        kind, key = line[0], line[1]
        if kind == "T":
            transfer = ledger.get_transfer(key)
            assert transfer.amount_tokens == int(line[3])
            assert ledger.get_wallet(line[2]).id == transfer.credit_account_id
        elif kind == "O":
            assert ledger.get_period(key).tolls
        elif kind == "A":
            assert ledger.get_period(key).last_k is not None
            assert ledger.get_period(key).last_k >= int(line[2])
        else:
            assert ledger.get_period(key).status == "closed"
    assert all(ledger.get_wallet(v).available_tokens >= 0 for v in VEHICLES)
