"""The leaves of the trees: one verb each, never blocking a tick.

Motions start in `initialise()`, are polled in `update()` and cancelled in
`terminate(INVALID)`. A device or planning fault is written to `/cycle/fault` and turns the
leaf FAILURE, so the tree's SafeState branch runs.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import py_trees
from py_trees.common import Access, Status

from cell.base.errors import CellError, DeviceFaultError, DeviceTimeoutError
from cell.base.geometry import project_points, yaw_of_pose
from cell.base.hal import Pose
from cell.runtime.motions import (
    MotionRunner,
    RunState,
    Step,
    grasp_steps,
    push_steps,
    release_steps,
    retreat_steps,
    rough_grab_steps,
    singulation_steps,
    transfer_to,
)
from trees import keys, recovery
from trees.context import CycleContext, camera_of_view

logger = logging.getLogger(__name__)


class CellBehaviour(py_trees.behaviour.Behaviour):
    """A leaf with the run's context and a blackboard client that may read and write /cycle/*."""

    def __init__(self, name: str) -> None:
        super().__init__(name=name)
        self.bb = self.attach_blackboard_client(name=name)
        for key in keys.ALL:
            self.bb.register_key(key=key, access=Access.WRITE)
        self._ctx: CycleContext | None = None

    @property
    def ctx(self) -> CycleContext:
        if self._ctx is None:
            raise CellError(f"{self.name}: setup(ctx=...) was not called")
        return self._ctx

    def setup(self, **kwargs: Any) -> None:
        self._ctx = kwargs["ctx"]

    def get(self, key: str) -> Any:
        return self.bb.get(key)

    def set(self, key: str, value: Any) -> None:
        self.bb.set(key, value, overwrite=True)

    def fail(self, message: str) -> Status:
        self.feedback_message = message
        self.set(keys.FAULT, f"{self.name}: {message}")
        logger.info("%s failed: %s", self.name, message)
        return Status.FAILURE

    def stage(self, text: str) -> None:
        self.set(keys.STAGE, text)

    def fault(self, exc: CellError) -> Status:
        """Fail on `exc`; a device fault also asks for a safe stop that names it (trees.recovery)."""
        if recovery.safe_stops(exc) and not self.get(keys.SAFE_STOP):
            self.set(keys.SAFE_STOP, recovery.explain(exc))
        return self.fail(str(exc))


class MotionBehaviour(CellBehaviour):
    """Runs the steps `plan()` returns. `plan()` returns None (with a reason) to fail at once."""

    stage_name = "moving"

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.runner: MotionRunner | None = None
        self._error = ""
        self._exc: CellError | None = None
        self._retries = 0

    def plan(self) -> list[Step] | str:
        raise NotImplementedError

    def on_start(self) -> None:
        """Bookkeeping when the motion starts (counters)."""

    def on_done(self) -> Status:
        return Status.SUCCESS

    def initialise(self) -> None:
        self.runner, self._error, self._exc, self._retries = None, "", None, 0
        self.stage(self.stage_name)
        try:
            steps = self.plan()
            if isinstance(steps, str):
                self._error = steps
                return
            self.runner = MotionRunner(self.ctx.cell, steps, name=self.name)
            self.runner.start()
            self.on_start()
        except CellError as exc:
            self._error, self._exc = str(exc), exc

    def update(self) -> Status:
        if self._exc is not None and self.runner is not None:
            exc, self._exc, self._error = self._exc, None, ""
            return self._device_error(exc)
        if self._exc is not None:
            return self.fault(self._exc)
        if self._error or self.runner is None:
            return self.fail(self._error or "nothing to do")
        try:
            state = self.runner.poll()
        except CellError as exc:
            return self._device_error(exc)
        self.feedback_message = self.runner.feedback
        return self.on_done() if state is RunState.DONE else Status.RUNNING

    def _device_error(self, exc: CellError) -> Status:
        """Re-send the step a device dropped (a timeout, an exception response), a bounded number
        of times; otherwise fail (a device fault safe-stops)."""
        if self.runner is None or not recovery.retryable(exc) or self._retries >= recovery.MAX_DEVICE_RETRIES:
            return self.fault(exc)
        self._retries += 1
        logger.warning("%s: retry %d after: %s", self.name, self._retries, exc)
        self.runner = recovery.resumed(self.runner)
        try:
            self.runner.start()
        except CellError as again:
            return self._device_error(again)
        self.feedback_message = f"retry {self._retries} after: {exc}"
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID and self.runner is not None:
            try:
                self.runner.cancel()
            except CellError as exc:
                logger.warning("%s: cancel failed: %s", self.name, exc)


