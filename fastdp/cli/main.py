"""The `fastdp` command: a Typer app; each sub-command lives in its own module."""

from __future__ import annotations

import importlib
import sys

import typer
from rich.console import Console
from rich.markup import escape

from fastdp import __version__
from fastdp.errors import FastDPError

app = typer.Typer(
    name="fastdp",
    help="Fast, deployable diffusion policies on point clouds: collect, train, eval, export.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# Each module defines `register(app)`; the order is the order in `fastdp --help`.
_COMMAND_MODULES = [
    "tasks",
    "collect",
    "data",
    "importer",
    "train",
    "info",
    "eval",
    "export",
    "bench",
]


def _version(value: bool) -> None:
    if value:
        print(f"fastdp {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Fast, deployable diffusion policies on point clouds."""


for _name in _COMMAND_MODULES:
    importlib.import_module(f"fastdp.cli.{_name}").register(app)


def main() -> None:
    """Console-script entry: user errors become one red line and exit code 2."""
    try:
        app()
    except FastDPError as exc:
        # escape: a message such as "pip install 'fastdp[viz]'" is not rich markup
        message = escape(str(exc))
        Console(stderr=True).print(
            f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True
        )
        sys.exit(2)
    except KeyboardInterrupt:
        Console(stderr=True).print("[yellow]interrupted[/]")
        sys.exit(130)


if __name__ == "__main__":
    main()
