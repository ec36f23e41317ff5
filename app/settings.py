"""Service settings, from the environment (prefix ``CCC_``) with safe defaults.

``DATABASE_URL`` (no prefix) overrides the database; the default is an SQLite file.
Outside ``environment = "development"`` the staff tokens must be real secrets: at least
32 characters, different from each other, no placeholder in any case, and random-looking
(``random_looking``).
"""

from __future__ import annotations

import math
from collections import Counter
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from sim.scenario import PAPER_SCENARIO

PLACEHOLDER = "change-me"
MIN_TOKEN_LENGTH = 32
MIN_TOKEN_BITS = 90
"""The least a staff token's characters must carry by their frequencies (length times
their Shannon entropy): 32 random hex digits (128 bits) never gave less than 96 in 20,000
draws; 40 times ``a`` gives 0, ``ab`` twenty times 40."""


def random_looking(token: str) -> bool:
    """Whether a token could be a random secret: its characters' frequencies carry at
    least ``MIN_TOKEN_BITS``, and it is no shorter string repeated. A heuristic against
    mistakes (a test value, a pattern), not a proof of randomness."""
    n = len(token)
    counts = Counter(token)
    bits = -sum(c * math.log2(c / n) for c in counts.values())
    periodic = any(
        all(token[i] == token[i + p] for i in range(n - p)) for p in range(1, n // 2 + 1)
    )
    return bits >= MIN_TOKEN_BITS and not periodic


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CCC_", extra="ignore")

    environment: Literal["development", "test", "production"] = "development"
    database_url: str = Field(
        default="sqlite:///social-planner.sqlite3",
        validation_alias=AliasChoices("DATABASE_URL", "CCC_DATABASE_URL"),
    )
    scenario_path: Path = PAPER_SCENARIO
    """Planner and controller parameters (the vehicles of the file are not used)."""
    operator_token: SecretStr = SecretStr(f"{PLACEHOLDER}-operator")
    auditor_token: SecretStr = SecretStr(f"{PLACEHOLDER}-auditor")
    ledger_signing_key: SecretStr | None = None
    """The Ed25519 key that signs the ledger's checkpoints (``CCC_LEDGER_SIGNING_KEY``, 64
    hex digits; ``ledger.checkpoints.generate_signing_key()`` makes one). Unset: the
    checkpoint routes answer 503; malformed: the service does not start."""
    credential_lifetime_s: float = Field(default=24 * 3600.0, gt=0)
    max_page_size: int = Field(default=500, ge=1, le=1000)
    max_body_bytes: int = Field(default=2_000_000, ge=1024)
    """Largest request body, counted as it streams in (413 past it)."""
    fast_reports: bool = True
    """REST state reports that are nothing unusual answered by ``app.api.fast_reports``
    (the same answers as the route's, with less of the event loop)."""
    migrate_on_start: bool = True
    """Upgrade the database to the newest migration at start."""
    warm_up_on_start: bool = True
    """Compile and run every solver once before /readyz says ready."""

    # -- the database -------------------------------------------------------------------
    db_pool_size: int = Field(default=20, ge=1, le=200)
    """Connections; the worker threads are as many, so no thread waits for one."""
    db_pool_timeout_s: float = Field(default=5.0, gt=0)
    """A request that waits longer for a connection gets 503 with Retry-After."""
    db_lock_timeout_ms: int = Field(default=2000, ge=0)
    """PostgreSQL: a lock not granted in this time fails the statement (then retried)."""
    db_statement_timeout_ms: int = Field(default=10_000, ge=0)
    """PostgreSQL: a statement running longer is cancelled (503)."""
    sqlite_synchronous: Literal["full", "normal"] = "full"
    """SQLite: ``full`` syncs every commit to disk; ``normal`` (a scratch database, such as
    a co-simulation's) syncs at checkpoints only: a commit survives a crash of any
    process, the last ones may be lost in a power cut."""

    # -- what the SP believes -----------------------------------------------------------
    clock_rate_max: float = Field(default=50.0, ge=1.0)
    """How much faster than the server's clock a vehicle's clock may run (a simulation may
    play faster than real time): a report may be at most ``clock_jump_max_s`` plus this
    rate times the server time elapsed ahead of the vehicle's previous one."""
    clock_jump_max_s: float = Field(default=10.0, gt=0)
    first_report_window_s: float = Field(default=30.0, gt=0)
    """A vehicle's first report (or its first after a reset) must lie this close to the
    road's clock (the newest report of the other vehicles, carried to now)."""
    measurement_window_periods: float = Field(default=3.0, gt=0)
    """A report farther than this many sampling periods from t_k does not measure the
    vehicle at t_k: a human driver is then non-compliant (M_i = 0), never compliant."""
    history_spacing_s: float = Field(default=0.025, gt=0)
    """At most one stored report per vehicle per this much of its clock (a quarter of the
    paper's 0.1 s sampling period)."""
    observation_sigma_floor_m: float = Field(default=0.01, gt=0)
    """The smallest position uncertainty a CAV's observation is believed to have (with the
    paper's e_max = 0.2 the sensors must resolve centimetres to measure anyone fairly)."""
    self_report_sigma_m: float = Field(default=0.5, gt=0)
    """The position uncertainty of a vehicle's own report (GNSS class)."""
    corroborate_requests: bool = True
    """A maneuver that charges drivers on their own trips, or in a period any CAV may use,
    starts only where another observer corroborates C's position (periods opened for one
    CAV are the operator's word for where it is)."""
    sensor_range_m: float = Field(default=150.0, gt=0, le=5000.0)
    """How far a CAV's sensors see: an observation of a vehicle farther from the observer
    (by the observer's own credible position) does not count (a roadside unit's range is
    its registration's)."""

    # -- bounds on what one vehicle may start -------------------------------------------
    max_active_maneuvers_per_cav: int = Field(default=1, ge=1, le=100)
    maneuver_idle_timeout_s: float = Field(default=30.0, gt=0)
    """A maneuver not ticked for this long (server time) is ended as abandoned."""
    vehicle_requests_per_s: float = Field(default=40.0, gt=0)
    """Lane-change and tick requests per vehicle (over REST and its streams together)."""
    ws_messages_per_s: float = Field(default=50.0, gt=0)
    """Per vehicle, over all its streams: a 10 Hz vehicle sends a report, a tick and an
    advice request."""
    ws_burst: float = Field(default=100.0, ge=1)
    ws_max_message_bytes: int = Field(default=65_536, ge=1024)
    max_streams_per_vehicle: int = Field(default=2, ge=1, le=16)
    max_streams: int = Field(default=10_000, ge=1, le=1_000_000)
    """WebSocket streams open at once in a process, by all vehicles."""
    credential_recheck_s: float = Field(default=2.0, gt=0)
    """An open stream re-checks its credential this often (rotated or expired: 4401)."""
    max_waits_per_vehicle: int = Field(default=4, ge=1, le=64)
    """Long polls and event streams (SSE) one vehicle may hold at once in a process."""
    max_waits: int = Field(default=2_000, ge=1, le=100_000)
    """Long polls and event streams held at once in a process, by all vehicles."""
    period_expiry_scan_s: float = Field(default=1.0, gt=0)
    """How often the service expires the periods (and pending transfers) past their
    deadline, ends idle maneuvers and seals the ledger's journal."""

    # -- the SP's clock -----------------------------------------------------------------
    default_clock: Literal["stepped", "wall"] = "stepped"
    """The clock of a maneuver whose request names none: ``stepped`` (its CAV asks for
    each t_k) or ``wall`` (the SP ticks at t_0 + k Delta on the road's clock, ``wire.clock``)."""
    report_grace_s: float = Field(default=0.05, ge=0)
    """A wall tick for t_k starts this long after t_k, so that the reports generated at
    t_k are in (their flight time: ETSI asks 100 ms at most of a CAM's latency); its
    lateness is counted from then."""
    lost_after_periods: float = Field(default=3.0, gt=0)
    """A participant silent for longer than this many sampling periods at a wall tick is
    lost: the maneuver ends (C keeps its lane) and every participant is told why."""
    wall_clock_skew_max_s: float = Field(default=1.0, gt=0)
    """A wall maneuver starts only when C's latest report lies this close to the road's
    clock now (a vehicle on another clock could never be ticked on time)."""
    tick_concurrency: int = Field(default=8, ge=1, le=64)
    """Wall ticks of different maneuvers run at once in worker threads (their solves
    share the process's cores; IPOPT solves one at a time)."""

    report_batch_wait_s: float = Field(default=0.002, ge=0, le=0.1)
    """How long the first report of a batch waits for others to join it (``app.reports``;
    0: each batch is what has arrived by the time the writer is free)."""
    report_queue_delay_s: float = Field(default=0.02, gt=0, le=10)
    """The report writer's target: the oldest report not yet stored waits at most this long
    before the writer calls its queue standing (``app.reports``)."""
    report_shed_interval_s: float = Field(default=0.03, gt=0, le=10)
    """How long the queue must stand above the target before the writer refuses arrivals
    (CoDel's interval, ``app.reports``)."""
    report_retry_after_s: float = Field(default=0.15, gt=0, le=60)
    """How long a vehicle told to slow down (its report dropped under load) waits before
    its next report: under the lost bound (``lost_after_periods`` Delta, 0.3 s), or a
    participant told to wait would be lost from its wall maneuver for obeying. A burst
    (a replica's streams all reconnecting to another) sheds one report per vehicle."""

    # -- replicas (PostgreSQL) ----------------------------------------------------------
    replica_id: str = Field(default="", max_length=64)
    """This replica's name in logs, /metrics and the pushes it publishes (default: the
    host name and process id)."""
    lease_depose_after_s: float = Field(default=2.0, gt=0)
    """A wall maneuver due whose lease holder has not moved it on for this long is taken
    from it: the holder's lease session is ended (a replica that hangs without dying,
    e.g. stopped, or cut off from the database on one side only)."""
    clock_skew_max_s: float = Field(default=0.1, gt=0, le=10)
    """How far this replica's clock may be off the database's (``app.agreed_clock``):
    past it, beyond the reading's uncertainty, the replica holds no lease, starts no wall
    maneuver and is not ready (/readyz) until it is back within. The wall clock's t_k and
    the leases' deadlines are the database's clock whatever this is."""

    @model_validator(mode="after")
    def _a_signing_key_that_loads(self) -> Settings:
        if self.ledger_signing_key is not None:
            value = self.ledger_signing_key.get_secret_value().strip()
            if len(value) != 64 or any(c not in "0123456789abcdefABCDEF" for c in value):
                raise ValueError(
                    "ledger_signing_key must be a 32-byte Ed25519 key as 64 hex digits; "
                    "set CCC_LEDGER_SIGNING_KEY"
                )
        return self

    @model_validator(mode="after")
    def _real_secrets_outside_development(self) -> Settings:
        for name in ("operator_token", "auditor_token"):
            if not getattr(self, name).get_secret_value().strip():
                raise ValueError(f"{name} is empty; set CCC_{name.upper()}")
        if self.environment == "development":
            return self
        tokens = {
            name: getattr(self, name).get_secret_value()
            for name in ("operator_token", "auditor_token")
        }
        for name, token in tokens.items():
            if PLACEHOLDER in token.lower():
                raise ValueError(f"{name} is a placeholder; set CCC_{name.upper()}")
            if len(token.strip()) < MIN_TOKEN_LENGTH or token != token.strip():
                raise ValueError(
                    f"{name} must be at least {MIN_TOKEN_LENGTH} characters without "
                    "surrounding spaces"
                )
            if not random_looking(token):
                raise ValueError(
                    f"{name} is too regular to be a secret (a repeated pattern, or under "
                    f"{MIN_TOKEN_BITS} bits by its characters' frequencies); make one with "
                    "python -c 'import secrets; print(secrets.token_urlsafe(32))'"
                )
        if tokens["operator_token"] == tokens["auditor_token"]:
            raise ValueError("the operator and auditor tokens must differ")
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
