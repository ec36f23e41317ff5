"""/live and ``ccc view`` in headless Chromium (Debian's, with its chromedriver), every
host but this one unreachable, at 1280x720: the page loads with no console error; a
viewer without a token gets the sign-in and no data; the vehicles are drawn where the
ticks put them and a maneuver's series are its stored ticks (read back from the page's
``window.liveView``); the replay's slider lands on the tick it names. Each test saves a
screenshot under its tmp_path."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from sim.closed_loop import run_closed_loop
from sim.scenario import load_scenario
from sim_client.embedded import embedded_server
from sim_client.experiments import write_run
from sim_client.sdk import AuditorClient, OperatorClient, VehicleClient, state_report
from sim_client.view import FRAMES, serving
from tests.browser import chromium, console_errors, needs_browser, until

pytestmark = [pytest.mark.slow, needs_browser]  # a server and a browser

PLACED = {
    "C": ("CAV", 30.0, 0.0, 23.0),
    "U": ("obstacle", 80.0, 0.0, 22.0),
    "h1": ("HDV", 20.0, 4.0, 26.0),
    "h2": ("HDV", 60.0, 4.0, 26.0),
    "h3": ("HDV", 100.0, 4.0, 26.0),
}
DELTA = 0.1
TICKS = 8


def _drive(url: str, op: OperatorClient) -> None:
    """Every vehicle reports at t_k, then C asks for tick k; the last act is a tick."""
    clients = {}
    for vid, (kind, *_) in PLACED.items():
        credential = op.register(vid, kind, proclivity=0.3).credential  # type: ignore[arg-type]
        clients[vid] = VehicleClient(url, vid, credential)
    try:
        for k in range(TICKS):
            t = round(k * DELTA, 9)
            for vid, (_, x, y, v) in PLACED.items():
                clients[vid].report(state_report(t, x + v * t, y, 0.0, v))
            if k == 0:
                clients["C"].request_lane_change("m1", "U")
            clients["C"].tick("m1", t)
    finally:
        for client in clients.values():
            client.close()


def test_without_a_token_the_page_asks_for_one_and_shows_nothing(tmp_path: Path) -> None:
    with embedded_server() as server, chromium() as browser:
        browser.get(f"{server.url}/live")
        until(browser, "return document.getElementById('signin').open")
        asked = browser.execute_script(
            "return performance.getEntriesByType('resource').map(e => e.name)"
        )
        assert not [name for name in asked if "/v1/" in name]  # no data asked for
        assert browser.execute_script("return window.liveView.model().vehicles.size") == 0
        browser.find_element("id", "token").send_keys("not-the-token")
        browser.find_element("css selector", "#signin-form button").click()
        message = until(browser, "return document.getElementById('signin-error').textContent")
        assert "refused" in message
        assert browser.execute_script("return window.liveView.model().vehicles.size") == 0
        browser.save_screenshot(str(tmp_path / "signin.png"))
        assert console_errors(browser) == []
        assert "not-the-token" not in browser.current_url


def test_the_live_page_draws_the_ticks_and_the_series_of_the_stored_ticks(
    tmp_path: Path,
) -> None:
    with (
        embedded_server() as server,
        OperatorClient(server.url, server.operator_token) as op,
        chromium() as browser,
    ):
        browser.get(f"{server.url}/live")
        browser.find_element("id", "token").send_keys(server.auditor_token)
        browser.find_element("css selector", "#signin-form button").click()
        until(browser, "return document.getElementById('status').textContent === 'live'")
        _drive(server.url, op)
        until(browser, f"return (window.liveView.series() || {{t: []}}).t.length === {TICKS}")
        with AuditorClient(server.url, server.auditor_token) as auditor:
            stored = [t.record for t in auditor.all_ticks("m1")]
        drawn = {v["id"]: v for v in browser.execute_script("return window.liveView.drawn()")}
        last = stored[-1]
        for vid, (_, x, y, v) in PLACED.items():  # where tick k = TICKS - 1 put them
            assert drawn[vid]["x_m"] == pytest.approx(x + v * last.time_s, abs=1e-9)
            assert drawn[vid]["y_m"] == y
        assert drawn["C"]["role"] == "merging" and drawn["U"]["role"] == "obstacle"
        series: dict[str, Any] = browser.execute_script("return window.liveView.series()")
        assessed = [r for r in stored if r.assessment is not None]
        assert series["C"] == [r.costs_in_force.global_cost for r in assessed]
        for vid in ("h1", "h2", "h3"):
            assert series["Mbar"][vid] == [
                r.assessment.agents[vid].compliance_avg for r in assessed
            ]  # type: ignore[union-attr]
            assert series["P"][vid] == [
                r.assessment.agents[vid].compliance_probability  # type: ignore[union-attr]
                for r in assessed
            ]
            assert series["c"][vid] == [r.costs_in_force.individual_cost[vid] for r in assessed]
        info = browser.find_element("id", "maneuver-info").text
        assert f"k {last.k}" in info and "C = C" in info
        browser.save_screenshot(str(tmp_path / "live.png"))
        assert console_errors(browser) == []


def test_the_replay_slider_lands_on_the_tick_it_names(tmp_path: Path) -> None:
    paper = load_scenario()
    write_run(run_closed_loop(paper), tmp_path / "run")
    frames = [line for line in (tmp_path / "run" / FRAMES).read_text().splitlines() if line]
    import json

    decoded = [json.loads(line) for line in frames]
    times = [f["time_s"] for f in decoded if f["type"] == "vehicles"]
    ticks = [f["record"] for f in decoded if f["type"] == "tick"]
    with serving(tmp_path / "run") as url, chromium() as browser:
        browser.get(f"{url}/live")
        until(browser, "return (window.liveView.replay() || {steps: 0}).steps > 0")
        index = 23
        browser.execute_script(
            "const s = document.getElementById('slider');"
            f"s.value = {index}; s.dispatchEvent(new Event('input'));"
        )
        state = browser.execute_script("return window.liveView.replay()")
        in_force = [r for r in ticks if r["time_s"] <= times[index] + 1e-9][-1]
        assert state["index"] == index and state["time_s"] == times[index]
        assert state["k"] == in_force["k"]
        vehicles = next(
            f for f in decoded if f["type"] == "vehicles" and f["time_s"] == times[index]
        )
        drawn = {v["id"]: v for v in browser.execute_script("return window.liveView.drawn()")}
        for v in vehicles["vehicles"]:
            assert (drawn[v["station_id"]]["x_m"], drawn[v["station_id"]]["y_m"]) == (
                v["x_m"],
                v["y_m"],
            )
        browser.find_element("id", "road").click()
        browser.find_element("tag name", "body").send_keys(".")  # one step on, by the keyboard
        assert browser.execute_script("return window.liveView.replay().index") == index + 1
        assert browser.find_element("id", "when").text.endswith(f"k = {in_force['k'] + 1}")
        browser.save_screenshot(str(tmp_path / "replay.png"))
        assert console_errors(browser) == []


ROADS = {"1": 0.0, "2": 5000.0}
"""Two copies of the road 5 km apart, one in each region."""
B_SPEED = {"1": 28.0, "2": 22.0}
"""B2 drives otherwise than B1: the two regions' C move differently."""


