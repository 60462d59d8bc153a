"""`cell bench engines`: one sweep on the local pool and on Ray, side by side (wall time, identity)."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cell.app.cli import bench_app, console
from cell.app.engines import ADDRESS_HELP, Engine, LocalEngine, RayEngine, task_overhead_ms
from perception.singulation import METHODS

WALL_FIELDS = ("wall_s",)


def _sweep(engine: Engine, config: Path, specs: list, label: str) -> tuple[float, list[dict[str, Any]]]:
    """Run the singulation `specs` on `engine` behind a progress bar; (wall s, rows without wall fields)."""
    from cell.app.experiments.singulation import run_experiment

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as progress:
        task = progress.add_task(label, total=len(specs))
        t0 = time.perf_counter()
        results = run_experiment(config, specs, engine=engine, on_result=lambda _r: progress.advance(task))
        wall_s = time.perf_counter() - t0
    rows = [{k: v for k, v in asdict(r).items() if k not in WALL_FIELDS} for r in results]
    return wall_s, rows


@bench_app.command("engines")
def bench_engines(
    trials: Annotated[int, typer.Option(min=1, help="singulation trials in the sweep")] = 32,
    size: Annotated[int, typer.Option(min=1, help="parts per cluster (trial length grows with it)")] = 3,
    jobs: Annotated[int, typer.Option(min=1, help="local workers, and the local Ray's CPUs")] = 2,
    address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
    seed: Annotated[int, typer.Option(help="base seed of the trials")] = 0,
    config: Annotated[Path, typer.Option(help="cell config, every device on the sim backend")] = Path(
        "config/sim.yaml"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print the figures as JSON on stdout")] = False,
) -> None:
    """The same singulation sweep with `--engine local --jobs N` and on Ray: both wall times, their
    ratio, Ray's per-task overhead and whether the results are identical trial for trial."""
    from cell.app.experiments.singulation import trial_specs

    methods = list(METHODS)
    specs = trial_specs([size], math.ceil(trials / len(methods)), methods, seed)[:trials]
    local_s, local_rows = _sweep(LocalEngine(jobs), config, specs, f"local pool ({jobs} workers)")
    ray = RayEngine(address=address, jobs=jobs)
    t0 = time.perf_counter()
    ray.connect()
    try:
        connect_s = time.perf_counter() - t0
        ray_s, ray_rows = _sweep(ray, config, specs, "ray")
        overhead_ms = task_overhead_ms(ray)
    finally:
        ray.close()
    differ = [i for i, (a, b) in enumerate(zip(local_rows, ray_rows, strict=True)) if a != b]
    figures = {
        "trials": len(specs),
        "cluster_size": size,
        "jobs": jobs,
        "ray_address": address or "local (started for the benchmark)",
        "local_wall_s": round(local_s, 2),
        "ray_wall_s": round(ray_s, 2),
        "ratio": round(ray_s / local_s, 3),
        "ray_connect_s": round(connect_s, 2),
        "ray_task_overhead_ms": round(overhead_ms, 2),
        "identical": not differ,
        "differing_trials": differ,
    }
    if as_json:
        typer.echo(json.dumps(figures, indent=2))
        return
    table = Table(title=f"{len(specs)} singulation trials (clusters of {size})")
    table.add_column("engine")
    table.add_column("wall s", justify="right")
    table.add_row(f"local --jobs {jobs}", f"{local_s:.1f}")
    table.add_row(f"ray ({figures['ray_address']})", f"{ray_s:.1f}")
    console.print(table)
    same = "[green]identical[/]" if not differ else f"[red]{len(differ)} trials differ[/]"
    console.print(
        f"ray / local = {figures['ratio']:.3f}; results {same}; ray connect {connect_s:.1f} s (not counted), "
        f"per-task overhead {overhead_ms:.1f} ms"
    )
