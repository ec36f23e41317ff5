"""Results folders: checked before a run, written atomically, with their provenance.

A run writes into a temporary folder beside the target (``.NAME.partial-XXXX``) and
renames it into place at the end, so a failed or interrupted run leaves no half folder.
Every folder holds ``provenance.json`` (the inputs: the resolved scenario with every
value, the solver, the seed, the mode; and the version, git commit, command line) and
``scenario.json`` (the resolved scenario, loadable by ``ccc run``). Writing into a folder
that holds results of other inputs is refused unless asked to overwrite.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

PROVENANCE = "provenance.json"


class OutputError(ValueError):
    """The output folder cannot be used."""


def check_out(out: Path, inputs: dict[str, Any], overwrite: bool = False) -> None:
    """Refuse, before any work, an ``out`` that is a file, cannot be created, or holds the
    results of other inputs."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: a file of that name exists")
    parent = out.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise OutputError(f"--out {out}: cannot write into {parent}")
    stored = out / PROVENANCE
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        if not stored.exists():
            raise OutputError(
                f"--out {out}: the folder holds other files (no {PROVENANCE}); "
                "choose another folder or pass --overwrite"
            )
        try:
            before = json.loads(stored.read_text(encoding="utf-8")).get("inputs", {})
        except (OSError, ValueError):
            before = {}
        differing = differences(before, json.loads(json.dumps(inputs)))
        if differing:
            shown = ", ".join(differing[:5]) + (" ..." if len(differing) > 5 else "")
            raise OutputError(
                f"--out {out} holds results of other inputs (differing: {shown}); "
                "choose another folder or pass --overwrite"
            )


def differences(before: Any, after: Any, prefix: str = "") -> list[str]:
    """The dotted paths where two JSON documents differ; entries of a list of objects with
    ids by their id, as ``--set`` names them (``scenario.vehicles.4.proclivity``)."""
    by_id = _by_id(before), _by_id(after)
    if by_id[0] is not None and by_id[1] is not None:
        before, after = by_id
    if isinstance(before, dict) and isinstance(after, dict):
        found: list[str] = []
        for key in sorted(set(before) | set(after), key=str):
            path = f"{prefix}.{key}" if prefix else str(key)
            found += differences(before.get(key), after.get(key), path)
        return found
    if isinstance(before, list) and isinstance(after, list) and len(before) == len(after):
        found = []
        for index, (b, a) in enumerate(zip(before, after, strict=True)):
            found += differences(b, a, f"{prefix}[{index}]")
        return found
    return [] if before == after else [prefix or "(all)"]


def _by_id(value: Any) -> dict[str, Any] | None:
    """A list of objects with distinct ``id``s as a mapping by id, else None."""
    if not isinstance(value, list) or not value:
        return None
    if not all(isinstance(item, dict) and isinstance(item.get("id"), str) for item in value):
        return None
    keyed = {item["id"]: item for item in value}
    return keyed if len(keyed) == len(value) else None


@contextmanager
def atomic_folder(out: Path) -> Iterator[Path]:
    """A temporary folder beside ``out`` to write into; renamed to ``out`` when the block
    ends without an error (an older ``out`` is replaced), removed when it fails."""
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield partial
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / out.name)
    os.replace(partial, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def version() -> str:
    try:
        return metadata.version("social-planner")
    except metadata.PackageNotFoundError:
        return "unknown"


def git_commit(source: Path | None = None) -> dict[str, Any] | None:
    """The commit of the checkout the code runs from (and whether it has changes); for an
    installed package, the commit pip recorded when it installed from a repository, else
    None. A checkout counts only when ``source`` is its top level: a package installed
    into a virtual environment inside some other repository does not take that one's."""
    source = source or Path(__file__).resolve().parents[1]
    try:
        top, head = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "--show-toplevel", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.splitlines()
        if Path(top).resolve() != source.resolve():
            return installed_commit()
        status = subprocess.run(
            ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError, ValueError):
        return installed_commit()
    return {"commit": head, "dirty": bool(status.strip())}


def installed_commit() -> dict[str, Any] | None:
    """The commit in pip's ``direct_url.json`` (``pip install git+URL@REF``), or None."""
    try:
        recorded = metadata.distribution("social-planner").read_text("direct_url.json")
        commit = json.loads(recorded or "{}").get("vcs_info", {}).get("commit_id")
    except (metadata.PackageNotFoundError, ValueError, AttributeError):
        return None
    return {"commit": commit, "dirty": None} if isinstance(commit, str) else None


def provenance(inputs: dict[str, Any]) -> dict[str, Any]:
    return {
        "inputs": inputs,
        "version": version(),
        "git": git_commit(),
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
        "python": platform.python_version(),
        "platform": platform.platform(),
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_provenance(folder: Path, inputs: dict[str, Any], scenario: Any = None) -> None:
    """``provenance.json`` (and ``scenario.json``, the resolved scenario, when given)."""
    text = json.dumps(provenance(inputs), indent=2, sort_keys=True) + "\n"
    (folder / PROVENANCE).write_text(text, encoding="utf-8")
    if scenario is not None:
        resolved = json.dumps(scenario.model_dump(mode="json"), indent=2) + "\n"
        (folder / "scenario.json").write_text(resolved, encoding="utf-8")
