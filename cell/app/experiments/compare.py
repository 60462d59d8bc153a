"""The paper's Table II in simulation: two-stage grasping against the one-stage baseline.

Protocol (one invocation = one robot speed): for every part type and trial, a fresh bin of that
part alone with `count` parts (drawn from the trial seed, 100–300 by default) is dropped and
settled; the world is snapshotted, and each strategy runs one cycle of the task "pick one part"
(`task.target_count` = 1) from that same snapshot, so both see the identical pile, the identical
sim time and the identical seed for every random choice. A trial's seed depends on the base seed,
the part's name and the trial index only, so a part's piles do not change with `--parts`,
`--jobs` or the speed.

What a trial records, per strategy: the runner's `CycleRecord` (outcome from ground truth, sim
seconds per stage, singulations, rough grabs) and, from ground truth observed between ticks,
the parts each rough grab held when it ended and the parts that landed on the manipulation tray
(the tray's count when PlaceOnTray ends, minus its count when the grab began).

This module is a composition root: it builds the sim cell through `cell.runtime.factory` and drives it
with `cell.app.runner.CellRun`. Each worker process builds one cell per part type and keeps it
(`CellRun(cell=...)`), restoring the world to its post-build snapshot before each new pile so a
trial's result does not depend on what the worker ran before. Trials are handed out trial-major,
so a run stopped early still covers every part type.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import multiprocessing
import re
import time
import zlib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees

from cell.app.runner import CellRun, RunOptions
from cell.app.workers import exit_with_parent
from cell.base.config import LoadedConfig
from cell.base.errors import CellError, CheckpointError, ConfigError
from cell.runtime.config_loading import load_config
from cell.runtime.factory import Cell, build_cell
from trees.builders import STRATEGIES

if TYPE_CHECKING:
    from sim_backend.world import SimState

log = logging.getLogger(__name__)

DEFAULT_PARTS = (
    "m3_nut",
    "m5_nut",
    "m8_nut",
    "m6_washer",
    "m3x10_screw",
    "m4x12_bolt",
    "pin_4x16",
    "spacer_8x6",
)
"""Eight library types spanning the shapes: small / medium / large nuts, a thin washer, a screw,
a bolt, a pin and a spacer (the washer and the bolt are the density model's held-out types)."""
QUICK_PARTS = ("m5_nut", "m6_washer")
BIN_COUNT_RANGE = (100, 300)
QUICK_BIN_COUNT_RANGE = (20, 40)

PAPER_TABLE_II = {
    "speed": 0.3,
    "two-stage": {"success_rate": 0.925, "mean_cycle_s": 50.1},
    "one-stage": {"success_rate": 0.375, "mean_cycle_s": 29.9},
}
"""Cao et al., Table II (real cell, 30 % robot speed, five bins, one part per bin, five repeats)."""
TARGET_SUCCESS_RATE = 0.97
TARGET_CYCLE_S = {0.3: 40.0, 1.0: 15.0}
TARGET_PICKS_PER_HOUR = 240.0

RESULTS_FILE = "trials.jsonl"
SUMMARY_FILE = "summary.json"
KIND = "compare"


@dataclass(frozen=True)
class Protocol:
    """Everything that decides the trials; stored with the results (and checked on resume)."""

    parts: tuple[str, ...]
    trials: int
    speed: float
    seed: int
    bin_count_range: tuple[int, int]
    rough: str
    config: str
    strategies: tuple[str, ...] = STRATEGIES
    cycle_timeout_s: float = 240.0
    quick: bool = False
    density_model: str = ""
    """The density checkpoint the two-stage rough stage loads, as `<models.density as the config
    names it> sha256:<16 hex>` (`density_model_identity`); '' with the depth heuristic. Part of
    the protocol, so a run is not resumed on other weights."""

    def __post_init__(self) -> None:
        lo, hi = self.bin_count_range
        if not 1 <= lo <= hi <= 400:
            raise ConfigError(f"bin count range {self.bin_count_range}: need 1 <= low <= high <= 400")
        if not 0.0 < self.speed <= 1.0:
            raise ConfigError(f"--speed {self.speed}: a fraction in (0, 1]")
        unknown = [s for s in self.strategies if s not in STRATEGIES]
        if unknown:
            raise ConfigError(f"unknown strategies {unknown}; known: {', '.join(STRATEGIES)}")
        if self.trials < 1 or not self.parts or not self.strategies:
            raise ConfigError("the protocol needs at least one part, one trial and one strategy")

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "kind": KIND}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Protocol:
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for name in ("parts", "bin_count_range", "strategies"):
            fields[name] = tuple(fields[name])
        return cls(**fields)


