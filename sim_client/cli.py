"""The `ccc` command line."""

import typer

cli = typer.Typer(no_args_is_help=True, add_completion=False)


@cli.callback()
def _root() -> None:
    """Social Planner for mixed traffic."""


def main() -> None:
    cli()
