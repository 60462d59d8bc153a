"""One sim cell that runs singulation trials: senses the tray (from ground truth, or through the tray
camera and the cell's perception), picks with the real grasp motion and pushes with the method
under test.

This module is a composition root: it builds the sim cell through `cell.runtime.factory` and drives it
with `cell.runtime.motions`, planning with `perception.singulation`. A trial's steps are its own
methods (lay the cluster, pick one, push once, tally the result), in the order the loop runs them.

The two sensing modes (`MODES`) share the loop and differ in what the planner is given:
`ground_truth` plans from the true footprints and picks at a random part the footprint check
finds graspable; `perception` plans from a tray-camera frame (`perceived.TrayEyes`: the sensor
model, registration, segmentation and grasp detection the fine stage runs) and picks with the
detector's best feasible grasp, as the cell does. In both, the ground truth decides when the
tray is empty and scores each pick and loss; in `perception` it also scores each look
(`looks`, `miscounted_looks`, `false_singulations`, `missed_singulations`). Both use the
experiment's progress check (`PushHistory()`: a lone ungraspable part is left for reflow, where
the cell's tree gives it one push), so the modes differ in what is sensed only.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cell.app.experiments.singulation.layout import (
    GRASP_CLEARANCE_M,
    Grasp,
    TrayPart,
    feasible_grasp,
    footprint_m,
    make_cluster,
)
from cell.app.experiments.singulation.perceived import PerceivedTray, TrayEyes, true_target
from cell.base.errors import CellError, DeviceError, SafetyLimitError
from cell.runtime.config_loading import load_config
from cell.runtime.factory import Cell, build_cell
from cell.runtime.motions import (
    MotionRunner,
    RunState,
    Speeds,
    Step,
    detected_grasp_steps,
    grasp_steps,
    release_steps,
    singulation_steps,
)
from perception.grasps import Grasp as PerceivedGrasp
from perception.push_geometry import GripperGeom, check_push
from perception.singulation import MIN_WALL_MARGIN_M, PushHistory, plan

log = logging.getLogger(__name__)

TICK_S = 0.02
SETTLE_AFTER_PUSH_S = 0.3
MAX_RUN_SIM_S = 20.0
GROUND_TRUTH = "ground_truth"
PERCEPTION = "perception"
MODES = (GROUND_TRUTH, PERCEPTION)
"""How a trial senses the tray: true footprints, or the tray camera through the cell's perception."""


@dataclass(frozen=True)
class TrialSpec:
    method: str
    size: int
    trial: int
    seed: int
    mode: str = GROUND_TRUTH


@dataclass
class TrialResult:
    """One trial's record (one CSV row).

    `looks` … `missed_singulations` are counted in `perception` mode only (0 in `ground_truth`):
    looks at the tray, looks whose instance count was not the true part count (parts merged or
    split, or missed), picks of a part the ground truth did not find graspable (perception called
    it singulated when it was not, or the grasp was on no part), and looks that found no feasible
    grasp although the ground truth had one (a push where a pick would have done).
    """

    method: str
    size: int
    trial: int
    seed: int
    mode: str = GROUND_TRUTH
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
    looks: int = 0
    miscounted_looks: int = 0
    false_singulations: int = 0
    missed_singulations: int = 0
    sim_s: float = 0.0
    wall_s: float = 0.0
    used: dict[str, int] = field(default_factory=dict, repr=False)

    @property
    def spec(self) -> TrialSpec:
        return TrialSpec(self.method, self.size, self.trial, self.seed, self.mode)


