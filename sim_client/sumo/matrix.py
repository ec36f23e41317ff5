"""The traffic matrix (``ccc sim sumo-matrix``, ``bench/traffic.py``): every scenario x
demand x CAV share x seed, every mode, each run measured inside its window.

A specification (a TOML file, ``sim_client/sumo/matrices/*.toml``, validated by pydantic)
names the grid, the modes and the window: each run lasts ``warmup_s + measure_s``, the
demand entering throughout, and is measured over [warmup_s, warmup_s + measure_s). One
task is one run (a cell, a seed, a mode); an SP mode's task starts an embedded service of
its own (``matrix_run``: here, on the machine's cores or on a Dask cluster; its figures:
``matrix_measure``; the cells: ``matrix_stats``). The bottleneck's capacity is measured
by tasks of their own: LC2013 (SUMO's defaults) at ``capacity_demand_veh_per_h``, above every demand
of the grid, where a queue stands upstream of the bottleneck and the flow through it is
its discharge flow.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sim.scenario import ScenarioError
from sim_client.sumo import measures
from sim_client.sumo.run import RunMode, mode_scenario
from sim_client.sumo.scenario import CoScenario, load_co_scenario

MATRICES = Path(str(resources.files("sim_client.sumo.matrices")))
"""The matrices shipped with the package (``full``, ``quick``, ``congested``, ``tiny``)."""
CAPACITY_MODE = RunMode.LC2013
Demand = Annotated[float, Field(gt=0, le=7200)]
Share = Annotated[float, Field(ge=0, le=1)]
Seed = Annotated[int, Field(ge=0, le=2**31 - 1)]


class MatrixSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str
    scenarios: list[str] = Field(min_length=1)
    """Co-simulation scenarios with a demand (shipped names or files)."""
    demands_veh_per_h: list[Demand] = Field(min_length=1)
    cav_shares: list[Share] = Field(min_length=1)
    seeds: list[Seed] = Field(min_length=1)
    modes: list[RunMode] = Field(min_length=1)
    warmup_s: float = Field(ge=0, le=3600)
    measure_s: float = Field(gt=0, le=7200)
    transport: Literal["relay", "streams"] = "relay"
    """How the SP modes' reports reach the SP (relay: one request a step)."""
    capacity_demand_veh_per_h: Demand
    """LC2013's demand for the capacity runs: above every demand of the grid."""

    @model_validator(mode="after")
    def _grid(self) -> Self:
        for field in ("demands_veh_per_h", "cav_shares", "seeds", "modes", "scenarios"):
            values = getattr(self, field)
            if len(set(values)) != len(values):
                raise ValueError(f"{field}: a value is given twice")
        if self.capacity_demand_veh_per_h <= max(self.demands_veh_per_h):
            raise ValueError(
                "capacity_demand_veh_per_h must exceed every demand of the grid (the capacity "
                "is the flow through the bottleneck with a queue upstream of it)"
            )
        for i, name in enumerate(self.scenarios):
            try:
                co, _ = load_co_scenario(name)
            except ScenarioError as exc:
                raise ValueError(f"scenarios.{i}: {exc}") from None
            if co.demand is None:
                raise ValueError(f"scenarios.{i}: {name} has no [demand] to vary")
            for mode in self.modes:
                try:
                    mode_scenario(co, mode)
                except ScenarioError as exc:
                    raise ValueError(f"modes: {exc}") from None
        return self

    @property
    def window(self) -> measures.Window:
        return measures.Window(self.warmup_s, self.warmup_s + self.measure_s)


def load_spec(name_or_path: str | Path, changes: dict[str, Any] | None = None) -> MatrixSpec:
    """A shipped matrix by name, or a file; ``changes`` replace its fields (the command's
    options). A bad specification is refused in one line naming the field."""
    path = Path(name_or_path)
    shipped = MATRICES / f"{path.stem}.toml"
    if not path.exists() and path.parent == Path(".") and shipped.exists():
        path = shipped
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        names = ", ".join(sorted(p.stem for p in MATRICES.glob("*.toml")))
        raise ScenarioError(f"{path}: no such matrix (shipped, by name: {names})") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from None
    data = {**data, **(changes or {})}
    try:
        return MatrixSpec.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(_problem(e["loc"], e["msg"]) for e in exc.errors())
        raise ScenarioError(f"{path}: {problems}") from None


def _problem(loc: tuple[int | str, ...], message: str) -> str:
    """``field: message``; a check over several fields names them in its message."""
    message = message.removeprefix("Value error, ")
    return f"{'.'.join(str(p) for p in loc)}: {message}" if loc else message


@dataclass(frozen=True)
class Task:
    """One run: a cell of the grid (or a capacity run), a seed, a mode."""

    scenario: str
    demand_veh_per_h: float
    cav_share: float
    seed: int
    mode: str
    warmup_s: float
    measure_s: float
    transport: str
    capacity: bool = False
    tuned: tuple[tuple[str, float], ...] = ()
    """Fields of the scenario's ``[baselines.lc2013_tuned]`` replaced (the tuning search)."""

    @property
    def key(self) -> str:
        kind = "capacity" if self.capacity else "cell"
        tuned = "".join(f"/{k}={v:g}" for k, v in self.tuned)
        return (
            f"{kind}/{self.scenario}/{self.demand_veh_per_h:g}/{self.cav_share:g}/"
            f"{self.seed}/{self.mode}/{self.warmup_s:g}+{self.measure_s:g}/{self.transport}"
            f"{tuned}"
        )

    @property
    def cost(self) -> float:
        """A guess of its wall time, to start the longest first."""
        sp = RunMode(self.mode).controller_mode is not None
        return (30.0 if sp else 1.0) * self.demand_veh_per_h * (self.warmup_s + self.measure_s)


def tasks_of(spec: MatrixSpec) -> list[Task]:
    """Every run of the matrix (the capacity runs too), the longest first."""

    def task(scenario: str, demand: float, share: float, seed: int, mode: str) -> Task:
        return Task(
            scenario,
            demand,
            share,
            seed,
            mode,
            spec.warmup_s,
            spec.measure_s,
            spec.transport,
            capacity=demand == spec.capacity_demand_veh_per_h,
        )

    tasks = [
        task(scenario, demand, share, seed, mode.value)
        for scenario in spec.scenarios
        for demand in spec.demands_veh_per_h
        for share in spec.cav_shares
        for seed in spec.seeds
        for mode in spec.modes
    ]
    tasks += [
        task(scenario, spec.capacity_demand_veh_per_h, share, seed, CAPACITY_MODE.value)
        for scenario in spec.scenarios
        for share in spec.cav_shares
        for seed in spec.seeds
    ]
    return sorted(tasks, key=lambda t: -t.cost)


def task_scenario(task: Task) -> tuple[CoScenario, Any]:
    """The scenario of a task: its demand, CAV share and seed, the demand entering over the
    whole run, the reports by the matrix's transport."""
    co, ccc = load_co_scenario(task.scenario)
    duration = task.warmup_s + task.measure_s
    data = co.model_dump()
    data["meta"]["seed"] = task.seed
    data["sumo"]["duration_s"] = duration
    data["demand"].update(
        flow_veh_per_h=task.demand_veh_per_h, cav_share=task.cav_share, end_s=duration
    )
    data["bridge"]["transport"] = task.transport
    if task.tuned:
        data["baselines"]["lc2013_tuned"] = {
            **data["baselines"]["lc2013_tuned"],
            **dict(task.tuned),
        }
    return CoScenario.model_validate(data), ccc
