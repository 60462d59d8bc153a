"""`cell check` and `cell recover`: hardware bring-up and the operator's protective-stop recovery."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from cell.app.cli import app, console
from cell.runtime.config_loading import load_config
from cell.runtime.registry import device_options

ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="cell config YAML (e.g. config/hil.yaml)")]


@app.command("check")
def check(config: ConfigOpt) -> None:
    """Connect to every configured device, print what it is and one live reading.

    It only connects (never `activate()`): nothing is moved, actuated or stopped."""
    from cell.runtime.device_check import check_devices

    loaded = load_config(config)
    results = check_devices(loaded)
    table = Table(title=f"cell check: {config}")
    for column in ("device", "backend", "connected", "firmware / version", "live reading"):
        table.add_column(column)
    for r in results:
        connected = "[green]yes[/]" if r.connected else "[red]no[/]"
        reading = r.reading if r.ok else f"[red]{r.error}[/]"
        table.add_row(r.device, r.backend, connected, r.version, reading)
    Console().print(table)
    failed = [r for r in results if not r.ok]
    for r in failed:
        console.print(f"[bold red]FAILED[/] {r.device} ({r.backend}): {r.error}")
    if failed:
        raise typer.Exit(1)
    console.print(f"[green]all {len(results)} devices answered[/]")


@app.command("recover")
def recover(
    config: ConfigOpt,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="do not ask for confirmation")] = False,
) -> None:
    """Unlock the arm's protective stop and restart its control script (the cause must be cleared).

    Unlike `cell check`, this takes control of the arm: the driver's `recover()` connects and
    activates it (on a UR, RTDE control), then `close()` gives control back."""
    from cell.runtime.factory import device_context

    loaded = load_config(config)
    backend = loaded.config.devices.arm.backend
    cls, options = device_options(loaded, "arm")
    if not hasattr(cls, "recover"):
        console.print(f"the '{backend}' arm has no protective stop to recover from")
        return
    if not yes:
        typer.confirm("Is the cause of the protective stop cleared and the cell safe to move?", abort=True)
    arm = cls.create("arm", options, device_context(loaded))
    try:
        answer = arm.recover()
        status = arm.status()
    finally:
        arm.close()
    console.print(
        f"arm: {answer or 'no protective stop was active'}; control script restarted; now {status.mode.value}"
    )
