"""`cell experiment clear`: empty a whole bin with the two-stage cell and measure it as a factory
would: mean picks per hour over the whole clearing (MPPH), success per pick, what is left and
why, what fell outside every container, empty rough grabs and the time per stage.

One clearing is one (part, seed): the bin is filled with `count` parts and the cell runs cycle
after cycle (tray leftovers kept, as the cell config ships) until the bin and the tray hold no
part, or the cell stops: it says the bin looks empty (the parts it could not see or reach are
then reported with where they lie), or it placed nothing for `stall_cycles` cycles in a row, or
it ran `max_cycles`. Each finished clearing is one line of clearings.jsonl in the result folder,
so a stopped run continues where it stopped; summary.json holds the totals.

Success per pick counts fine picks that put exactly one part in the placing tray (ground truth);
a cycle that placed one part but also dropped one outside every container is not a success.
MPPH counts those successful picks over the clearing's simulated time.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.environment import environment_record
from cell.app.experiments.compare.bench import GrabObserver
from cell.app.runner import CellRun, CycleRecord, RunOptions
from cell.app.workers import init_sim_worker
from cell.base.config import LoadedConfig
from cell.base.errors import CellError, ConfigError
from cell.runtime.config_loading import load_config, with_sim_overrides
from cell.runtime.factory import Cell, build_cell
from cell.runtime.ticklog import read_jsonl_records

if TYPE_CHECKING:
    from sim_backend.world import SimState

log = logging.getLogger(__name__)

KIND = "clear"
RESULTS_FILE = "clearings.jsonl"
SUMMARY_FILE = "summary.json"
CYCLES = ("pipelined", "sequential")

TARGET_PICKS_PER_HOUR = 700.0
TARGET_SUCCESS_PER_PICK = 0.99
TARGET_MAX_LEFT = 2
TARGET_DROPPED = 0


@dataclass(frozen=True)
class ClearProtocol:
    """Everything that decides the clearings; stored with the results and checked on resume."""

    parts: tuple[str, ...]
    seeds: tuple[int, ...]
    count: int
    speed: float
    config: str
    cycles: tuple[str, ...] = ("pipelined",)
    camera_profile: str = ""
    stall_cycles: int = 5
    max_cycles: int = 0  # 0: three cycles per part in the bin, plus 20
    cycle_timeout_s: float = 240.0

    def __post_init__(self) -> None:
        if not 1 <= self.count <= 400:
            raise ConfigError(f"--count {self.count}: a bin holds 1 to 400 parts")
        if not 0.0 < self.speed <= 1.0:
            raise ConfigError(f"--speed {self.speed}: a fraction in (0, 1]")
        if not self.parts or not self.seeds:
            raise ConfigError("a clearing needs at least one part and one seed")
        unknown = [c for c in self.cycles if c not in CYCLES]
        if unknown or not self.cycles:
            raise ConfigError(f"cycle kinds {list(self.cycles)}: choose from {', '.join(CYCLES)}")

    @property
    def cycle_limit(self) -> int:
        return self.max_cycles or 3 * self.count + 20

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "kind": KIND, "environment": environment_record()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ClearProtocol:
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for name in ("parts", "seeds", "cycles"):
            fields[name] = tuple(fields[name])
        return cls(**fields)


@dataclass(frozen=True)
class ClearSpec:
    part: str
    seed: int
    cycle: str  # "pipelined" | "sequential"

    @property
    def key(self) -> str:
        return f"{self.part}#{self.seed}#{self.cycle}"

    @property
    def pile_seed(self) -> int:
        """The pile's seed: the same for both cycle kinds, so they clear identical bins."""
        return int(np.random.SeedSequence([self.seed, zlib.crc32(self.part.encode())]).generate_state(1)[0])


def clear_specs(protocol: ClearProtocol) -> list[ClearSpec]:
    """Seed-major, so a run stopped early covers every part type."""
    return [ClearSpec(p, s, c) for s in protocol.seeds for p in protocol.parts for c in protocol.cycles]


@dataclass
class LeftPart:
    """A part still in the cell when the clearing ended: where, and why it stayed there."""

    container: str
    x_m: float
    y_m: float
    wall_mm: float  # distance from the part's centre to the nearest inner wall of its container
    reason: str