@dataclass(frozen=True)
class TrialSpec:
    part: str
    trial: int
    seed: int
    bin_count: int
    speed: float

    @property
    def key(self) -> str:
        return f"{self.part}#{self.trial}"


@dataclass
class TrialRecord:
    """One strategy on one pile (one row of trials.jsonl)."""

    strategy: str
    part: str
    trial: int
    seed: int
    bin_count: int
    speed: float
    outcome: str
    failure: str  # "" on success, else the failure category (see `failure_category`)
    reason: str  # the fault or give-up text of the cycle ("" when none)
    last_stage: str  # the last stage before SafeState (where a failed cycle stopped)
    cycle_s: float
    wall_s: float
    cpu_s: float  # this process's CPU seconds for the cycle (wall_s / cpu_s shows a shared machine's load)
    singulations: int
    rough_grabs: int
    fine_picks: int
    placed_truth: int
    held_per_grab: list[int] = field(default_factory=list)
    landed_per_grab: list[int] = field(default_factory=list)
    stage_s: dict[str, float] = field(default_factory=dict)
    rough_estimator: str = ""
    placed_at: dict[str, int] = field(default_factory=dict)  # stage -> parts into the placing tray
    dropped_at: dict[str, int] = field(default_factory=dict)  # stage -> parts onto the floor

    @property
    def failed_at(self) -> str:
        """Where the cycle was lost: the stages in which parts entered the placing tray (multi-pick)
        or fell (dropped), else the last stage before SafeState."""
        if self.outcome == "multi-pick" and self.placed_at:
            return "placed: " + " + ".join(f"{n} in {s}" for s, n in self.placed_at.items())
        if self.outcome == "dropped" and self.dropped_at:
            return "fell: " + " + ".join(f"{n} in {s}" for s, n in self.dropped_at.items())
        if self.outcome in ("multi-pick", "dropped"):
            return f"cycle ended in {self.last_stage or '?'}"
        return f"at {self.last_stage or '?'}"

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "success": self.success}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrialRecord:
        return cls(**{k: v for k, v in data.items() if k in cls.__dataclass_fields__})


def trial_seed(seed: int, part: str, trial: int) -> int:
    return int(np.random.SeedSequence([seed, zlib.crc32(part.encode()), trial]).generate_state(1)[0])


def trial_specs(protocol: Protocol) -> list[TrialSpec]:
    """Every (part, trial), trial-major: a run stopped early still covers every part type."""
    lo, hi = protocol.bin_count_range
    specs = []
    for t in range(protocol.trials):
        for part in protocol.parts:
            s = trial_seed(protocol.seed, part, t)
            count = int(np.random.default_rng(s).integers(lo, hi + 1))
            specs.append(TrialSpec(part=part, trial=t, seed=s, bin_count=count, speed=protocol.speed))
    return specs


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?")


def failure_category(outcome: str, fault: str, gave_up: str) -> str:
    """'' on success; else multi-pick / dropped (from truth), protective stop, fault (another
    device or planning fault), gave up (the tree stopped trying), nothing (never saw a part)."""
    if outcome == "success":
        return ""
    if outcome in ("multi-pick", "dropped"):
        return outcome
    if "protective stop" in fault:
        return "protective stop"
    if fault:
        return "fault"
    if gave_up:
        return "gave up"
    return outcome


