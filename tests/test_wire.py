"""The wire contract states the registry's limits, and depends on nothing of the service."""

import re

from db.ids import ID_REGEX as REGISTRY_ID_REGEX
from ledger.validation import MAX_BATCH_TRANSFERS
from registry import MAX_BATCH_REPORTS, MAX_OBSERVATIONS, STATION_TYPES
from tests.test_architecture import imports, modules
from wire import limits


def test_the_wire_states_the_registrys_limits() -> None:
    assert limits.ID_REGEX == REGISTRY_ID_REGEX
    assert limits.MAX_BATCH_REPORTS == MAX_BATCH_REPORTS
    assert limits.MAX_OBSERVATIONS == MAX_OBSERVATIONS
    assert set(limits.STATION_TYPES) == set(STATION_TYPES)
    assert re.fullmatch(limits.ID_REGEX, "hdv-4") and not re.fullmatch(limits.ID_REGEX, "-x")
    assert limits.MAX_BATCH_TRANSFERS == MAX_BATCH_TRANSFERS


def test_an_account_is_a_system_account_or_a_wallet_of_a_valid_id() -> None:
    for code in ("issuance", "pool", "wallet:hdv-4", f"wallet:{'a' * 64}"):
        assert re.fullmatch(limits.ACCOUNT_REGEX, code), code
    for code in ("escrow", "wallet:", "wallet:-x", f"wallet:{'a' * 65}", "wallet:a:b"):
        assert not re.fullmatch(limits.ACCOUNT_REGEX, code), code


def test_the_wire_takes_only_the_tick_record_and_the_station_types_from_the_planner() -> None:
    planner = {
        module
        for path in modules("wire")
        for module, _ in imports(path)
        if module.split(".")[0] == "planner"
    }
    assert planner == {"planner.record", "planner.stations"}