@dataclass
class ClearingRecord:
    """One clearing (one line of clearings.jsonl)."""

    part: str
    seed: int
    cycle: str
    count: int
    speed: float
    picks: int  # fine picks that placed exactly one part (ground truth)
    fine_picks: int
    multi_picks: int  # fine picks that placed more than one part
    cycles: int
    sim_s: float
    wall_s: float
    rough_grabs: int
    empty_rough_grabs: int  # grabs that put no part on the tray
    singulations: int
    dropped: int  # parts that fell outside every container (ground truth)
    dropped_at: dict[str, int]
    left: list[LeftPart]
    ended: str  # why the clearing ended, in the cell's words
    stage_s: dict[str, float]
    remaining_after: list[int] = field(default_factory=list)  # parts in bin + tray after each cycle
    time_after_s: list[float] = field(default_factory=list)  # sim seconds since the start, per cycle
    picks_after: list[int] = field(default_factory=list)  # successful picks so far, per cycle
    outcomes: list[str] = field(default_factory=list)  # each cycle's outcome
    max_tick_ms: float = 0.0  # the longest tick's wall time (a tick that blocks shows here)
    p99_tick_ms: float = 0.0

    @property
    def picks_per_hour(self) -> float:
        return 3600.0 * self.picks / self.sim_s if self.sim_s > 0 else 0.0

    @property
    def success_per_pick(self) -> float:
        return self.picks / self.fine_picks if self.fine_picks else 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            **asdict(self),
            "picks_per_hour": self.picks_per_hour,
            "success_per_pick": self.success_per_pick,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ClearingRecord:
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        fields["left"] = [LeftPart(**p) for p in fields.get("left", [])]
        return cls(**fields)


def clearing_config(config_path: Path, camera_profile: str, cycle: str) -> LoadedConfig:
    """The config a clearing runs: every device on sim, tray leftovers kept, one part per cycle,
    and the cycle kind (`task.pipelined`)."""
    loaded = with_sim_overrides(load_config(config_path), camera_profile=camera_profile or None)
    cfg = loaded.config
    if any(
        getattr(cfg.devices, d).backend != "sim" for d in ("arm", "regulator", "bin_camera", "tray_camera")
    ):
        raise ConfigError(f"{config_path}: the clearing experiment needs every device on the sim backend")
    task = cfg.task.model_copy(
        update={"target_count": 1, "keep_tray_leftovers": True, "pipelined": cycle == "pipelined"}
    )
    return dataclasses.replace(loaded, config=cfg.model_copy(update={"task": task}))


def _wall_distance_mm(container: Any, x: float, y: float) -> float:
    cx, cy, _ = container.floor_center_m
    hx, hy = container.inner_size_m[0] / 2, container.inner_size_m[1] / 2
    return 1e3 * min(hx - abs(x - cx), hy - abs(y - cy))


def left_parts(cell: Cell, ended: str) -> list[LeftPart]:
    """Every part not in the placing tray, with where it lies and why the cell left it."""
    world = cell.sim.world if cell.sim is not None else None
    if world is None:
        return []
    geo = cell.config.geometry
    g = cell.config.gripper
    # How close to a wall the gripper can centre a grasp in the bin: its body (wider than the
    # open fingers) reaches below the rim when the fingers reach the floor.
    reach_mm = 1e3 * max(g.finger_width_m / 2, g.body_footprint_m[1] / 2)
    out = []
    for s in world.part_states():
        if s.container == "placing_tray":
            continue
        x, y = float(s.position_m[0]), float(s.position_m[1])
        container = {"bin": geo.bin, "tray": geo.manipulation_tray}.get(s.container)
        wall_mm = _wall_distance_mm(container, x, y) if container is not None else math.nan
        if s.container == "bin" and wall_mm < reach_mm:
            reason = (
                f"against the bin wall ({wall_mm:.0f} mm from it): the gripper's body "
                f"({1e3 * g.body_footprint_m[1]:.0f} mm across) cannot centre a grasp closer "
                f"than {reach_mm:.0f} mm"
            )
        elif s.container == "bin":
            reason = f"in the bin, {wall_mm:.0f} mm from the walls; the cell stopped: {ended}"
        elif s.container == "tray":
            reason = f"on the manipulation tray; the cell stopped: {ended}"
        elif s.container == "gripper":
            reason = "still in the fingers"
        else:
            reason = "outside every container"
        out.append(LeftPart(s.container, round(x, 4), round(y, 4), round(wall_mm, 1), reason))
    return out