def reason_pattern(reason: str) -> str:
    """A failure text with its numbers blanked, so alike failures group together."""
    return _NUMBER.sub("#", reason)


# -- running ---------------------------------------------------------------------------------


class GrabObserver:
    """`on_tick` hook: ground truth read from the world at every stage change.

    `held_per_grab`: parts in the fingers when RoughGrab ends (the tick PlaceOnTray starts);
    `landed_per_grab`: the tray's count when PlaceOnTray ends minus its count when the grab began
    (leftovers of an earlier attempt are not counted again); `placed_at` / `dropped_at`: parts that
    reached the placing tray / the floor during each stage (where a multi-pick or a drop happened);
    `last_stage`: the last stage before SafeState."""

    def __init__(self, cell: Cell) -> None:
        if cell.sim is None:
            raise CellError("the compare experiment needs every device on the sim backend")
        self.world = cell.sim.world
        self.held_per_grab: list[int] = []
        self.landed_per_grab: list[int] = []
        self.placed_at: dict[str, int] = {}
        self.dropped_at: dict[str, int] = {}
        self.last_stage = ""
        self._stage = ""
        self._tray_before = 0
        self._placed = self.world.count_in("placing_tray")
        self._floor = self.world.count_in("floor")

    def __call__(self, stage: str, _cycle: int) -> None:
        if stage != self._stage:
            self._stage_ended(self._stage)
            if stage == "rough grab":
                self._tray_before = self.world.count_in("tray")
            if stage != "safe state":
                self.last_stage = stage
            self._stage = stage

    def finish(self) -> None:
        """Account the last stage (call once the cycle is over)."""
        self._stage_ended(self._stage)
        self._stage = ""

    def _stage_ended(self, stage: str) -> None:
        if stage == "rough grab":
            self.held_per_grab.append(self.world.count_in("gripper"))
        elif stage == "place on tray":
            self.landed_per_grab.append(self.world.count_in("tray") - self._tray_before)
        placed, floor = self.world.count_in("placing_tray"), self.world.count_in("floor")
        if placed > self._placed:
            self.placed_at[stage] = self.placed_at.get(stage, 0) + placed - self._placed
        if floor > self._floor:
            self.dropped_at[stage] = self.dropped_at.get(stage, 0) + floor - self._floor
        self._placed, self._floor = placed, floor


def task_config(config_path: Path) -> LoadedConfig:
    """The config with the task set to "pick one part" (leftovers reflowed, as in the paper)."""
    loaded = load_config(config_path)
    cfg = loaded.config
    if any(
        getattr(cfg.devices, d).backend != "sim" for d in ("arm", "regulator", "bin_camera", "tray_camera")
    ):
        raise ConfigError(f"{config_path}: the compare experiment needs every device on the sim backend")
    # The paper's cycle: one part, and the leftovers reflowed within the cycle.
    task = cfg.task.model_copy(update={"target_count": 1, "keep_tray_leftovers": False})
    return dataclasses.replace(loaded, config=cfg.model_copy(update={"task": task}))