class SingulationBench:
    """One sim cell that runs trials; built once per process and restored to its clean state per trial."""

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
        # How each part lies as the world lays it (its most probable resting pose), read once.
        self.rest_poses = {name: spec.resting_poses[0] for name, spec in self.cell.library.items()}
        self.eyes = TrayEyes(self.cell)
        self._clean = world.save_state()

    # -- sensing (ground truth) --------------------------------------------------------------

    def sense(self) -> list[TrayPart]:
        floor_z = self.tray.floor_center_m[2]
        out = []
        for s in self.world.part_states():
            if s.container != "tray":
                continue
            rest = self.rest_poses[s.part]
            rot = self.world.data.xmat[s.body_id].reshape(3, 3) @ np.array(rest.rotation).T
            length, width = self.footprints[s.part]
            low = s.position_m[2] < floor_z + rest.origin_height_m + 0.0015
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
        return self._pick_and_place(steps, grasp.index)

    def pick_perceived(self, grasp: PerceivedGrasp, target: int | None) -> bool:
        """Pick with a detected grasp as the fine stage's FinePick does (its pose, yaw and the
        detector's pressures) and place it; True when the lift carried the true part `target`
        (the part index the scoring matched the grasp to; None: on no part) off the tray."""
        steps = detected_grasp_steps(self.cell, grasp, speeds=self.speeds)
        return self._pick_and_place(steps, target)

    def _pick_and_place(self, steps: list[Step], index: int | None) -> bool:
        floor_z = self.tray.floor_center_m[2]
        err = self._run(steps, "pick")
        body = {s.index: s for s in self.world.part_states()}.get(index) if index is not None else None
        lifted = body is not None and float(body.position_m[2]) > floor_z + 0.03
        err = err or self._run(
            release_steps(self.cell, self.cell.config.geometry.placing_tray, speeds=self.speeds), "place"
        )
        if err:
            log.info("pick of part %s: %s", index, err)
        self.cell.clock.advance(SETTLE_AFTER_PUSH_S)
        return lifted

    def look(self) -> PerceivedTray:
        """The tray through the cell's perception: the arm out of the camera's view, the sensing
        latency waited (sim time), then capture, registration, segmentation, grasps."""
        err = self._run(self.eyes.clear_view_steps(self.speeds), "clear view")
        if err:
            log.info("clearing the camera's view: %s", err)
        self.cell.clock.advance(self.cell.config.sim.sensing_latency_s)
        return self.eyes.look()

    # -- one trial --------------------------------------------------------------------------

    def run_trial(self, spec: TrialSpec, *, budget: int) -> TrialResult:
        """Lay the cluster, then pick a part when one has a feasible grasp and push otherwise,
        until the tray is empty, the budget is spent or no step can be taken (`stuck`)."""
        if spec.mode not in MODES:
            raise CellError(f"unknown sensing mode '{spec.mode}'; known: {', '.join(MODES)}")
        t_wall = time.perf_counter()
        self._lay_out(spec)
        t_sim0 = self.world.time_s
        planner_rng = np.random.default_rng([spec.seed, 1])
        result = TrialResult(spec.method, spec.size, spec.trial, spec.seed, spec.mode)
        # Algorithm 1's progress check. The other methods do not steer by it; it only counts
        # their pushes that left the layout no less clustered (`useless_pushes`).
        history = PushHistory()
        if spec.mode == PERCEPTION:
            self.eyes.reseed(spec.seed)
        while True:
            parts = self.sense()
            if not parts:
                break
            if spec.mode == PERCEPTION:
                step = self._perceived_step(spec, parts, result, history, budget, planner_rng)
            else:
                step = self._true_step(spec, parts, result, history, budget, planner_rng)
            if not step:
                break
        self._tally(result, history, t_sim0, t_wall)
        return result

    def _true_step(
        self,
        spec: TrialSpec,
        parts: list[TrayPart],
        result: TrialResult,
        history: PushHistory,
        budget: int,
        rng: np.random.Generator,
    ) -> bool:
        """One step on ground truth: pick a random graspable part, else push; False ends the trial."""
        found = (feasible_grasp(parts, k, self.tray, self.gripper) for k in range(len(parts)))
        grasps = [gr for gr in found if gr is not None]
        if grasps:
            return self._pick_one(spec, grasps, result, rng)
        if result.actions >= budget:
            result.exhausted = True
            return False
        centres = np.array([p.xy_m for p in parts])
        radii = np.array([p.radius_m for p in parts])
        return self._push_once(spec, centres, radii, result, history, rng)

    def _perceived_step(
        self,
        spec: TrialSpec,
        parts: list[TrayPart],
        result: TrialResult,
        history: PushHistory,
        budget: int,
        rng: np.random.Generator,
    ) -> bool:
        """One step through the cell's perception: look; pick with the best feasible grasp, else
        push from the segmented centres. `parts` (the truth) only scores the look and the pick."""
        seen = self.look()
        result.looks += 1
        result.miscounted_looks += int(seen.count != len(parts))
        if seen.count == 0:
            result.stuck = "perception sees an empty tray"
            return False
        grasp = seen.pick
        if grasp is not None:
            target = true_target(grasp, parts)
            if target is None or feasible_grasp(parts, target, self.tray, self.gripper) is None:
                result.false_singulations += 1
            index = parts[target].index if target is not None else None
            return self._count_pick(spec, self.pick_perceived(grasp, index), index, result)
        truly = (feasible_grasp(parts, k, self.tray, self.gripper) for k in range(len(parts)))
        result.missed_singulations += int(any(g is not None for g in truly))
        if result.actions >= budget:
            result.exhausted = True
            return False
        return self._push_once(spec, seen.centres_xy_m, seen.radii_m, result, history, rng)

    def _lay_out(self, spec: TrialSpec) -> None:
        """The clean world with the trial's cluster (from its seed) on the tray."""
        self.world.restore_state(self._clean)
        layout_rng = np.random.default_rng(spec.seed)
        layout = make_cluster(self.cell.library, self.world.pool, spec.size, self.tray, layout_rng)
        self.world.place_on_tray(layout)

    def _pick_one(
        self, spec: TrialSpec, grasps: list[Grasp], result: TrialResult, rng: np.random.Generator
    ) -> bool:
        """Pick at one of the feasible grasps, chosen at random; False (stuck) once the failed
        picks pass twice the cluster size."""
        grasp = grasps[int(rng.integers(len(grasps)))]
        return self._count_pick(spec, self.pick(grasp), grasp.index, result)

    def _count_pick(self, spec: TrialSpec, lifted: bool, index: int | None, result: TrialResult) -> bool:
        """Count a pick; False (stuck) once the failed picks pass twice the cluster size."""
        if lifted:
            result.picks += 1
            log.debug("trial %s %d/%d: picked part %s", spec.method, spec.size, spec.trial, index)
        else:
            result.pick_failures += 1
            if result.pick_failures > 2 * spec.size:
                result.stuck = "pick failures"
                return False
        return True

    def _push_once(
        self,
        spec: TrialSpec,
        centres: np.ndarray,
        radii: np.ndarray,
        result: TrialResult,
        history: PushHistory,
        rng: np.random.Generator,
    ) -> bool:
        """Plan a push with the method under test on the sensed centres and radii, check it and
        execute it (one action); False (stuck) when no push is planned or the check rejects it."""
        if spec.method != "algorithm1":
            history.observe(centres, radii, self.gripper)
        push = plan(spec.method, centres, radii, self.tray, self.gripper, rng, history=history)
        if push is not None and spec.method != "algorithm1":
            history.record(centres, radii, push)
        if push is None:
            result.stuck = "no feasible push"
            return False
        ws = self.cell.config.safety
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
            return False
        result.actions += 1
        result.used[push.method] = result.used.get(push.method, 0) + 1
        before = self.sense() if log.isEnabledFor(logging.DEBUG) else []
        err = self._run(singulation_steps(self.cell, push, speeds=self.speeds), push.method)
        if err:
            log.info("trial %s: push failed: %s", spec, err)
        self.cell.clock.advance(SETTLE_AFTER_PUSH_S)
        if log.isEnabledFor(logging.DEBUG):
            self._log_moved(spec, before, result, push.reason)
        return True

    def _log_moved(self, spec: TrialSpec, before: list[TrayPart], result: TrialResult, reason: str) -> None:
        after = {p.index: p.xy_m for p in self.sense()}
        moved_m = [float(np.linalg.norm(after[p.index] - p.xy_m)) for p in before if p.index in after]
        log.debug(
            "trial %s %d/%d action %d: %s; %d part(s) moved > 2 mm, max %.1f mm",
            spec.method,
            spec.size,
            spec.trial,
            result.actions,
            reason,
            sum(m > 0.002 for m in moved_m),
            1e3 * max(moved_m, default=0.0),
        )

    def _tally(self, result: TrialResult, history: PushHistory, t_sim0: float, t_wall: float) -> None:
        """What is left on the tray, what was lost, and the trial's times."""
        states = self.world.part_states()
        result.remaining = sum(1 for s in states if s.container == "tray")
        result.lost = result.size - result.picks - result.remaining
        result.useless_pushes = history.useless_pushes
        result.policies = ";".join(f"{k}:{v}" for k, v in sorted(result.used.items()))
        result.sim_s = round(self.world.time_s - t_sim0, 3)
        result.wall_s = round(time.perf_counter() - t_wall, 3)
