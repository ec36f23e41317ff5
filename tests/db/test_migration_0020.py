"""0020 puts every existing maneuver into the default region and adds the regions' C(k)
histories, and goes back."""

from __future__ import annotations

from alembic import command
from sqlalchemy import inspect, text

from db.engine import make_engine
from planner.regions import DEFAULT_REGION
from registry import Mover, RegionCost, Registry
from tests.db.test_migrations import alembic_config

TABLES = {"sp_region_costs", "sp_region_measures"}
VEHICLE = (
    "INSERT INTO sp_vehicles (vehicle_id, station_type, proclivity, credential_expires_at_us,"
    " created_at_us) VALUES ('C', 'CAV', 1.0, 0, 0)"
)
MANEUVER = (
    "INSERT INTO sp_maneuvers (maneuver_id, cav_id, obstacle_id, period_id, participants_json,"
    " config_json, phase, next_k, version, snapshot_json, created_at_us, updated_at_us,"
    " clock) VALUES (:m, 'C', 'U', :p, '[\"C\"]', '{}', 'longitudinal', 0, 0, '{}', 0, 0,"
    " :clock)"
)
OLD = [("m-old", None, "stepped"), ("m-wall", "any", "wall"), ("m-own", "own", "wall")]
"""Maneuvers stored before: a stepped one, a wall one in a period any CAV may use, a wall
one in a period opened for its CAV."""


def test_0020_moves_every_maneuver_into_the_default_region_and_back(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0019")
    engine = make_engine(empty_url)
    try:
        with engine.begin() as conn:
            conn.execute(text(VEHICLE))
            conn.execute(text("INSERT INTO sp_period_cavs VALUES ('own', 'C', 0)"))
            for m, p, clock in OLD:
                conn.execute(text(MANEUVER), {"m": m, "p": p, "clock": clock})
        command.upgrade(config, "0020")
        engine.dispose()
        assert TABLES <= set(inspect(engine).get_table_names())
        registry = Registry(engine)
        found = registry.maneuvers.many([m for m, _, _ in OLD])
        assert {m.region_id for m in found.values()} == {DEFAULT_REGION}
        # whose ticks read the region's C: by the rule of app.sp.regional.reads_region
        assert {m: r.region_cost for m, r in found.items()} == {
            "m-old": False,
            "m-wall": True,
            "m-own": False,
        }
        row = RegionCost("east", 1, 0.1, 0.0, 0.05, [Mover("h1", "m-old", 0.9)], "m-old")
        with engine.begin() as conn:
            registry.regions.appending([row], []).run(conn)
        assert registry.regions.page("east") == [row]
        command.downgrade(config, "0019")
        engine.dispose()
        assert not TABLES & set(inspect(engine).get_table_names())
        columns = {c["name"] for c in inspect(engine).get_columns("sp_maneuvers")}
        assert "region_id" not in columns
        with engine.connect() as conn:  # the maneuver itself stays
            kept = conn.execute(text("SELECT maneuver_id FROM sp_maneuvers")).scalars()
            assert sorted(kept) == sorted(m for m, _, _ in OLD)
    finally:
        engine.dispose()
