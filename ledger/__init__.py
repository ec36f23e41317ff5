"""The token ledger behind the refundable toll (see docs/ledger.md): money only.

Start with ``ledger.service``: ``create_ledger(url)`` or ``Ledger(engine)``.
"""
