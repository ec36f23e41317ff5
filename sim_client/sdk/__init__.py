"""The Social Planner's client SDK: typed (every answer is the service's own model from
``wire.schemas``), synchronous and asynchronous over httpx, with the WebSocket stream as
the fast path, retries with jittered backoff for the calls the service makes idempotent,
and one error class per documented status. See docs/client.md.

>>> from sim_client.sdk import VehicleClient
>>> hdv = VehicleClient("http://127.0.0.1:8000", "hdv-4", credential)      # doctest: +SKIP
>>> hdv.report_state(time_s=0.0, x_m=20.0, y_m=4.0, heading_rad=0.0, speed_mps=26.0)
ReportAck(stored=1, ignored=0)                                             # doctest: +SKIP
"""

from sim_client.sdk.errors import (
    Conflict,
    Forbidden,
    InvalidInput,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    ServiceError,
    ServiceUnreachable,
    SlowDown,
    SPError,
    Unauthorized,
    Unavailable,
)
from sim_client.sdk.live import Dropped, LiveStream
from sim_client.sdk.relay import AsyncRelayClient, signed
from sim_client.sdk.retry import NO_RETRY, RetryPolicy
from sim_client.sdk.staff import AuditorClient, OperatorClient
from sim_client.sdk.stream import AsyncVehicleStream, VehicleStream
from sim_client.sdk.vehicle import AsyncVehicleClient, VehicleClient, state_report

__all__ = [
    "NO_RETRY",
    "AsyncRelayClient",
    "AsyncVehicleClient",
    "AsyncVehicleStream",
    "AuditorClient",
    "Conflict",
    "Dropped",
    "Forbidden",
    "InvalidInput",
    "LiveStream",
    "NotFound",
    "OperatorClient",
    "PayloadTooLarge",
    "RateLimited",
    "RetryPolicy",
    "SPError",
    "ServiceError",
    "ServiceUnreachable",
    "Unauthorized",
    "SlowDown",
    "Unavailable",
    "VehicleClient",
    "VehicleStream",
    "signed",
    "state_report",
]
