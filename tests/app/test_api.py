"""The API's contract: health, bad input, stale reports, the stream, metrics, configuration."""

import asyncio
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.limits import TokenBucket
from app.main import create_app
from tests.app.conftest import AUDITOR, OPERATOR, make_settings, register, report
from tests.databases import FakeClock
from tests.virtual_time import VirtualTime


def test_health_and_readiness(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"
    assert ready.json()["revision"] == client.app.state.head_revision  # type: ignore[attr-defined]
    assert "/v1/vehicles/{station_id}/reports" in client.get("/openapi.json").json()["paths"]


def test_readiness_fails_when_migrations_are_behind(tmp_path: Path) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3")
    with TestClient(create_app(settings)) as client:
        client.app.state.head_revision = "9999"  # type: ignore[attr-defined]
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "migrations behind"


def test_reports_validate_and_stale_ones_are_ignored(client: TestClient) -> None:
    token = register(client, "h1")
    assert client.post("/v1/vehicles/h1/reports", json=report(1.0), headers=token).json() == {
        "stored": 1,
        "ignored": 0,
    }
    # older and equal generation times are ignored, newer ones stored, batches allowed
    batch = {"reports": [report(0.5), report(1.0), report(1.1)]}
    assert client.post("/v1/vehicles/h1/reports", json=batch, headers=token).json() == {
        "stored": 1,
        "ignored": 2,
    }
    for bad in (
        {**report(), "speed_mps": -1.0},
        {**report(), "speed_mps": "fast"},
        {**report(), "station_id": "h2"},  # unknown field: the id comes from the credential
        {**report(), "position": {"x_m": 1e12, "y_m": 0.0}},
        {"reports": []},
    ):
        r = client.post("/v1/vehicles/h1/reports", json=bad, headers=token)
        assert r.status_code == 422, bad
    r = client.post(
        "/v1/vehicles/h1/reports",
        content=b'{"generation_time_s": NaN}',
        headers={**token, "Content-Type": "application/json"},
    )
    assert r.status_code == 422


def test_oversized_bodies_are_refused(tmp_path: Path) -> None:
    with TestClient(
        create_app(make_settings(tmp_path / "sp.sqlite3", max_body_bytes=2048))
    ) as client:
        token = register(client, "h1")
        batch = {"reports": [report(t / 10) for t in range(200)]}
        r = client.post("/v1/vehicles/h1/reports", json=batch, headers=token)
        assert r.status_code == 413


def test_expired_credentials_are_refused(tmp_path: Path) -> None:
    clock = FakeClock()
    settings = make_settings(tmp_path / "sp.sqlite3", credential_lifetime_s=60.0)
    with TestClient(create_app(settings, clock=clock)) as client:
        token = register(client, "h1")
        clock.now += 59.0
        assert client.post("/v1/vehicles/h1/reports", json=report(), headers=token).is_success
        clock.now += 2.0  # past its lifetime (and past the lookup cache)
        r = client.post("/v1/vehicles/h1/reports", json=report(1.0), headers=token)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"


def test_rotated_credential_replaces_the_old(client: TestClient) -> None:
    old = register(client, "h1")
    r = client.post("/v1/vehicles/h1/credentials", headers=OPERATOR)
    new = {"Authorization": f"Bearer {r.json()['credential']}"}
    assert client.post("/v1/vehicles/h1/reports", json=report(), headers=old).status_code == 401
    assert client.post("/v1/vehicles/h1/reports", json=report(), headers=new).status_code == 200


def test_registering_twice_is_a_conflict(client: TestClient) -> None:
    register(client, "h1")
    r = client.post(
        "/v1/vehicles", json={"station_id": "h1", "station_type": "HDV"}, headers=OPERATOR
    )
    assert r.status_code == 409


def test_configuration_is_validated_and_versioned(client: TestClient) -> None:
    r = client.put(
        "/v1/config",
        json={
            "compliance": {"e_max": 0.5, "alpha": 0.1},
            "charge_rule": {"charge_fraction_per_tick": 0.05},
        },
        headers=OPERATOR,
    )
    assert r.status_code == 200 and r.json()["version"] == 1
    assert client.get("/v1/config", headers=AUDITOR).json()["values"]["compliance"] == {
        "e_max": 0.5,
        "alpha": 0.1,
    }
    assert (
        client.put("/v1/config", json={"compliance": {"gamma": 1.5}}, headers=OPERATOR).status_code
        == 422
    )
    assert client.put("/v1/config", json={"tolls": 5}, headers=OPERATOR).status_code == 422
    assert client.put("/v1/config", json={}, headers=AUDITOR).status_code == 403


def test_stream_reports_and_rate_limit(tmp_path: Path) -> None:
    """The budget is on the service's clock, which stands still here: three messages in
    its burst, the fourth refused however long the test takes."""
    settings = make_settings(
        tmp_path / "sp.sqlite3", ws_messages_per_s=1.0, ws_burst=3.0, report_batch_wait_s=0.0
    )
    clock = VirtualTime(1_800_000_000.0)
    with TestClient(create_app(settings, clock=clock.timing())) as client:
        token = register(client, "h1")
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert ws.receive_json() == {"type": "ack", "stored": 1, "ignored": 0}
            ws.send_json({"type": "report", "report": {"speed_mps": 1}})
            assert ws.receive_json()["status"] == 422
            ws.send_json({"type": "advice", "maneuver_id": "nope"})
            assert ws.receive_json()["status"] == 404
            ws.send_json({"type": "report", "report": report(0.2)})
            answer = ws.receive_json()
            assert answer["status"] == 429  # the fourth message within a second
        metrics = client.get("/metrics").text
        assert 'sp_websocket_messages_total{outcome="rate_limited"} 1.0' in metrics
        assert 'sp_reports_total{outcome="stored"} 1.0' in metrics
        assert "sp_request_seconds_bucket" in metrics


@pytest.mark.parametrize(("credential", "code"), [(None, 4401), ("wrong", 4401), ("other", 4403)])
def test_stream_refuses_strangers(client: TestClient, credential: str | None, code: int) -> None:
    register(client, "h1")
    other = register(client, "h2")
    headers = (
        {}
        if credential is None
        else (other if credential == "other" else {"Authorization": "Bearer wrong"})
    )
    with client.websocket_connect("/v1/vehicles/h1/stream", headers=headers) as ws:
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == code


def test_token_bucket() -> None:
    now = [0.0]
    bucket = TokenBucket(rate=10.0, burst=2.0, clock=lambda: now[0])
    assert bucket.take() and bucket.take() and not bucket.take()
    now[0] += 0.1
    assert bucket.take() and not bucket.take()


def _resolve(schema: dict, spec: dict) -> dict:  # type: ignore[type-arg]
    while "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def test_every_answer_has_a_schema_with_named_properties(client: TestClient) -> None:
    """OpenAPI names the properties of every 2xx answer, the tick record's included."""
    spec = client.get("/openapi.json").json()
    unnamed = []
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            for status, answer in operation["responses"].items():
                if not status.startswith("2") or status == "204":
                    continue  # 204: no body
                if "text/event-stream" in answer.get("content", {}):
                    continue  # Server-Sent Events: each event's data is a documented model
                schema = _resolve(answer["content"]["application/json"]["schema"], spec)
                if not schema.get("properties"):
                    unnamed.append(f"{method.upper()} {path} {status}")
            assert operation.get("operationId"), (method, path)
    assert unnamed == []
    tick = _resolve(spec["components"]["schemas"]["TickRead"], spec)
    record = _resolve(tick["properties"]["record"], spec)
    assert {"k", "phase", "pair", "assessment", "references", "lateral_go"} <= set(
        record["properties"]
    )
    assessment = record["properties"]["assessment"]["anyOf"][0]
    agents = _resolve(assessment, spec)["properties"]["agents"]["additionalProperties"]
    assert set(_resolve(agents, spec)["properties"]) == {
        "compliance",
        "compliance_avg",
        "compliance_probability",
        "error",
        "individual_cost",
        "measured_from",
    }


def test_the_grafana_dashboard_queries_only_metrics_that_exist() -> None:
    """docs/grafana/social-planner.json: every metric it plots is one the service exports,
    and the solve-time buckets resolve microseconds."""
    import json
    import re
    from pathlib import Path

    from app.metrics import SOLVE_BUCKETS_S, Metrics

    dashboard = Path(__file__).resolve().parents[2] / "docs" / "grafana" / "social-planner.json"
    exprs = [t["expr"] for p in json.loads(dashboard.read_text())["panels"] for t in p["targets"]]
    used = {
        m for e in exprs for m in re.findall(r"\b(sp_\w+?)(?:_bucket|_count|_sum)?\b[\[{( ]", e)
    }
    exported = {metric.name for metric in Metrics().registry.collect()}
    assert used and used <= exported | {f"{name}_total" for name in exported}
    assert SOLVE_BUCKETS_S[0] <= 1e-6 and 5e-6 in SOLVE_BUCKETS_S


def test_the_metrics_time_the_collector_and_count_refusals_by_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full pass of the garbage collector while the service runs is in
    ``sp_gc_pause_seconds{generation="2"}``; a report refused for a standing queue is in
    ``sp_reports_total{outcome="refused_queue"}``; a batch written, in the batch times."""
    import gc
    import re

    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        token = register(client, "h1")
        assert client.post("/v1/vehicles/h1/reports", json=report(0.1), headers=token).is_success
        gc.collect()
        writer = client.app.state.report_writer  # type: ignore[attr-defined]
        monkeypatch.setattr(writer, "_shed", lambda now: True)  # as a standing queue decides
        refused = client.post("/v1/vehicles/h1/reports", json=report(0.2), headers=token)
        monkeypatch.undo()
        text = client.get("/metrics").text
    assert refused.status_code == 503
    assert 'sp_reports_total{outcome="refused_queue"} 1.0' in text
    found = re.search(r'sp_gc_pause_seconds_count\{generation="2"\} (\d+)', text)
    assert found and int(found.group(1)) >= 1
    batches = re.search(r"sp_report_batch_seconds_count (\d+)", text)
    assert batches and batches.group(1) != "0"


def test_on_sqlite_the_reports_are_written_on_the_event_loop(tmp_path: Path) -> None:
    """The batches are written on the loop on SQLite too (the one write interface, a
    connection of the writer's own); a report is stored and acknowledged."""
    from registry.reports.loop_writes import SqliteLoopWrites

    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        token = register(client, "h1")
        writer = client.app.state.report_writer  # type: ignore[attr-defined]
        assert isinstance(writer.records, SqliteLoopWrites)
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert ws.receive_json() == {"type": "ack", "stored": 1, "ignored": 0}
        latest = client.app.state.planner.registry.reports.latest(["h1"])  # type: ignore[attr-defined]
        assert latest["h1"].generation_time_s == 0.1
        handed = "sp_report_batches_handed_over_total 0.0"  # a batch handed to a thread
        assert handed in client.get("/metrics").text  # (SQLite's lock held) is counted
        writer.records.on_handed_over()
        assert handed.replace("0.0", "1.0") in client.get("/metrics").text


def test_a_stream_reads_on_while_its_reports_wait_for_their_batch(tmp_path: Path) -> None:
    """Reports sent back to back all reach the writer while the first batch is still
    being written (the stream reads ahead), their acks come in order, and a later advice
    request is answered only after them."""
    import threading

    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        token = register(client, "h1")
        writer = client.app.state.report_writer  # type: ignore[attr-defined]
        store, gate, entered = writer.records.record, threading.Event(), threading.Event()

        async def slow(reports: object) -> object:  # the batch held until the gate opens
            entered.set()
            await asyncio.to_thread(gate.wait, 10.0)
            return await store(reports)

        writer.records.record = slow
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert entered.wait(10.0)  # the first batch is being written
            for t in (0.2, 0.3, 0.3):
                ws.send_json({"type": "report", "report": report(t)})
            ws.send_json({"type": "advice", "maneuver_id": "nope"})
            for _ in range(100):  # the stream read the three while the batch waited
                if writer.batches.queued == 3:
                    break
                threading.Event().wait(0.02)
            assert writer.batches.queued == 3
            gate.set()
            answers = [ws.receive_json() for _ in range(5)]
        assert answers[:4] == [{"type": "ack", "stored": 1, "ignored": 0}] * 3 + [
            {"type": "ack", "stored": 0, "ignored": 1}  # 0.3 again: stale
        ]
        assert answers[4]["status"] == 404


def test_a_streams_report_is_answered_by_its_batch_in_order_whatever_became_of_it(
    tmp_path: Path,
) -> None:
    """Each report's answer comes from its batch (no task per report): a far-future
    report is a 422 naming its time, a batch the database refused is a 503, and the
    acks around them keep their order."""
    from db.errors import Unavailable

    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        token = register(client, "h1")
        writer = client.app.state.report_writer  # type: ignore[attr-defined]
        store, failures = writer.records.record, []

        async def flaky(reports: list[object]) -> object:
            if failures:
                failures.pop()
                raise Unavailable("database unavailable: the connection was lost")
            return await store(reports)

        writer.records.record = flaky
        with client.websocket_connect("/v1/vehicles/h1/stream", headers=token) as ws:
            ws.send_json({"type": "report", "report": report(0.1)})
            assert ws.receive_json() == {"type": "ack", "stored": 1, "ignored": 0}
            ws.send_json({"type": "report", "report": report(1e8)})
            far = ws.receive_json()
            assert far["status"] == 422 and "too far ahead" in far["detail"]
            failures.append(True)
            ws.send_json({"type": "report", "report": report(0.2)})
            lost = ws.receive_json()
            assert lost["status"] == 503 and "unavailable" in lost["detail"]
            ws.send_json({"type": "report", "report": report(0.3)})
            assert ws.receive_json() == {"type": "ack", "stored": 1, "ignored": 0}
        metrics = client.get("/metrics").text
        assert 'sp_reports_total{outcome="implausible"} 1.0' in metrics
        assert 'sp_websocket_messages_total{outcome="ok"} 2.0' in metrics
