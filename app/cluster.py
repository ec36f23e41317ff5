"""Several SP replicas on one PostgreSQL from one command (``ccc serve --replicas N``):
N service processes on ports ``port + 1 .. port + N``, each its own uvicorn with its own
/healthz, /readyz and /metrics, a replica that dies started again, and a plain TCP
balancer on ``port`` in front of them.

The balancer is the smallest one that does the job on one machine (tests, the bench, a
demo): each new connection goes to the next replica in turn, and to the one after when
that one refuses it. A WebSocket is a TCP connection like any other, so a stream stays on
the replica that took it until that replica goes, then the client reconnects and lands
on another. On a road put a real load balancer in front instead (docs/deploy.md) and
run the replicas as N ``ccc serve`` processes.

>>> with Replicas(3, database_url, env) as cluster:  # doctest: +SKIP
...     cluster.url              # the balancer
...     cluster.kill(1)          # SIGKILL replica 1; it is started again
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import httpx

UVICORN_FLAGS = (
    "--limit-concurrency",
    "1000",
    "--timeout-keep-alive",
    "5",
    "--ws-max-size",
    "65536",
    "--http",
    "app.serving:HeadTimeoutProtocol",
)
RESTART_AFTER_S = 0.5
"""A replica that died is started again this long after (its maneuvers are another's)."""
CONNECT_TIMEOUT_S = 1.0
PIPE_CHUNK_BYTES = 65_536


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class Replica:
    index: int
    port: int
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    starts: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"


@dataclass
class Balancer:
    """Round-robin TCP forwarding to the replicas' ports (a refused one is skipped)."""

    ports: Sequence[int]
    host: str = "127.0.0.1"
    port: int = 0
    connections: int = 0
    _turn: itertools.count[int] = field(default_factory=itertools.count)

    async def serve(self, ready: threading.Event | None = None) -> None:
        server = await asyncio.start_server(self._forward, self.host, self.port)
        self.port = int(server.sockets[0].getsockname()[1])
        if ready is not None:
            ready.set()
        async with server:
            await server.serve_forever()

    async def _forward(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await self._to_a_replica(reader, writer)
        finally:
            writer.close()

    async def _to_a_replica(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        first = next(self._turn)
        for attempt in range(len(self.ports)):
            port = self.ports[(first + attempt) % len(self.ports)]
            try:
                up_reader, up_writer = await asyncio.wait_for(
                    asyncio.open_connection("127.0.0.1", port), CONNECT_TIMEOUT_S
                )
            except (OSError, TimeoutError):
                continue
            self.connections += 1
            try:
                await asyncio.gather(
                    _pipe(reader, up_writer), _pipe(up_reader, writer), return_exceptions=True
                )
            finally:
                up_writer.close()
            return


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while chunk := await reader.read(PIPE_CHUNK_BYTES):
            writer.write(chunk)
            await writer.drain()
    finally:
        with contextlib.suppress(OSError):
            writer.close()


class Replicas:
    """N replica processes on one database and the balancer in front, in this process's
    background (a thread runs the balancer and the supervisor)."""

    def __init__(
        self,
        count: int,
        database_url: str,
        environment: dict[str, str],
        directory: Path,
        host: str = "127.0.0.1",
        port: int = 0,
        restart: bool = True,
    ) -> None:
        assert count >= 1
        self.database_url, self.environment, self.respawn = database_url, environment, restart
        ports = [port + 1 + i if port else free_port() for i in range(count)]
        self.replicas = [Replica(i, ports[i], directory / f"replica-{i}.log") for i in range(count)]
        self.balancer = Balancer([r.port for r in self.replicas], host, port)
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.balancer.host}:{self.balancer.port}"

    def start(self, ready_timeout_s: float = 120.0) -> Replicas:
        self._spawn(self.replicas[0])  # the first migrates the database; then the others
        self.wait_ready(0, ready_timeout_s)
        for replica in self.replicas[1:]:
            self._spawn(replica)
        ready = threading.Event()
        self._thread = threading.Thread(target=self._background, args=(ready,), daemon=True)
        self._thread.start()
        ready.wait(10)
        for replica in self.replicas:
            self.wait_ready(replica.index, ready_timeout_s)
        return self

    def _spawn(self, replica: Replica) -> None:
        env = {
            **os.environ,
            **self.environment,
            "DATABASE_URL": self.database_url,
            "CCC_REPLICA_ID": f"replica-{replica.index}",
        }
        command = [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "app.main:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(replica.port),
            "--log-level",
            "warning",
            "--no-access-log",
            *UVICORN_FLAGS,
        ]
        with replica.log_path.open("ab") as log:
            replica.process = subprocess.Popen(
                command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        replica.starts += 1

    def _background(self, ready: threading.Event) -> None:
        loop = self._loop = asyncio.new_event_loop()
        loop.create_task(self.balancer.serve(ready))
        loop.create_task(self._supervise())
        try:
            loop.run_forever()
        finally:  # every connection and the listening socket closed before the loop
            tasks = asyncio.all_tasks(loop)
            for task in tasks:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
            loop.close()

    async def _supervise(self) -> None:
        while not self._stop.is_set():
            await asyncio.sleep(RESTART_AFTER_S)
            if self._stop.is_set():
                return  # stopping: a replica that ended stays ended
            for replica in self.replicas:
                process = replica.process
                if self.respawn and process is not None and process.poll() is not None:
                    self._spawn(replica)

    def wait_ready(self, index: int, timeout_s: float = 120.0) -> None:
        replica = self.replicas[index]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{replica.url}/readyz", timeout=2.0).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        tail = replica.log_path.read_text(errors="replace").splitlines()[-5:]
        raise RuntimeError(f"replica {index} not ready within {timeout_s:.0f} s: {tail}")

    def kill(self, index: int) -> None:
        """SIGKILL the replica (no goodbye); the supervisor starts it again."""
        process = self.replicas[index].process
        if process is not None and process.poll() is None:
            os.kill(process.pid, signal.SIGKILL)
            process.wait()

    def pause(self, index: int) -> None:
        """SIGSTOP the replica: it lives (its sessions too) but does nothing."""
        process = self.replicas[index].process
        if process is not None and process.poll() is None:
            os.kill(process.pid, signal.SIGSTOP)

    def resume(self, index: int) -> None:
        process = self.replicas[index].process
        if process is not None and process.poll() is None:
            os.kill(process.pid, signal.SIGCONT)

    def restart(self, index: int, ready_timeout_s: float = 120.0) -> None:
        """Start a killed replica again (with ``restart=False``) and wait until ready."""
        process = self.replicas[index].process
        if process is None or process.poll() is not None:
            self._spawn(self.replicas[index])
        self.wait_ready(index, ready_timeout_s)

    def metrics(self, index: int) -> str:
        return httpx.get(f"{self.replicas[index].url}/metrics", timeout=2.0).text

    @property
    def supervising(self) -> bool:
        """Whether the supervisor (which starts a replica that ended again) and the
        balancer still run."""
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        """The supervisor and the balancer first (none is started again while the replicas
        end), then every replica."""
        self._stop.set()
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(5)
        for replica in self.replicas:
            process = replica.process
            if process is not None and process.poll() is None:
                process.terminate()
        for replica in self.replicas:
            process = replica.process
            if process is not None:
                try:
                    process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    process.kill()

    def __enter__(self) -> Replicas:
        return self.start()

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def serve_replicas(count: int, host: str, port: int, directory: Path) -> None:
    """``ccc serve --replicas N``: run until interrupted (the replicas' logs in
    ``directory``)."""
    database_url = os.environ.get("DATABASE_URL", "")
    if not database_url.startswith("postgresql"):
        raise SystemExit(
            "error: replicas share a PostgreSQL database: set DATABASE_URL=postgresql+psycopg://"
            " (SQLite serves one process: run ccc serve without --replicas)"
        )
    cluster = Replicas(count, database_url, {}, directory, host, port)
    stopping = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopping.set())
    with cluster:
        ports = ", ".join(str(r.port) for r in cluster.replicas)
        print(f"{count} replicas on ports {ports} behind {cluster.url}", flush=True)
        try:
            stopping.wait()
        except KeyboardInterrupt:
            pass
