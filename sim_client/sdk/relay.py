"""A relay's client: many vehicles' reports in one request (``POST /v1/relay/reports``).

A roadside unit (a station of type RSU, with a credential of its own), or a simulator
playing a whole road, sends what the vehicles in its range reported: each report as the
JSON text its vehicle signed with its report key (``signed``, done by the vehicle; the
relay never holds a vehicle's credential or key). A batch over the service's limit is
sent as several requests.

>>> item = signed("hdv-4", report_key, state_report(1.0, 20.0))      # on the vehicle
>>> async with AsyncRelayClient(url, rsu_credential) as relay:        # doctest: +SKIP
...     ack = await relay.report([item])
...     ack.stored, ack.refused                                       # RelayAck
"""

from __future__ import annotations

from collections.abc import Sequence

import httpx

from sim_client.sdk import calls
from sim_client.sdk.core import DEFAULT_TIMEOUT_S, AsyncSession
from sim_client.sdk.retry import RetryPolicy
from wire.limits import MAX_BATCH_REPORTS
from wire.relay import RelayAck, SignedReport
from wire.schemas import ReportCreate
from wire.signing import report_mac


def signed(station_id: str, report_key: str, report: ReportCreate) -> SignedReport:
    """The vehicle's report as its JSON text with the vehicle's MAC: what a relay carries."""
    text = report.model_dump_json()
    return SignedReport(
        station_id=station_id, report=text, mac=report_mac(report_key, station_id, text)
    )


class AsyncRelayClient:
    def __init__(
        self,
        base_url: str,
        relay_credential: str,
        *,
        http: httpx.AsyncClient | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.session = AsyncSession(
            base_url,
            relay_credential,
            http=http,
            transport=transport,
            timeout_s=timeout_s,
            retry=retry,
        )

    async def report(self, items: Sequence[SignedReport]) -> RelayAck:
        """Every report of ``items`` (in requests of at most the service's batch limit),
        one answer for all."""
        acks = [
            await self.session.run(calls.relay_reports(items[i : i + MAX_BATCH_REPORTS]))
            for i in range(0, len(items), MAX_BATCH_REPORTS)
        ]
        return RelayAck(
            stored=sum(a.stored for a in acks),
            ignored=sum(a.ignored for a in acks),
            refused=[r for a in acks for r in a.refused],
        )

    async def aclose(self) -> None:
        await self.session.close()

    async def __aenter__(self) -> AsyncRelayClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()
