"""The singulation trials and how they are run: specs and seeds, the action budget, the engine.

A trial's seed depends on (seed, size, trial) only, so every method sees the same layouts and a
run's trials do not change with `--jobs`, the engine or the methods chosen. A trial that fails
twice on its worker (`cell.app.engines`) is kept as a result whose `stuck` names the error.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.experiments.singulation.bench import SingulationBench, TrialResult, TrialSpec
from cell.app.workers import init_sim_worker
from cell.base.errors import CellError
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


def trial_specs(sizes: Sequence[int], trials: int, methods: Sequence[str], seed: int) -> list[TrialSpec]:
    """Every (method, size, trial); the trial seed depends on (seed, size, trial) only."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise CellError(f"unknown method(s) {unknown}; known: {', '.join(METHODS)}")
    specs = []
    for size in sizes:
        for t in range(trials):
            trial_seed = int(np.random.SeedSequence([seed, size, t]).generate_state(1)[0])
            specs.extend(TrialSpec(m, size, t, trial_seed) for m in methods)
    return specs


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
