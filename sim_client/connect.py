"""The service a command plays against: none (in-process), an embedded one, or the one at
``--server``; with ``--view``, where its live view is (``/live``) and, once the run is
over, the service kept until the viewer is done (asked on a terminal only)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim_client.runner import Service


@contextmanager
def service_for(
    through_service: bool,
    server: str | None,
    operator_token: str | None,
    auditor_token: str | None,
    view: bool = False,
) -> Iterator[Service | None]:
    """None (in-process), a client of an embedded service, or of the one at ``server``."""
    if server is None and not through_service:
        yield None
        return
    from sim_client.cli import Failure
    from sim_client.console import progress
    from sim_client.runner import Service

    if server is None:
        from sim_client.embedded import embedded_server

        progress("starting an embedded service (SQLite)")
        with embedded_server() as embedded:
            with Service.connect(
                embedded.url, embedded.operator_token, embedded.auditor_token
            ) as s:
                if view:
                    announce(embedded.url, embedded.auditor_token)
                yield s
                if view:
                    hold()
        return
    if not operator_token or not auditor_token:
        raise Failure(
            "--server needs the operator and auditor tokens (--operator-token/--auditor-token "
            "or CCC_OPERATOR_TOKEN/CCC_AUDITOR_TOKEN)"
        )
    with Service.connect(server, operator_token, auditor_token) as service:
        service.auditor.ready()
        service.operator.config()  # both tokens checked before any work
        service.auditor.config()
        if view:
            announce(server, None)
        yield service


def announce(url: str, auditor_token: str | None) -> None:
    """Where to watch the run (an embedded service's token is this run's own)."""
    from sim_client.console import say

    token = "your auditor's token" if auditor_token is None else f"the token {auditor_token}"
    say(f"live view: open {url.rstrip('/')}/live and sign in with {token}")


def hold() -> None:
    """Keep the embedded service (and its live view) until Enter, on a terminal only."""
    if sys.stdin.isatty():
        from sim_client.console import say

        say("the run is over: press Enter to stop the service and its live view")
        sys.stdin.readline()
