"""`ccc drivers`: what the SP has learned of each human driver's response to the costs
(docs/learning.md), read from a running service with the auditor's (or the operator's)
token.

ccc drivers list --server URL [--stubborn] [--json]
ccc drivers show ID --server URL [--evidence] [--json]

``list`` prints one line per driver (maneuvers seen, the predicted compliance at zero
costs, the sensitivities with their standard deviations, the stubborn flag); ``show``
prints one driver's model, and with ``--evidence`` the maneuvers behind it. ``--json``
prints the service's answers as they are. Refused input and unknown drivers: one line on
stderr, exit code 1.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Any

import typer

from sim_client.failures import guarded

if TYPE_CHECKING:
    from sim_client.sdk import AuditorClient
    from wire.learning import DriverModelRead

drivers_cli = typer.Typer(
    no_args_is_help=True, help="The drivers' learned responses to the costs (docs/learning.md)."
)

ServerOption = Annotated[str, typer.Option(help="The running service's URL.")]
AuditorOption = Annotated[
    str | None,
    typer.Option(envvar="CCC_AUDITOR_TOKEN", help="The auditor's (or operator's) token."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print the answers as JSON.")]


class DriversFailure(Exception):
    """Refused input: one line on stderr, exit code 1."""


def auditor_client(server: str, token: str | None) -> AuditorClient:
    """The auditor's client of the service at ``server`` (tests replace this)."""
    from sim_client.sdk import AuditorClient

    if not token:
        raise DriversFailure(
            "--server needs the auditor token (--auditor-token or CCC_AUDITOR_TOKEN)"
        )  # noqa: ISC001
    return AuditorClient(server, token)


def line_of(model: DriverModelRead) -> str:
    g, i = model.sensitivity_global, model.sensitivity_individual
    flag = "STUBBORN" if model.stubborn else ""
    return (
        f"{model.vehicle_id:<20} {model.maneuvers:>5} {model.compliance_at_zero_costs:>6.2f} "
        f"{g.mean:>7.2f}±{g.sd:<5.2f} {i.mean:>7.2f}±{i.sd:<5.2f} {model.prior_weight:>5.2f} "
        f"{flag}"
    ).rstrip()


HEADER = f"{'driver':<20} {'seen':>5} {'P(0,0)':>6} {'theta_c':>13} {'theta_i':>13} {'eq.5':>5}"


@drivers_cli.command("list")
def list_drivers(
    server: ServerOption,
    auditor_token: AuditorOption = None,
    stubborn: Annotated[bool, typer.Option(help="Only the drivers flagged stubborn.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Every driver the SP has learned about."""
    with guarded(DriversFailure):
        with auditor_client(server, auditor_token) as client:
            models = list(client.all_driver_models(True if stubborn else None))
        if as_json:
            typer.echo(json.dumps([m.model_dump(mode="json") for m in models], indent=2))
            return
        typer.echo(HEADER)
        for model in models:
            typer.echo(line_of(model))


@drivers_cli.command("show")
def show_driver(
    driver_id: Annotated[str, typer.Argument(help="The driver's station id.")],
    server: ServerOption,
    auditor_token: AuditorOption = None,
    evidence: Annotated[bool, typer.Option(help="Also the evidence of each maneuver.")] = False,
    as_json: JsonOption = False,
) -> None:
    """One driver's learned model (and the evidence behind it)."""
    with guarded(DriversFailure):
        with auditor_client(server, auditor_token) as client:
            model = client.driver_model(driver_id)
            pages = []
            after: int | None = None
            while evidence:
                page = client.driver_evidence(driver_id, after)
                pages += page.items
                if page.next_after is None:
                    break
                after = page.next_after
        if as_json:
            answer: dict[str, Any] = {"model": model.model_dump(mode="json")}
            if evidence:
                answer["evidence"] = [e.model_dump(mode="json") for e in pages]
            typer.echo(json.dumps(answer, indent=2))
            return
        typer.echo(HEADER)
        typer.echo(line_of(model))
        for e in pages:
            rate = sum(e.compliance) / e.ticks if e.ticks else float("nan")
            typer.echo(f"  {e.maneuver_id}: {e.ticks} ticks, complied {rate:.2f}")