class CompareBench:
    """One worker's cells: one per part type, built on first use and kept (with a snapshot of
    the world right after the build, restored before every new pile)."""

    def __init__(self, protocol: Protocol) -> None:
        self.protocol = protocol
        self.loaded = task_config(Path(protocol.config))
        self._cells: dict[str, tuple[Cell, SimState]] = {}

    def cell_for(self, part: str) -> tuple[Cell, SimState]:
        if part not in self._cells:
            # The pool holds the protocol's largest pile, so every trial of this part fits the same model.
            cell = build_cell(self.loaded, seed=0, bin_part=part, bin_count=self.protocol.bin_count_range[1])
            if cell.sim is None:
                raise CellError("the compare experiment needs every device on the sim backend")
            self._cells[part] = (cell, cell.sim.world.save_state())
        return self._cells[part]

    def run_trial(self, spec: TrialSpec) -> list[TrialRecord]:
        cell, fresh = self.cell_for(spec.part)
        world = cell.sim.world
        assert world is not None
        world.restore_state(fresh)
        world.reset_bin(spec.part, spec.bin_count, spec.seed)
        scene = world.save_state()
        records = []
        for strategy in self.protocol.strategies:
            world.restore_state(scene)
            py_trees.blackboard.Blackboard.clear()
            options = RunOptions(
                strategy=strategy,
                cycles=1,
                seed=spec.seed,
                part=spec.part,
                bin_count=spec.bin_count,
                speed=spec.speed,
                rough=self.protocol.rough,
                cycle_timeout_s=self.protocol.cycle_timeout_s,
            )
            run = CellRun(self.loaded, options, cell=cell)
            observer = GrabObserver(cell)
            cpu0_s = time.process_time()
            cycle = run.run(on_tick=observer).cycles[0]
            cpu_s = time.process_time() - cpu0_s
            observer.finish()
            records.append(
                TrialRecord(
                    strategy=strategy,
                    part=spec.part,
                    trial=spec.trial,
                    seed=spec.seed,
                    bin_count=spec.bin_count,
                    speed=spec.speed,
                    outcome=cycle.outcome,
                    failure=failure_category(cycle.outcome, cycle.fault, cycle.gave_up),
                    reason=cycle.fault or cycle.gave_up,
                    last_stage=observer.last_stage,
                    cycle_s=cycle.sim_s,
                    wall_s=cycle.wall_s,
                    cpu_s=round(cpu_s, 3),
                    singulations=cycle.singulations,
                    rough_grabs=cycle.rough_grabs,
                    fine_picks=cycle.fine_picks,
                    placed_truth=int(cycle.placed_truth if cycle.placed_truth is not None else -1),
                    held_per_grab=observer.held_per_grab,
                    landed_per_grab=observer.landed_per_grab,
                    placed_at=observer.placed_at,
                    dropped_at=observer.dropped_at,
                    stage_s=dict(cycle.stage_s),
                    rough_estimator=run.rough_name,
                )
            )
        return records


_BENCH: CompareBench | None = None


def _init_worker(protocol_json: dict[str, Any]) -> None:
    global _BENCH
    exit_with_parent()
    logging.getLogger("sim_backend").setLevel(logging.ERROR)
    logging.getLogger("trees").setLevel(logging.ERROR)
    _BENCH = CompareBench(Protocol.from_json(protocol_json))


def _run_one(spec: TrialSpec) -> list[TrialRecord]:
    assert _BENCH is not None, "worker not initialised"
    return _BENCH.run_trial(spec)


def read_records(path: Path) -> list[TrialRecord]:
    """The records in a trials.jsonl (a line cut short by a kill is dropped)."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            records.append(TrialRecord.from_json(json.loads(line)))
        except (json.JSONDecodeError, TypeError):
            log.warning("%s: dropping a cut-short line", path)
    return records


def density_model_identity(loaded: LoadedConfig, rough: str) -> str:
    """`<path> sha256:<first 16 hex of the file>` of the config's density checkpoint when the rough
    stage runs the U-Net (`rough` = 'density'), else ''; a missing file is a CheckpointError."""
    name = loaded.config.models.get("density")
    if rough != "density" or name is None:  # none configured: the cell's own error says so
        return ""
    path = loaded.resolve(name)
    if not path.is_file():
        from perception.density import MAKE_ONE

        raise CheckpointError(f"density model {path}: not found; {MAKE_ONE}")
    return f"{name} sha256:{hashlib.sha256(path.read_bytes()).hexdigest()[:16]}"


def prepare_out(out_dir: Path, protocol: Protocol) -> list[TrialRecord]:
    """Create `out_dir` (protocol.json) or, if it holds the same protocol, return its finished
    trials so the run continues where it stopped."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = out_dir / "protocol.json"
    if meta.exists():
        old = Protocol.from_json(json.loads(meta.read_text()))
        if old != protocol:
            raise CellError(f"{out_dir} holds results of another protocol ({old}); choose another --out")
    else:
        meta.write_text(json.dumps(protocol.to_json(), indent=2))
    return read_records(out_dir / RESULTS_FILE)