def arm_occludes(ctx: CycleContext, view_name: str) -> bool:
    """Whether the gripper (a box around the TCP) hides any of the container from its camera."""
    view = ctx.views[view_name]
    tcp = ctx.cell.arm.tcp_pose()
    g = ctx.cell.config.gripper
    half = ctx.cell.gripper.max_aperture_m / 2 + g.finger_thickness_m + 0.01
    corners = np.array(
        [
            [tcp.x + dx, tcp.y + dy, tcp.z + dz]
            for dx in (-half, half)
            for dy in (-half, half)
            for dz in (0.0, 0.08)
        ]
    )
    if (corners[:, 2] >= view.t_base_cam[2, 3] - 0.01).any():
        return True
    uv = project_points(corners, view.intrinsics, view.t_base_cam)[:, :2]
    region = project_points(view.floor_corners_base(), view.intrinsics, view.t_base_cam)[:, :2]
    return bool(
        uv[:, 0].max() >= region[:, 0].min()
        and uv[:, 0].min() <= region[:, 0].max()
        and uv[:, 1].max() >= region[:, 1].min()
        and uv[:, 1].min() <= region[:, 1].max()
    )


class Sense(CellBehaviour):
    """Capture a frame of a container: move the arm out of the view first if it is in the way,
    wait the sensing latency (sim time), then capture. Writes `frame_key`."""

    def __init__(self, name: str, view_name: str, frame_key: str) -> None:
        super().__init__(name)
        self.view_name = view_name
        self.frame_key = frame_key
        self.runner: MotionRunner | None = None
        self._t0 = 0.0
        self._tries = 0
        self._exc: CellError | None = None

    def initialise(self) -> None:
        self.stage(f"sense {self.view_name}")
        self.runner, self._tries, self._exc = None, 0, None
        try:
            self._clear_view()
        except CellError as exc:
            self._exc = exc
        self._t0 = self.ctx.cell.clock.now_s()

    def _clear_view(self) -> None:
        cam_cfg = self.ctx.cell.config.cameras[camera_of_view(self.view_name)]
        # One tray-camera frame serves both trays (DetectGrasps and VerifyPlaced), so keep both clear.
        watched = (
            ("tray", "placing") if camera_of_view(self.view_name) == "tray_camera" else (self.view_name,)
        )
        if any(arm_occludes(self.ctx, v) for v in watched):
            clear = Pose.from_list(cam_cfg.clear_pose_in_base or self.ctx.cell.config.geometry.home_pose)
            steps = transfer_to(self.ctx.cell, clear.x, clear.y, yaw_of_pose(clear), self.ctx.speeds)
            self.runner = MotionRunner(self.ctx.cell, steps, name=f"{self.name}: clear view")
            try:
                self.runner.start()
            except CellError as exc:
                self.feedback_message = str(exc)

    def update(self) -> Status:
        if self._exc is not None:
            return self.fault(self._exc)
        try:
            if self.runner is not None:
                if self.runner.poll() is RunState.RUNNING:
                    self.feedback_message = self.runner.feedback
                    return Status.RUNNING
                self.runner = None
                self._t0 = self.ctx.cell.clock.now_s()
            if self.ctx.cell.clock.now_s() - self._t0 < self.ctx.cell.config.sim.sensing_latency_s:
                self.feedback_message = "exposing"
                return Status.RUNNING
            frame = self.ctx.cell.cameras[camera_of_view(self.view_name)].capture()
        except DeviceTimeoutError as exc:
            return self._capture_again(exc, str(exc))
        except CellError as exc:
            return self.fault(exc)
        valid = recovery.valid_depth_fraction(frame)
        if valid < recovery.MIN_VALID_DEPTH:
            return self._capture_again(
                DeviceFaultError(
                    f"only {valid:.0%} of the depth image is valid (holes): check the lens and the "
                    "IR projector",
                    device=camera_of_view(self.view_name),
                ),
                f"depth {valid:.0%} valid",
            )
        self.set(self.frame_key, frame)
        self.feedback_message = f"frame {frame.frame_number} at {frame.timestamp_s:.2f} s"
        return Status.SUCCESS

    def _capture_again(self, exc: CellError, why: str) -> Status:
        """Expose and capture once more, up to MAX_CAPTURE_TRIES captures; then a safe stop."""
        self._tries += 1
        if self._tries >= recovery.MAX_CAPTURE_TRIES:
            return self.fault(exc)
        logger.warning("%s: capture %d failed (%s); capturing again", self.name, self._tries, why)
        self.feedback_message = f"capture {self._tries} failed ({why}): again"
        self._t0 = self.ctx.cell.clock.now_s()
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID and self.runner is not None:
            try:
                self.runner.cancel()
            except CellError as exc:
                logger.warning("%s: cancel failed: %s", self.name, exc)


