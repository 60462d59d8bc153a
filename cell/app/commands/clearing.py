"""`cell experiment clear`: empty whole bins and measure picks per hour, success per pick, what
is left and why (`cell.app.experiments.clearing`)."""

from __future__ import annotations

import json
import shlex
import sys
import time
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from cell.app.cli import console, experiment_app
from cell.app.commands.options import CameraProfileOpt
from cell.app.engines import ADDRESS_HELP, ENGINE_HELP, JOBS_HELP, EngineName, make_engine
from cell.base.errors import ConfigError


class CycleKind(StrEnum):
    pipelined = "pipelined"
    sequential = "sequential"
    both = "both"


def _parts(text: str, library: set[str]) -> tuple[str, ...]:
    from cell.app.experiments.compare import DEFAULT_PARTS

    if text.strip() == "all":
        return DEFAULT_PARTS
    names = tuple(dict.fromkeys(p.strip() for p in text.split(",") if p.strip()))
    unknown = [n for n in names if n not in library]
    if unknown or not names:
        raise ConfigError(
            f"--part: unknown part(s) {unknown or [text]}; name library parts (comma-separated) or "
            f"'all' (the eight Table II types); the library has: {', '.join(sorted(library))}"
        )
    return names


def _table(summary: dict[str, Any]) -> Table:
    from cell.app.experiments.clearing import table_rows

    p = summary["protocol"]
    table = Table(title=f"Bin clearing, {p['count']} parts, {p['speed']:.0%} speed (sim time)")
    columns = (
        "cycle",
        "part",
        "MPPH",
        "success / pick",
        "most left",
        "dropped",
        "empty grabs",
        "max tick ms",
    )
    for col in columns:
        table.add_column(col, justify="left" if col in ("cycle", "part") else "right")
    for kind, part, mpph, success, left, dropped in table_rows(summary):
        cells = [f"{mpph:.0f}", f"{100 * success:.1f} %", str(left), str(dropped)]
        if part != "all":
            table.add_row(kind, part, *cells, "", "")
            continue
        k = summary[kind]
        extra = [f"{100 * k['empty_rough_grab_rate']:.1f} %", f"{k['max_tick_ms']:.0f}"]
        table.add_row(f"[bold]{kind}", "[bold]all", *cells, *extra, end_section=True)
    return table


@experiment_app.command("clear")
def clear(
    part: Annotated[
        str, typer.Option(help="library part(s), comma-separated, or 'all' (the eight Table II types)")
    ] = "m5_nut",
    count: Annotated[int, typer.Option(min=1, max=400, help="parts in the bin at the start")] = 150,
    speed: Annotated[float, typer.Option(min=0.01, max=1.0, help="robot speed fraction")] = 1.0,
    seed: Annotated[int, typer.Option(help="first seed; the pile depends on (seed, part) only")] = 0,
    seeds: Annotated[int, typer.Option(min=1, help="clearings per part (seeds seed, seed+1, …)")] = 1,
    cycle: Annotated[
        CycleKind, typer.Option(help="the pipelined cycle, the sequential one, or both on the same piles")
    ] = CycleKind.pipelined,
    out: Annotated[
        Path, typer.Option(help="result folder: protocol.json, clearings.jsonl, summary.json")
    ] = Path("runs/clear"),
    jobs: Annotated[int | None, typer.Option(min=1, help=JOBS_HELP)] = None,
    engine: Annotated[EngineName, typer.Option(help=ENGINE_HELP)] = EngineName.local,
    address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
    config: Annotated[Path, typer.Option("--config", "-c", help="cell config, every device on sim")] = Path(
        "config/sim.yaml"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print summary.json on stdout")] = False,
    camera_profile: CameraProfileOpt = None,
) -> None:
    """Fill the bin with --count parts and run the two-stage cell until the bin and the tray are
    empty or the cell stops (it says why); report picks per hour over the whole clearing, success
    per pick, parts left and why, parts dropped, empty rough grabs and time per stage.

    `--cycle both` clears the same piles with the pipelined and the sequential cycle and prints
    the ratio of their picks per hour. Rerunning with the same options and --out continues."""
    from cell.app.experiments.clearing import (
        ClearingRecord,
        ClearProtocol,
        clear_specs,
        run_clearings,
        summarise,
    )
    from cell.app.report.figures import clearing_figure
    from cell.base.parts import load_library
    from cell.runtime.config_loading import load_config

    loaded = load_config(config)
    library = set(load_library(loaded.resolve(loaded.config.parts_dir)))
    protocol = ClearProtocol(
        parts=_parts(part, library),
        seeds=tuple(range(seed, seed + seeds)),
        count=count,
        speed=speed,
        config=str(config),
        cycles=("pipelined", "sequential") if cycle is CycleKind.both else (cycle.value,),
        camera_profile=camera_profile or "",
    )
    runner = make_engine(engine.value, jobs=jobs, address=address)
    total = len(clear_specs(protocol))
    done = [0]

    def on_clearing(r: ClearingRecord) -> None:
        done[0] += 1
        colour = "green" if r.ended == "cleared" and not r.dropped else "yellow"
        console.print(
            f"[{done[0]}/{total}] {r.part} seed {r.seed} ({r.cycle}): [{colour}]{r.ended}[/]; "
            f"{r.picks} picks in {r.sim_s:.0f} sim s = {r.picks_per_hour:.0f}/h, "
            f"success/pick {100 * r.success_per_pick:.1f} %, left {len(r.left)}, dropped {r.dropped}, "
            f"wall {r.wall_s:.0f} s"
        )
        for p in r.left:
            console.print(f"    left: {p.container} at ({p.x_m:.3f}, {p.y_m:.3f}): {p.reason}")

    t0 = time.perf_counter()
    records = run_clearings(protocol, out, engine=runner, on_clearing=on_clearing)
    wall_s = time.perf_counter() - t0
    summary = summarise(records, protocol, wall_s, shlex.join(["cell", *sys.argv[1:]]))
    (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    (out / "picks_per_hour.png").write_bytes(clearing_figure(records))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    console.print(_table(summary))
    if "pipelined_over_sequential" in summary:
        console.print(
            f"pipelined / sequential picks per hour, same piles: {summary['pipelined_over_sequential']:.2f}"
        )
    console.print(f"{len(records)} clearings, wall {wall_s:.0f} s; results and the plot in {out}")
