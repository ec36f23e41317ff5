"""Readings of a benchmark's service: its Prometheus histograms and counters between two
scrapes (``quantile``), and the CPU the service's and the local PostgreSQL server's
processes used (``cpu_s``, from /proc)."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path


def histogram(metrics: str, name: str, labels: str = "") -> dict[float, float]:
    """Cumulative bucket counts of a Prometheus histogram (``labels``: 'clock="wall",')."""
    found: dict[float, float] = {}
    pattern = rf'^{name}_bucket\{{{labels}le="([^"]+)"\}} ([0-9.e+-]+)$'
    for match in re.finditer(pattern, metrics, re.M):
        bound = math.inf if match.group(1) == "+Inf" else float(match.group(1))
        found[bound] = float(match.group(2))
    return found


def counter(metrics: str, name: str) -> float:
    match = re.search(rf"^{name} ([0-9.e+-]+)$", metrics, re.M)
    return float(match.group(1)) if match else 0.0


def quantile(before: dict[float, float], after: dict[float, float], q: float) -> float | None:
    """The q-quantile of what the histogram counted between two readings, interpolated
    linearly within its bucket (bucket resolution: 1, 2.5, 5, 10, 25, 50, 100 ms ...)."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    total = counts[-1] if counts else 0.0
    if total <= 0:
        return None
    rank, lower, below = q * total, 0.0, 0.0
    for bound, cumulative in zip(bounds, counts, strict=True):
        if cumulative >= rank:
            if math.isinf(bound):
                return lower
            inside = cumulative - below
            return lower + (bound - lower) * ((rank - below) / inside if inside else 1.0)
        lower, below = bound, cumulative
    return lower


def cpu_s(pids: list[int]) -> float | None:
    """CPU seconds (user + system) the processes have used (Linux's /proc; None elsewhere)."""
    if not Path("/proc/self/stat").exists():
        return None
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile (a backend that ended)
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def cores(before: float | None, after: float | None, elapsed_s: float) -> float | None:
    return None if before is None or after is None else round((after - before) / elapsed_s, 3)


def postgres_pids() -> list[int]:
    """The local PostgreSQL server's processes (its backends among them), by name."""
    found = []
    for comm in Path("/proc").glob("[0-9]*/comm"):
        try:
            if comm.read_text().strip() == "postgres":
                found.append(int(comm.parent.name))
        except OSError:
            continue
    return found


def percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]
