"""`cell experiment generalise`: random catalogue parts added as a user adds one (the README's
teach-in), then picked by the two-stage cell (`cell.app.experiments.generalise`)."""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from cell.app.cli import console, experiment_app
from cell.app.commands.options import CameraProfileOpt
from cell.app.engines import LocalEngine, default_jobs
from cell.base.errors import ConfigError


def parse_pile(text: str) -> tuple[int, int]:
    """`--pile MIN-MAX` (or one number) as (min, max)."""
    lo, sep, hi = text.partition("-")
    try:
        pile = (int(lo), int(hi if sep else lo))
    except ValueError:
        raise ConfigError(f"--pile {text!r}: give MIN-MAX parts in the bin, e.g. 100-200") from None
    return pile


_SHORT = {
    "across_flats": "AF",
    "thickness": "t",
    "hole_diameter": "hole",
    "outer_diameter": "OD",
    "inner_diameter": "ID",
    "diameter": "d",
    "length": "L",
    "head_height": "head h",
    "shank_diameter": "shank",
    "head_across_flats": "head AF",
    "head_diameter": "head d",
}


def _dims(dims: dict[str, Any]) -> str:
    return " ".join(f"{_SHORT.get(k, k)} {v:g}" for k, v in dims.items() if k != "shape")


def _table(summary: dict[str, Any]) -> Table:
    table = Table(title="Random catalogue parts, two-stage (sim time)")
    for col in ("part", "mm", "L/W", "kg/m³", "ok", "picks/h", "empty grabs", "failures"):
        table.add_column(col, justify="left" if col in ("part", "mm", "failures") else "right")
    for r in summary["parts"]:
        run = r["run"]
        n = max(run.get("planned_cycles", 0), len(r["cycles"]))
        failures = ", ".join(f"{k} ×{v}" for k, v in (run.get("failures") or {}).items())
        colour = "green" if r["success_rate"] >= 0.8 else "red"
        table.add_row(
            r["part"].removeprefix("gen_"),
            f"M{r['thread_mm']:g}: {_dims(r['dimensions_mm'])}",
            f"{r['aspect_ratios']['axial']:.2f}",
            f"{r['density_kg_m3']:.0f}",
            f"[{colour}]{r['successes']}/{n}",
            f"{run.get('picks_per_hour') or 0:.0f}",
            str(run.get("empty_rough_grabs", "—")),
            "error" if r["error"] else failures,
        )
    return table


@experiment_app.command("generalise")
def generalise(
    parts: Annotated[int, typer.Option(min=1, max=500, help="random catalogue parts to add and pick")] = 30,
    seed: Annotated[int, typer.Option(help="seed of the parts and of their piles")] = 0,
    cycles: Annotated[int, typer.Option(min=1, help="two-stage cycles per part, each from a fresh pile")] = 5,
    pile: Annotated[str, typer.Option(help="parts in the bin per cycle, MIN-MAX")] = "100-200",
    speed: Annotated[float, typer.Option(min=0.01, max=1.0, help="robot speed fraction")] = 1.0,
    teach_scenes: Annotated[
        int,
        typer.Option(min=8, help="teach-in scenes per part (`cell synth density --scenes`; the README's 60)"),
    ] = 60,
    out: Annotated[
        Path, typer.Option(help="result folder: protocol.json, parts.jsonl, summary.json, the plot, parts/")
    ] = Path("runs/generalise"),
    jobs: Annotated[
        int | None, typer.Option(min=1, help="parts run side by side (default: this machine's cores)")
    ] = None,
    config: Annotated[Path, typer.Option("--config", "-c", help="cell config, every device on sim")] = Path(
        "config/sim.yaml"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print summary.json on stdout")] = False,
    camera_profile: CameraProfileOpt = None,
) -> None:
    """Draw random catalogue parts (every family, M2–M10, lengths 0.3–4× the width, brass / steel
    / nylon), add each as the README's *Adding a part* says (its part file, the density teach-in)
    and run short two-stage runs on it; report success, picks per hour, empty rough grabs and
    failure reasons per part, and plot success against the parts' aspect ratios.

    The committed density checkpoint is never written: each part's calibration goes to a copy
    in --out. Rerunning with the same options and --out continues where a run stopped."""
    from cell.app.experiments.generalise import (
        FIGURE_FILE,
        PartResult,
        draw_parts,
        make_protocol,
        run_generalise,
        save_outputs,
        summarise,
    )

    protocol = make_protocol(
        config,
        parts=parts,
        seed=seed,
        cycles=cycles,
        pile=parse_pile(pile),
        speed=speed,
        teach_scenes=teach_scenes,
        camera_profile=camera_profile or "",
    )
    draw = draw_parts(protocol)
    if draw.refusals:
        console.print(f"{len(draw.refusals)} draws refused and drawn again: {draw.refusal_counts()}")

    def on_part(r: PartResult) -> None:
        n = max(r.planned_cycles, len(r.cycles))
        colour = "green" if r.success_rate >= 0.8 else "red"
        why = r.error or "; ".join(f"{k} ×{v}" for k, v in (r.run.get("failure_reasons") or {}).items())
        pph = r.run.get("picks_per_hour") or 0
        console.print(
            f"[{r.index + 1}/{len(draw.parts)}] {r.part} (M{r.thread_mm:g},"
            f" L/W {r.aspect_ratios['axial']:.2f}, {r.material}): [{colour}]{r.successes}/{n}[/],"
            f" {pph:.0f} picks/h, empty grabs {r.run.get('empty_rough_grabs', '—')}, wall {r.wall_s:.0f} s"
            + (f"; {why}" if why else ""),
            soft_wrap=True,
        )

    t0 = time.perf_counter()
    engine = LocalEngine(jobs or default_jobs())
    results = run_generalise(protocol, out, draw=draw, engine=engine, on_part=on_part)
    wall_s = time.perf_counter() - t0
    summary = summarise(results, protocol, draw, wall_s, command=shlex.join(["cell", *sys.argv[1:]]))
    save_outputs(out, summary, results)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    console.print(_table(summary))
    t = summary["targets"]
    console.print(
        f"success over all cycles {100 * summary['success_rate']:.1f} % (target ≥ 95 %:"
        f" {'met' if t['success_rate']['met'] else 'NOT met'}); parts below 80 %:"
        f" {', '.join(summary['parts_below_target']) or 'none'}; {summary['picks_per_hour']:.0f} picks/h"
    )
    console.print(f"{len(results)} parts, wall {wall_s:.0f} s; results and {FIGURE_FILE} in {out}")