def SenseBin(name: str = "SenseBin") -> Sense:  # noqa: N802 - a behaviour constructor
    return Sense(name, "bin", keys.BIN_FRAME)


def SenseTray(name: str = "SenseTray") -> Sense:  # noqa: N802
    return Sense(name, "tray", keys.TRAY_FRAME)


class EstimateRoughGrasp(CellBehaviour):
    """Rough grasp candidates in the bin (density model or depth heuristic), best first."""

    def update(self) -> Status:
        self.stage("estimate rough grasp")
        frame = self.get(keys.BIN_FRAME)
        ctx = self.ctx
        try:
            cands = ctx.rough.propose(
                frame,
                ctx.views["bin"],
                part_size_m=ctx.part.size_m,
                open_aperture_m=ctx.cell.gripper.max_aperture_m,
                part_extents_m=ctx.part.extents_m,
                part_name=ctx.part.name,
            )
        except CellError as exc:
            return self.fail(str(exc))
        if not cands:
            self.set(keys.GAVE_UP, "bin looks empty")
            return self.fail("no rough grasp: the bin looks empty (refill it)")
        self.set(keys.ROUGH_CANDIDATES, cands)
        best = cands[0]
        self.feedback_message = f"{len(cands)} candidates; best expects {best.expected_count:.1f} parts"
        return Status.SUCCESS


class RoughGrab(MotionBehaviour):
    """Open wide, descend into the pile at the current candidate, close, lift.

    Retries take the next candidate (`/cycle/rough_attempt` indexes the list)."""

    stage_name = "rough grab"

    def plan(self) -> list[Step] | str:
        cands = self.get(keys.ROUGH_CANDIDATES)
        attempt = int(self.get(keys.ROUGH_ATTEMPT))
        cand = cands[min(attempt, len(cands) - 1)]
        self.feedback_message = f"candidate {attempt + 1} at ({cand.x_m:.3f}, {cand.y_m:.3f})"
        return rough_grab_steps(
            self.ctx.cell,
            cand,
            part_size_m=self.ctx.part.size_m,
            speeds=self.ctx.speeds,
        )

    def on_start(self) -> None:
        self.set(keys.ROUGH_ATTEMPT, int(self.get(keys.ROUGH_ATTEMPT)) + 1)
        self.set(keys.ROUGH_GRABS, int(self.get(keys.ROUGH_GRABS)) + 1)


class PlaceOnTray(MotionBehaviour):
    """Lower over the manipulation tray's centre and open: the grabbed parts spread on it."""

    stage_name = "place on tray"

    def plan(self) -> list[Step] | str:
        tray = self.ctx.cell.config.geometry.manipulation_tray
        # Released from 4 cm the parts scatter as they land: in sim, half the tray loads then offer
        # a collision-free grasp at once (1 in 10 from 1.2 cm, and parts bounce out from 6 cm).
        return release_steps(self.ctx.cell, tray, speeds=self.ctx.speeds, drop_height_m=0.04, label="tray")

    def on_start(self) -> None:
        self.set(keys.TRAY_SINGULATIONS, 0)  # a new tray load gets the whole singulation budget


