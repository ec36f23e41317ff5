"""``ccc view RESULTS_DIR``: a finished run's replay on the live page, served on a local
port (the page's files from ``wire.live_page``, the run's ``live.jsonl`` and
``money.json``), with play, pause, speed and a time slider. Nothing but this machine is
asked for anything; the page needs no token (a finished run is the viewer's own)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from sim_client.failures import guarded

if TYPE_CHECKING:  # imported by the command itself: `ccc --help` answers at once
    from starlette.applications import Starlette

FRAMES = "live.jsonl"
"""The replay's frames (``sim_client.replay`` writes them)."""
MONEY = "money.json"


class ViewError(ValueError):
    """The folder holds no replay."""


def replay_folder(folder: Path, mode: str | None = None) -> Path:
    """The folder whose ``live.jsonl`` to play: ``folder`` itself, or one of its modes'
    (``ccc sim sumo``: ``--mode``, else the first that has one)."""
    if not folder.is_dir():
        raise ViewError(f"{folder}: no such folder")
    if mode is not None:
        folder = folder / mode
    if (folder / FRAMES).is_file():
        return folder
    found = sorted(p.parent for p in folder.glob(f"*/{FRAMES}"))
    if not found:
        raise ViewError(
            f"{folder}: no {FRAMES} here (a results folder of ccc run, ccc sim run or "
            "ccc sim sumo written by this version)"
        )
    return found[0]


def replay_app(folder: Path) -> Starlette:
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, HTMLResponse, RedirectResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    from wire import live_page

    async def page(_: object) -> Response:
        return HTMLResponse(live_page.index_html("replay"), headers=live_page.HEADERS)

    async def home(_: object) -> Response:
        return RedirectResponse("/live")

    def file(name: str) -> Route:
        async def send(_: object) -> Response:
            path = folder / name
            if not path.is_file():
                return Response(f"no {name}", status_code=404)
            return FileResponse(path, headers={"Cache-Control": "no-store"})

        return Route(f"/replay/{name}", send)

    return Starlette(
        routes=[
            Route("/", home),
            Route("/live", page),
            file(FRAMES),
            file(MONEY),
            Mount("/live/assets", StaticFiles(directory=live_page.folder())),
        ]
    )


@contextmanager
def serving(folder: Path, host: str = "127.0.0.1", port: int = 0) -> Iterator[str]:
    """The replay served in a background thread; yields its address."""
    import uvicorn

    config = uvicorn.Config(replay_app(folder), host=host, port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        while not server.started:
            if not thread.is_alive():
                raise ViewError(f"cannot serve on {host}:{port}")
            thread.join(0.02)
        bound = server.servers[0].sockets[0].getsockname()[1]
        yield f"http://{host}:{bound}"
    finally:
        server.should_exit = True
        thread.join(10)


def view_command(
    results_dir: Annotated[Path, typer.Argument(help="A results folder of a finished run.")],
    mode: Annotated[str | None, typer.Option(help="ccc sim sumo: the mode to play.")] = None,
    port: Annotated[int, typer.Option(help="The local port (0: a free one).")] = 8765,
) -> None:
    """Replay a finished run on the live page: play/pause (space), speed ([ ]), the time
    slider (, .); the road, the vehicles, the references and the series of each maneuver."""
    from sim_client import cli, console

    with guarded(cli.Failure):
        try:
            folder = replay_folder(results_dir, mode)
            with serving(folder, port=port) as url:
                console.say(f"replay of {folder}: open {url}/live (Ctrl-C to stop)")
                threading.Event().wait()
        except ViewError as exc:
            raise cli.Failure(str(exc)) from None
