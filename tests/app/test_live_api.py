"""The live view's routes: the vehicles with their latest states, the maneuvers filtered
by state with their pair, k and C(k), the money of their trips, and the stream of every
tick with the participants' states, for the operator and the auditors only."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import TypeAdapter
from starlette.websockets import WebSocketDisconnect

from app.main import create_app
from sim.scenario import load_scenario
from tests.app.conftest import make_settings
from tests.app.paper_api import AUDITOR, OPERATOR, drive, report_all, setup_paper, world_of
from wire.live import LiveFrame, LiveManeuverPage, LiveVehiclePage, MoneyRead

AUDITOR_TOKEN = AUDITOR["Authorization"].removeprefix("Bearer ")


@pytest.fixture
def paper_client(tmp_path: Path) -> Iterator[tuple[TestClient, dict[str, dict[str, str]], Any]]:
    paper = load_scenario()
    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        tokens = setup_paper(client, paper)
        world = world_of(paper)
        report_all(client, tokens, world)
        yield client, tokens, world


def _start(client: TestClient, tokens: dict[str, dict[str, str]]) -> None:
    r = client.post(
        "/v1/maneuvers",
        json={"maneuver_id": "m1", "obstacle_id": "U", "period_id": "p1"},
        headers=tokens["C"],
    )
    assert r.status_code == 201, r.text


def test_the_routes_need_the_operators_or_an_auditors_token(paper_client: Any) -> None:
    client, tokens, _ = paper_client
    for path in ("/v1/live/vehicles", "/v1/live/maneuvers", "/v1/live/money"):
        assert client.get(path).status_code == 401
        assert client.get(path, headers=tokens["1"]).status_code == 403  # a vehicle's
        assert client.get(path, headers=AUDITOR).status_code == 200
        assert client.get(path, headers=OPERATOR).status_code == 200
    bad = client.get("/v1/live/maneuvers?state=lost", headers=AUDITOR)
    assert bad.status_code == 422 and "state" in bad.text


def test_vehicles_are_listed_with_their_kind_and_latest_state_page_by_page(
    paper_client: Any,
) -> None:
    client, _, world = paper_client
    seen: dict[str, Any] = {}
    after = None
    while True:
        query = "?limit=3" + (f"&after={after}" if after else "")
        page = LiveVehiclePage.model_validate(
            client.get(f"/v1/live/vehicles{query}", headers=AUDITOR).json()
        )
        assert len(page.items) <= 3
        seen.update({v.station_id: v for v in page.items})
        if page.next_after is None:
            break
        after = page.next_after
    assert set(seen) == set(world.states())
    for vid, state in world.states().items():
        listed = seen[vid]
        assert listed.state is not None
        assert (listed.state.x_m, listed.state.y_m) == (state.x_m, state.y_m)
        assert listed.state.time_s == world.time_s
    assert seen["C"].station_type == "CAV" and seen["U"].station_type == "obstacle"


def test_maneuvers_filter_by_state_with_their_pair_tick_and_cost(paper_client: Any) -> None:
    client, tokens, world = paper_client
    _start(client, tokens)
    drive(client, tokens, world, load_scenario().maneuver.sampling_period_s, until_k=3)
    under_way = LiveManeuverPage.model_validate(
        client.get("/v1/live/maneuvers?state=under_way", headers=AUDITOR).json()
    )
    ended = client.get("/v1/live/maneuvers?state=ended", headers=AUDITOR).json()
    assert ended["items"] == []
    [m1] = under_way.items
    stored = client.get("/v1/maneuvers/m1/ticks?after_k=1", headers=AUDITOR).json()["items"]
    last = stored[-1]["record"]
    assert (m1.maneuver_id, m1.cav_id, m1.obstacle_id, m1.k) == ("m1", "C", "U", last["k"])
    assert m1.time_s == last["time_s"]
    assert m1.global_cost == last["costs_in_force"]["global_cost"]
    assert m1.pair is not None and m1.pair.front_id == last["pair"]["front_id"]
    assert m1.pair.rear_id == last["pair"]["rear_id"]
    client.post("/v1/maneuvers/m1/abort", headers=OPERATOR)
    ended = client.get("/v1/live/maneuvers?state=ended", headers=AUDITOR).json()
    assert [m["maneuver_id"] for m in ended["items"]] == ["m1"]
    assert ended["items"][0]["phase"] == "failed"


def test_money_sums_the_trips_of_the_maneuvers(paper_client: Any) -> None:
    client, tokens, world = paper_client
    _start(client, tokens)
    drive(client, tokens, world, load_scenario().maneuver.sampling_period_s, until_k=5)
    money = MoneyRead.model_validate(client.get("/v1/live/money", headers=AUDITOR).json())
    period = client.get("/v1/periods/p1", headers=AUDITOR).json()
    humans = [t for t in period["tolls"] if t["is_human"]]
    [trip] = money.trips
    assert trip.period_id == "p1" and trip.status == "open"
    assert trip.committed_tokens == sum(t["toll_tokens"] for t in humans) == 20 * len(humans)
    assert trip.forfeited_tokens == sum(t["charged_tokens"] for t in humans)
    assert trip.refunded_tokens == 0  # nothing is refunded before the trip is settled
    client.post("/v1/maneuvers/m1/abort", headers=OPERATOR)
    settled = client.post("/v1/periods/p1/close", headers=OPERATOR).json()
    money = MoneyRead.model_validate(client.get("/v1/live/money", headers=AUDITOR).json())
    assert money.forfeited_tokens == sum(settled["charged_tokens"].values())
    assert money.refunded_tokens == sum(settled["refunded_tokens"].values())
    assert money.committed_tokens == money.forfeited_tokens + money.refunded_tokens


FRAMES: TypeAdapter[Any] = TypeAdapter(LiveFrame)


def _frames_until_tick(stream: Any) -> list[dict[str, Any]]:
    """The stream's frames up to the next tick, each one of the documented frames."""
    frames = []
    while not frames or frames[-1]["type"] != "tick":
        frames.append(stream.receive_json())
        FRAMES.validate_python(frames[-1])
    return frames


