"""The fault matrix: each injected fault × outcome (recovered, safe-stopped, crashed), with part
conservation from simulator ground truth.

Every run is one fresh cell (its own pile, seed `seed + k`) with one fault scheduled early in the
cycle, on a short task budget so the whole matrix stays small. A run is

    crashed       an exception other than the project's clear errors escaped the run loop, or
                  the parts no longer add up
    safe-stopped  the cycle ended in a safe stop (`/cycle/safe_stop`): its message must name
                  the fault (`names_fault`)
    recovered     the fault fired and the cycle went on to its normal end (success, or giving
                  up on the usual budgets: `cycle_outcome` says which)
    not fired     the fault's hook was never reached (the schedule missed): a defect of the matrix

Conservation: the parts in the cell at the cycle's start equal those in the bin, tray, placing
tray and gripper at its end, plus those on the floor (which the cycle record must report as
dropped), plus those an empty-bin fault took away.

The runs go through an engine (`cell.app.engines`): in this process, a local pool or a Ray
cluster; each run builds its own cell, so where it runs does not change it. A run whose worker
fails twice is recorded as crashed with the engine's error.
"""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.runner import CellRun, RunOptions
from cell.app.workers import exit_with_parent
from cell.base.config import CellConfig, LoadedConfig
from cell.base.errors import CellError

logger = logging.getLogger(__name__)

# One schedule per fault: at which opportunity it fires, and how long a device stays down.
SCENARIOS: dict[str, dict[str, Any]] = {
    "slip": {"at": [0]},
    "drop_at_pick": {"at": [0]},
    "empty_bin": {"at": [0]},
    "tray_overflow": {"at": [0]},
    "camera_timeout": {"at": [0], "repeat": 1},
    "depth_corruption": {"at": [0]},
    "regulator_timeout": {"at": [1], "repeat": 1},
    "regulator_exception": {"at": [1], "repeat": 50},
    "pressure_drift": {"at": [0]},
    "protective_stop": {"at": [2]},
    "arm_disconnect": {"at": [3]},
}

# Words a safe-stop message must hold to name the fault.
NAMES: dict[str, tuple[str, ...]] = {
    "slip": ("slip",),
    "drop_at_pick": ("drop",),
    "empty_bin": ("empty bin",),
    "tray_overflow": ("overflow",),
    "camera_timeout": ("camera", "timeout"),
    "depth_corruption": ("depth",),
    "regulator_timeout": ("regulator", "timeout"),
    "regulator_exception": ("regulator", "exception"),
    "pressure_drift": ("regulator", "pressure did not reach"),
    "protective_stop": ("protective stop",),
    "arm_disconnect": ("arm", "connection lost"),
}

CLASSES = ("recovered", "safe-stopped", "crashed", "not fired")
BASELINE = "none"  # the same cycle with no fault: what "recovered" cycles are compared with
CONTAINERS = ("bin", "tray", "placing_tray", "gripper", "floor")

# A short task, so a fault's cycle ends soon after its recovery shows.
EXPERIMENT_TASK = {"singulation_budget": 2, "max_rough_grabs": 2, "max_fine_attempts": 2}


@dataclass
class FaultRun:
    fault: str
    seed: int
    outcome: str
    cycle_outcome: str = ""
    message: str = ""
    names_fault: bool = False
    fired: list[dict[str, Any]] = field(default_factory=list)
    parts_start: int = 0
    parts_end: dict[str, int] = field(default_factory=dict)
    held_back: int = 0
    dropped_reported: int = 0
    unaccounted: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    error: str = ""


def fault_config(loaded: LoadedConfig, fault: str, seed: int) -> LoadedConfig:
    """`loaded` with one fault scheduled (`sim.faults`) and the experiment's short task."""
    data = loaded.config.model_dump(mode="json")
    data["sim"]["faults"] = {"seed": seed, **({fault: SCENARIOS[fault]} if fault in SCENARIOS else {})}
    data["task"] = {**data["task"], **EXPERIMENT_TASK}
    return LoadedConfig(CellConfig.model_validate(data), loaded.path, loaded.sources)


def names_fault(fault: str, message: str) -> bool:
    text = message.lower()
    return all(word in text for word in NAMES[fault])


