"""The singulation trials and how they are run: specs and seeds, the action budget, the worker pool.

A trial's seed depends on (seed, size, trial) only, so every method sees the same layouts and a
run's trials do not change with `--jobs` or with the methods chosen.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from cell.app.experiments.singulation.bench import SingulationBench, TrialResult, TrialSpec
from cell.app.workers import exit_with_parent
from cell.base.errors import CellError
from perception.singulation import METHODS

_BENCH: SingulationBench | None = None


def _init_worker(config_path: str) -> None:
    """Pool initializer (also called in-process with `--jobs 1`): this process's bench."""
    global _BENCH
    exit_with_parent()
    logging.getLogger("sim_backend").setLevel(logging.ERROR)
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
    config_path: Path, specs: Sequence[TrialSpec], *, jobs: int = 1, on_result: object = None
) -> list[TrialResult]:
    """Run trials (in `jobs` worker processes when > 1), in spec order."""
    work = [(s, budget_for(s.size)) for s in specs]
    callback = on_result if callable(on_result) else None
    results: list[TrialResult] = []
    if jobs <= 1:
        _init_worker(str(config_path))
        for w in work:
            results.append(_run_one(w))
            if callback:
                callback(results[-1])
        return results
    with ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker, initargs=(str(config_path),)) as ex:
        for r in ex.map(_run_one, work):
            results.append(r)
            if callback:
                callback(r)
    return results
