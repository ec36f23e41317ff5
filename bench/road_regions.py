"""Regions of road for ``bench/realtime.py --regions N``: the regions it declares over its
copies of the paper's road (``declared_regions``, a pure function of the roads) and what
it reads back of them (each region's rows appended in the measured window, and whether
only that region's maneuvers moved them).

The roads are split in blocks: road i (of R) is in region ``i * N // R``, so each region
holds consecutive roads and the regions' sizes differ by one at most. Region j is the
stretch from half a spacing before its first road to half a spacing before the next
region's first road (the last open ahead, the first from half a spacing before road 0),
all on one contiguous road: every road's vehicles lie inside their region's stretch.
"""

from __future__ import annotations

import math
from typing import Any

import httpx


def region_id(index: int) -> str:
    return f"rg{index}"


def region_of_road(road: int, roads: int, regions: int) -> int:
    """The block road ``road`` of ``roads`` falls in, of ``regions`` blocks."""
    return road * regions // roads


def declared_regions(roads: int, regions: int, spacing_m: float) -> dict[str, Any]:
    """The ``"regions"`` body of ``PUT /v1/config``: ``regions`` blocks of the ``roads``
    roads ``spacing_m`` apart (road i starts at ``i * spacing_m``)."""
    check_regions(regions, roads)
    firsts = [
        min(i for i in range(roads) if region_of_road(i, roads, regions) == j)
        for j in range(regions)
    ]
    stretches = []
    for j, first in enumerate(firsts):
        stretch: dict[str, Any] = {
            "region_id": region_id(j),
            "road": "main",
            "x_start_m": (first - 0.5) * spacing_m,
        }
        if j + 1 < regions:
            stretch["x_end_m"] = (firsts[j + 1] - 0.5) * spacing_m
        stretches.append(stretch)
    return {"regions": stretches, "contiguous": ["main"], "road": "main"}


async def closed_instants(http: httpx.AsyncClient, auditor: dict[str, str]) -> dict[str, int]:
    """How many instants each region (the default one too) has closed so far."""
    r = await http.get("/v1/regions", headers=auditor)
    r.raise_for_status()
    return {item["region_id"]: item["closed_instants"] for item in r.json()["items"]}


async def movers_by_region(
    http: httpx.AsyncClient, auditor: dict[str, str], after: dict[str, int]
) -> dict[str, set[str]]:
    """The maneuvers whose agents moved each region's C in its rows after ``after``."""
    found: dict[str, set[str]] = {}
    for rid, seq in after.items():
        movers: set[str] = set()
        cursor: int | None = seq
        while cursor is not None:
            r = await http.get(
                f"/v1/regions/{rid}/costs", params={"after": cursor, "limit": 1000}, headers=auditor
            )
            r.raise_for_status()
            page = r.json()
            movers |= {m["maneuver_id"] for row in page["items"] for m in row["movers"]}
            cursor = page["next_after"]
        found[rid] = movers
    return found


def region_figures(
    expected: dict[str, str],
    seen: dict[str, set[str | None]],
    ended: dict[str, str],
    before: dict[str, int],
    after: dict[str, int],
    movers: dict[str, set[str]],
) -> dict[str, Any]:
    """A level's region figures: the rows each region appended in the window, the
    maneuvers whose advice in the window named another region than their road's, or none
    (``expected``: maneuver -> region, None without regions; each with the regions it
    named and why it ended, if it did), and the movers of a region's rows that are not
    its maneuvers."""
    strays = {
        rid: sorted(m for m in found if expected.get(m) != rid) for rid, found in movers.items()
    }
    return {
        "region_rows": {rid: after[rid] - before.get(rid, 0) for rid in after},
        "region_maneuvers_moving": {rid: len(found) for rid, found in movers.items()},
        "region_mismatches": {
            m: {"named": sorted(map(str, seen.get(m, set()))), "ended": ended.get(m)}
            for m, rid in sorted(expected.items())
            if seen.get(m) != {rid}
        },
        "region_strays": {rid: names[:5] for rid, names in strays.items() if names},
    }


def parse_regions(text: str | None, levels: list[int]) -> list[int | None]:
    """``--regions``: none (no regions declared), N, or a list of N to alternate; each at
    least 1 and at most the smallest level (a region needs a road)."""
    if text is None:
        return [None]
    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--regions takes whole numbers, comma-separated (got {text!r})") from None
    for n in counts:
        check_regions(n, min(levels))
    return list(counts)


