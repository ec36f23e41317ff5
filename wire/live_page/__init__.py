"""The live view's page: plain JavaScript modules and a canvas, no build step, no file
from elsewhere. The SP serves it at ``/live`` (``mode`` live: the stream) and
``ccc view`` serves it for a finished run (``mode`` replay: the run's ``live.jsonl``)."""

from __future__ import annotations

from importlib import resources
from typing import Literal

MODES = ("live", "replay")
HEADERS = {
    "Cache-Control": "no-store",
    # nothing from another host, no inline script: the page's own files and its stream
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'",
}
"""The page's response headers (the SP's and ``ccc view``'s)."""


def folder() -> str:
    """The folder of the page's files (served under ``/live/assets``)."""
    return str(resources.files(__name__))


def index_html(mode: Literal["live", "replay"]) -> str:
    """The page, for the stream (``live``) or a finished run (``replay``)."""
    assert mode in MODES
    text = resources.files(__name__).joinpath("index.html").read_text(encoding="utf-8")
    return text.replace('data-mode="live"', f'data-mode="{mode}"')
