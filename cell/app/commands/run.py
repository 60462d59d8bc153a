"""`cell run`, `cell tree`, `cell replay`: run cycles, dump the tree, re-render a tick log."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import py_trees
import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.prompt import Confirm

from cell.app.cli import app, console
from cell.app.commands.options import CameraProfileOpt
from cell.app.environment import environment_record
from cell.app.runner import CellRun, CycleRecord, RunInterrupted, RunOptions, RunSummary, resume_options
from cell.base.errors import CellError
from cell.runtime.config_loading import load_config
from cell.runtime.ticklog import replay as replay_log
from trees.access import access_tree
from trees.builders import build_tree


class Strategy(StrEnum):
    two_stage = "two-stage"
    one_stage = "one-stage"


class Rough(StrEnum):
    auto = "auto"
    density = "density"
    depth = "depth"


class TreeFormat(StrEnum):
    ascii = "ascii"
    unicode = "unicode"
    dot = "dot"
    svg = "svg"
    png = "png"


ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="cell config YAML (e.g. config/sim.yaml)")]


def _cycle_line(r: CycleRecord) -> str:
    colour = "green" if r.outcome == "success" else "red"
    why = r.message or r.gave_up or r.fault
    extra = f" ({why})" if r.outcome != "success" and why else ""
    if r.belief_disagrees:
        extra += f" [yellow](the tree believed: {r.believed})[/]"
    dropped = f"  dropped {r.dropped_truth}" if r.dropped_truth else ""
    return (
        f"cycle {r.cycle + 1:3d}: [{colour}]{r.outcome:<10}[/]{extra}  sim {r.sim_s:6.1f} s  "
        f"wall {r.wall_s:6.1f} s  singulations {r.singulations}  rough grabs {r.rough_grabs}  "
        f"placed {r.placed_truth if r.placed_truth is not None else r.placed_camera}{dropped}"
    )


def _summary_lines(s: RunSummary) -> str:
    disagreed = sum(c.belief_disagrees for c in s.cycles)
    belief = f", the tree's belief ≠ truth in {disagreed}" if disagreed else ""
    return (
        f"{len(s.cycles)} cycles: success {s.success_rate * 100:.1f} %{belief}, "
        f"mean cycle {s.mean_cycle_s:.1f} s (sim), {s.picks_per_hour:.0f} picks/h (sim), "
        f"wall {s.wall_s:.1f} s"
    )


@app.command()
def run(
    config: ConfigOpt = Path("config/sim.yaml"),
    cycles: Annotated[int | None, typer.Option(min=1, help="cycles in the run (default 1)")] = None,
    seed: Annotated[int, typer.Option(help="seed of the pile and of every random choice")] = 0,
    strategy: Annotated[
        Strategy, typer.Option(help="two-stage (the paper) or one-stage (baseline)")
    ] = Strategy.two_stage,
    part: Annotated[str | None, typer.Option(help="part type in the bin (default: sim.bin_part)")] = None,
    bin_count: Annotated[
        int | None, typer.Option(min=0, max=400, help="parts in the bin (default: sim.bin_count)")
    ] = None,
    speed: Annotated[
        float, typer.Option(min=0.01, max=1.0, help="robot speed fraction, as on the UR pendant")
    ] = 1.0,
    rough: Annotated[
        Rough, typer.Option(help="rough-grasp estimator (auto: the config's task.rough_estimator)")
    ] = Rough.auto,
    log_dir: Annotated[Path | None, typer.Option(help="write ticks.jsonl and cycles.jsonl here")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")] = False,
    resume: Annotated[
        Path | None, typer.Option(help="continue the run logged in this --log-dir (its totals and settings)")
    ] = None,
    unattended: Annotated[
        bool, typer.Option(help="nobody to ask: what needs the operator (an empty bin) safe-stops the cycle")
    ] = False,
    camera_profile: CameraProfileOpt = None,
) -> None:
    """Run pick cycles and report each one; Ctrl-C runs SafeState and keeps the logs."""
    if resume is not None:
        config, options = resume_options(resume, cycles)
        runner = CellRun(load_config(config), options)
        console.print(f"resuming {resume}: {len(runner.previous)} of {options.cycles} cycles already done")
    else:
        options = run_options(strategy, cycles or 1, seed, part, bin_count, speed, rough, log_dir)
        runner = CellRun(load_config(config), dataclasses.replace(options, camera_profile=camera_profile))
    _run_and_report(runner, json_out, unattended=unattended)


def run_options(
    strategy: Strategy,
    cycles: int,
    seed: int,
    part: str | None,
    bin_count: int | None,
    speed: float,
    rough: Rough,
    log_dir: Path | None,
) -> RunOptions:
    """The run options the command line names (`cell run`, `cell serve`)."""
    return RunOptions(
        strategy=strategy.value,
        cycles=cycles,
        seed=seed,
        part=part,
        bin_count=bin_count,
        speed=speed,
        rough=rough.value,
        log_dir=log_dir,
    )


def _run_and_report(runner: CellRun, json_out: bool, *, unattended: bool = False) -> None:
    options = runner.options
    log_dir = options.log_dir
    successes = sum(r.outcome == "success" for r in runner.previous)
    placed = sum((r.placed_truth if r.placed_truth is not None else r.placed_camera) for r in runner.previous)
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} cycles"),
        TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )
    task = progress.add_task(
        options.strategy, total=options.cycles, completed=len(runner.previous), status=""
    )

    def on_tick(stage: str, cycle: int) -> None:
        progress.update(
            task,
            description=f"cycle {cycle + 1}: {stage:<22}",
            status=f"placed {placed}, success {successes}/{cycle}",
        )

    def on_cycle(record: CycleRecord) -> None:
        nonlocal successes, placed
        successes += record.outcome == "success"
        placed += record.placed_truth if record.placed_truth is not None else record.placed_camera
        progress.advance(task)
        progress.console.print(_cycle_line(record), highlight=False)

    def on_operator(request: str) -> bool:
        progress.stop()
        try:
            return Confirm.ask(f"[bold yellow]operator:[/] {request}. Done?", console=console)
        finally:
            progress.start()

    console.print(
        f"[bold]{options.strategy}[/] on {runner.ctx.part.name} (rough: {runner.rough_name}), "
        f"backends {runner.cell.backends}",
        highlight=False,
    )
    try:
        with progress:
            summary = runner.run(
                on_tick=on_tick, on_cycle=on_cycle, on_operator=None if unattended else on_operator
            )
    except RunInterrupted as exc:
        console.print(f"[bold yellow]interrupted[/]: {exc}. {_summary_lines(exc.summary)}")
        if json_out:
            sys.stdout.write(json.dumps(_json_summary(exc.summary)) + "\n")
        raise typer.Exit(130) from None
    console.print(_summary_lines(summary), highlight=False)
    if log_dir is not None:
        console.print(f"logs: {log_dir / 'ticks.jsonl'}, {log_dir / 'cycles.jsonl'}")
    if json_out:
        sys.stdout.write(json.dumps(_json_summary(summary)) + "\n")
    if summary.stopped:
        console.print(f"[bold red]safe-stopped after {len(summary.cycles)} cycle(s)[/]: {summary.stopped}")
        raise typer.Exit(3)


def _json_summary(summary: RunSummary) -> dict:
    """`--json`'s object: the run's summary and the environment it ran in."""
    return {**summary.to_json(), "environment": environment_record()}


def render_tree(strategy: str, fmt: str, cfg_path: Path, *, blackboard: bool = False) -> str | bytes:
    """The tree in `fmt`; `blackboard`: with the keys each leaf reads and writes."""
    cfg = load_config(cfg_path).config
    root = build_tree(
        strategy,
        target_count=cfg.task.target_count,
        max_rough_grabs=cfg.task.max_rough_grabs,
        singulation_budget=cfg.task.singulation_budget,
        max_fine_attempts=cfg.task.max_fine_attempts,
        keep_tray_leftovers=cfg.task.keep_tray_leftovers,
        pipelined=cfg.task.pipelined,
    )
    if fmt in ("ascii", "unicode") and blackboard:
        return access_tree(root, unicode=fmt == "unicode")
    if fmt == "ascii":
        return py_trees.display.ascii_tree(root)
    if fmt == "unicode":
        return py_trees.display.unicode_tree(root)
    dot = py_trees.display.dot_tree(root, with_blackboard_variables=blackboard).to_string()
    if fmt == "dot":
        return dot
    try:
        done = subprocess.run(
            ["dot", f"-T{fmt}"], input=dot.encode(), capture_output=True, check=True, timeout=60
        )
    except FileNotFoundError:
        raise CellError(
            f"--format {fmt} needs Graphviz's `dot`: apt-get install graphviz (or use --format dot)"
        ) from None
    except subprocess.CalledProcessError as exc:
        raise CellError(f"dot failed: {exc.stderr.decode(errors='replace')[:300]}") from None
    return done.stdout


@app.command()
def tree(
    config: ConfigOpt = Path("config/sim.yaml"),
    strategy: Annotated[Strategy, typer.Option()] = Strategy.two_stage,
    format: Annotated[TreeFormat, typer.Option("--format", "-f")] = TreeFormat.unicode,  # noqa: A002
    out: Annotated[Path | None, typer.Option(help="write here instead of stdout")] = None,
    blackboard: Annotated[
        bool, typer.Option("--blackboard", help="show the blackboard keys each leaf reads and writes")
    ] = False,
) -> None:
    """Dump the behaviour tree as text, Graphviz dot, SVG or PNG."""
    result = render_tree(strategy.value, format.value, config, blackboard=blackboard)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(result if isinstance(result, bytes) else result.encode())
        console.print(f"wrote {out}")
    elif isinstance(result, bytes):
        if format is TreeFormat.svg:
            sys.stdout.write(result.decode())
        else:
            raise CellError("--format png is binary: give --out FILE.png")
    else:
        sys.stdout.write(result if result.endswith("\n") else result + "\n")


@app.command()
def replay(
    logfile: Annotated[Path, typer.Argument(help="a ticks.jsonl written by `cell run --log-dir`")],
    tick: Annotated[int | None, typer.Option(help="show only this tick")] = None,
) -> None:
    """Re-render a recorded run tick by tick (tree with statuses and feedback)."""
    if not logfile.exists():
        raise CellError(f"{logfile}: no such tick log (write one with `cell run --log-dir DIR`)")
    for block in replay_log(logfile, tick):
        sys.stdout.write(block + "\n\n")
