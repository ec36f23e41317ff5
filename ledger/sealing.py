"""The sealer on SQLite: append one block over the rows not yet sealed.

SQLite serializes its writers, so when the sealer holds the write lock every
transaction numbered up to the head's counter has committed: the block covers
``tx_to`` (exclusive) = that counter + 1 and nothing is pending. PostgreSQL's sealer
(``ledger_seal`` in ``ledger/sql/``) takes the bound from its
snapshot (xmax) and leaves the transactions still running (xip) to a later block.
Both cut a block at ``MAX_BLOCK_ROWS`` rows on a transaction boundary.
"""

from __future__ import annotations

from sqlalchemy import Connection, insert, select, union_all, update

from ledger.errors import NotFound
from ledger.journal import block_hash, rows_digest
from ledger.models import Assessment, Block, ChainHead, Transfer
from ledger.schemas import BlockRecord

MAX_BLOCK_ROWS = 100_000
"""Rows of one block, unless one transaction alone has more."""


def seal(conn: Connection, now_us: int, max_rows: int = MAX_BLOCK_ROWS) -> BlockRecord | None:
    """Seal the rows of every finished transaction into one block (None: nothing new)."""
    head = conn.execute(select(ChainHead.__table__).where(ChainHead.id == 1)).first()
    if head is None:
        raise NotFound("the ledger is not set up: run setup() first")
    bound = head.tx + 1
    rows = sorted(_rows(conn, head.tx_to, bound), key=lambda row: (row[0], row[1]))
    if not rows:
        return None
    if len(rows) > max_rows:
        bound = max(rows[max_rows][0], rows[0][0] + 1, head.tx_to)
        rows = [row for row in rows if row[0] < bound]
    rows.sort(key=lambda row: row[1])
    block = {
        "number": head.block + 1,
        "tx_from": head.tx_to,
        "tx_to": bound,
        "row_count": len(rows),
        "first_seq": rows[0][1],
        "last_seq": rows[-1][1],
        "rows_digest": rows_digest(row[2] for row in rows),
        "pending_txs": "",
        "sealed_at_us": now_us,
        "prev_hash": head.hash,
    }
    block["hash"] = block_hash(head.hash, block)
    conn.execute(insert(Block).values(block))
    conn.execute(
        update(ChainHead)
        .where(ChainHead.id == 1)
        .values(block=block["number"], tx_to=bound, pending_txs="", hash=block["hash"])
    )
    return block_read(block)


def _rows(conn: Connection, tx_from: int, tx_to: int) -> list[tuple[int, int, str]]:
    """(tx_id, seq, hash) of the journal rows of transactions tx_from <= tx < tx_to."""
    parts = [
        select(table.tx_id, table.seq, table.hash).where(
            table.tx_id >= tx_from, table.tx_id < tx_to
        )
        for table in (Transfer, Assessment)
    ]
    return [(row[0], row[1], row[2]) for row in conn.execute(union_all(*parts))]


def block_read(row: object) -> BlockRecord:
    get = row.__getitem__ if isinstance(row, dict) else lambda name: getattr(row, name)
    return BlockRecord(**{name: get(name) for name in BlockRecord.__dataclass_fields__})


def latest_block(conn: Connection) -> BlockRecord | None:
    row = conn.execute(select(Block.__table__).order_by(Block.number.desc()).limit(1)).first()
    return None if row is None else block_read(row)


__all__ = ["MAX_BLOCK_ROWS", "block_read", "latest_block", "seal"]
