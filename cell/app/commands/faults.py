"""`cell experiment faults`: the fault × outcome matrix with part conservation."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cell.app.cli import console, experiment_app
from cell.app.engines import ADDRESS_HELP, ENGINE_HELP, JOBS_HELP, EngineName, make_engine
from cell.app.environment import environment_record
from cell.app.experiments.faults import CLASSES, SCENARIOS, FaultRun, run_matrix
from cell.base.errors import ConfigError
from cell.runtime.config_loading import load_config


def _run_line(r: FaultRun) -> str:
    colour = {"recovered": "green", "safe-stopped": "yellow"}.get(r.outcome, "red")
    why = r.message or r.error or r.cycle_outcome
    return f"{r.fault:<20} seed {r.seed}: [{colour}]{r.outcome}[/] ({why})  wall {r.wall_s:.0f} s"


def _partial_runs(out: Path | None, resume: bool) -> tuple[Path | None, dict[tuple[str, int], FaultRun]]:
    """Where the finished runs are kept until the matrix completes, and those already there."""
    if out is None:
        if resume:
            raise ConfigError("--resume continues the matrix in --out DIR: name that folder")
        return None, {}
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "runs.partial.jsonl"
    if not partial.exists():
        return partial, {}
    if not resume:
        raise ConfigError(
            f"{out} holds an interrupted matrix ({partial.name}): continue it with --resume, "
            "or choose another --out"
        )
    previous: dict[tuple[str, int], FaultRun] = {}
    lines = partial.read_text(encoding="utf-8").splitlines()
    for line in lines:
        try:
            run = FaultRun(**json.loads(line))
        except (json.JSONDecodeError, TypeError):
            continue  # the line a kill cut short
        previous[(run.fault, run.seed)] = run
    partial.write_text("".join(json.dumps(asdict(r)) + "\n" for r in previous.values()), encoding="utf-8")
    return partial, previous


@experiment_app.command("faults")
def faults(
    config: Annotated[Path, typer.Option("--config", "-c", help="a sim config")] = Path("config/sim.yaml"),
    cycles_per_fault: Annotated[int, typer.Option(min=1, max=50, help="runs (one cycle each) per fault")] = 1,
    seed: Annotated[int, typer.Option(help="seed of the first run's pile; run k uses seed + k")] = 0,
    bin_count: Annotated[int, typer.Option(min=1, max=400, help="parts in the bin")] = 40,
    fault: Annotated[
        list[str] | None, typer.Option("--fault", help=f"only these faults (of {', '.join(SCENARIOS)})")
    ] = None,
    baseline: Annotated[bool, typer.Option(help="also run each seed without a fault, to compare")] = True,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")] = False,
    out: Annotated[Path | None, typer.Option(help="write faults.json here")] = None,
    jobs: Annotated[int | None, typer.Option(min=1, help=JOBS_HELP)] = None,
    engine: Annotated[EngineName, typer.Option(help=ENGINE_HELP)] = EngineName.local,
    address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
    resume: Annotated[
        bool, typer.Option(help="continue an interrupted matrix in --out: only its missing runs run")
    ] = False,
) -> None:
    """Inject each fault into a sim cycle: recovered, safe-stopped or crashed; every part counted."""
    partial, previous = _partial_runs(out, resume)

    def finished(r: FaultRun) -> None:
        console.print(_run_line(r), highlight=False)
        if partial is not None:
            with partial.open("a", encoding="utf-8") as fh:  # survives an interrupted matrix
                fh.write(json.dumps(asdict(r)) + "\n")

    result = run_matrix(
        load_config(config),
        faults=fault,
        cycles_per_fault=cycles_per_fault,
        seed=seed,
        bin_count=bin_count,
        baseline=baseline,
        engine=make_engine(engine.value, jobs=jobs, address=address),
        on_run=finished,
        previous=previous,
    )
    result["environment"] = environment_record()
    table = Table(title="fault × outcome")
    table.add_column("fault")
    for c in CLASSES:
        table.add_column(c, justify="right")
    for name, row in result["matrix"].items():
        table.add_row(name, *(str(row[c]) for c in CLASSES))
    console.print(table)
    t = result["totals"]
    verdict = "[green]targets met[/]" if result["targets_met"] else "[red]targets missed[/]"
    console.print(
        f"{verdict}: {t['crashes']} crashes, {t['unaccounted_parts']} unaccounted parts, "
        f"{t['dropped_reported']} dropped (reported), {len(t['safe_stops_not_naming_the_fault'])} "
        f"safe stops not naming the fault, {t['not_fired']} not fired; wall {result['wall_s']:.0f} s"
    )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "faults.json").write_text(json.dumps(result, indent=2))
        if partial is not None:
            partial.unlink(missing_ok=True)
        console.print(f"wrote {out / 'faults.json'}")
    if json_out:
        sys.stdout.write(json.dumps(result) + "\n")
