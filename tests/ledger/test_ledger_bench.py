"""bench/ledger.py runs end to end (a tiny workload) and writes the keys it promises."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "ledger.py"
KEYS = {
    "backend",
    "settled_tolls_per_s",
    "assessments_per_s",
    "p99_ms",
    "verify_clean",
    "tokens_created_or_lost",
    "single_transfers_per_s",
    "single_p99_ms",
}


@pytest.fixture
def bench(monkeypatch: pytest.MonkeyPatch):
    spec = importlib.util.spec_from_file_location("ledger_bench", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "ledger_bench", module)
    spec.loader.exec_module(module)
    tiny = module.Workload(
        periods=3, humans_per_period=5, cavs_per_period=2, ticks_per_period=4, wallets=10, top_ups=5
    )
    monkeypatch.setattr(module, "QUICK", tiny)
    single = module.SingleLoad(clients=(1, 2), seconds=0.2, rounds=1, wallets=4)
    monkeypatch.setattr(module, "QUICK_SINGLE", single)
    return module


def test_quick_bench_writes_its_json(bench, tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    assert bench.main(["--quick", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert KEYS <= set(result)
    assert result["backend"] == "sqlite" and result["verify_clean"] is True
    assert result["tokens_created_or_lost"] == 0 and result["unsealed_rows"] == 0
    assert set(result["single_transfers_per_s"]) == {"1", "2"}
    assert all(rate > 0 for rate in result["single_transfers_per_s"].values())
    idle = result["single_idle_share"]
    assert set(idle) == {"1", "2"}
    assert all(share is None or 0.0 <= share <= 1.0 for share in idle.values())
    if Path("/proc/stat").exists():
        assert all(share is not None for share in idle.values())
    assert result["latency_ms"]["record_assessments"]["calls"] == 12
    assert "settled tolls/s" in capsys.readouterr().out