class ClearingObserver:
    """`on_tick` hook over a whole clearing: a fresh `GrabObserver` per cycle (rough grabs that
    landed nothing, where parts fell)."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self.cycle = -1
        self.grabs: GrabObserver | None = None
        self.empty_rough_grabs = 0
        self.dropped_at: dict[str, int] = {}

    def __call__(self, stage: str, cycle: int) -> None:
        if cycle != self.cycle:
            self.cycle_ended()
            self.cycle = cycle
            self.grabs = GrabObserver(self.cell)
        assert self.grabs is not None
        self.grabs(stage, cycle)

    def cycle_ended(self) -> None:
        if self.grabs is None:
            return
        self.grabs.finish()
        self.empty_rough_grabs += sum(1 for n in self.grabs.landed_per_grab if n <= 0)
        for stage, n in self.grabs.dropped_at.items():
            self.dropped_at[stage] = self.dropped_at.get(stage, 0) + n
        self.grabs = None


class ClearingBench:
    """One worker's cells: one per (part, cycle kind), built on first use and kept, with a
    snapshot of the world right after the build restored before every clearing."""

    def __init__(self, protocol: ClearProtocol) -> None:
        self.protocol = protocol
        self._loaded = {
            c: clearing_config(Path(protocol.config), protocol.camera_profile, c) for c in protocol.cycles
        }
        self._cells: dict[tuple[str, str], tuple[Cell, SimState]] = {}

    def cell_for(self, part: str, cycle: str) -> tuple[Cell, SimState]:
        if (part, cycle) not in self._cells:
            cell = build_cell(self._loaded[cycle], seed=0, bin_part=part, bin_count=self.protocol.count)
            if cell.sim is None:
                raise CellError("the clearing experiment needs every device on the sim backend")
            self._cells[(part, cycle)] = (cell, cell.sim.world.save_state())
        return self._cells[(part, cycle)]

    def run(self, spec: ClearSpec) -> ClearingRecord:
        p = self.protocol
        cell, fresh = self.cell_for(spec.part, spec.cycle)
        world = cell.sim.world
        world.restore_state(fresh)
        world.reset_bin(spec.part, p.count, spec.pile_seed)
        py_trees.blackboard.Blackboard.clear()
        options = RunOptions(
            cycles=p.cycle_limit,
            seed=spec.seed,
            part=spec.part,
            bin_count=p.count,
            speed=p.speed,
            cycle_timeout_s=p.cycle_timeout_s,
        )
        run = CellRun(self._loaded[spec.cycle], options, cell=cell)
        observer = ClearingObserver(cell)
        tick_ms: list[float] = []
        run.on_tick_duration = lambda duration_s: tick_ms.append(1e3 * duration_s)
        remaining: list[int] = []

        def parts_left() -> int:
            return world.count_in("bin") + world.count_in("tray") + world.count_in("gripper")

        def cleared(record: CycleRecord) -> bool:
            """After each cycle: empty, or no pick in the last `stall_cycles` cycles."""
            observer.cycle_ended()
            remaining.append(parts_left())
            recent = [*outcomes, record.outcome][-p.stall_cycles :]
            outcomes.append(record.outcome)
            return remaining[-1] == 0 or (len(recent) == p.stall_cycles and "success" not in recent)

        outcomes: list[str] = []
        summary = run.run(on_tick=observer, until=cleared)
        observer.cycle_ended()
        if len(remaining) < len(summary.cycles):  # a safe stop ends the run before `until` sees it
            remaining.append(parts_left())
        return summarise_clearing(spec, p, summary.cycles, summary.wall_s, observer, remaining, tick_ms, cell)


def _ended(cycles: list[CycleRecord], remaining: list[int], protocol: ClearProtocol) -> str:
    last = cycles[-1] if cycles else None
    if remaining and remaining[-1] == 0:
        return "cleared"
    if last is not None and last.outcome == "safe-stopped":
        return last.message or last.gave_up or "safe stop"
    if len(cycles) >= protocol.cycle_limit:
        return f"cycle limit ({protocol.cycle_limit}) reached"
    reasons = [c.fault or c.gave_up or c.outcome for c in cycles[-protocol.stall_cycles :]]
    return f"no part placed in {protocol.stall_cycles} cycles in a row ({'; '.join(dict.fromkeys(reasons))})"


def summarise_clearing(
    spec: ClearSpec,
    protocol: ClearProtocol,
    cycles: list[CycleRecord],
    wall_s: float,
    observer: ClearingObserver,
    remaining: list[int],
    tick_ms: list[float],
    cell: Cell,
) -> ClearingRecord:
    # A safe-stopped cycle (the bin looked empty) placed nothing and its time is the look that
    # found nothing: it counts towards the clearing's time, not as a pick.
    stage_s: dict[str, float] = {}
    for c in cycles:
        for k, v in c.stage_s.items():
            stage_s[k] = stage_s.get(k, 0.0) + v
    picks_after, elapsed, t = [], [], 0.0
    n = 0
    for c in cycles:
        n += c.outcome == "success"
        t += c.sim_s
        picks_after.append(n)
        elapsed.append(round(t, 3))
    ended = _ended(cycles, remaining, protocol)
    return ClearingRecord(
        part=spec.part,
        seed=spec.seed,
        cycle=spec.cycle,
        count=protocol.count,
        speed=protocol.speed,
        picks=n,
        fine_picks=sum(c.fine_picks for c in cycles),
        multi_picks=sum(c.outcome == "multi-pick" for c in cycles),
        cycles=len(cycles),
        sim_s=round(t, 3),
        wall_s=round(wall_s, 3),
        rough_grabs=sum(c.rough_grabs for c in cycles),
        empty_rough_grabs=observer.empty_rough_grabs,
        singulations=sum(c.singulations for c in cycles),
        dropped=sum(int(c.dropped_truth or 0) for c in cycles),
        dropped_at=observer.dropped_at,
        left=left_parts(cell, ended),
        ended=ended,
        stage_s={k: round(v, 3) for k, v in sorted(stage_s.items())},
        remaining_after=remaining,
        time_after_s=elapsed,
        picks_after=picks_after,
        outcomes=[c.outcome for c in cycles],
        max_tick_ms=round(max(tick_ms), 2) if tick_ms else 0.0,
        p99_tick_ms=round(float(np.percentile(tick_ms, 99)), 2) if tick_ms else 0.0,
    )


_BENCH: ClearingBench | None = None


def init_worker(protocol_json: dict[str, Any]) -> None:
    """Pool initializer (also called in-process with `--jobs 1`): this process's bench."""
    global _BENCH
    init_sim_worker()
    _BENCH = ClearingBench(ClearProtocol.from_json(protocol_json))


