"""Plain, immutable values that the ledger service returns or takes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from ledger.models import PeriodStatus

T = TypeVar("T")


@dataclass(frozen=True)
class AccountRecord:
    id: int
    code: str
    kind: str
    vehicle_id: str | None
    is_human: bool
    debits_pending_tokens: int
    debits_posted_tokens: int
    credits_pending_tokens: int
    credits_posted_tokens: int

    @property
    def available_tokens(self) -> int:
        """What the account can still commit or spend."""
        return self.credits_posted_tokens - self.debits_posted_tokens - self.debits_pending_tokens

    @property
    def posted_balance_tokens(self) -> int:
        return self.credits_posted_tokens - self.debits_posted_tokens


@dataclass(frozen=True)
class TransferRecord:
    id: str
    seq: int
    kind: str
    debit_account_id: int
    credit_account_id: int
    amount_tokens: int
    pending_id: str | None
    period_id: str | None
    created_at_us: int
    hash: str
    expires_at_us: int | None = None
    """A pending transfer's deadline (None: it never expires)."""
    debit_balance_after_tokens: int = 0
    debit_available_after_tokens: int = 0
    credit_balance_after_tokens: int = 0
    credit_available_after_tokens: int = 0


@dataclass(frozen=True)
class TransferOrder:
    """One transfer of a batch (``Ledger.transfer_batch``), TigerBeetle style.

    ``kind`` is ``single`` or ``pending`` (accounts and amount), ``post`` (a pending
    transfer's id and, for a partial post, the amount) or ``void`` (a pending id).
    ``timeout_s`` gives a pending transfer a deadline: past it, it can no longer be
    posted or voided, and ``Ledger.expire_due`` expires it (everything goes back).
    """

    id: str
    kind: str
    debit_code: str | None = None
    credit_code: str | None = None
    amount_tokens: int | None = None
    pending_id: str | None = None
    timeout_s: float | None = None


@dataclass(frozen=True)
class AccountEntryRecord:
    """One transfer as an account's history shows it, with the balance right after it."""

    seq: int
    transfer_id: str
    kind: str
    side: str
    """``debit`` or ``credit``: which side of the transfer the account is on."""
    amount_tokens: int
    counterparty_account_id: int
    pending_id: str | None
    period_id: str | None
    created_at_us: int
    balance_after_tokens: int
    """The account's posted balance (credits posted - debits posted) after the entry."""
    available_after_tokens: int
    """What the account could still spend or commit after the entry."""


@dataclass(frozen=True)
class ExpiredRecord:
    """What one ``Ledger.expire_due`` call expired."""

    period_ids: list[str]
    pending_ids: list[str]


@dataclass(frozen=True)
class BlockRecord:
    """A sealed block of the journal (``ledger.journal``)."""

    number: int
    row_count: int
    first_seq: int
    last_seq: int
    rows_digest: str
    sealed_at_us: int
    prev_hash: str
    hash: str
    pending_txs: str = ""
    """Transactions below the block's bound still running when it was sealed (their rows
    go to a later block); always empty on SQLite."""


@dataclass(frozen=True)
class AssessmentRow:
    """One driver's values at a tick, as the planner computed them (paper Sec. II)."""

    vehicle_id: str
    individual_cost: float
    """c_i(k)"""
    compliance: float
    """M_i(k) in [0, 1]"""
    compliance_avg: float
    """M̄_i(k) in [0, 1]"""
    compliance_probability: float
    """P_i(k) in [0, 1]"""
    error: float
    """e_i(t_k) >= 0, the state deviation from the reference"""

    _PAPER_KEYS = {
        "c_i": "individual_cost",
        "M_i": "compliance",
        "Mbar_i": "compliance_avg",
        "P_i": "compliance_probability",
        "e_i": "error",
    }

    @classmethod
    def from_mapping(cls, row: Mapping[str, Any]) -> AssessmentRow:
        """Accept the field names or the paper's symbols (c_i, M_i, Mbar_i, P_i)."""
        from ledger.errors import InvalidInput

        values = {cls._PAPER_KEYS.get(key, key): value for key, value in row.items()}
        names = {"vehicle_id", *cls._PAPER_KEYS.values()}
        if set(values) != names:
            missing, extra = names - set(values), set(values) - names
            raise InvalidInput(
                f"assessment row keys: missing {sorted(missing)}, unexpected {sorted(extra)}"
            )
        return cls(**values)


@dataclass(frozen=True)
class ChargedAssessment:
    seq: int
    period_id: str
    vehicle_id: str
    maneuver_id: str
    """The maneuver whose tick k this is ("" for a tick of no maneuver)."""
    k: int
    global_cost: float
    individual_cost: float
    compliance: float
    compliance_avg: float
    compliance_probability: float
    error: float
    charge_tokens: int
    hash: str


@dataclass(frozen=True)
class TollRecord:
    vehicle_id: str
    is_human: bool
    toll_tokens: int
    charged_tokens: int
    pending_transfer_id: str | None


@dataclass(frozen=True)
class PeriodRecord:
    id: str
    status: str
    opened_at_us: int
    expires_at_us: int
    resolved_at_us: int | None
    last_k: int | None
    redistribute: bool
    tolls: tuple[TollRecord, ...]

    @property
    def is_open(self) -> bool:
        """Takes commitments and charges (neither closed nor expired)."""
        return self.status == PeriodStatus.OPEN


@dataclass(frozen=True)
class TickResult:
    """What one batched ``record_assessments`` call charged."""

    period_id: str
    k: int
    charges_tokens: dict[str, int]
    maneuver_id: str = ""

    @property
    def total_tokens(self) -> int:
        return sum(self.charges_tokens.values())


@dataclass(frozen=True)
class Settlement:
    """How a period was resolved: charges to the pool, the rest back to wallets."""

    period_id: str
    status: str
    charged_tokens: dict[str, int]
    refunded_tokens: dict[str, int]
    redistributed_tokens: dict[str, int]

    @property
    def pool_tokens(self) -> int:
        return sum(self.charged_tokens.values())


@dataclass(frozen=True)
class ControllerState:
    """The feedback loop's state after the last recorded tick of a period."""

    period_id: str
    maneuver_id: str
    """The maneuver of the period's latest assessment ("" for none)."""
    k: int
    global_cost: float
    individual_cost: dict[str, float]
    compliance_avg: dict[str, float]
    compliance_probability: dict[str, float]
    last_k_by_vehicle: dict[str, int]
    seq: int = 0
    """The journal position of the period's latest assessment (which of two periods'
    states is the more recent)."""


@dataclass(frozen=True)
class ControllerTickRecord:
    k: int
    global_cost: float
    maneuver_id: str = ""


@dataclass(frozen=True)
class RecordPage(Generic[T]):
    """One page of an audit query; pass ``next_after`` back to get the next one."""

    items: list[T]
    next_after: int | None


@dataclass(frozen=True)
class VerifyReport:
    clean: bool
    journal_rows: int
    transfers: int
    assessments: int
    head_hash: str
    """The hash of the last sealed block (64 zeros before the first seal)."""
    first_mismatch: str | None = None
    mismatches: list[str] = field(default_factory=list)
    blocks: int = 0
    sealed_rows: int = 0
    unsealed_rows: int = 0
    """Rows written after the last seal: their hashes and balances were checked, but
    only a block (and a checkpoint of it) makes them tamper-evident."""
    checkpoints_checked: int = 0
