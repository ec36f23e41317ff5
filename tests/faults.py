"""Faults the tests inject between the service and its PostgreSQL server, and into a
flow's unit of work (``dying_after``).

``DatabaseLink`` is a TCP relay in front of the machine's server: the service is given
its address instead of the server's, and the test cuts it (every open connection reset,
every new one refused, as a killed server looks from the client's side) and restores it
(the server is back). The real server, shared with every other test, is never touched.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from sqlalchemy import Connection

from db.unit import Part


class DatabaseLink:
    """A relay from a local port to ``upstream`` (host, port) that can be cut."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()
        self._cut = False
        self._closed = False
        threading.Thread(target=self._accept, name="db-link", daemon=True).start()

    def url(self, database_url: str) -> str:
        """``database_url`` with its host and port replaced by the relay's."""
        parts = urlsplit(database_url)
        userinfo, _, _ = parts.netloc.rpartition("@")
        netloc = f"{userinfo}@127.0.0.1:{self.port}" if userinfo else f"127.0.0.1:{self.port}"
        return urlunsplit(parts._replace(netloc=netloc))

    def cut(self) -> None:
        """Reset every connection and refuse new ones until ``restore``."""
        with self._lock:
            self._cut = True
            sockets, self._open = list(self._open), set()
        for s in sockets:
            _reset(s)

    def restore(self) -> None:
        with self._lock:
            self._cut = False

    def close(self) -> None:
        self._closed = True
        self.cut()
        self._listener.close()

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            with self._lock:
                if self._cut:
                    _reset(client)
                    continue
            try:
                server = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                _reset(client)
                continue
            server.settimeout(None)
            with self._lock:
                self._open.update((client, server))
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=_pump, args=(a, b), daemon=True).start()


def _pump(source: socket.socket, sink: socket.socket) -> None:
    try:
        while chunk := source.recv(65536):
            sink.sendall(chunk)
    except OSError:
        pass
    finally:
        _reset(sink)


def _reset(s: socket.socket) -> None:
    """Close with a reset (SO_LINGER 0), as a dead server's kernel answers. The socket is
    shut down first: a close alone does not wake the pump blocked in ``recv`` on it, and
    until that returns the kernel keeps the connection open (the service's query then
    waits for an answer that never comes)."""
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    except OSError:
        pass
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass


@contextmanager
def database_link(database_url: str) -> Iterator[DatabaseLink]:
    """A relay to the server of ``database_url`` (a PostgreSQL URL)."""
    parts = urlsplit(database_url)
    link = DatabaseLink((parts.hostname or "127.0.0.1", parts.port or 5432))
    try:
        yield link
    finally:
        link.close()


def dying_after(part: Part[Any]) -> Part[Any]:
    """``part`` run whole in its carrier's transaction, then the process dies before that
    transaction commits (with no single-statement call: the carrier takes its
    transaction's path)."""

    def run(conn: Connection | None) -> Any:
        part.run(conn)
        raise ConnectionError("the process died here")

    return Part(run)
