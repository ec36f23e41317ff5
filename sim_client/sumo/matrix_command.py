"""``ccc sim sumo-matrix [--quick | --spec NAME|FILE] --json FILE``: the traffic matrix
(``sim_client/sumo/matrix.py``), registered by ``sim_client.cli``; ``bench/traffic.py``
calls it. Only typer at import."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from sim_client.failures import guarded


def matrix_command(
    json_path: Annotated[Path, typer.Option("--json", help="The matrix's JSON document.")],
    spec: Annotated[
        str | None,
        typer.Option(help="A matrix: a TOML file, or full / quick / tiny. Default: full."),
    ] = None,
    quick: Annotated[bool, typer.Option(help="The quick matrix (--spec quick).")] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            help="Folder for the table, the figures and the runs (default: beside "
            "the JSON, named after it)."
        ),
    ] = None,
    modes: Annotated[
        str | None, typer.Option(help="Comma-separated modes (the matrix's else).")
    ] = None,
    workers: Annotated[
        int, typer.Option(min=0, help="Worker processes (0: the machine's cores).")
    ] = 0,
    scheduler: Annotated[
        str | None, typer.Option(help="A Dask scheduler's address: run the tasks there.")
    ] = None,
    resume: Annotated[
        bool, typer.Option(help="Keep the runs the folder already holds; run the others.")
    ] = False,
) -> None:
    """Every scenario x demand x CAV share x seed, every mode, measured inside a window
    (warm-up left out): mean and 95 % interval per cell and mode, a Markdown table, JSON, a
    figure per metric (docs/sumo.md, "The traffic matrix")."""
    from sim_client import cli

    with guarded(cli.Failure):
        if quick and spec is not None and spec != "quick":
            raise cli.Failure(f"--quick and --spec {spec}: one matrix at a time")
        changes: dict[str, Any] = {}
        if modes is not None:
            changes["modes"] = [m.strip() for m in modes.split(",") if m.strip()]
        _run(
            "quick" if quick else spec or "full",
            changes,
            json_path,
            out,
            workers,
            scheduler,
            resume,
        )


def _run(
    name: str,
    changes: dict[str, Any],
    json_path: Path,
    out: Path | None,
    workers: int,
    scheduler: str | None,
    resume: bool,
) -> None:
    from sim_client import cli, console
    from sim_client.outputs import provenance
    from sim_client.sumo.install import SumoUnavailable, find_sumo
    from sim_client.sumo.matrix import load_spec, tasks_of
    from sim_client.sumo.matrix_run import ClusterUnavailable, Store, execute
    from sim_client.sumo.matrix_stats import TOP_KEYS

    spec = load_spec(name, changes)
    try:
        sumo = find_sumo()
    except SumoUnavailable as exc:
        raise cli.Failure(str(exc)) from None
    folder = out or json_path.parent / json_path.stem
    if json_path.exists() and json_path.is_dir():
        raise cli.Failure(f"--json {json_path}: a folder of that name exists")
    tasks = tasks_of(spec)
    store = Store(folder / "tasks.jsonl", resume)
    missing = store.missing(tasks)
    console.progress(f"matrix {spec.name}: {len(tasks)} runs, {len(missing)} to go, into {folder}/")
    started = time.perf_counter()

    def done(result: dict[str, Any]) -> None:
        store.add(result)
        state = "FAILED " + str(result["error"]) if result["error"] else "done"
        console.progress(
            f"[{len(store.results)}/{len(tasks)}] {result['key']}: {state} "
            f"({result['wall_s']:.0f} s)"
        )

    try:
        execute(missing, done, workers, scheduler)
    except ClusterUnavailable as exc:
        raise cli.Failure(str(exc)) from None
    results = [store.results[t.key] for t in tasks if t.key in store.results]
    inputs = {
        "command": "sim sumo-matrix",
        "spec": spec.model_dump(mode="json"),
        "workers": workers,
        "scheduler": scheduler,
    }
    doc = _document(spec, results, sumo.version, time.perf_counter() - started, inputs)
    doc["provenance"] = provenance(inputs)
    _write(doc, json_path, folder)
    console.say(
        f"matrix {spec.name}: best SP mode {doc['best_sp_mode']}; "
        + ", ".join(f"{k} {doc[k]}" for k in TOP_KEYS)
    )
    console.say(f"results: {json_path}, {folder}/table.md, {folder}/figures/")
    if doc["failed_runs"]:
        for failed in doc["failed_runs"]:
            console.error(f"run {failed['key']} failed: {failed['error']}")
        raise typer.Exit(code=1)


def _document(
    spec: Any, results: list[dict[str, Any]], sumo: str, wall_s: float, inputs: dict[str, Any]
) -> dict[str, Any]:
    from sim_client.sumo.matrix_stats import summarize

    modes = [m.value for m in spec.modes]
    window = spec.window
    return {
        **summarize(results, modes),
        "spec": spec.model_dump(mode="json"),
        "window": {"warmup_s": window.start_s, "end_s": window.end_s},
        "window_text": f"each run {window.end_s:g} s, the demand entering throughout; "
        f"warm-up {window.start_s:g} s, measured over [{window.start_s:g}, {window.end_s:g}) s",
        "runs": len(results),
        "runs_wall_s": round(sum(r["wall_s"] for r in results), 1),
        "wall_s": round(wall_s, 1),
        "sumo": sumo,
    }


def _write(doc: dict[str, Any], json_path: Path, folder: Path) -> None:
    from sim_client.sumo.matrix_report import figures, markdown
    from sim_client.sumo.matrix_run import finite

    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(_clean(doc, finite), indent=1) + "\n", encoding="utf-8")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "table.md").write_text(markdown(doc), encoding="utf-8")
    figures(doc, folder / "figures")


def _clean(value: Any, finite: Any) -> Any:
    if isinstance(value, dict):
        return {k: _clean(v, finite) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v, finite) for v in value]
    return finite(value)
