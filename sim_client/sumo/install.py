"""Find Eclipse SUMO and load its Python API, or say in one line why it cannot be had.

SUMO comes from the package registry with the project's ``sumo`` extra
(``pip install -e '.[sumo]'``): the ``eclipse-sumo`` wheel carries the ``sumo`` and
``netconvert`` binaries, ``libsumo`` runs SUMO inside this process, ``traci`` talks to a
``sumo`` subprocess over a socket.
"""

from __future__ import annotations

import importlib
import os
import shutil
import subprocess
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from types import ModuleType

INSTALL_HINT = "install it with pip install -e '.[sumo]' (docs/sumo.md)"


class SumoUnavailable(RuntimeError):
    """SUMO is missing or broken: the message is one line that says what to do."""


class Api(StrEnum):
    LIBSUMO = "libsumo"
    """SUMO inside this process: no socket, every call a function call."""
    TRACI = "traci"
    """SUMO in a subprocess, each call a round trip over TraCI's socket."""


@dataclass(frozen=True)
class Sumo:
    """The SUMO found: its binaries and the API module (``libsumo`` or ``traci``)."""

    sumo_binary: Path
    netconvert_binary: Path
    api: Api
    module: ModuleType
    version: str


def _binary(name: str) -> Path:
    """A SUMO binary: from the ``eclipse-sumo`` wheel (``sumo.SUMO_HOME``), else SUMO_HOME,
    else the PATH."""
    homes: list[Path] = []
    try:
        wheel = importlib.import_module("sumo")
        if getattr(wheel, "SUMO_HOME", None):
            homes.append(Path(wheel.SUMO_HOME))
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(Path(os.environ["SUMO_HOME"]))
    for home in homes:
        candidate = home / "bin" / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return candidate
    found = shutil.which(name)
    if found is None:
        raise SumoUnavailable(f"SUMO's {name} binary was not found: {INSTALL_HINT}")
    return Path(found)


def find_sumo(api: Api | str = Api.LIBSUMO) -> Sumo:
    """The binaries and the API module; ``SumoUnavailable`` (one line) when either is
    missing or the binary does not run."""
    api = Api(api)
    sumo_binary, netconvert = _binary("sumo"), _binary("netconvert")
    try:
        shown = subprocess.run(
            [str(sumo_binary), "--version"], capture_output=True, text=True, timeout=30
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SumoUnavailable(f"{sumo_binary} does not run ({exc}): {INSTALL_HINT}") from None
    first = shown.stdout.splitlines()[0] if shown.stdout else ""
    if shown.returncode != 0 or "SUMO" not in first:
        raise SumoUnavailable(f"{sumo_binary} --version failed: {INSTALL_HINT}")
    try:
        module = importlib.import_module(api.value)
    except ImportError as exc:
        raise SumoUnavailable(
            f"the {api.value} module cannot be imported ({exc}): {INSTALL_HINT}"
        ) from None
    return Sumo(sumo_binary, netconvert, api, module, first.split()[-1])
