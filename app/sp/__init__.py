"""The Social Planner's flows, the only door the routes use.

``SocialPlanner`` holds one object per responsibility: ``credentials`` (vehicles and
their bearer credentials), ``accounts`` (wallets, top-ups, linked batches of transfers,
driving periods), ``audit`` (signed checkpoints and verification), ``maneuvers``
(a CAV's lane change, tick by tick, and its assessments in the ledger), ``views`` (what
vehicles, operators and auditors read) and ``parameters`` (the scenario's parameters with
the operator's overrides). They decide with ``planner``, remember with ``registry`` and
``ledger``, and hold no math and no SQL. ``learning`` (each driver's response, learned
at each maneuver's end) is the one ``maneuvers`` learns with.

The ledger and the registry share one engine: a flow that changes both (a tick and its
assessment; a period's binding and its opening) is one transaction (``db.unit``).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from app.settings import Settings
from app.sp.accounts import Accounts
from app.sp.audit import Audit, signing_key_of
from app.sp.credentials import Credentials, IssuedCredential
from app.sp.maneuvers import Maneuvers, Runtime
from app.sp.observers import Standing
from app.sp.parameters import Parameters
from app.sp.views import Views
from ledger.service import Ledger
from registry import Registry
from sim.scenario import Scenario


class SocialPlanner:
    def __init__(
        self,
        ledger: Ledger,
        registry: Registry,
        scenario: Scenario,
        settings: Settings | None = None,
        clock: Callable[[], float] = time.time,
        runtime: Runtime | None = None,
    ) -> None:
        if ledger.engine is not registry.engine:  # a flow's unit of work spans both
            raise ValueError("the ledger and the registry must share one database engine")
        settings = settings or Settings()
        self.ledger, self.registry, self.settings = ledger, registry, settings
        self.parameters = Parameters(scenario, registry)
        self.credentials = Credentials(ledger, registry, clock)
        self.maneuvers = Maneuvers(ledger, registry, self.parameters, settings, clock, runtime)
        self.learning = self.maneuvers.learning
        self.accounts = Accounts(ledger, registry, self.parameters, self.maneuvers)
        self.views = Views(ledger, registry, self.parameters)
        self.observers = Standing(registry, self.maneuvers.verdicts)
        key = settings.ledger_signing_key
        self.audit = Audit(ledger, signing_key_of(None if key is None else key.get_secret_value()))


__all__ = ["IssuedCredential", "Runtime", "SocialPlanner"]
