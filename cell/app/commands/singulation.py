"""`cell experiment singulation`: the paper's Fig. 7 (singulation actions per cluster size)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cell.app.cli import console, experiment_app
from cell.app.engines import ADDRESS_HELP, ENGINE_HELP, JOBS_HELP, EngineName, make_engine
from cell.base.errors import ConfigError
from perception.singulation import METHODS


def _ints(text: str, option: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(f"{option}: expected comma-separated integers, got '{text}'") from None
    if not values or min(values) < 1:
        raise ConfigError(f"{option}: expected positive integers, got '{text}'")
    return values


@experiment_app.command("singulation")
def singulation(
    out: Annotated[Path, typer.Option(help="output folder: trials.csv, singulation_fig7.png, summary.json")],
    sizes: Annotated[str, typer.Option(help="cluster sizes (parts per cluster)")] = "2,3,4,6,10,20",
    trials: Annotated[int, typer.Option(min=1, help="trials per size and method")] = 5,
    methods: Annotated[str, typer.Option(help="singulation methods")] = ",".join(METHODS),
    jobs: Annotated[int | None, typer.Option(min=1, help=JOBS_HELP)] = None,
    engine: Annotated[EngineName, typer.Option(help=ENGINE_HELP)] = EngineName.local,
    address: Annotated[str | None, typer.Option(help=ADDRESS_HELP)] = None,
    seed: Annotated[int, typer.Option(help="base seed; each layout is the same for every method")] = 0,
    config: Annotated[Path, typer.Option(help="cell config, every device on the sim backend")] = Path(
        "config/sim.yaml"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON on stdout")] = False,
    resume: Annotated[
        bool, typer.Option(help="continue an interrupted run in --out: only its missing trials run")
    ] = False,
) -> None:
    """Count singulation actions until a random touching cluster is picked empty, per method."""
    from cell.app.experiments.singulation import (
        TrialResult,
        TrialSpec,
        read_csv,
        run_experiment,
        save_outputs,
        trial_specs,
        write_csv,
    )

    runner = make_engine(engine.value, jobs=jobs, address=address)
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    specs = trial_specs(_ints(sizes, "--sizes"), trials, method_list, seed)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "trials.partial.csv"
    done_before: dict[TrialSpec, TrialResult] = {}
    if partial.exists() and not resume:
        raise ConfigError(
            f"{out} holds an interrupted run ({partial.name}): continue it with --resume, "
            "or choose another --out"
        )
    if resume and partial.exists():
        done_before = {TrialSpec(r.method, r.size, r.trial, r.seed): r for r in read_csv(partial)}
        if unknown := set(done_before) - set(specs):
            raise ConfigError(
                f"{partial}: {len(unknown)} recorded trial(s) are not trials of these options "
                "(--sizes, --trials, --methods, --seed): resume with the options it was started with"
            )
        write_csv(done_before.values(), partial)  # drops a row a kill cut short
    todo = [s for s in specs if s not in done_before]
    t0 = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("singulation trials", total=len(specs), completed=len(done_before))

        def done(result: TrialResult) -> None:
            write_csv([result], partial, append=True)  # survives an interrupted run
            progress.advance(task)

        ran = run_experiment(config, todo, engine=runner, on_result=done) if todo else []
    by_spec = {**done_before, **{TrialSpec(r.method, r.size, r.trial, r.seed): r for r in ran}}
    results = [by_spec[s] for s in specs]
    summary = save_outputs(results, out, time.perf_counter() - t0)
    partial.unlink()
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    table = Table(title=f"mean singulation actions ({trials} trials each)")
    table.add_column("method")
    size_keys = [str(s) for s in _ints(sizes, "--sizes")]
    for s in size_keys:
        table.add_column(s, justify="right")
    mean = summary["mean_actions"]
    exhausted = summary["exhausted"]
    for m in method_list:
        cells = []
        for s in size_keys:
            n_out = exhausted[m][s]
            cells.append(f"{mean[m][s]:.1f}" + (f" ({n_out}× out of budget)" if n_out else ""))
        table.add_row(m, *cells)
    console.print(table)
    console.print(f"wall time {summary['wall_s']} s; outputs in {out}")
