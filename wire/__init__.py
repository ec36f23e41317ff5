"""The wire contract of the Social Planner: every request and response body of its REST
and WebSocket API as pydantic models, and the limits they state.

It is its own package so that both sides of the wire share one definition: the service
(``app``) validates and publishes these models, and the client SDK (``sim_client.sdk``)
returns them, typed, without importing the service. It imports only pydantic and the
planner's tick record (``planner.record``), which it publishes as it is defined.
"""

from wire.limits import ID_REGEX, MAX_BATCH_REPORTS, STATION_TYPES

__all__ = ["ID_REGEX", "MAX_BATCH_REPORTS", "STATION_TYPES"]
