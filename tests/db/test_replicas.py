"""The replicas' notifications on PostgreSQL: a batch is sent in one statement, in order."""

from __future__ import annotations

import asyncio
import uuid

from db.replicas import listen_forever, publish_forever
from tests.databases import POSTGRES_URL, require_postgres


def test_a_batch_of_notifications_arrives_whole_and_in_order() -> None:
    require_postgres()
    channel = f"test_{uuid.uuid4().hex[:8]}"
    batches = [[f"n{i}" for i in range(5)], ["n5"], [f"n{i}" for i in range(6, 40)]]
    received: list[str] = []
    sent: list[int] = []

    async def play() -> None:
        up, all_in = asyncio.Event(), asyncio.Event()

        def done() -> None:
            if len(received) == 40 and sum(sent) == 40:  # every one sent and received
                all_in.set()

        def receive(note: str) -> None:
            received.append(note)
            done()

        def published(count: int) -> None:
            sent.append(count)
            done()

        listener = asyncio.create_task(
            listen_forever(POSTGRES_URL, channel, receive, lambda on: up.set() if on else None)
        )
        await asyncio.wait_for(up.wait(), 10)
        queue: asyncio.Queue[list[str]] = asyncio.Queue()
        for batch in batches:
            queue.put_nowait(batch)
        publisher = asyncio.create_task(
            publish_forever(POSTGRES_URL, channel, queue.get, published)
        )
        await asyncio.wait_for(all_in.wait(), 10)
        for task in (publisher, listener):
            task.cancel()
        await asyncio.gather(publisher, listener, return_exceptions=True)

    asyncio.run(play())
    assert received == [f"n{i}" for i in range(40)]
    assert sent == [5, 1, 34]