def run_experiment(
    protocol: Protocol,
    out_dir: Path,
    *,
    jobs: int = 1,
    on_trial: Callable[[list[TrialRecord]], None] | None = None,
) -> list[TrialRecord]:
    """Run the trials not yet in `out_dir/trials.jsonl` (in `jobs` spawned processes when > 1),
    appending each trial's records as it finishes; returns every record of the protocol."""
    records = prepare_out(out_dir, protocol)
    done = {f"{r.part}#{r.trial}" for r in records}
    todo = [s for s in trial_specs(protocol) if s.key not in done]
    with (out_dir / RESULTS_FILE).open("a", encoding="utf-8") as fh:

        def keep(new: list[TrialRecord]) -> None:
            for r in new:
                fh.write(json.dumps(r.to_json()) + "\n")
            fh.flush()
            records.extend(new)
            if on_trial is not None:
                on_trial(new)

        if jobs <= 1:
            _init_worker(protocol.to_json())
            for spec in todo:
                keep(_run_one(spec))
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(
                max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(protocol.to_json(),)
            ) as ex:
                futures = [ex.submit(_run_one, s) for s in todo]
                for fut in as_completed(futures):
                    keep(fut.result())
    order = {s.key: i for i, s in enumerate(trial_specs(protocol))}
    strategies = {s: i for i, s in enumerate(protocol.strategies)}
    return sorted(records, key=lambda r: (order.get(f"{r.part}#{r.trial}", 0), strategies.get(r.strategy, 0)))


# -- aggregation -----------------------------------------------------------------------------


def _mean(values: Iterable[float]) -> float | None:
    vals = list(values)
    return float(np.mean(vals)) if vals else None


def aggregate(records: Sequence[TrialRecord]) -> dict[str, Any]:
    """Table II figures of one group of records (one strategy, or one strategy and part).

    `picks_per_hour` is successes per hour of cycle time (3600 × successes / Σ cycle_s), as
    `RunSummary` counts it; `mean_cycle_s` is over every trial, failed ones included."""
    n = len(records)
    good = [r for r in records if r.success]
    total_s = sum(r.cycle_s for r in records)
    held = [h for r in records for h in r.held_per_grab]
    landed = [k for r in records for k in r.landed_per_grab]
    failures: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for r in records:
        if not r.success:
            failures[r.failure] = failures.get(r.failure, 0) + 1
            text = f"{r.failure}, {r.failed_at}" + (f": {reason_pattern(r.reason)}" if r.reason else "")
            reasons[text] = reasons.get(text, 0) + 1
    stages = sorted({s for r in records for s in r.stage_s})
    return {
        "trials": n,
        "successes": len(good),
        "success_rate": len(good) / n if n else 0.0,
        "mean_cycle_s": _mean(r.cycle_s for r in records) or 0.0,
        "mean_success_cycle_s": _mean(r.cycle_s for r in good),
        "picks_per_hour": 3600.0 * len(good) / total_s if total_s > 0 else 0.0,
        "mean_singulations": _mean(r.singulations for r in records) or 0.0,
        "mean_rough_grabs": _mean(r.rough_grabs for r in records) or 0.0,
        "parts_per_rough_grab": _mean(landed),
        "held_per_rough_grab": _mean(held),
        "empty_rough_grabs": sum(k == 0 for k in landed),
        "mean_stage_s": {s: float(np.mean([r.stage_s.get(s, 0.0) for r in records])) for s in stages},
        "failures": dict(sorted(failures.items(), key=lambda kv: -kv[1])),
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "mean_wall_s": _mean(r.wall_s for r in records) or 0.0,
        "mean_cpu_s": _mean(r.cpu_s for r in records) or 0.0,
    }


