"""The token ledger behind the refundable toll (see docs/ledger.md).

Start with ``ledger.service``: ``create_ledger(url)`` or ``Ledger(engine)``.
"""

from ledger import registry as _registry  # noqa: E402, F401  (its tables join the metadata)