def test_the_stream_shows_every_tick_with_the_participants_states(paper_client: Any) -> None:
    client, tokens, world = paper_client
    with client.websocket_connect(
        "/v1/live/stream", subprotocols=["bearer", AUDITOR_TOKEN]
    ) as stream:
        road = stream.receive_json()
        assert road["type"] == "road" and road["lanes"] == 2
        _start(client, tokens)
        delta = load_scenario().maneuver.sampling_period_s
        drive(client, tokens, world, delta, until_k=1)  # tick 0, then the reports at t_1
        first = [f for f in _frames_until_tick(stream) if f["type"] == "tick"][-1]
        assert first["maneuver_id"] == "m1" and first["record"]["k"] == 0
        stored = client.get("/v1/maneuvers/m1/ticks", headers=AUDITOR).json()["items"]
        assert first["record"] == stored[0]["record"]
        assert set(first["states"]) == set(first["participants"])
        reported = world.states()  # at t_1, what tick 1 reads
        drive(client, tokens, world, delta, until_k=2)
        second = [f for f in _frames_until_tick(stream) if f["type"] == "tick"][-1]
        assert second["record"]["k"] == 1
        assert set(second["states"]) == set(second["participants"])
        for vid, shown in second["states"].items():  # not the newer reports at t_2
            assert (shown["x_m"], shown["y_m"]) == (reported[vid].x_m, reported[vid].y_m)
            assert shown["time_s"] == second["record"]["time_s"]


@pytest.mark.parametrize(
    "how",
    ["none", "vehicle", "in the URL", "wrong"],
)
def test_the_stream_refuses_anyone_but_the_staff(paper_client: Any, how: str) -> None:
    client, tokens, _ = paper_client
    vehicle = tokens["1"]["Authorization"].removeprefix("Bearer ")
    options: dict[str, Any] = {
        "none": {},
        "vehicle": {"subprotocols": ["bearer", vehicle]},
        "wrong": {"headers": {"Authorization": "Bearer not-a-token"}},
    }.get(how, {})
    path = f"/v1/live/stream?credential={AUDITOR_TOKEN}" if how == "in the URL" else ""
    with client.websocket_connect(path or "/v1/live/stream", **options) as stream:
        with pytest.raises(WebSocketDisconnect) as closed:
            stream.receive_json()
    assert closed.value.code == 4401


def test_the_page_and_its_files_are_served_with_no_other_host(paper_client: Any) -> None:
    client, _, _ = paper_client
    page = client.get("/live")
    assert page.status_code == 200 and 'data-mode="live"' in page.text
    assert "default-src 'self'" in page.headers["content-security-policy"]
    for asset in ("live.js", "model.js", "road.js", "series.js", "palette.js", "replay.js"):
        r = client.get(f"/live/assets/{asset}")
        assert r.status_code == 200 and "javascript" in r.headers["content-type"], asset
        assert "http://" not in r.text and "https://" not in r.text, asset
    assert "http" not in page.text.replace("http-equiv", "")


def test_a_viewer_dropped_for_falling_behind_is_closed_with_4408(paper_client: Any) -> None:
    """The feed drops a viewer whose queue is full (``tests/app/test_live_feed.py``); its
    stream then closes with 4408 and the feed holds it no more."""
    client, _, _ = paper_client
    feed = client.app.state.live  # type: ignore[attr-defined]
    with client.websocket_connect(
        "/v1/live/stream", subprotocols=["bearer", AUDITOR_TOKEN]
    ) as stream:
        assert stream.receive_json()["type"] == "road"
        [viewer] = feed.viewers
        stream.portal.call(viewer.dropped.set)  # on the stream's own event loop
        with pytest.raises(WebSocketDisconnect) as closed:
            while True:
                stream.receive_json()
    assert closed.value.code == 4408 and "too slow" in str(closed.value.reason)
    assert not feed.viewers


def test_money_in_all_counts_every_trip_not_only_the_pages(paper_client: Any) -> None:
    """The sums are the ledger's over every trip; the trips listed are the page's: a trip
    no maneuver of the page holds (here none at all) is in the sums, not in the list."""
    client, tokens, _ = paper_client
    _start(client, tokens)
    human = next(v for v in ("1", "2", "3", "4", "5") if v in tokens)
    other = client.post(
        "/v1/periods",
        json={"period_id": "p2", "cav_id": "C", "tolls_tokens": {human: 30}},
        headers=OPERATOR,
    )
    assert other.status_code == 201, other.text
    money = MoneyRead.model_validate(client.get("/v1/live/money", headers=AUDITOR).json())
    p1 = client.get("/v1/periods/p1", headers=AUDITOR).json()
    in_p1 = sum(t["toll_tokens"] for t in p1["tolls"] if t["is_human"])
    assert [t.period_id for t in money.trips] == ["p1"]
    assert money.committed_tokens == in_p1 + 30
    client.post("/v1/periods/p2/close", headers=OPERATOR)
    money = MoneyRead.model_validate(client.get("/v1/live/money", headers=AUDITOR).json())
    assert money.refunded_tokens == 30 and money.forfeited_tokens == 0  # p2 charged nothing