def summarise(
    records: Sequence[TrialRecord], protocol: Protocol, wall_s: float, *, command: str = ""
) -> dict[str, Any]:
    """`{strategy: {success_rate, mean_cycle_s, picks_per_hour, per_part: {...}, ...}}` plus the
    protocol, the command, wall time (of every invocation that added trials, summed), the paper's
    Table II and the targets with met / not met for the two-stage cell."""
    summary: dict[str, Any] = {}
    for strategy in protocol.strategies:
        mine = [r for r in records if r.strategy == strategy]
        entry = aggregate(mine)
        entry["per_part"] = {p: aggregate([r for r in mine if r.part == p]) for p in protocol.parts}
        entry["rough_estimator"] = sorted({r.rough_estimator for r in mine if r.rough_estimator})
        summary[strategy] = entry
    summary["protocol"] = protocol.to_json()
    summary["command"] = command
    summary["wall_s"] = round(wall_s, 1)
    summary["cycles"] = len(records)
    summary["paper_table_ii"] = PAPER_TABLE_II
    summary["targets"] = targets(summary, protocol)
    return summary


def targets(summary: dict[str, Any], protocol: Protocol) -> dict[str, Any]:
    """The issue's targets for the two-stage cell at this speed, and whether they are met."""
    two = summary.get("two-stage")
    if two is None:
        return {}
    cycle_target = TARGET_CYCLE_S.get(round(protocol.speed, 2))
    out: dict[str, Any] = {
        "success_rate": {"target": TARGET_SUCCESS_RATE, "value": two["success_rate"]},
        "picks_per_hour": {"target": TARGET_PICKS_PER_HOUR, "value": two["picks_per_hour"]},
    }
    out["success_rate"]["met"] = two["success_rate"] >= TARGET_SUCCESS_RATE
    out["picks_per_hour"]["met"] = two["picks_per_hour"] >= TARGET_PICKS_PER_HOUR
    if cycle_target is not None:
        out["mean_cycle_s"] = {
            "target": cycle_target,
            "value": two["mean_cycle_s"],
            "met": two["mean_cycle_s"] <= cycle_target,
        }
    return out


def save_outputs(
    records: Sequence[TrialRecord],
    protocol: Protocol,
    out_dir: Path,
    wall_s: float,
    *,
    command: str = "",
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json (with `extra` keys) and trials.csv (one row per strategy and trial) in
    `out_dir`; `wall_s` is added to the wall time of earlier invocations recorded there."""
    path = out_dir / SUMMARY_FILE
    earlier_s = float(json.loads(path.read_text()).get("wall_s", 0.0)) if path.exists() else 0.0
    summary = {**summarise(records, protocol, earlier_s + wall_s, command=command), **(extra or {})}
    path.write_text(json.dumps(summary, indent=2))
    write_csv(records, out_dir / "trials.csv")
    return summary


def write_csv(records: Iterable[TrialRecord], path: Path) -> None:
    rows = list(records)
    stages = sorted({s for r in rows for s in r.stage_s})
    base = [f for f in TrialRecord.__dataclass_fields__ if f not in ("stage_s",)]
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([*base, *(f"stage_s[{s}]" for s in stages)])
        for r in rows:
            row = asdict(r)
            cells = [" ".join(str(v) for v in row[f]) if isinstance(row[f], list) else row[f] for f in base]
            w.writerow([*cells, *(r.stage_s.get(s, 0.0) for s in stages)])
