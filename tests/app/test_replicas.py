"""Two SP replicas on one PostgreSQL behind a balancer: a wall maneuver whose ticking
replica is SIGKILLed at a random tick is finished by the other, with the same pair and
t^l as an undisturbed run when no tick came late (within one sampling period when the
takeover's tick did), every tick stored once and assessed once, the ledger clean."""

from __future__ import annotations

import math
import random
import re
import secrets
import threading
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine

from app.cluster import Replicas
from db.schema import upgrade_to_head
from ledger.service import Ledger
from planner.compliance import ControllerMode
from sim.scenario import load_scenario
from sim_client.runner import Service, WallStats, play_wall
from sim_client.sdk.stream import VehicleStream
from tests.app.conftest import OPERATOR, register, report
from tests.databases import postgres_schema
from wire.clock import road_time_s
from wire.schemas import PushedAdvice, PushedEnded

pytestmark = pytest.mark.slow
ATTEMPTS = 3
"""Real time on shared cores: a run in which a vehicle's reports fell 3 Delta behind (the
SP then ends the maneuver, as on a road) says nothing of the takeover, and is played
again (the killed replica started again first), at most this often."""


def holder(cluster: Replicas, maneuver_id: str) -> int | None:
    """The replica whose /metrics show the maneuver's lease."""
    pattern = re.compile(rf'^sp_lease\{{maneuver_id="{re.escape(maneuver_id)}"\}} 1', re.M)
    for replica in cluster.replicas:
        try:
            if pattern.search(cluster.metrics(replica.index)):
                return replica.index
        except OSError:
            continue
        except Exception:  # noqa: BLE001 - a replica going down answers nothing
            continue
    return None


def kill_the_ticking_one(
    cluster: Replicas, service: Service, maneuver_id: str, at_k: int, killed: list[int]
) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            maneuver = service.operator.maneuver(maneuver_id)
        except Exception:  # noqa: BLE001 - not requested yet
            time.sleep(0.02)
            continue
        index = holder(cluster, maneuver_id)
        if maneuver.next_k >= at_k and index is not None:
            cluster.kill(index)
            killed.append(index)
            return
        time.sleep(0.02)


def test_a_replica_killed_mid_maneuver_costs_no_tick(tmp_path: Path) -> None:
    paper = load_scenario()
    with postgres_schema() as url:
        upgrade_to_head(url)
        operator, auditor = secrets.token_urlsafe(24), secrets.token_urlsafe(24)
        env = {
            "CCC_ENVIRONMENT": "production",
            "CCC_OPERATOR_TOKEN": operator,
            "CCC_AUDITOR_TOKEN": auditor,
            "CCC_MIGRATE_ON_START": "false",
        }
        with Replicas(2, url, env, tmp_path, restart=False) as cluster:
            with Service.connect(cluster.url, operator, auditor) as service:
                for attempt in range(ATTEMPTS):  # the undisturbed run, played to its end
                    calm_stats = WallStats()
                    calm = play_wall(
                        service, paper, ControllerMode.BOTH, f"calm-{attempt}", stats=calm_stats
                    )
                    if calm_stats.ended_reason is None:
                        break
                for attempt in range(ATTEMPTS):
                    fault_id = f"fault-{attempt}"
                    at_k = random.Random().randint(2, 12)
                    killed: list[int] = []
                    killer = threading.Thread(
                        target=kill_the_ticking_one,
                        args=(cluster, service, fault_id, at_k, killed),
                        daemon=True,
                    )
                    killer.start()
                    stats = WallStats()
                    fault = play_wall(service, paper, ControllerMode.BOTH, fault_id, stats=stats)
                    killer.join(5)
                    assert killed, "the ticking replica was never seen"
                    if stats.ended_reason is None:
                        break
                    cluster.restart(killed[0])
                ticks = list(service.operator.all_ticks(fault_id))
                assessed = service.auditor.period_assessments(fault_id, limit=1000).items
        ledger = Ledger(create_engine(url))
        totals = ledger.totals()
        verified = ledger.verify().clean
        ledger.engine.dispose()
    assert calm_stats.ended_reason is None, calm_stats
    assert stats.ended_reason is None, (at_k, stats)
    assert fault.summary()["merging_pair"] == calm.summary()["merging_pair"], at_k
    assert fault.last.t_lateral_s is not None and calm.last.t_lateral_s is not None
    # late: a tick that reached the vehicles after its period, or one that predicted a
    # vehicle whose report was not stored in time (its notes say so; test_wall_clock's
    # "nothing late" is the same)
    late = stats.late_ticks + calm_stats.late_ticks
    late += sum(1 for r in (*fault.records, *calm.records) if r.notes)
    if late == 0 and stats.dropped_reports == 0 and calm_stats.dropped_reports == 0:
        assert fault.last.t_lateral_s == pytest.approx(calm.last.t_lateral_s, abs=1e-6), at_k
    else:  # a tick came late (the takeover's, or one on a busy machine): the vehicles
        # followed older references for a period each time
        delta = paper.maneuver.sampling_period_s
        gap = abs(fault.last.t_lateral_s - calm.last.t_lateral_s)
        assert gap <= max(1, late) * delta + 1e-6, (at_k, late)
    # no tick lost: 0..n-1 stored once each; none assessed twice: one row per (driver, k)
    assert [t.k for t in ticks] == list(range(len(ticks)))
    keys = [(a.vehicle_id, a.k) for a in assessed]
    assert len(keys) == len(set(keys))
    # the ledger charged exactly the drivers each tick measured (a driver out of S(t) at a
    # tick, its reports late around the takeover, is measured and charged at neither)
    humans = {v.id for v in paper.fast_lane if v.kind == "HDV"}
    measured = {
        t.k: humans & set(t.record.assessment.agents)
        for t in ticks
        if t.record.assessment is not None and humans & set(t.record.assessment.agents)
    }
    charged: dict[int, set[str]] = {}
    for a in assessed:
        charged.setdefault(a.k, set()).add(a.vehicle_id)
    assert charged == measured
    assert len(measured) >= len(ticks) // 2  # the drivers were measured along the maneuver
    # the ledger: its journal verified, and not a token created or lost
    assert fault.summary()["ledger_verified"] is True and verified
    assert totals["debits_posted_tokens"] == totals["credits_posted_tokens"]
    assert totals["debits_pending_tokens"] == totals["credits_pending_tokens"]
    for vid, tokens in fault.tokens.items():
        assert tokens["forfeited"] + tokens["refunded"] == tokens["committed"], vid