class DetectGrasps(CellBehaviour):
    """Segment a container and find collision-free two-finger grasps (paper §III-C).

    With `best_guess` (the one-stage baseline, which has no way to singulate) the best-scored
    grasp is selected even when none is collision-free, as a traditional pipeline would try it.
    """

    def __init__(
        self,
        name: str = "DetectGrasps",
        view_name: str = "tray",
        frame_key: str = keys.TRAY_FRAME,
        best_guess: bool = False,
    ) -> None:
        super().__init__(name)
        self.view_name = view_name
        self.frame_key = frame_key
        self.best_guess = best_guess

    def update(self) -> Status:
        from perception.grasps import best_feasible, detect_grasps
        from perception.segmentation import segment

        self.stage(f"detect grasps ({self.view_name})")
        ctx = self.ctx
        frame = self.get(self.frame_key)
        try:
            view = ctx.views[self.view_name]
            seg = segment(frame, view, ctx.known_parts)
            grasps = detect_grasps(
                frame, view, seg, ctx.cell.gripper, ctx.cell.config.gripper, ctx.known_parts
            )
        except CellError as exc:
            return self.fail(str(exc))
        best = best_feasible(grasps)
        if best is None and self.best_guess:
            best = self._best_guess(grasps, view)
        self.set(keys.TRAY_SEGMENTATION, seg)
        self.set(keys.TRAY_COUNT, len(seg.instances))
        self.set(keys.GRASPS, grasps)
        self.set(keys.SELECTED_GRASP, best)
        n_ok = sum(1 for g in grasps if g.feasible)
        self.feedback_message = f"{len(seg.instances)} parts, {n_ok} feasible grasps"
        return Status.SUCCESS

    def _best_guess(self, grasps: list[Any], view: Any) -> Any:
        """The best-scored grasp whose open fingers stay clear of the walls (clutter allowed)."""
        g = self.ctx.cell.config.gripper
        cx, cy, _ = view.floor_center_m
        hx, hy = view.inner_size_m[0] / 2, view.inner_size_m[1] / 2

        def clear_of_walls(grasp: Any) -> bool:
            reach = grasp.open_aperture_m / 2 + g.finger_thickness_m + g.finger_width_m / 2 + 0.003
            return abs(grasp.pose.x - cx) <= hx - reach and abs(grasp.pose.y - cy) <= hy - reach

        candidates = [gr for gr in grasps if clear_of_walls(gr)]
        return max(candidates, key=lambda gr: gr.score) if candidates else None


class HasGrasp(CellBehaviour):
    def update(self) -> Status:
        ok = self.get(keys.SELECTED_GRASP) is not None
        self.feedback_message = "a feasible grasp" if ok else "no feasible grasp"
        return Status.SUCCESS if ok else Status.FAILURE


class TrayHasParts(CellBehaviour):
    def update(self) -> Status:
        n = int(self.get(keys.TRAY_COUNT))
        self.feedback_message = f"{n} parts on the tray"
        return Status.SUCCESS if n > 0 else Status.FAILURE


class TargetPlaced(CellBehaviour):
    """SUCCESS once VerifyPlaced counted the cycle's target in the placing tray."""

    def update(self) -> Status:
        n = int(self.get(keys.PLACED_COUNT))
        self.feedback_message = f"{n}/{self.ctx.target_count} placed"
        return Status.SUCCESS if n >= self.ctx.target_count else Status.FAILURE


