"""Start-up's warm-up: the solvers warmed, then what start-up built kept out of the
collector's full passes (a full pass over it would cost a tick's length)."""

from __future__ import annotations

import asyncio
import gc
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any, cast

import pytest

from app.housekeeping import Housekeeping


@pytest.fixture
def unfrozen() -> Iterator[None]:
    gc.unfreeze()
    yield
    gc.unfreeze()


def test_the_warm_up_freezes_what_start_up_built(unfrozen: None) -> None:
    warmed: list[bool] = []
    sp = SimpleNamespace(parameters=SimpleNamespace(warm_up=lambda: warmed.append(True)))
    chores = Housekeeping(cast(Any, sp), cast(Any, None), cast(Any, None))
    assert gc.get_freeze_count() == 0 and not chores.warm
    asyncio.run(chores._warm_up())
    assert warmed == [True] and chores.warm
    assert gc.get_freeze_count() > 0


def test_a_failed_warm_up_still_freezes_and_reports_warm(unfrozen: None) -> None:
    def broken() -> None:
        raise RuntimeError("no solver")

    sp = SimpleNamespace(parameters=SimpleNamespace(warm_up=broken))
    chores = Housekeeping(cast(Any, sp), cast(Any, None), cast(Any, None))
    asyncio.run(chores._warm_up())
    assert chores.warm and gc.get_freeze_count() > 0