def run_fault(loaded: LoadedConfig, fault: str, *, seed: int, bin_count: int, rough: str) -> FaultRun:
    """One cycle with `fault` injected; classified, with its part balance."""
    t0 = time.perf_counter()
    cfg = fault_config(loaded, fault, seed)
    options = RunOptions(cycles=1, seed=seed, bin_count=bin_count, rough=rough, cycle_timeout_s=150.0)
    runner = CellRun(cfg, options)
    world, faults = runner.cell.sim.world, runner.cell.sim.faults
    if world is None or faults is None:
        raise CellError("the fault matrix needs every device on the sim backend (config/sim.yaml)")
    floor_start = world.count_in("floor")
    start = len(world.part_states())
    result = FaultRun(fault=fault, seed=seed, outcome="crashed", parts_start=start)
    try:
        summary = runner.run()
    except Exception as exc:  # noqa: BLE001 - a crash is what this experiment counts
        result.error = "".join(traceback.format_exception_only(exc)).strip()
        logger.error("%s (seed %d) crashed:\n%s", fault, seed, traceback.format_exc())
        summary = None
    result.fired = [asdict(e) for e in faults.fired(fault)]
    end = {c: 0 for c in CONTAINERS}
    for s in world.part_states():
        end[s.container] += 1
    result.parts_end = end
    result.held_back = len(faults.held_back)
    result.unaccounted = start - sum(end.values()) - result.held_back
    result.wall_s = round(time.perf_counter() - t0, 2)
    if summary is None or not summary.cycles:
        return result
    record = summary.cycles[0]
    result.cycle_outcome, result.message, result.sim_s = record.outcome, record.message, record.sim_s
    result.dropped_reported = record.dropped_truth or 0
    result.names_fault = fault in NAMES and names_fault(fault, record.message)
    if result.unaccounted != 0 or end["floor"] - floor_start != result.dropped_reported:
        result.error = (
            f"parts do not add up: {start} at the start ({floor_start} on the floor), {end} at the end, "
            f"{result.held_back} held back, {result.dropped_reported} reported dropped"
        )
    elif fault == BASELINE:
        result.outcome = record.outcome
    elif not result.fired:
        result.outcome = "not fired"
    elif record.outcome == "safe-stopped":
        result.outcome = "safe-stopped"
    else:
        result.outcome = "recovered"
    return result


_LOADED: LoadedConfig | None = None
_RUN_ARGS: dict[str, Any] = {}


def _init_worker(loaded: LoadedConfig, bin_count: int, rough: str) -> None:
    """Engine initializer (also run in-process with one job): the config this process runs."""
    global _LOADED, _RUN_ARGS
    exit_with_parent()
    _LOADED, _RUN_ARGS = loaded, {"bin_count": bin_count, "rough": rough}


def _run_one(spec: tuple[str, int]) -> FaultRun:
    assert _LOADED is not None, "worker not initialised"
    fault, seed = spec
    return run_fault(_LOADED, fault, seed=seed, **_RUN_ARGS)


def run_matrix(
    loaded: LoadedConfig,
    *,
    faults: list[str] | None = None,
    cycles_per_fault: int = 1,
    seed: int = 0,
    bin_count: int = 40,
    rough: str = "depth",
    baseline: bool = True,
    jobs: int = 1,
    engine: Engine | None = None,
    on_run: Callable[[FaultRun], None] | None = None,
    previous: Mapping[tuple[str, int], FaultRun] | None = None,
) -> dict[str, Any]:
    """Every fault × `cycles_per_fault` runs on `engine` (default: `jobs` local processes); the
    matrix, each run, and whether the targets hold. With `baseline`, the same seeds also run
    without a fault (`baseline` in the result). `on_run` is called as each run finishes.
    `previous`: runs an interrupted matrix finished, by (fault, seed); only the others run."""
    names = faults or list(SCENARIOS)
    unknown = sorted(set(names) - set(SCENARIOS))
    if unknown:
        raise CellError(f"unknown fault(s) {', '.join(unknown)}; known: {', '.join(SCENARIOS)}")
    engine = engine or LocalEngine(jobs)
    t0 = time.perf_counter()
    specs = [(BASELINE, seed + k) for k in range(cycles_per_fault if baseline else 0)]
    specs += [(fault, seed + k) for fault in names for k in range(cycles_per_fault)]
    previous = previous or {}
    done: list[FaultRun | None] = [previous.get(spec) for spec in specs]
    todo = [i for i, run in enumerate(done) if run is None]
    task = Task(_run_one, _init_worker, (loaded, bin_count, rough))
    for outcome in engine.run(task, [specs[i] for i in todo]) if todo else ():
        run = outcome.result
        if not outcome.ok:
            fault, run_seed = outcome.spec
            logger.error("%s (seed %d) failed on its worker: %s", fault, run_seed, outcome.error)
            run = FaultRun(fault=fault, seed=run_seed, outcome="crashed", error=outcome.error)
        done[todo[outcome.index]] = run
        if on_run is not None:
            on_run(run)
    n_base = len(specs) - len(names) * cycles_per_fault
    base = [r for r in done[:n_base] if r is not None]
    runs = [r for r in done[n_base:] if r is not None]
    matrix = {f: {c: sum(r.fault == f and r.outcome == c for r in runs) for c in CLASSES} for f in names}
    crashes = sum(r.outcome == "crashed" for r in runs + base)
    unaccounted = sum(abs(r.unaccounted) for r in runs + base)
    unexplained = [
        f"{r.fault} (seed {r.seed})" for r in runs if r.outcome == "safe-stopped" and not r.names_fault
    ]
    not_fired = sum(r.outcome == "not fired" for r in runs)
    return {
        "matrix": matrix,
        "runs": [asdict(r) for r in runs],
        "baseline": [asdict(r) for r in base],
        "totals": {
            "runs": len(runs),
            "crashes": crashes,
            "unaccounted_parts": unaccounted,
            "dropped_reported": sum(r.dropped_reported for r in runs),
            "safe_stops_not_naming_the_fault": unexplained,
            "not_fired": not_fired,
        },
        "targets_met": crashes == 0 and unaccounted == 0 and not unexplained and not_fired == 0,
        "settings": {
            "cycles_per_fault": cycles_per_fault,
            "seed": seed,
            "bin_count": bin_count,
            "rough": rough,
            "task": EXPERIMENT_TASK,
        },
        "wall_s": round(time.perf_counter() - t0, 1),
    }
