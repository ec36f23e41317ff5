"""The drivers' learned models in the registry: one maneuver's evidence is added once, the
version moves by one, pages are ordered, a fresh store (a restart, another replica) reads
what was written."""

from __future__ import annotations

import threading
from typing import Any

from sqlalchemy import Engine

from registry import Learned, Registry


def _update(calls: list[int]) -> Any:
    def update(current: dict[str, Any] | None) -> Learned:
        calls.append(1)
        seen = 0 if current is None else current["seen"]
        return Learned({"seen": seen + 1}, stubborn=seen + 1 >= 3, maneuvers=seen + 1)

    return update


def test_each_maneuver_adds_its_evidence_once(engine: Engine) -> None:
    registry = Registry(engine)
    calls: list[int] = []
    first = registry.responses.learn("h1", "m1", {"ticks": 3}, _update(calls))
    assert (first.version, first.maneuvers, first.model, first.stubborn) == (
        1,
        1,
        {"seen": 1},
        False,
    )
    again = registry.responses.learn("h1", "m1", {"ticks": 3}, _update(calls))
    assert again == first and len(calls) == 1  # ended twice (a take-over): nothing added
    registry.responses.learn("h1", "m2", {"ticks": 4}, _update(calls))
    third = registry.responses.learn("h1", "m3", {"ticks": 5}, _update(calls))
    assert (third.version, third.stubborn) == (3, True)
    # another store on the same database (a restarted SP, a replica) reads the same
    other = Registry(engine).responses
    assert other.get("h1") == third
    evidence = other.evidence("h1")
    assert [(e.maneuver_id, e.seq, e.evidence["ticks"]) for e in evidence] == [
        ("m1", 1, 3),
        ("m2", 2, 4),
        ("m3", 3, 5),
    ]
    assert [e.stubborn_after for e in evidence] == [False, False, True]
    assert [e.seq for e in other.evidence("h1", after_seq=1, limit=1)] == [2]
    assert other.get("nobody") is None and other.evidence("nobody") == []


def test_pages_of_models_are_ordered_and_filter_the_stubborn(engine: Engine) -> None:
    registry = Registry(engine)
    for driver, count in (("h3", 3), ("h1", 1), ("h2", 3)):
        for n in range(count):
            registry.responses.learn(driver, f"m{n}", {}, _update([]))
    assert [m.vehicle_id for m in registry.responses.page()] == ["h1", "h2", "h3"]
    assert [m.vehicle_id for m in registry.responses.page(after="h1", limit=1)] == ["h2"]
    assert [m.vehicle_id for m in registry.responses.page(stubborn=True)] == ["h2", "h3"]


def test_replicas_ending_maneuvers_of_one_driver_at_once_lose_no_update(engine: Engine) -> None:
    """Writers in parallel, each its own maneuver: every evidence counted, versions 1..N."""
    registries = [Registry(engine) for _ in range(4)]
    errors: list[BaseException] = []

    def end(n: int) -> None:
        try:
            registries[n % 4].responses.learn("h1", f"m{n}", {}, _update([]))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=end, args=(n,)) for n in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    model = registries[0].responses.get("h1")
    assert model is not None and model.version == 8 and model.model == {"seen": 8}
    assert sorted(e.seq for e in registries[0].responses.evidence("h1")) == list(range(1, 9))