class FinePick(MotionBehaviour):
    """Pick exactly one part with the selected grasp: open to the planned width, descend, close."""

    stage_name = "fine pick"

    def __init__(self, name: str, on_pile: bool = False) -> None:
        super().__init__(name)
        self.on_pile = on_pile

    def plan(self) -> list[Step] | str:
        grasp = self.get(keys.SELECTED_GRASP)
        if grasp is None:
            return "no grasp selected"
        grasp_z = grasp.pose.z
        approach = None
        if self.on_pile:
            # The detector's grasp height is for a part on a flat floor; in the bin the part lies on
            # the pile, so pinch it at its own height (from the height map) and start the slow
            # descent above the heap around it.
            inst = self.get(keys.TRAY_SEGMENTATION).instances[grasp.instance]
            floor_z = self.ctx.views["bin"].floor_z_m
            grasp_z = max(grasp_z, floor_z + inst.height_m - 0.75 * self.ctx.part.rest_height_m)
            approach = self.ctx.cell.config.motion.approach_height_m + self.ctx.part.size_m * 3
        return grasp_steps(
            self.ctx.cell,
            grasp.pose.x,
            grasp.pose.y,
            grasp.yaw_rad,
            grasp_z_m=grasp_z,
            open_pressure_kpa=grasp.open_pressure_kpa,
            close_pressure_kpa=grasp.close_pressure_kpa,
            speeds=self.ctx.speeds,
            label="fine",
            approach_height_m=approach,
        )

    def on_start(self) -> None:
        self.set(keys.FINE_PICKS, int(self.get(keys.FINE_PICKS)) + 1)


class PlaceInOutput(MotionBehaviour):
    stage_name = "place in output"

    def plan(self) -> list[Step] | str:
        tray = self.ctx.cell.config.geometry.placing_tray
        return release_steps(self.ctx.cell, tray, speeds=self.ctx.speeds, drop_height_m=0.015, label="output")


class VerifyPlaced(CellBehaviour):
    """Count the parts in the placing tray on the latest tray-camera frame (it sees both trays)."""

    def update(self) -> Status:
        from perception.segmentation import segment

        self.stage("verify placed")
        frame = self.get(keys.TRAY_FRAME)
        try:
            seg = segment(frame, self.ctx.views["placing"], self.ctx.known_parts)
        except CellError as exc:
            return self.fail(str(exc))
        n = len(seg.instances)
        self.set(keys.PLACED_COUNT, n)
        self.feedback_message = f"{n} part(s) in the placing tray (target {self.ctx.target_count})"
        return Status.SUCCESS


class SingulationBudgetLeft(CellBehaviour):
    def update(self) -> Status:
        used = int(self.get(keys.TRAY_SINGULATIONS))
        budget = self.ctx.cell.config.task.singulation_budget
        self.feedback_message = f"{used}/{budget} singulations used on this tray load"
        if used >= budget:
            self.set(keys.GAVE_UP, f"singulation budget of {budget} spent")
            return Status.FAILURE
        return Status.SUCCESS


