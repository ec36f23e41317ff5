"""The client SDK: typed answers (the service's own models), typed errors, retries only
where the service makes a call idempotent, the async variant, and a run that stops early
closing its period."""

import asyncio
import random
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from planner.compliance import ControllerMode
from sim.scenario import Scenario
from sim_client.runner import Service, play
from sim_client.sdk import (
    AsyncVehicleClient,
    Conflict,
    Forbidden,
    NotFound,
    OperatorClient,
    RetryPolicy,
    ServiceUnreachable,
    Unauthorized,
    Unavailable,
    VehicleClient,
    state_report,
)
from wire.schemas import CredentialRead, ReportAck, TickRead, WalletRead

OPERATOR, AUDITOR = (
    "operator-token-for-the-sdk-tests-0123456",
    "auditor-token-for-the-sdk-tests-01234567",
)
URL = "http://testserver"
QUICK = RetryPolicy(attempts=4, base_delay_s=0.0, max_delay_s=0.0)


def settings(tmp_path: Path) -> Settings:
    return Settings(
        environment="test",
        database_url=f"sqlite:///{tmp_path / 'sp.sqlite3'}",
        operator_token=OPERATOR,
        auditor_token=AUDITOR,
    )


@pytest.fixture
def http(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(settings(tmp_path))) as client:
        yield client


def test_answers_are_the_services_models(http: TestClient) -> None:
    operator = OperatorClient(URL, OPERATOR, http=http)
    issued = operator.register("hdv-4", "HDV", proclivity=0.3)
    assert isinstance(issued, CredentialRead) and issued.station_id == "hdv-4"
    hdv = VehicleClient(URL, "hdv-4", issued.credential, http=http)
    report = state_report(0.0, 20.0, 4.0, 0.0, 26.0, acceleration_mps2=-0.5)
    assert hdv.report(report) == ReportAck(stored=1, ignored=0)
    assert hdv.report(report) == ReportAck(stored=0, ignored=1)  # a replay is stale
    batch = [state_report(t, 20.0 + 26.0 * t, 4.0, 0.0, 26.0) for t in (0.1, 0.2)]
    assert hdv.report(batch) == ReportAck(stored=2, ignored=0)
    wallet = hdv.wallet()
    assert isinstance(wallet, WalletRead) and wallet.available_tokens == 0
    operator.top_up("hdv-4", 50, "hdv-4-topup-1")
    operator.top_up("hdv-4", 50, "hdv-4-topup-1")  # the same id: the same transfer
    assert hdv.wallet().available_tokens == 50


def test_errors_are_typed(http: TestClient) -> None:
    operator = OperatorClient(URL, OPERATOR, http=http)
    c = VehicleClient(URL, "C", operator.register("C", "CAV").credential, http=http)
    operator.register("U", "obstacle")
    with pytest.raises(Unauthorized):
        VehicleClient(URL, "C", "not-a-credential", http=http).wallet()
    with pytest.raises(Forbidden):
        VehicleClient(URL, "U", c.credential, http=http).wallet()
    with pytest.raises(NotFound):
        operator.period("no-such-period")
    with pytest.raises(Conflict) as refused:
        operator.register("C", "CAV")  # registered already
    assert refused.value.status == 409 and "C" in refused.value.detail
    with pytest.raises(Forbidden):
        OperatorClient(URL, AUDITOR, http=http).top_up("C", 1, "t-1")


class Flaky:
    """A transport that fails the first ``failures`` requests, then answers 200."""

    def __init__(self, failures: int, failure: Exception | int, body: object = None) -> None:
        self.failures, self.failure, self.calls = failures, failure, 0
        self.body = body if body is not None else {"stored": 1, "ignored": 0}

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.calls += 1
        if self.calls <= self.failures:
            if isinstance(self.failure, Exception):
                raise self.failure
            return httpx.Response(self.failure, json={"detail": "busy"})
        return httpx.Response(200, json=self.body)


