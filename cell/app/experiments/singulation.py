"""The paper's Fig. 7 experiment in simulation: singulation actions per cluster size and method.

Each trial lays a random cluster of k random library parts, touching, on the manipulation tray,
then loops: sense the tray → if a part has a collision-free grasp, pick it with the real grasp
motion and place it in the placing tray (a pick, not counted as an action) → else plan a push
with the method under test, check it, execute it (one singulation action) — until the tray is
empty or the action budget is spent. Every method sees the same layouts (the trial seed fixes
the cluster) and the same planner seed.

Sensing is ground truth: part poses come from the simulator (`SimWorld.part_states`), and a
grasp is feasible when the two open fingertips beside the part clear every other part's
footprint and the tray walls (the check the fine-stage detector makes on pixels). Picks are
executed for real (`cell.runtime.motions.grasp_steps` + `release_steps`), so a failed pick leaves
the part on the tray; a pick counts when the lift carried the part off the tray.

A trial ends when the tray is empty, when the action budget (`budget_for`) is spent
(`exhausted`), or when parts are left that no method can push (`stuck`, typically one part
pressed into a corner or against a wall: no grasp fits beside it and no push can get behind it;
the cell's reflow would sweep it back to the bin; for Algorithm 1 also when its progress check
finds that every cluster left has had its useless pushes, see `perception.singulation.PushHistory`).
`useless_pushes` counts, for every method, pushes after which the layout was no less clustered
(no part picked, no touching group split; Algorithm 1 steers by this, the others do not).
`lost` counts parts that left the tray other than by a counted pick (thrown over a wall, pushed
off the open reflow edge, or carried along with a picked part).

This module is a composition root: it builds the sim cell through `cell.runtime.factory` and drives it
with `cell.runtime.motions`, planning with `perception.singulation`.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cell.app.workers import exit_with_parent
from cell.base.config import Container
from cell.base.errors import CellError, DeviceError, SafetyLimitError
from cell.base.parts import PartSpec
from cell.runtime.config_loading import load_config
from cell.runtime.factory import Cell, build_cell
from cell.runtime.motions import (
    MotionRunner,
    RunState,
    Speeds,
    Step,
    grasp_steps,
    release_steps,
    singulation_steps,
)
from perception.singulation import METHODS, MIN_WALL_MARGIN_M, GripperGeom, PushHistory, check_push, plan

log = logging.getLogger(__name__)

TICK_S = 0.02
GRASP_CLEARANCE_M = 0.002
"""Gap left between each open fingertip and the part it grasps."""
GRASP_SAFETY_M = 0.002
"""Margin around each fingertip that must be free of other parts (positioning and sensing error),
as the detector's fingerprint check dilates the fingers."""
SETTLE_AFTER_PUSH_S = 0.3
MAX_RUN_SIM_S = 20.0


@dataclass(frozen=True)
class TrialSpec:
    method: str
    size: int
    trial: int
    seed: int


@dataclass
class TrialResult:
    """One trial's record (one CSV row)."""

    method: str
    size: int
    trial: int
    seed: int
    actions: int = 0
    picks: int = 0
    pick_failures: int = 0
    lost: int = 0
    remaining: int = 0
    exhausted: bool = False
    stuck: str = ""
    policies: str = ""
    rejected_plans: int = 0
    useless_pushes: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    used: dict[str, int] = field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class TrayPart:
    """A part on the tray as sensed (ground truth): footprint rectangle in the base frame."""

    index: int
    part: str
    xy_m: np.ndarray
    yaw_rad: float  # of the long footprint axis
    length_m: float
    width_m: float
    lying_flat: bool

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return np.array([c, s]), np.array([-s, c])

    @property
    def radius_m(self) -> float:
        """Covering radius: exact for round and hexagonal parts, the rectangle's for long ones."""
        if self.length_m < 1.3 * self.width_m:
            return self.length_m / 2
        return math.hypot(self.length_m, self.width_m) / 2


def footprint_m(spec: PartSpec) -> tuple[float, float]:
    """(length, width) of a part lying flat as the sim lays it."""
    from sim_backend.scene import part_frame_extents_m

    ext = np.sort(part_frame_extents_m(spec))[::-1]
    return float(ext[0]), float(ext[1])


