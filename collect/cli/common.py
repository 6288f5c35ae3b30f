"""What every command group shares: the Typer apps, the consoles and ``fail``."""

from __future__ import annotations

from typing import NoReturn

import typer
from rich.console import Console

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    help="Teleoperation data collection with a virtual-robot preview.",
)
bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks (each ends with one JSON line).")
app.add_typer(bench_app, name="bench")
calibrate_app = typer.Typer(
    no_args_is_help=True, help="Calibrations: the glove per operator, the cameras, printable tags."
)
app.add_typer(calibrate_app, name="calibrate")
console = Console()
err_console = Console(stderr=True)


def fail(message: str, code: int = 2) -> NoReturn:
    """One line on stderr, then exit (2: an expected failure such as a bad config or file)."""
    from rich.markup import escape

    # Escaped: a message quotes paths and commands (`pkg[extra]`, `[1, 2]`), which rich would read as markup.
    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


train_app = typer.Typer(no_args_is_help=True, help="Self-collision networks (CPN + CCN) for the hand.")
app.add_typer(train_app, name="train-collision")