def test_a_push_reaches_a_stream_on_another_replica(tmp_path: Path) -> None:
    """h1's stream is on replica 1; C asks replica 0, which ticks t_0 in the request: the
    advice of k = 0, and the end when the vehicles fall silent, cross by NOTIFY."""
    with postgres_schema() as url:
        upgrade_to_head(url)
        env = {
            "CCC_ENVIRONMENT": "production",
            "CCC_OPERATOR_TOKEN": OPERATOR["Authorization"].removeprefix("Bearer "),
            "CCC_AUDITOR_TOKEN": "auditor-secret-for-the-tests-01234567890",
            "CCC_MIGRATE_ON_START": "false",
        }
        with Replicas(2, url, env, tmp_path, restart=False) as cluster:
            zero, one = (httpx.Client(base_url=r.url) for r in cluster.replicas)
            tokens = {
                "C": register(zero, "C", "CAV", desired_speed_mps=30.0),  # type: ignore[arg-type]
                "U": register(zero, "U", "obstacle"),  # type: ignore[arg-type]
                "h1": register(zero, "h1", "HDV", proclivity=0.5),  # type: ignore[arg-type]
            }
            credential = tokens["h1"]["Authorization"].removeprefix("Bearer ")
            with VehicleStream(cluster.replicas[1].url, "h1", credential) as h1:
                t0 = math.floor(road_time_s() / 0.1) * 0.1
                for vid, state in (
                    ("C", report(t0, 30.0, 0.0, 23.0)),
                    ("U", report(t0, 80.0, 0.0, 22.0)),
                    ("h1", report(t0, 20.0, 4.0, 26.0)),
                ):
                    r = one.post(f"/v1/vehicles/{vid}/reports", json=state, headers=tokens[vid])
                    assert r.status_code == 200, r.text
                r = zero.post(
                    "/v1/maneuvers",
                    json={"maneuver_id": "m1", "obstacle_id": "U", "clock": "wall"},
                    headers=tokens["C"],
                )
                assert r.status_code == 201, r.text
                frames = [h1.pushed(timeout_s=5.0)]
                while not isinstance(frames[-1], PushedEnded | None) and len(frames) < 20:
                    frames.append(h1.pushed(timeout_s=5.0))
            relayed = cluster.metrics(1)
            zero.close()
            one.close()
    first = frames[0]
    assert isinstance(first, PushedAdvice) and first.k == 0 and first.station_id == "h1"
    assert isinstance(frames[-1], PushedEnded) and frames[-1].reason.startswith("lost")
    received = re.search(
        r'^sp_relay_notifications_total\{direction="received"\} ([0-9.]+)', relayed, re.M
    )
    assert received is not None and float(received.group(1)) >= 1


def test_a_replica_killed_just_before_the_stop_is_not_started_again(tmp_path: Path) -> None:
    """The supervisor starts a killed replica again, but not once the cluster is stopping:
    after ``stop`` no replica process is left running."""
    with postgres_schema() as url:
        upgrade_to_head(url)
        env = {"CCC_MIGRATE_ON_START": "false", "CCC_WARM_UP_ON_START": "false"}
        cluster = Replicas(2, url, env, tmp_path).start()
        first = cluster.replicas[0].process
        cluster.kill(0)  # the supervisor would start it again within its period
        cluster.stop()
        assert not cluster.supervising  # ended with the stop: nothing can start it later
        assert first is not None and first.poll() is not None
        for replica in cluster.replicas:
            assert replica.process is not None and replica.process.poll() is not None
            assert replica.starts == 1, replica.index