def run_one(spec: ClearSpec) -> ClearingRecord:
    assert _BENCH is not None, "worker not initialised"
    return _BENCH.run(spec)


def read_clearings(path: Path) -> list[ClearingRecord]:
    """The clearings in a clearings.jsonl (a line cut short by a kill is dropped)."""
    return read_jsonl_records(path, ClearingRecord.from_json)


def prepare_out(out_dir: Path, protocol: ClearProtocol) -> list[ClearingRecord]:
    """Create `out_dir` (protocol.json) or, if it holds the same protocol, return the clearings
    it has finished, so the run continues where it stopped."""
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = out_dir / "protocol.json"
    if meta.exists():
        try:
            old = ClearProtocol.from_json(json.loads(meta.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, TypeError, ConfigError) as exc:
            raise CellError(f"{meta}: not a clearing protocol ({exc}); choose another --out") from None
        if old != protocol:
            raise CellError(f"{out_dir} holds clearings of another protocol ({old}); choose another --out")
    else:
        meta.write_text(json.dumps(protocol.to_json(), indent=2), encoding="utf-8")
    return read_clearings(out_dir / RESULTS_FILE)


def run_clearings(
    protocol: ClearProtocol,
    out_dir: Path,
    *,
    engine: Engine | None = None,
    on_clearing: Any = None,
) -> list[ClearingRecord]:
    """Run the clearings not yet in `out_dir`, appending each as it finishes; every record of the
    protocol, in spec order."""
    engine = engine or LocalEngine(1)
    records = prepare_out(out_dir, protocol)
    done = {f"{r.part}#{r.seed}#{r.cycle}" for r in records}
    todo = [s for s in clear_specs(protocol) if s.key not in done]
    with (out_dir / RESULTS_FILE).open("a", encoding="utf-8") as fh:
        for outcome in engine.run(Task(run_one, init_worker, (protocol.to_json(),)), todo):
            if not outcome.ok:
                raise CellError(f"clearing {outcome.spec.key} failed on its worker: {outcome.error}")
            rec: ClearingRecord = outcome.result
            fh.write(json.dumps(rec.to_json()) + "\n")
            fh.flush()
            records.append(rec)
            if on_clearing is not None:
                on_clearing(rec)
    order = {s.key: i for i, s in enumerate(clear_specs(protocol))}
    return sorted(records, key=lambda r: order.get(f"{r.part}#{r.seed}#{r.cycle}", 0))


def summarise(
    records: list[ClearingRecord], protocol: ClearProtocol, wall_s: float, command: str
) -> dict[str, Any]:
    """Per cycle kind: MPPH over all clearings (successful picks over their summed sim time),
    success per pick, parts left and dropped (worst clearing and total), empty rough grabs, and the
    targets; the pipelined / sequential ratio of MPPH when both ran."""
    out: dict[str, Any] = {"protocol": protocol.to_json(), "command": command, "wall_s": round(wall_s, 1)}
    for kind in protocol.cycles:
        rs = [r for r in records if r.cycle == kind]
        if not rs:
            continue
        sim_s = sum(r.sim_s for r in rs)
        picks = sum(r.picks for r in rs)
        fine = sum(r.fine_picks for r in rs)
        grabs = sum(r.rough_grabs for r in rs)
        stage_s: dict[str, float] = {}
        for r in rs:
            for k, v in r.stage_s.items():
                stage_s[k] = stage_s.get(k, 0.0) + v / max(1, r.picks)
        out[kind] = {
            "clearings": len(rs),
            "mpph": 3600.0 * picks / sim_s if sim_s > 0 else 0.0,
            "min_picks_per_hour": min(r.picks_per_hour for r in rs),
            "success_per_pick": picks / fine if fine else 0.0,
            "max_left": max(len(r.left) for r in rs),
            "left": sum(len(r.left) for r in rs),
            "dropped": sum(r.dropped for r in rs),
            "empty_rough_grab_rate": sum(r.empty_rough_grabs for r in rs) / grabs if grabs else 0.0,
            "rough_grabs": grabs,
            "stage_s_per_pick": {k: round(v / len(rs), 3) for k, v in sorted(stage_s.items())},
            "max_tick_ms": max(r.max_tick_ms for r in rs),
            "per_part": {
                part: {
                    "mpph": 3600.0 * sum(r.picks for r in pr) / max(1e-9, sum(r.sim_s for r in pr)),
                    "success_per_pick": sum(r.picks for r in pr) / max(1, sum(r.fine_picks for r in pr)),
                    "left": [len(r.left) for r in pr],
                    "dropped": [r.dropped for r in pr],
                    "ended": [r.ended for r in pr],
                }
                for part in protocol.parts
                if (pr := [r for r in rs if r.part == part])
            },
        }
        k = out[kind]
        k["targets_met"] = {
            "mpph": k["mpph"] >= TARGET_PICKS_PER_HOUR,
            "success_per_pick": k["success_per_pick"] >= TARGET_SUCCESS_PER_PICK,
            "left": k["max_left"] <= TARGET_MAX_LEFT,
            "dropped": k["dropped"] <= TARGET_DROPPED,
        }
    if "pipelined" in out and "sequential" in out and out["sequential"]["mpph"] > 0:
        out["pipelined_over_sequential"] = out["pipelined"]["mpph"] / out["sequential"]["mpph"]
    return out


def table_rows(summary: dict[str, Any]) -> list[tuple[str, str, float, float, int, int]]:
    """`summarise`'s figures as table rows: (cycle kind, part or 'all', MPPH, success per pick,
    most parts left in one clearing, parts dropped), each kind's parts then its total."""
    rows = []
    for kind in summary["protocol"]["cycles"]:
        k = summary.get(kind)
        if k is None:
            continue
        for part, e in k["per_part"].items():
            rows.append((kind, part, e["mpph"], e["success_per_pick"], max(e["left"]), sum(e["dropped"])))
        rows.append((kind, "all", k["mpph"], k["success_per_pick"], k["max_left"], k["dropped"]))
    return rows


def picks_per_hour_curve(record: ClearingRecord, window: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """(parts remaining, picks per hour over the last `window` cycles) after each cycle."""
    rem = np.asarray(record.remaining_after, float)
    t = np.concatenate([[0.0], np.asarray(record.time_after_s, float)])
    n = np.concatenate([[0], np.asarray(record.picks_after, float)])
    rate = np.zeros(len(rem))
    for i in range(len(rem)):
        j = max(0, i + 1 - window)
        dt = t[i + 1] - t[j]
        rate[i] = 3600.0 * (n[i + 1] - n[j]) / dt if dt > 0 else 0.0
    return rem, rate