def _rect_corners(centre: np.ndarray, ax: np.ndarray, ay: np.ndarray, hx: float, hy: float) -> np.ndarray:
    return np.array([centre + s * hx * ax + t * hy * ay for s, t in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as 4×2 corners."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            n = np.array([-edge[1], edge[0]])
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def part_rect(p: TrayPart) -> np.ndarray:
    ax, ay = p.axes
    return _rect_corners(p.xy_m, ax, ay, p.length_m / 2, p.width_m / 2)


@dataclass(frozen=True)
class Grasp:
    index: int
    xy_m: np.ndarray
    yaw_rad: float  # closing axis
    width_m: float  # across the closing axis' contacts


def feasible_grasp(parts: Sequence[TrayPart], k: int, tray: Container, g: GripperGeom) -> Grasp | None:
    """A collision-free grasp of part k (closing across its width, or its length if that fits)."""
    p = parts[k]
    if not p.lying_flat:
        return None
    ax, ay = p.axes
    others = [part_rect(q) for j, q in enumerate(parts) if j != k]
    for axis, half in ((ay, p.width_m / 2), (ax, p.length_m / 2)):
        aperture = 2 * (half + GRASP_CLEARANCE_M)
        if aperture > g.max_aperture_m:
            continue
        across = np.array([-axis[1], axis[0]])
        offset = half + GRASP_CLEARANCE_M + g.finger_thickness_m / 2
        fingers = [
            _rect_corners(
                p.xy_m + s * offset * axis,
                axis,
                across,
                g.finger_thickness_m / 2 + GRASP_SAFETY_M,
                g.along_half_m + GRASP_SAFETY_M,
            )
            for s in (1.0, -1.0)
        ]
        # The walls are where the config says: the margin is only against the (sensed) parts.
        wall_margin = MIN_WALL_MARGIN_M - GRASP_SAFETY_M
        inside = all(tray.contains_xy(float(x), float(y), wall_margin) for f in fingers for x, y in f)
        if inside and not any(rects_overlap(f, o) for f in fingers for o in others):
            return Grasp(p.index, p.xy_m, math.atan2(axis[1], axis[0]), 2 * half)
    return None


def make_cluster(
    library: dict[str, PartSpec],
    pool: dict[str, int],
    size: int,
    tray: Container,
    rng: np.random.Generator,
    *,
    wall_margin_m: float = 0.02,
    step_m: float = 0.0005,
) -> list[tuple[str, float, float, float]]:
    """A random cluster of `size` random parts, each touching one placed before it.

    Part types are drawn without replacement from the world's pool (mixed types). Each new part
    goes at a random yaw next to a random placed part, in a random direction, slid towards it
    until its footprint would overlap one — so it touches (within `step_m`) but does not overlap.
    """
    bag = [name for name in sorted(pool) for _ in range(pool[name])]
    if size > len(bag):
        raise CellError(f"a cluster of {size} needs more parts than the world's pool holds ({len(bag)})")
    names = [bag[i] for i in rng.choice(len(bag), size=size, replace=False)]
    cx, cy, _ = tray.floor_center_m
    placed: list[TrayPart] = []
    out: list[tuple[str, float, float, float]] = []
    for n, name in enumerate(names):
        length, width = footprint_m(library[name])
        for _attempt in range(200):
            yaw = float(rng.uniform(0, math.pi))
            if not placed:
                xy = np.array([cx, cy]) + rng.uniform(-0.005, 0.005, 2)
            else:
                anchor = placed[int(rng.integers(len(placed)))]
                d = rng.normal(size=2)
                d /= np.linalg.norm(d)
                reach = anchor.radius_m + math.hypot(length, width) / 2 + 0.002
                xy = None
                for s in np.arange(reach, 0.0, -step_m):
                    cand = TrayPart(-1, name, anchor.xy_m + s * d, yaw, length, width, True)
                    if any(rects_overlap(part_rect(cand), part_rect(q)) for q in placed):
                        break
                    xy = cand.xy_m
                if xy is None:
                    continue
            cand = TrayPart(n, name, xy, yaw, length, width, True)
            if all(tray.contains_xy(float(x), float(y), wall_margin_m) for x, y in part_rect(cand)):
                placed.append(cand)
                out.append((name, float(xy[0]), float(xy[1]), yaw))
                break
        else:
            raise CellError(f"could not place part {n} of a {size}-part cluster on the tray")
    return out


class SingulationBench:
    """One sim cell that runs trials; build once per process (about 2 s)."""

    def __init__(self, config_path: Path) -> None:
        loaded = load_config(config_path)
        self.cell: Cell = build_cell(loaded, bin_count=0)
        self.cell.connect()
        if self.cell.sim is None:
            raise CellError(f"{config_path}: the singulation experiment needs the sim backend")
        world = self.cell.sim.world
        self.world = world
        self.tray = self.cell.config.geometry.manipulation_tray
        self.gripper = GripperGeom.from_config(self.cell.config.gripper)
        self.speeds = Speeds.from_cell(self.cell, 1.0)
        self.footprints = {name: footprint_m(spec) for name, spec in self.cell.library.items()}
        self._clean = world.save_state()

    # -- sensing (ground truth) --------------------------------------------------------------

    def sense(self) -> list[TrayPart]:
        floor_z = self.tray.floor_center_m[2]
        from sim_backend.scene import flat_rotation

        out = []
        for s in self.world.part_states():
            if s.container != "tray":
                continue
            spec = self.cell.library[s.part]
            rot = self.world.data.xmat[s.body_id].reshape(3, 3) @ flat_rotation(spec).T
            length, width = self.footprints[s.part]
            thickness = float(spec.rest_height_m)
            low = s.position_m[2] < floor_z + thickness / 2 + 0.0015
            if length > 1.3 * width:
                # Long parts (pins, screws, bolts) roll about their axis and still lie flat: the
                # axis must be level (within 25°), whatever the roll.
                flat = low and abs(rot[2, 0]) < 0.42
            else:
                flat = low and abs(rot[2, 2]) > 0.9
            out.append(
                TrayPart(
                    s.index,
                    s.part,
                    np.array(s.position_m[:2]),
                    math.atan2(rot[1, 0], rot[0, 0]),
                    length,
                    width,
                    bool(flat),
                )
            )
        return out

    # -- acting -----------------------------------------------------------------------------

    def _run(self, steps: list[Step], name: str) -> str:
        """Run steps to completion on sim time; returns '' or the device error's text."""
        runner = MotionRunner(self.cell, steps, name=name)
        t0 = self.world.time_s
        try:
            runner.start()
            while runner.poll() is RunState.RUNNING:
                self.cell.clock.advance(TICK_S)
                if self.world.time_s - t0 > MAX_RUN_SIM_S:
                    runner.cancel()
                    return f"{name}: did not finish within {MAX_RUN_SIM_S} s of sim time"
        except (DeviceError, SafetyLimitError) as exc:
            # A push into a jam can protective-stop the sim arm; clear it as an operator would.
            self.cell.arm.inner.unlock_protective_stop()  # type: ignore[attr-defined]
            runner.cancel()
            return str(exc)
        return ""

    def pick(self, grasp: Grasp) -> bool:
        """Grasp the part and place it in the placing tray; True when the lift carried it off
        the tray (what happens to it in the placing tray is not this experiment's concern)."""
        gr = self.cell.gripper
        g = self.gripper
        open_ap = min(grasp.width_m + 2 * GRASP_CLEARANCE_M + 0.002, g.max_aperture_m)
        close_ap = max(grasp.width_m - self.cell.config.gripper.squeeze_m, gr.min_aperture_m)
        floor_z = self.tray.floor_center_m[2]
        steps = grasp_steps(
            self.cell,
            float(grasp.xy_m[0]),
            float(grasp.xy_m[1]),
            grasp.yaw_rad,
            grasp_z_m=floor_z - 0.0005,
            open_pressure_kpa=gr.pressure_for_aperture(open_ap),
            close_pressure_kpa=gr.pressure_for_aperture(close_ap),
            speeds=self.speeds,
        )
        err = self._run(steps, "pick")
        body = {s.index: s for s in self.world.part_states()}.get(grasp.index)
        lifted = body is not None and float(body.position_m[2]) > floor_z + 0.03
        err = err or self._run(
            release_steps(self.cell, self.cell.config.geometry.placing_tray, speeds=self.speeds), "place"
        )
        if err:
            log.info("pick of part %d: %s", grasp.index, err)
        self.cell.clock.advance(SETTLE_AFTER_PUSH_S)
        return lifted

    # -- one trial --------------------------------------------------------------------------

    def run_trial(self, spec: TrialSpec, *, budget: int) -> TrialResult:
        t_wall = time.perf_counter()
        self.world.restore_state(self._clean)
        layout_rng = np.random.default_rng(spec.seed)
        layout = make_cluster(self.cell.library, self.world.pool, spec.size, self.tray, layout_rng)
        self.world.place_on_tray(layout)
        t_sim0 = self.world.time_s
        planner_rng = np.random.default_rng([spec.seed, 1])
        result = TrialResult(spec.method, spec.size, spec.trial, spec.seed)
        max_pick_failures = 2 * spec.size
        # Algorithm 1's progress check. The other methods do not steer by it; it only counts
        # their pushes that left the layout no less clustered (`useless_pushes`).
        history = PushHistory()
        ws = self.cell.config.safety
        while True:
            parts = self.sense()
            if not parts:
                break
            found = (feasible_grasp(parts, k, self.tray, self.gripper) for k in range(len(parts)))
            grasps = [gr for gr in found if gr is not None]
            if grasps:
                grasp = grasps[int(planner_rng.integers(len(grasps)))]
                if self.pick(grasp):
                    result.picks += 1
                    log.debug(
                        "trial %s %d/%d: picked part %d", spec.method, spec.size, spec.trial, grasp.index
                    )
                else:
                    result.pick_failures += 1
                    if result.pick_failures > max_pick_failures:
                        result.stuck = "pick failures"
                        break
                continue
            if result.actions >= budget:
                result.exhausted = True
                break
            centres = np.array([p.xy_m for p in parts])
            radii = np.array([p.radius_m for p in parts])
            if spec.method != "algorithm1":
                history.observe(centres, radii, self.gripper)
            push = plan(spec.method, centres, radii, self.tray, self.gripper, planner_rng, history=history)
            if push is not None and spec.method != "algorithm1":
                history.record(centres, radii, push)
            if push is None:
                result.stuck = "no feasible push"
                break
            why = check_push(
                push,
                self.tray,
                MIN_WALL_MARGIN_M,
                gripper=self.gripper,
                workspace_min_m=ws.workspace_min_m,
                workspace_max_m=ws.workspace_max_m,
                tcp_to_tip_m=self.cell.config.gripper.tcp_to_tip_m,
            )
            if why is not None:
                result.rejected_plans += 1
                result.stuck = why
                break
            result.actions += 1
            result.used[push.method] = result.used.get(push.method, 0) + 1
            err = self._run(singulation_steps(self.cell, push, speeds=self.speeds), push.method)
            if err:
                log.info("trial %s: push failed: %s", spec, err)
            self.cell.clock.advance(SETTLE_AFTER_PUSH_S)
            if log.isEnabledFor(logging.DEBUG):
                after = {p.index: p.xy_m for p in self.sense()}
                moved_m = [float(np.linalg.norm(after[p.index] - p.xy_m)) for p in parts if p.index in after]
                log.debug(
                    "trial %s %d/%d action %d: %s; %d part(s) moved > 2 mm, max %.1f mm",
                    spec.method,
                    spec.size,
                    spec.trial,
                    result.actions,
                    push.reason,
                    sum(m > 0.002 for m in moved_m),
                    1e3 * max(moved_m, default=0.0),
                )
        states = self.world.part_states()
        result.remaining = sum(1 for s in states if s.container == "tray")
        result.lost = result.size - result.picks - result.remaining
        result.useless_pushes = history.useless_pushes
        result.policies = ";".join(f"{k}:{v}" for k, v in sorted(result.used.items()))
        result.sim_s = round(self.world.time_s - t_sim0, 3)
        result.wall_s = round(time.perf_counter() - t_wall, 3)
        return result


# -- the protocol ---------------------------------------------------------------------------

_BENCH: SingulationBench | None = None


def _init_worker(config_path: str) -> None:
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


CSV_FIELDS = [f for f in TrialResult.__dataclass_fields__ if f != "used"]


def write_csv(results: Iterable[TrialResult], path: Path, *, append: bool = False) -> None:
    """Write trial rows; with `append`, add to the file (header only when it is new)."""
    new = not (append and path.exists())
    with path.open("a" if append else "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        if new:
            w.writeheader()
        for r in results:
            row = asdict(r)
            row.pop("used")
            w.writerow(row)


def summarise(results: Sequence[TrialResult], wall_s: float) -> dict[str, object]:
    """{method: {size: mean_actions}} plus exhausted / stuck / lost / useless-push counts and wall time."""
    methods = list(dict.fromkeys(r.method for r in results))
    sizes = sorted({r.size for r in results})
    mean: dict[str, dict[str, float]] = {}
    exhausted: dict[str, dict[str, int]] = {}
    stuck: dict[str, dict[str, int]] = {}
    lost: dict[str, dict[str, int]] = {}
    useless: dict[str, dict[str, int]] = {}
    for m in methods:
        mean[m], exhausted[m], stuck[m], lost[m], useless[m] = {}, {}, {}, {}, {}
        for s in sizes:
            rs = [r for r in results if r.method == m and r.size == s]
            if not rs:
                continue
            mean[m][str(s)] = round(float(np.mean([r.actions for r in rs])), 2)
            exhausted[m][str(s)] = sum(r.exhausted for r in rs)
            stuck[m][str(s)] = sum(bool(r.stuck) for r in rs)
            lost[m][str(s)] = sum(r.lost for r in rs)
            useless[m][str(s)] = sum(r.useless_pushes for r in rs)
    return {
        "mean_actions": mean,
        "exhausted": exhausted,
        "stuck": stuck,
        "lost_parts": lost,
        "useless_pushes": useless,
        "targets": targets(mean),
        "trials": len(results),
        "wall_s": round(wall_s, 1),
    }


def targets(mean: dict[str, dict[str, float]]) -> dict[str, object]:
    """The issue's targets for Algorithm 1, evaluated on the means (None where a method is missing)."""
    need = {"algorithm1", "baseline", "outsweep", "breakoff"}
    if not need <= set(mean):
        return {}
    a1, base = mean["algorithm1"], mean["baseline"]
    sizes = [s for s in a1 if s in base and s in mean["outsweep"] and s in mean["breakoff"]]
    vs_best = {s: a1[s] <= 1.1 * min(mean["outsweep"][s], mean["breakoff"][s]) + 1e-9 for s in sizes}
    vs_base = {s: a1[s] < base[s] for s in sizes}
    ratio = float(np.mean([a1[s] for s in sizes])) / max(float(np.mean([base[s] for s in sizes])), 1e-9)
    return {
        "a1_within_10pct_of_best_policy": vs_best,
        "a1_below_baseline": vs_base,
        "a1_over_baseline_mean_ratio": round(ratio, 3),
        "a1_ratio_at_most_0.7": ratio <= 0.7,
    }


def plot(results: Sequence[TrialResult], path: Path) -> None:
    """Grouped bars of mean singulation actions (± std) per cluster size and method (Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r.method for r in results))
    sizes = sorted({r.size for r in results})
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=120)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(sizes))
    for i, m in enumerate(methods):
        vals = [[r.actions for r in results if r.method == m and r.size == s] for s in sizes]
        means = [float(np.mean(v)) if v else 0.0 for v in vals]
        stds = [float(np.std(v)) if v else 0.0 for v in vals]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=m)
    ax.set_xticks(x, [str(s) for s in sizes])
    ax.set_xlabel("items in the cluster")
    ax.set_ylabel("singulation actions (mean ± std)")
    n = len({(r.size, r.trial) for r in results}) // max(len(sizes), 1)
    ax.set_title(f"Singulation actions until the tray is empty (sim, {n} trials per size)")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_outputs(results: Sequence[TrialResult], out_dir: Path, wall_s: float) -> dict[str, object]:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(results, out_dir / "trials.csv")
    plot(results, out_dir / "singulation_fig7.png")
    summary = summarise(results, wall_s)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