def vehicle_on(transport: Flaky) -> VehicleClient:
    return VehicleClient(URL, "v", "cred", transport=httpx.MockTransport(transport), retry=QUICK)


def test_idempotent_calls_are_retried_after_503_and_broken_connections() -> None:
    for failure in (503, httpx.ReadTimeout("slow"), httpx.RemoteProtocolError("cut")):
        flaky = Flaky(2, failure)
        assert vehicle_on(flaky).report(state_report(0.0, 0.0, 0.0, 0.0, 20.0)).stored == 1
        assert flaky.calls == 3
    gone = Flaky(10, 503)
    with pytest.raises(Unavailable):
        vehicle_on(gone).report(state_report(0.0, 0.0, 0.0, 0.0, 20.0))
    assert gone.calls == QUICK.attempts  # bounded


def test_calls_that_are_not_idempotent_are_not_retried() -> None:
    flaky = Flaky(1, 503)
    with pytest.raises(Unavailable):
        vehicle_on(flaky).request_lane_change("m-1", "U")
    assert flaky.calls == 1
    timeout = Flaky(1, httpx.ReadTimeout("slow"))
    with pytest.raises(ServiceUnreachable):
        vehicle_on(timeout).request_lane_change("m-1", "U")
    assert timeout.calls == 1
    # a connection never opened sent nothing: safe to try again, whatever the call
    issued = {
        "station_id": "v",
        "station_type": "CAV",
        "credential": "c",
        "expires_at_us": 1,
        "report_key": "0" * 64,
    }
    refused = Flaky(1, httpx.ConnectError("refused"), issued)
    operator = OperatorClient(URL, "t", transport=httpx.MockTransport(refused), retry=QUICK)
    assert operator.register("v", "CAV").credential == "c"
    assert refused.calls == 2


def test_backoff_is_jittered_bounded_and_honours_retry_after() -> None:
    policy = RetryPolicy(attempts=5, base_delay_s=0.1, max_delay_s=1.0, rng=random.Random(3))
    delays = [policy.delay_s(n) for n in range(5) for _ in range(50)]
    assert all(0.0 <= d <= 1.0 for d in delays) and len(set(delays)) > 200  # jittered
    assert max(policy.delay_s(0) for _ in range(100)) <= 0.1  # the first ceiling
    assert policy.delay_s(0, retry_after_s=0.7) >= 0.7
    assert policy.delay_s(0, retry_after_s=30.0) <= 1.0  # capped


def test_the_async_client(tmp_path: Path) -> None:
    app = create_app(settings(tmp_path))

    async def scenario() -> None:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url=URL) as http:
                operator = await http.post(
                    "/v1/vehicles",
                    json={"station_id": "C", "station_type": "CAV"},
                    headers={"Authorization": f"Bearer {OPERATOR}"},
                )
                credential = operator.json()["credential"]
                async with AsyncVehicleClient(URL, "C", credential, http=http) as c:
                    ack = await c.report(state_report(0.0, 30.0, 0.0, 0.0, 23.0))
                    assert ack == ReportAck(stored=1, ignored=0)
                    assert (await c.wallet()).available_tokens == 0
                    with pytest.raises(NotFound):
                        await c.tick("no-such-maneuver", 0.0)

    asyncio.run(scenario())


def test_a_run_stopped_early_closes_its_period(http: TestClient, paper: Scenario) -> None:
    service = Service.connect(URL, OPERATOR, AUDITOR, http=http)

    def interrupt(k: int) -> None:
        if k == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        play(service, paper, ControllerMode.BOTH, "stopped", progress=interrupt)
    period = service.auditor.period("stopped")
    assert period.status == "closed"
    for driver in ("1", "4"):
        wallet = service.auditor.wallet(driver)
        assert wallet.debits_pending_tokens == 0  # no toll left committed
        assert wallet.available_tokens == 100 - next(
            t.charged_tokens for t in period.tolls if t.vehicle_id == driver
        )
    assert service.auditor.verify().clean


