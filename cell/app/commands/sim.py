"""`cell bench sim`: physics cost of the MuJoCo cell per pile size (settled and under a rough grab)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from cell.app.cli import bench_app, console
from cell.base.errors import ConfigError
from cell.base.parts import load_library, part_from_library
from cell.runtime.config_loading import load_config


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"--parts: expected comma-separated counts like 50,150,300, got '{text}'") from None
    if not sizes or any(not 0 <= n <= 400 for n in sizes):
        raise ConfigError(f"--parts: each count must be in 0…400, got '{text}'")
    return sizes


@bench_app.command("sim")
def bench_sim(
    parts: Annotated[str, typer.Option("--parts", help="pile sizes, comma-separated")] = "50,150,300",
    part: Annotated[str, typer.Option("--part", help="part type in the library")] = "m5_nut",
    seed: Annotated[int, typer.Option("--seed")] = 0,
    config: Annotated[Path, typer.Option("--config", "-c", help="cell config")] = Path("config/sim.yaml"),
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object per pile size on stdout")] = False,
) -> None:
    """Per pile size: ms per physics step and real-time factor (settled, and with the gripper
    grabbing through the pile), and the pile's settle time in sim and wall seconds."""
    import sim_backend  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
    from sim_backend.bench import bench_pile

    loaded = load_config(config)
    library = load_library(loaded.resolve(loaded.config.parts_dir))
    part_from_library(library, part)
    rows = []
    for n in _sizes(parts):
        if not as_json:
            console.print(f"[dim]benchmarking {n} × {part}…[/]")
        row = bench_pile(loaded.config, library, n, part=part, seed=seed)
        rows.append(row)
        if as_json:
            sys.stdout.write(json.dumps(row.as_dict()) + "\n")
            sys.stdout.flush()
    if as_json:
        return
    table = Table(title=f"MuJoCo cell, {part}, timestep {loaded.config.sim.physics.timestep_s * 1e3:g} ms")
    columns = {
        "parts": lambda r: str(r.parts),
        "settled\nms/step": lambda r: f"{r.settled_ms_per_step:.3f}",
        "settled\nRTF": lambda r: f"{r.settled_rtf:.1f}",
        "grab\nms/step": lambda r: f"{r.grab_ms_per_step:.2f}",
        "grab cpu\nms/step": lambda r: f"{r.grab_cpu_ms_per_step:.2f}",
        "grab\nRTF": lambda r: f"{r.grab_rtf:.2f}",
        "grab cpu\nRTF": lambda r: f"{r.grab_cpu_rtf:.2f}",
        "awake\ndof": lambda r: str(r.grab_peak_awake_dof),
        "settle\nsim s": lambda r: f"{r.settle_sim_s:.2f}",
        "settle\nwall s": lambda r: f"{r.settle_wall_s:.2f}",
        "held": lambda r: str(r.parts_grabbed),
        "load": lambda r: f"{r.load_average_1min:.1f}",
    }
    for col in columns:
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(*(fmt(r) for fmt in columns.values()))
    Console(width=130).print(table)
    console.print(
        "[dim]RTF: sim s per wall s. cpu: per CPU second of this process (the idle-core figure "
        "when other jobs share the cores). awake dof: most dofs awake during the grab.[/]"
    )
