"""`cell experiment singulation`: the paper's Fig. 7 (singulation actions per cluster size), on
ground truth or (`--perception`) through the tray camera and the cell's perception."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cell.app.cli import console, experiment_app
from cell.app.engines import ADDRESS_HELP, ENGINE_HELP, JOBS_HELP, EngineName, make_engine
from cell.base.errors import ConfigError
from perception.singulation import METHODS

PERCEPTION_HELP = (
    "plan from the tray camera's frames (the configured sensor model) through the cell's "
    "registration, segmentation and grasp check, and pick with the detector's grasp; the ground "
    "truth only scores. A folder keeps each mode's trials: a run without and one with "
    "--perception into the same --out are summarised, plotted and reported side by side"
)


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
    seed: Annotated[
        int, typer.Option(help="base seed; the layouts are the same for every method and mode")
    ] = 0,
    config: Annotated[Path, typer.Option(help="cell config, every device on the sim backend")] = Path(
        "config/sim.yaml"
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON on stdout")] = False,
    resume: Annotated[
        bool, typer.Option(help="continue an interrupted run in --out: only its missing trials run")
    ] = False,
    perception: Annotated[bool, typer.Option("--perception", help=PERCEPTION_HELP)] = False,
) -> None:
    """Count singulation actions until a random touching cluster is picked empty, per method.

    Without --perception each policy plans from the true footprints; with it, from what the
    cell's perception makes of the tray camera's frames. The table printed (and summary.json,
    the plot, `cell report`) holds every mode the folder has trials of."""
    from cell.app.experiments.singulation import (
        GROUND_TRUTH,
        PERCEPTION,
        TrialResult,
        TrialSpec,
        check_resume,
        interrupted_mode,
        mode_flag,
        read_csv,
        run_experiment,
        save_outputs,
        trial_specs,
        write_csv,
    )

    runner = make_engine(engine.value, jobs=jobs, address=address)
    mode = PERCEPTION if perception else GROUND_TRUTH
    method_list = [m.strip() for m in methods.split(",") if m.strip()]
    size_list = _ints(sizes, "--sizes")
    specs = trial_specs(size_list, trials, method_list, seed, mode=mode)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "trials.partial.csv"
    done_before: dict[TrialSpec, TrialResult] = {}
    if partial.exists() and not resume:
        was = interrupted_mode(partial, read_csv(partial))
        what = f"an interrupted {was} run" if was else "an interrupted run"
        how = f"--resume {mode_flag(was)}" if was else "--resume"
        raise ConfigError(
            f"{out} holds {what} ({partial.name}): continue it with {how}, or choose another --out"
        )
    if resume and partial.exists():
        recorded = read_csv(partial)
        check_resume(partial, recorded, specs, mode)
        done_before = {r.spec: r for r in recorded}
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
    by_spec = {**done_before, **{r.spec: r for r in ran}}
    results = [by_spec[s] for s in specs]
    options = {
        "sizes": size_list,
        "trials": trials,
        "methods": method_list,
        "seed": seed,
        "config": str(config),
    }
    summary = save_outputs(results, out, time.perf_counter() - t0, options)
    partial.unlink()
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    _print_summary(summary, out, mode)


def _print_summary(summary: dict[str, Any], out: Path, ran: str) -> None:
    """One table of mean actions per mode and method, and Algorithm 1 against the baseline per
    mode; `ran` is the mode this run made."""
    from cell.app.experiments.singulation import MODE_TITLES, mode_summaries

    modes = mode_summaries(summary)
    size_keys = sorted({k for s in modes.values() for m in s["mean_actions"].values() for k in m}, key=int)
    table = Table(title="mean singulation actions")
    table.add_column("sensing")
    table.add_column("method")
    table.add_column("trials", justify="right")
    for k in size_keys:
        table.add_column(k, justify="right")
    for mode, s in modes.items():
        mean, exhausted = s["mean_actions"], s["exhausted"]
        cells_n = len(mean) * len({k for m in mean.values() for k in m})
        per_cell = (s.get("options") or {}).get("trials") or s["trials"] // max(cells_n, 1)
        for m in mean:
            cells = []
            for k in size_keys:
                if k not in mean[m]:
                    cells.append("—")
                    continue
                n_out = exhausted[m][k]
                cells.append(f"{mean[m][k]:.1f}" + (f" ({n_out}× out of budget)" if n_out else ""))
            table.add_row(MODE_TITLES[mode], m, str(per_cell), *cells)
    console.print(table)
    for mode, s in modes.items():
        t = s.get("targets") or {}
        if t:
            below = t["a1_below_baseline"]
            console.print(
                f"{MODE_TITLES[mode]}: Algorithm 1 / baseline = {t['a1_over_baseline_mean_ratio']:.2f}× "
                f"(target ≤ 0.7), below the baseline at {sum(below.values())} of {len(below)} sizes"
            )
    console.print(f"wall time {modes[ran]['wall_s']} s ({MODE_TITLES[ran]}); outputs in {out}")
