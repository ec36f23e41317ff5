"""How one service process serves: uvicorn's HTTP protocol with a deadline on the request
head (uvicorn sets none: a client that opens connections and never finishes a request
head would hold a file descriptor each, until the process has none left).

    uvicorn --factory app.main:create_app --http app.serving:HeadTimeoutProtocol

``CCC_HEAD_TIMEOUT_S`` (default 10) is how long a request head may take, from the
connection's first byte or the end of the previous response's keep-alive wait.
"""

from __future__ import annotations

import asyncio
import os

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

HEAD_TIMEOUT_S = float(os.environ.get("CCC_HEAD_TIMEOUT_S", "10"))


class HeadTimeoutProtocol(HttpToolsProtocol):
    """Closes a connection whose request head is not complete within ``HEAD_TIMEOUT_S``."""

    _head_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm()

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._disarm()
        self._head_timer = self.loop.call_later(HEAD_TIMEOUT_S, self._head_timed_out)

    def _disarm(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if not self.transport.is_closing():
            self.transport.close()