def check_regions(regions: int, roads: int) -> None:
    """That ``regions`` blocks of ``roads`` roads each hold one road at least."""
    if regions < 1:
        raise ValueError(f"--regions must be at least 1 (got {regions})")
    if regions > roads:
        raise ValueError(f"--regions {regions} leaves a region without a road ({roads} roads)")


def compare(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The runs of each (level, regions), side by side: medians over the runs, every run's
    lateness p99, the sums of overruns and lost vehicles, and the fewest rows a declared
    region appended in a run's window."""
    groups: dict[tuple[int, int | None], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["maneuvers"], row["regions"]), []).append(row)
    found = []
    for (count, regions), runs in groups.items():
        declared = [n for run in runs for rid, n in run["region_rows"].items() if rid != "default"]
        found.append(
            {
                "maneuvers": count,
                "regions": regions,
                "runs": len(runs),
                "tick_lateness_ms_p50_median": _median(runs, "tick_lateness_ms_p50"),
                "tick_lateness_ms_p50_interval": median_interval(runs, "tick_lateness_ms_p50"),
                "tick_lateness_ms_p99_median": _median(runs, "tick_lateness_ms_p99"),
                "tick_lateness_ms_p99_interval": median_interval(runs, "tick_lateness_ms_p99"),
                "tick_lateness_ms_p99_runs": [r["tick_lateness_ms_p99"] for r in runs],
                "overruns": sum(r["overruns"] for r in runs),
                "runs_with_overruns": sum(r["overruns"] > 0 for r in runs),
                "lost_vehicles": sum(r["lost_vehicles"] for r in runs),
                "service_cores_per_maneuver_median": _median(runs, "service_cores_per_maneuver"),
                "service_cores_per_maneuver_interval": median_interval(
                    runs, "service_cores_per_maneuver"
                ),
                "region_rows_fewest": min(declared, default=None),
                "region_rows_per_s_fewest": _rounded(
                    min(
                        (
                            n / run["duration_s"]
                            for run in runs
                            for rid, n in run["region_rows"].items()
                            if rid != "default"
                        ),
                        default=None,
                    )
                ),
                "region_mismatches": sum(len(r["region_mismatches"]) for r in runs),
                "region_strays": sum(len(r["region_strays"]) for r in runs),
            }
        )
    return found


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


def median_interval(runs: list[dict[str, Any]], key: str) -> dict[str, Any] | None:
    """A distribution-free interval for the median over the runs: the j-th smallest and
    j-th largest value, j the largest whose coverage (a binomial(n, 1/2) sum) is at least
    95 % (with fewer than 6 runs none reaches it: then the smallest and largest, with the
    coverage they have)."""
    values = sorted(r[key] for r in runs if r[key] is not None)
    n = len(values)
    if n == 0:
        return None
    j, coverage = 1, 1.0 - 2 * 0.5**n
    while j + 1 <= n // 2:
        wider = 1.0 - 2 * sum(math.comb(n, i) for i in range(j + 1)) * 0.5**n
        if wider < 0.95:
            break
        j, coverage = j + 1, wider
    return {"low": values[j - 1], "high": values[n - j], "coverage": round(coverage, 3)}


def _median(runs: list[dict[str, Any]], key: str) -> float | None:
    values = sorted(r[key] for r in runs if r[key] is not None)
    if not values:
        return None
    middle = len(values) // 2
    return round(
        values[middle] if len(values) % 2 else (values[middle - 1] + values[middle]) / 2, 4
    )


def describe_group(group: dict[str, Any]) -> str:
    return (
        f"{group['maneuvers']:>4} maneuvers, {group['regions']} region(s), {group['runs']} run(s):"
        f" lateness p50 {group['tick_lateness_ms_p50_median']} ms, p99"
        f" {group['tick_lateness_ms_p99_median']} ms {group['tick_lateness_ms_p99_interval']}"
        f" (runs {group['tick_lateness_ms_p99_runs']}), overruns {group['overruns']}"
        f" (in {group['runs_with_overruns']} run(s)), lost {group['lost_vehicles']}, service"
        " cores a maneuver"
        f" {group['service_cores_per_maneuver_median']}, fewest rows a region appended"
        f" {group['region_rows_fewest']} ({group['region_rows_per_s_fewest']} a second),"
        f" mismatched maneuvers {group['region_mismatches']}, strays {group['region_strays']}"
    )