def _drive_two_regions(url: str, op: OperatorClient) -> None:
    """On each road C behind U with B beside them, B on a trip of its own; each C asks
    with its drivers on their trips (a maneuver that reads its region's C), then both
    roads report at t_k and both Cs ask for tick k."""
    op.set_config(
        {
            "regions": {
                "regions": [
                    {"region_id": "west", "x_start_m": -2500.0, "x_end_m": 2500.0},
                    {"region_id": "east", "x_start_m": 2500.0},
                ],
                "contiguous": ["main"],
            }
        }
    )
    clients: dict[str, VehicleClient] = {}
    for road in ROADS:
        for vid, kind in ((f"C{road}", "CAV"), (f"U{road}", "obstacle"), (f"B{road}", "HDV")):
            credential = op.register(vid, kind, proclivity=0.3).credential  # type: ignore[arg-type]
            clients[vid] = VehicleClient(url, vid, credential)
        op.top_up(f"B{road}", 100, transfer_id=f"top-up-B{road}")
        op.open_period(f"trip-B{road}", {f"B{road}": 20})
    try:
        for k in range(TICKS):
            t = round(k * DELTA, 9)
            for road, x in ROADS.items():
                clients[f"B{road}"].report(
                    state_report(t, x - 50 + B_SPEED[road] * t, 4.0, 0.0, B_SPEED[road])
                )
                clients[f"C{road}"].report(state_report(t, x + 25.0 * t, 0.0, 0.0, 25.0))
                clients[f"U{road}"].report(state_report(t, x + 40 + 25.0 * t, 0.0, 0.0, 25.0))
            for road in ROADS:
                if k == 0:
                    clients[f"C{road}"].request_lane_change(
                        f"m{road}", f"U{road}", driver_trips=True
                    )
                clients[f"C{road}"].tick(f"m{road}", t)
    finally:
        for client in clients.values():
            client.close()


def test_the_live_page_draws_the_c_of_every_region_as_the_ticks_read_it(tmp_path: Path) -> None:
    no_observers = {"CCC_CORROBORATE_REQUESTS": "false"}  # no other CAV sees C on these roads
    with (
        embedded_server(environment=no_observers) as server,
        OperatorClient(server.url, server.operator_token) as op,
        chromium() as browser,
    ):
        browser.get(f"{server.url}/live")
        browser.find_element("id", "token").send_keys(server.auditor_token)
        browser.find_element("css selector", "#signin-form button").click()
        until(browser, "return document.getElementById('status').textContent === 'live'")
        _drive_two_regions(server.url, op)
        lengths = "Object.values(window.liveView.regions()).map(r => r.t.length).join()"
        until(browser, f"return {lengths} === '{TICKS},{TICKS}'")
        regions: dict[str, Any] = browser.execute_script("return window.liveView.regions()")
        with AuditorClient(server.url, server.auditor_token) as auditor:
            records = {road: [t.record for t in auditor.all_ticks(f"m{road}")] for road in ROADS}
            rows = {r: list(auditor.all_region_costs(r)) for r in ("west", "east")}
        assert sorted(regions) == ["east", "west"]
        for road, region in (("1", "west"), ("2", "east")):
            assert {r.region_id for r in records[road]} == {region}
            in_force = [r.costs_in_force.global_cost for r in records[road]]
            assert regions[region]["C"] == in_force  # the C each tick read, instant by instant
            assert regions[region]["t"] == pytest.approx([k * DELTA for k in range(TICKS)])
            # each closed instant's C(k + 1) is what the next tick read
            assert [row.cost_after for row in rows[region]] == in_force[1 : len(rows[region]) + 1]
        assert regions["west"]["C"] != regions["east"]["C"]  # moved each by its own drivers
        browser.save_screenshot(str(tmp_path / "regions.png"))
        assert console_errors(browser) == []
