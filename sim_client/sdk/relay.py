"""A relay's client: many vehicles' reports in one request (``POST /v1/relay/reports``).

A roadside unit, or a simulator playing a whole road, sends what the vehicles in its range
reported, each report with its vehicle's own credential; the operator's token opens the
route. A batch over the service's limit is sent as several requests.

>>> async with AsyncRelayClient(url, operator_token) as relay:          # doctest: +SKIP
...     ack = await relay.report([relayed("hdv-4", credential, state_report(1.0, 20.0))])
...     ack.stored, ack.refused                                       # RelayAck
"""

from __future__ import annotations

from collections.abc import Sequence

import httpx

from sim_client.sdk import calls
from sim_client.sdk.core import DEFAULT_TIMEOUT_S, AsyncSession
from sim_client.sdk.retry import RetryPolicy
from wire.limits import MAX_BATCH_REPORTS
from wire.relay import RelayAck, RelayedReport
from wire.schemas import ReportCreate


def relayed(station_id: str, credential: str, report: ReportCreate) -> RelayedReport:
    return RelayedReport(station_id=station_id, credential=credential, report=report)


class AsyncRelayClient:
    def __init__(
        self,
        base_url: str,
        operator_token: str,
        *,
        http: httpx.AsyncClient | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.session = AsyncSession(
            base_url, operator_token, http=http, transport=transport, timeout_s=timeout_s,
            retry=retry,
        )  # fmt: skip

    async def report(self, items: Sequence[RelayedReport]) -> RelayAck:
        """Every report of ``items`` (in requests of at most the service's batch limit),
        one answer for all."""
        acks = [
            await self.session.run(calls.relay_reports(items[i : i + MAX_BATCH_REPORTS]))
            for i in range(0, len(items), MAX_BATCH_REPORTS)
        ]
        return RelayAck(
            stored=sum(a.stored for a in acks), ignored=sum(a.ignored for a in acks),
            refused=[r for a in acks for r in a.refused],
        )  # fmt: skip

    async def aclose(self) -> None:
        await self.session.close()

    async def __aenter__(self) -> AsyncRelayClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()
