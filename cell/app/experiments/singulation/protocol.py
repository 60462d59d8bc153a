"""The singulation trials and how they are run: specs and seeds, the action budget, the engine.

A trial's seed depends on (seed, size, trial) only, so every method and both sensing modes see
the same layouts and a run's trials do not change with `--jobs`, the engine or the methods chosen
(in `perception` mode the camera's noise restarts from the trial seed too). A trial that fails
twice on its worker (`cell.app.engines`) is kept as a result whose `stuck` names the error.

A run's trials are of one sensing mode; `interrupted_mode` and `check_resume` keep an interrupted
run of one mode from being continued as the other.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.experiments.singulation.bench import (
    GROUND_TRUTH,
    MODES,
    PERCEPTION,
    SingulationBench,
    TrialResult,
    TrialSpec,
)
from cell.app.workers import init_sim_worker
from cell.base.errors import CellError, ConfigError
from perception.singulation import METHODS

log = logging.getLogger(__name__)

_BENCH: SingulationBench | None = None


def _init_worker(config_path: str) -> None:
    """Pool initializer (also called in-process with `--jobs 1`): this process's bench."""
    global _BENCH
    init_sim_worker(quiet=("sim_backend",))
    _BENCH = SingulationBench(Path(config_path))


def _run_one(args: tuple[TrialSpec, int]) -> TrialResult:
    assert _BENCH is not None, "worker not initialised"
    spec, budget = args
    return _BENCH.run_trial(spec, budget=budget)


def trial_specs(
    sizes: Sequence[int], trials: int, methods: Sequence[str], seed: int, *, mode: str = GROUND_TRUTH
) -> list[TrialSpec]:
    """Every (method, size, trial) in one sensing mode; the trial seed depends on (seed, size,
    trial) only."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise CellError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    if mode not in MODES:
        raise CellError(f"unknown sensing mode '{mode}'; known: {', '.join(MODES)}")
    specs = []
    for size in sizes:
        for t in range(trials):
            trial_seed = int(np.random.SeedSequence([seed, size, t]).generate_state(1)[0])
            specs.extend(TrialSpec(m, size, t, trial_seed, mode) for m in methods)
    return specs


def mode_flag(mode: str) -> str:
    """How the command line asks for a mode."""
    return "with --perception" if mode == PERCEPTION else "without --perception"


def interrupted_mode(partial: Path, recorded: Sequence[TrialResult]) -> str | None:
    """The sensing mode of an interrupted run's recorded trials (None when none was recorded)."""
    modes = sorted({r.mode for r in recorded})
    if len(modes) > 1:
        raise ConfigError(
            f"{partial}: holds trials of several sensing modes ({', '.join(modes)}); choose another --out"
        )
    return modes[0] if modes else None


def check_resume(
    partial: Path, recorded: Sequence[TrialResult], specs: Sequence[TrialSpec], mode: str
) -> None:
    """Refuse to continue an interrupted run in another sensing mode or with other options."""
    was = interrupted_mode(partial, recorded)
    if was is not None and was != mode:
        raise ConfigError(
            f"{partial}: an interrupted {was} run; this is a {mode} run. Resume it {mode_flag(was)}, "
            "as it was started, or choose another --out"
        )
    unknown = {r.spec for r in recorded} - set(specs)
    if unknown:
        raise ConfigError(
            f"{partial}: {len(unknown)} recorded trial(s) are not trials of these options "
            "(--sizes, --trials, --methods, --seed): resume with the options it was started with"
        )


def budget_for(size: int) -> int:
    """Singulation actions allowed per trial before it counts as exhausted."""
    return 3 * size + 10


def run_experiment(
    config_path: Path,
    specs: Sequence[TrialSpec],
    *,
    jobs: int = 1,
    engine: Engine | None = None,
    on_result: Callable[[TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run trials on `engine` (default: `jobs` local processes); `on_result` is called as each
    finishes; returns them in spec order."""
    engine = engine or LocalEngine(jobs)
    work = [(s, budget_for(s.size)) for s in specs]
    results: list[TrialResult | None] = [None] * len(work)
    for outcome in engine.run(Task(_run_one, _init_worker, (str(config_path),)), work):
        result = outcome.result
        if not outcome.ok:
            spec = outcome.spec[0]
            log.error("trial %s failed: %s", spec, outcome.error)
            error = f"error: {outcome.error}"
            result = TrialResult(
                spec.method, spec.size, spec.trial, spec.seed, remaining=spec.size, stuck=error
            )
        results[outcome.index] = result
        if on_result is not None:
            on_result(result)
    return [r for r in results if r is not None]
