"""The ledger against a simple in-memory model (hypothesis RuleBasedStateMachine).

The model keeps every wallet's available tokens, the pool, and each open
period's tolls and charges; the rules drive the real ledger and the model
side by side, and after every step every balance must agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from ledger.errors import IdempotencyConflict, InsufficientFunds, NotFound, PeriodClosed
from ledger.rules import ChargeRule
from ledger.schemas import AssessmentRow
from ledger.service import ISSUANCE, POOL, Ledger

VEHICLES = ("v0", "v1", "v2", "v3")
TRANSFER_IDS = ("t0", "t1", "t2", "t3", "t4", "t5")
PERIOD_IDS = ("p0", "p1", "p2", "p3")
EXAMPLES = 30
STEPS = 30
STATS = {"steps": 0, "assessed": 0, "closed": 0, "charged": 0}


@dataclass
class ModelPeriod:
    tolls: dict[str, int]
    charged: dict[str, int] = field(default_factory=dict)
    last_k: int = 0
    status: str = "open"


def make_machine(fresh_ledger) -> type[RuleBasedStateMachine]:
    class LedgerMachine(RuleBasedStateMachine):
        def __init__(self) -> None:
            super().__init__()
            self.ledger: Ledger = fresh_ledger()
            self.rule_ = ChargeRule()
            self.humans: dict[str, bool] = {}
            self.available: dict[str, int] = {}
            self.transfers: dict[str, tuple[str, str, str, int]] = {}
            self.periods: dict[str, ModelPeriod] = {}
            self.pool_tokens = 0
            self.issued_tokens = 0

        @initialize(
            humans=st.lists(st.booleans(), min_size=3, max_size=3),
            tolls=st.lists(st.integers(0, 50), min_size=3, max_size=3),
        )
        def seed(self, humans: list[bool], tolls: list[int]) -> None:
            """Three funded wallets (v0-v2, v3 is left for create_wallet) in an open period."""
            for vehicle_id, is_human in zip(VEHICLES, humans, strict=False):
                self.ledger.create_wallet(vehicle_id, is_human=is_human)
                self.ledger.top_up(vehicle_id, 100, transfer_id=f"seed-{vehicle_id}")
                self.humans[vehicle_id] = is_human
                self.available[vehicle_id] = 100
                self.issued_tokens += 100
            self.open_period("p0", dict(zip(VEHICLES, tolls, strict=False)))
            assert "p0" in self.periods

        @rule(vehicle_id=st.sampled_from(VEHICLES), is_human=st.booleans())
        def create_wallet(self, vehicle_id: str, is_human: bool) -> None:
            known = self.humans.get(vehicle_id)
            if known is not None and known != is_human:
                try:
                    self.ledger.create_wallet(vehicle_id, is_human=is_human)
                except IdempotencyConflict:
                    return
                raise AssertionError("wallet recreated with another kind")
            self.ledger.create_wallet(vehicle_id, is_human=is_human)
            self.humans[vehicle_id] = is_human
            self.available.setdefault(vehicle_id, 0)

        def _expect(self, transfer_id: str, body: tuple[str, str, str, int], call) -> None:
            """Run a keyed transfer; the model decides effect, replay, conflict or error."""
            debit, credit, amount = body[1], body[2], body[3]
            if transfer_id in self.transfers:
                if self.transfers[transfer_id] == body:
                    call()
                    return
                try:
                    call()
                except IdempotencyConflict:
                    return
                raise AssertionError(f"{transfer_id} reused with another body")
            missing = [v for v in (debit, credit) if v != ISSUANCE and v not in self.available]
            if missing:
                try:
                    call()
                except NotFound:
                    return
                raise AssertionError("transfer with an unknown wallet")
            if debit != ISSUANCE and self.available[debit] < amount:
                try:
                    call()
                except InsufficientFunds:
                    return
                raise AssertionError("overdraft accepted")
            call()
            self.transfers[transfer_id] = body
            if debit == ISSUANCE:
                self.issued_tokens += amount
            else:
                self.available[debit] -= amount
            self.available[credit] += amount

        @rule(
            transfer_id=st.sampled_from(TRANSFER_IDS),
            vehicle_id=st.sampled_from(VEHICLES),
            amount=st.integers(1, 200),
        )
        def top_up(self, transfer_id: str, vehicle_id: str, amount: int) -> None:
            body = ("single", ISSUANCE, vehicle_id, amount)
            self._expect(
                transfer_id, body, lambda: self.ledger.top_up(vehicle_id, amount, transfer_id)
            )

        @rule(
            transfer_id=st.sampled_from(TRANSFER_IDS),
            source=st.sampled_from(VEHICLES),
            sink=st.sampled_from(VEHICLES),
            amount=st.integers(1, 60),
        )
        def move(self, transfer_id: str, source: str, sink: str, amount: int) -> None:
            if source == sink:
                return
            body = ("single", source, sink, amount)
            self._expect(
                transfer_id,
                body,
                lambda: self.ledger.transfer(
                    transfer_id, f"wallet:{source}", f"wallet:{sink}", amount
                ),
            )

        @rule(
            period_id=st.sampled_from(PERIOD_IDS),
            tolls=st.dictionaries(
                st.sampled_from(VEHICLES),
                st.sampled_from([0, 10, 25, 40]) | st.integers(0, 60),
                min_size=1,
            ),
        )
        def open_period(self, period_id: str, tolls: dict[str, int]) -> None:
            call = lambda: self.ledger.open_period(period_id, tolls)  # noqa: E731
            if period_id in self.periods:
                stored = self.periods[period_id].tolls
                same = set(stored) == set(tolls) and all(
                    stored[v] == (t if self.humans[v] else 0) for v, t in tolls.items()
                )
                if same:
                    call()
                    return
                try:
                    call()
                except IdempotencyConflict:
                    return
                raise AssertionError("period reopened with other tolls")
            if any(v not in self.humans for v in tolls):
                try:
                    call()
                except NotFound:
                    return
                raise AssertionError("period opened with an unknown wallet")
            committed = {v: (t if self.humans[v] else 0) for v, t in tolls.items()}
            if any(self.available[v] < t for v, t in committed.items()):
                try:
                    call()
                except InsufficientFunds:
                    return
                raise AssertionError("toll committed without the tokens")
            call()
            self.periods[period_id] = ModelPeriod(committed, dict.fromkeys(committed, 0))
            for vehicle_id, toll in committed.items():
                self.available[vehicle_id] -= toll

        def _rows(self, data, period: ModelPeriod) -> list[AssessmentRow]:
            members = data.draw(
                st.lists(st.sampled_from(sorted(period.tolls)), min_size=1, unique=True)
            )
            compliance = st.sampled_from([1.0, 0.0, 0.5]) | st.floats(0.0, 1.0)
            return [
                AssessmentRow(
                    v, data.draw(st.floats(-1.0, 1.0)), data.draw(compliance), 0.5, 0.5, 0.0
                )
                for v in members
            ]

        def _with(self, status_open: bool) -> list[str]:
            return sorted(p for p, m in self.periods.items() if (m.status == "open") == status_open)

        @precondition(lambda self: self._with(status_open=False))
        @rule(data=st.data(), global_cost=st.floats(-1.0, 1.0))
        def assess_ended(self, data, global_cost: float) -> None:
            period_id = data.draw(st.sampled_from(self._with(status_open=False)))
            period = self.periods[period_id]
            rows = self._rows(data, period)
            try:
                self.ledger.record_assessments(period_id, period.last_k + 1, global_cost, rows)
            except PeriodClosed:
                return
            raise AssertionError("assessment accepted after the period ended")

        @precondition(lambda self: self._with(status_open=True))
        @rule(data=st.data(), global_cost=st.floats(-1.0, 1.0))
        def assess(self, data, global_cost: float) -> None:
            period_id = data.draw(st.sampled_from(self._with(status_open=True)))
            period = self.periods[period_id]
            rows = self._rows(data, period)
            k = period.last_k + 1
            result = self.ledger.record_assessments(period_id, k, global_cost, rows)
            STATS["assessed"] += 1
            for row in rows:
                expected = self.rule_.charge_tokens(
                    period.tolls[row.vehicle_id],
                    period.charged[row.vehicle_id],
                    row.compliance,
                    row.individual_cost,
                )
                assert result.charges_tokens[row.vehicle_id] == expected
                period.charged[row.vehicle_id] += expected
            period.last_k = k
            state = self.ledger.controller_state(period_id)
            assert state.k == k and state.global_cost == global_cost

        @precondition(lambda self: self.periods)
        @rule(data=st.data())
        def close(self, data) -> None:
            period_id = data.draw(st.sampled_from(sorted(self.periods)))
            period = self.periods[period_id]
            if period.status == "expired":
                try:
                    self.ledger.close_period(period_id)
                except PeriodClosed:
                    return
                raise AssertionError("an expired period was closed")
            settlement = self.ledger.close_period(period_id)
            if period.status == "open":
                for vehicle_id, toll in period.tolls.items():
                    self.available[vehicle_id] += toll - period.charged[vehicle_id]
                self.pool_tokens += sum(period.charged.values())
                period.status = "closed"
                STATS["closed"] += 1
                STATS["charged"] += sum(period.charged.values())
            assert settlement.pool_tokens == sum(
                period.charged[v] for v, toll in period.tolls.items() if toll > 0
            )

        @precondition(lambda self: self.periods)
        @rule(data=st.data())
        def expire(self, data) -> None:
            period_id = data.draw(st.sampled_from(sorted(self.periods)))
            period = self.periods[period_id]
            if period.status == "closed":
                try:
                    self.ledger.expire_period(period_id)
                except PeriodClosed:
                    return
                raise AssertionError("a closed period expired")
            self.ledger.expire_period(period_id)
            if period.status == "open":
                for vehicle_id, toll in period.tolls.items():
                    self.available[vehicle_id] += toll
                period.status = "expired"

        @invariant()
        def balances_agree(self) -> None:
            STATS["steps"] += 1
            for vehicle_id, tokens in self.available.items():
                assert self.ledger.get_wallet(vehicle_id).available_tokens == tokens
            assert self.ledger.get_account(POOL).posted_balance_tokens == self.pool_tokens
            issuance = self.ledger.get_account(ISSUANCE)
            assert issuance.debits_posted_tokens == self.issued_tokens

        def teardown(self) -> None:
            report = self.ledger.verify()
            assert report.clean, report.mismatches

    return LedgerMachine


def test_ledger_matches_the_model(fresh_ledger) -> None:
    STATS.update(steps=0, assessed=0, closed=0, charged=0)
    machine = make_machine(fresh_ledger)
    run_state_machine_as_test(
        machine,
        settings=settings(
            max_examples=EXAMPLES,
            stateful_step_count=STEPS,
            deadline=None,
            # the same examples every run: the coverage assertion below must not depend on
            # the draw (random draws sometimes never assessed an open period)
            derandomize=True,
            database=None,
            suppress_health_check=[HealthCheck.too_slow],
        ),
    )
    # the machine really ran, and reached the period rules
    assert STATS["steps"] >= EXAMPLES * 3 and STATS["assessed"] > 0, STATS
