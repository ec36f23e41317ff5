"""The background parts under one supervisor: started in order, stopped in the reverse one
(also when a start fails half way, or one part's stop fails), and a part whose loop ended
with an error is reported, by ``/readyz`` too."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.supervisor import Hooks, Loops, Supervisor
from tests.app.conftest import make_settings


class Recorded:
    """A part that records its calls in ``log``; ``fail`` names the call that raises."""

    def __init__(self, name: str, log: list[str], fail: str = "") -> None:
        self.name, self.log, self.fail = name, log, fail
        self.loops = Loops(name)

    def start(self) -> None:
        if self.fail == "start":
            raise RuntimeError(f"{self.name} cannot start")
        self.log.append(f"start {self.name}")

    async def stop(self) -> None:
        self.log.append(f"stop {self.name}")
        if self.fail == "stop":
            raise RuntimeError(f"{self.name} cannot stop")


def test_parts_start_in_order_and_stop_in_reverse() -> None:
    log: list[str] = []
    parts = Supervisor()
    for name in "abc":
        parts.add(name, Recorded(name, log))
    parts.start()
    asyncio.run(parts.stop())
    assert log == ["start a", "start b", "start c", "stop c", "stop b", "stop a"]
    asyncio.run(parts.stop())  # stopped once only
    assert len(log) == 6


def test_a_start_that_fails_leaves_the_started_parts_to_stop(
    caplog: pytest.LogCaptureFixture,
) -> None:
    log: list[str] = []
    parts = Supervisor()
    parts.add("a", Recorded("a", log, fail="stop"))
    parts.add("b", Recorded("b", log))
    parts.add("c", Recorded("c", log, fail="start"))
    parts.add("d", Recorded("d", log))
    with pytest.raises(RuntimeError, match="c cannot start"):
        parts.start()
    with caplog.at_level(logging.ERROR, logger="app"):
        asyncio.run(parts.stop())
    assert log == ["start a", "start b", "stop b", "stop a"]  # d never started
    assert "stopping the a failed" in caplog.text  # and b was stopped all the same


def test_a_loop_that_ends_with_an_error_is_reported_a_cancelled_one_is_not(
    caplog: pytest.LogCaptureFixture,
) -> None:
    ended: list[str] = []

    async def broken() -> None:
        raise ValueError("a bug in the loop")

    async def forever() -> None:
        try:
            await asyncio.Event().wait()
        finally:
            ended.append("forever")  # its clean-up ran before cancel() returned

    async def run() -> dict[str, str]:
        parts = Supervisor()
        good, bad = Recorded("good", []), Recorded("bad", [])
        parts.add("good", good)
        parts.add("bad", bad)
        parts.start()
        good.loops.spawn(forever())
        bad.loops.spawn(broken())
        await asyncio.sleep(0)  # both run until they wait or end
        failed = parts.failed()
        assert good.loops.running and not bad.loops.running
        await good.loops.cancel()
        assert ended == ["forever"] and not good.loops.running
        assert good.loops.failures() == []  # cancelled is not failed
        await parts.stop()
        return failed

    with caplog.at_level(logging.ERROR, logger="app"):
        failed = asyncio.run(run())
    assert failed == {"bad": "ValueError('a bug in the loop')"}
    assert "bad: broken ended with an error" in caplog.text


def test_hooks_are_a_part_without_loops() -> None:
    calls: list[str] = []
    hooks = Hooks(lambda: calls.append("on"), lambda: calls.append("off"))
    parts = Supervisor()
    parts.add("hooks", hooks)
    parts.start()
    asyncio.run(parts.stop())
    assert calls == ["on", "off"] and parts.failed() == {}


def test_the_service_is_not_ready_while_a_background_part_is_dead(tmp_path: Path) -> None:
    async def broken() -> None:
        raise RuntimeError("the writer's loop died")

    with TestClient(create_app(make_settings(tmp_path / "sp.sqlite3"))) as client:
        assert client.get("/readyz").json()["status"] == "ready"
        writer = client.app.state.report_writer  # type: ignore[attr-defined]
        assert client.portal is not None
        client.portal.call(lambda: writer.loops.spawn(broken()) and None)
        ready = client.get("/readyz")
        assert ready.status_code == 503
        assert ready.json() == {
            "status": "background part failed",
            "parts": ["report writer"],
        }


def test_a_service_started_twice_runs_the_parts_of_each_start_only(tmp_path: Path) -> None:
    """A stopped supervisor holds no part: an application started again (a second test
    client on it, as the schema fuzzer does) builds and starts its parts afresh, on its
    new event loop, instead of starting the first start's again."""
    app = create_app(make_settings(tmp_path / "sp.sqlite3"))
    for _ in range(2):
        with TestClient(app) as client:
            ready = client.get("/readyz")
            assert ready.json()["status"] == "ready", ready.json()
            assert client.app.state.supervisor.failed() == {}  # type: ignore[attr-defined]
    log: list[str] = []
    parts = Supervisor()
    parts.add("a", Recorded("a", log))
    parts.start()
    asyncio.run(parts.stop())
    parts.start()  # nothing left to start
    assert log == ["start a", "stop a"]
