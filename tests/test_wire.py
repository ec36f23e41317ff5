"""The wire contract states the registry's limits, and depends on nothing of the service."""

import re

from db.ids import ID_REGEX as REGISTRY_ID_REGEX
from registry import MAX_BATCH_REPORTS, MAX_OBSERVATIONS, STATION_TYPES
from tests.test_architecture import imports, modules
from wire import limits


def test_the_wire_states_the_registrys_limits() -> None:
    assert limits.ID_REGEX == REGISTRY_ID_REGEX
    assert limits.MAX_BATCH_REPORTS == MAX_BATCH_REPORTS
    assert limits.MAX_OBSERVATIONS == MAX_OBSERVATIONS
    assert set(limits.STATION_TYPES) == set(STATION_TYPES)
    assert re.fullmatch(limits.ID_REGEX, "hdv-4") and not re.fullmatch(limits.ID_REGEX, "-x")


def test_the_wire_takes_only_the_tick_record_from_the_planner() -> None:
    planner = {
        module
        for path in modules("wire")
        for module, _ in imports(path)
        if module.split(".")[0] == "planner"
    }
    assert planner == {"planner.record"}
