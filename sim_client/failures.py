"""How every command fails: an expected failure is one line on stderr and exit code 1, an
interruption (Ctrl-C) exit code 130, never a traceback. One rule for every command group
(``ccc``, ``ccc ledger``, ``ccc drivers``, ``ccc view``, ``ccc sim sumo``)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import typer


@contextmanager
def guarded(*own: type[Exception]) -> Iterator[None]:
    """Run a command's body: its own refusals (``own``) and the shared ones (a scenario
    or results folder refused, the embedded service not starting, the service unreachable
    or refusing, a file that cannot be read or written) as one line and exit code 1."""
    from sim.scenario import ScenarioError
    from sim_client.embedded import EmbeddedServiceError
    from sim_client.outputs import OutputError
    from sim_client.sdk import ServiceError, ServiceUnreachable, SPError

    expected: tuple[type[Exception], ...] = (
        *own,
        ScenarioError,
        OutputError,
        EmbeddedServiceError,
    )
    try:
        yield
    except expected as exc:
        raise failed(str(exc)) from None
    except ServiceUnreachable as exc:
        raise failed(f"the service is unreachable: {exc}") from None
    except ServiceError as exc:
        refused = "a credential" if exc.status in (401, 403) else "the request"
        raise failed(f"the service refused {refused}: {exc}") from None
    except SPError as exc:
        raise failed(str(exc)) from None
    except KeyboardInterrupt:
        from sim_client.console import error

        error("interrupted (no results folder written; a run's period was closed)")
        raise typer.Exit(code=130) from None
    except OSError as exc:
        raise failed(f"{exc.filename or ''}: {exc.strerror or exc}") from None


def failed(message: str) -> typer.Exit:
    """The one line on stderr; the exit (code 1) to raise."""
    from sim_client.console import error

    error(message)
    return typer.Exit(code=1)