@pytest.mark.slow  # a whole closed loop through the app
def test_ticks_decode_into_the_tick_record(http: TestClient, paper: Scenario) -> None:
    service = Service.connect(URL, OPERATOR, AUDITOR, http=http)
    result = play(
        service,
        paper.with_values({"maneuver.maneuver_time_max_s": 0.5}),
        ControllerMode.BOTH,
        "short",
    )
    ticks = list(service.auditor.all_ticks("short"))
    assert all(isinstance(t, TickRead) for t in ticks)
    assert [t.record for t in ticks] == result.records  # the same records as the run's


@pytest.mark.slow
def test_the_stream_helpers_against_a_server() -> None:
    from sim_client.embedded import embedded_server
    from sim_client.sdk import AsyncVehicleStream, InvalidInput, VehicleStream

    with embedded_server() as server, OperatorClient(server.url, server.operator_token) as op:
        credential = op.register("C", "CAV").credential
        op.register("U", "obstacle")
        first = state_report(0.0, 30.0, 0.0, 0.0, 23.0)
        with VehicleStream(server.url, "C", credential) as stream:
            assert stream.report(first) == ReportAck(stored=1, ignored=0)
            assert stream.report(first) == ReportAck(stored=0, ignored=1)
            with pytest.raises(NotFound):
                stream.tick("no-such-maneuver", 0.0)
            with pytest.raises(InvalidInput) as invalid:
                stream.tick("not an id!", 0.0)
            assert "maneuver_id: " in invalid.value.detail  # the REST answers' loc: msg
            assert stream.report(state_report(0.1, 32.3, 0.0, 0.0, 23.0)).stored == 1
        with pytest.raises(Unauthorized), VehicleStream(server.url, "C", "wrong") as refused:
            refused.report(first)
        with pytest.raises(Forbidden), VehicleStream(server.url, "U", credential) as other:
            other.report(first)

        async def asynchronous() -> ReportAck:
            async with AsyncVehicleStream(server.url, "C", credential) as stream:
                return await stream.report(state_report(0.2, 34.6, 0.0, 0.0, 23.0))

        assert asyncio.run(asynchronous()) == ReportAck(stored=1, ignored=0)


def test_a_slow_down_frame_is_raised_with_its_back_off() -> None:
    """The service's ``slow_down`` (wire.schemas.WsSlowDown) becomes ``SlowDown``, a 503
    with the back-off the stream then waits out before its next message."""
    from sim_client.sdk import SlowDown, Unavailable
    from sim_client.sdk.stream import answer_of
    from wire.schemas import WsSlowDown

    frame = WsSlowDown(retry_after_s=0.5, detail="the service is busy").model_dump_json()
    with pytest.raises(SlowDown) as raised:
        answer_of(frame, ReportAck, "report of h1")
    assert isinstance(raised.value, Unavailable) and raised.value.status == 503
    assert raised.value.retry_after_s == 0.5


def test_the_sdk_never_reuses_a_connection_the_service_may_be_closing() -> None:
    """Idle connections expire on the client's side before the service's keep-alive ends
    them: a request sent as the service closes its connection fails with no answer, and a
    registration (not idempotent) cannot be retried."""
    from sim_client.cli import SERVE_LIMITS
    from sim_client.sdk.core import KEEPALIVE_EXPIRY_S, AsyncSession, SyncSession

    assert KEEPALIVE_EXPIRY_S < SERVE_LIMITS["timeout_keep_alive"]
    sync = SyncSession("http://127.0.0.1:9", "token")
    pool = sync.http._transport._pool  # type: ignore[attr-defined]  # noqa: SLF001
    assert pool._keepalive_expiry == KEEPALIVE_EXPIRY_S  # noqa: SLF001
    sync.close()
    session = AsyncSession("http://127.0.0.1:9", "token")
    pool = session.http._transport._pool  # type: ignore[attr-defined]  # noqa: SLF001
    assert pool._keepalive_expiry == KEEPALIVE_EXPIRY_S  # noqa: SLF001
    asyncio.run(session.http.aclose())
