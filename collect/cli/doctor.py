"""`collect doctor`: the rig config against what is connected."""

from __future__ import annotations

from pathlib import Path
from typing import Never

import typer
from rich.table import Table

from collect.cli.common import app, console, fail
from collect.config import ConfigError, load_rig


@app.command()
def doctor(
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML (default: the simulated rig)."),
    listen: float = typer.Option(1.0, "--listen", help="Seconds to listen on each input stream's port."),
) -> Never:
    """What the rig config expects against what is connected: arm, hand, cameras, pedal, streams."""
    from collect.doctor import FAIL, OK, run_checks

    try:
        rig_cfg = load_rig(rig)
    except ConfigError as exc:
        fail(str(exc))
    checks = run_checks(rig_cfg, listen)
    table = Table(title=f"collect doctor: rig {rig_cfg.name} ({rig_cfg.source_file})")
    for col in ("item", "expected", "verdict", "detail"):
        table.add_column(col, overflow="fold")
    style = {OK: "green", FAIL: "red"}
    for c in checks:
        table.add_row(c.item, c.expected, f"[{style.get(c.verdict, 'yellow')}]{c.verdict}[/]", c.detail)
    console.print(table)
    failed = [c for c in checks if c.verdict == FAIL]
    console.print(
        f"[bold]{'ready' if not failed else f'{len(failed)} problem(s)'}[/]: "
        f"{sum(c.verdict == OK for c in checks)} ok, {sum(c.verdict == 'warn' for c in checks)} warn, "
        f"{len(failed)} fail"
    )
    raise typer.Exit(1 if failed else 0)