def instance_centres(seg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame centres (N×2) and footprint radii (N) of the segmented instances."""
    if not seg.instances:
        return np.zeros((0, 2)), np.zeros(0)
    centres = np.array([inst.centre_base_m[:2] for inst in seg.instances], dtype=float)
    # Half the silhouette's length: a circle that holds the part in any yaw.
    radii = np.array([inst.descriptor.length_mm / 2e3 for inst in seg.instances], dtype=float)
    return centres, radii


class ChooseSingulation(CellBehaviour):
    """Algorithm 1: k-means over instance centres, sample a cluster, outsweep if ≤ 3, else break-off.

    Keeps Algorithm 1's push history (`perception.singulation.PushHistory`) for the current tray
    load — a new one when the tray's singulation count is back at 0 — so a push that changed
    nothing is not repeated; when every cluster left has had its useless pushes, the tree gives
    up on the load (reflow) instead of pushing again.

    A lone part the detector finds no grasp for gets one push (`lone_tries=1`): in the cell it is
    usually against a wall or in an odd pose, and giving it up at once sent the whole load back to
    the bin (in the Table II protocol at 100 % speed, 2 of 40 trials gave up after 3 rough grabs
    of 1–2 parts with no push; both succeeded with one push allowed).
    """

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._history: Any = None

    def update(self) -> Status:
        from perception.singulation import GripperGeom, PushHistory, plan

        self.stage("choose singulation")
        seg = self.get(keys.TRAY_SEGMENTATION)
        centres, radii = instance_centres(seg)
        if len(centres) == 0:
            return self.fail("nothing on the tray to singulate")
        ctx = self.ctx
        geom = GripperGeom.from_config(ctx.cell.config.gripper)
        tray = ctx.cell.config.geometry.manipulation_tray
        if self._history is None or int(self.get(keys.TRAY_SINGULATIONS)) == 0:
            self._history = PushHistory(lone_tries=1)
        try:
            push = plan(ctx.singulation_method, centres, radii, tray, geom, ctx.rng, history=self._history)
        except CellError as exc:
            return self.fail(str(exc))
        if push is None:
            self.set(keys.GAVE_UP, "no push fits the tray")
            return self.fail("no collision-free push fits the tray")
        self.set(keys.PUSH_PLAN, push)
        self.feedback_message = f"{push.method} on a cluster of {len(push.cluster)}"
        return Status.SUCCESS


class Push(MotionBehaviour):
    stage_name = "singulate"

    def plan(self) -> list[Step] | str:
        return singulation_steps(self.ctx.cell, self.get(keys.PUSH_PLAN), speeds=self.ctx.speeds)

    def on_start(self) -> None:
        self.set(keys.SINGULATIONS, int(self.get(keys.SINGULATIONS)) + 1)
        self.set(keys.TRAY_SINGULATIONS, int(self.get(keys.TRAY_SINGULATIONS)) + 1)


def reflow_lanes(centres_xy: np.ndarray, tray: Any, lane_width_m: float, margin_m: float) -> list[float]:
    """x positions of sweep lanes that cover every part, clamped inside the tray's side walls."""
    cx = tray.floor_center_m[0]
    half = tray.inner_size_m[0] / 2 - margin_m
    lanes: list[float] = []
    for x in sorted(float(v) for v in centres_xy[:, 0]):
        x = min(max(x, cx - half), cx + half)
        if not lanes or x - lanes[-1] > lane_width_m * 0.6:
            lanes.append(x)
    return lanes


class Reflow(MotionBehaviour):
    """Sweep what is left on the manipulation tray off its open (−y) edge back into the bin.

    One straight stroke per lane of parts, fingers closed with the closing axis along the stroke
    (the fingers' width is the blade), from behind the parts to past the open edge."""

    stage_name = "reflow"

    def plan(self) -> list[Step] | str:
        seg = self.get(keys.TRAY_SEGMENTATION)
        centres, _ = instance_centres(seg)
        self._lanes = 0
        if len(centres) == 0:
            return []
        cell = self.ctx.cell
        tray = cell.config.geometry.manipulation_tray
        g = cell.config.gripper
        margin = g.finger_width_m / 2 + 0.002
        lanes = reflow_lanes(centres, tray, g.finger_width_m, margin)
        cx, cy, floor_z = tray.floor_center_m
        y_back = cy + tray.inner_size_m[1] / 2 - g.finger_thickness_m * 2 - 0.002
        y_out = cy - tray.inner_size_m[1] / 2 - 0.01
        closed = cell.gripper.pressure_for_aperture(cell.gripper.min_aperture_m)
        steps: list[Step] = []
        for x in lanes:
            ys = centres[np.abs(centres[:, 0] - x) < g.finger_width_m][:, 1]
            start_y = min(y_back, float(ys.max()) + 0.012) if len(ys) else y_back
            steps += push_steps(
                cell,
                (x, start_y),
                (x, y_out),
                tip_z_m=floor_z + 0.0005,
                yaw=-math.pi / 2,
                speeds=self.ctx.speeds,
                pressure_kpa=closed,
                label="reflow",
            )
        self._lanes = len(lanes)
        return steps

    def on_done(self) -> Status:
        self.feedback_message = f"swept {self._lanes} lane(s)"
        return Status.SUCCESS


class SafeState(MotionBehaviour):
    """Vent the gripper and retreat home. Used on failure and on interrupt."""

    stage_name = "safe state"

    def plan(self) -> list[Step] | str:
        cell = self.ctx.cell
        try:
            cell.gripper.vent()
        except CellError as exc:
            logger.error("SafeState: venting failed: %s", exc)
        try:
            return retreat_steps(cell, self.ctx.speeds)
        except CellError as exc:
            return f"cannot read the arm to retreat: {exc}"

    def update(self) -> Status:
        status = super().update()
        if status == Status.FAILURE:
            # Safe state is best effort: the gripper is vented even if the arm cannot move.
            self.feedback_message = f"vented; retreat failed: {self.feedback_message}"
        return status
