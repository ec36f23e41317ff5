"""The limits the wire contract states: what an id looks like, the largest report batch,
the most observations in a report, the station types (``planner.stations``, one enum).

The registry and the ledger enforce the same values on their side (``db.ids.ID_REGEX``,
``registry.MAX_BATCH_REPORTS``, ``registry.MAX_OBSERVATIONS``,
``ledger.validation.MAX_BATCH_TRANSFERS``); ``wire`` imports neither, so that a client can
depend on the contract without the service's database layer. ``tests/test_wire.py`` keeps
the two statements equal.
"""

from __future__ import annotations

from planner.stations import StationType

ID_REGEX = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""Station, maneuver, period and transfer ids: 1-64 characters, letters, digits, ``._-``."""
MAX_BATCH_REPORTS = 2000
"""The most reports one batch may carry."""
MAX_OBSERVATIONS = 32
"""The most other vehicles one report may say it observes."""
STATION_TYPES = tuple(t.value for t in StationType)
"""What a registered station may be (``planner.stations``: the registry's too)."""
MAX_BATCH_TRANSFERS = 1000
"""The most transfers one linked batch may carry (the ledger's limit)."""
MAX_VERIFY_CHECKPOINTS = 1000
"""The most checkpoints one verification request may carry (each pins every block before
it, so the newest ones are the ones that matter)."""
ACCOUNT_REGEX = rf"^(issuance|pool|wallet:{ID_REGEX[1:-1]})$"
"""The accounts an operator's transfer may name: ``issuance`` (where top-ups come from),
``pool`` (the planner's) and any vehicle's ``wallet:<station id>``; never ``escrow``,
which only the periods move."""
