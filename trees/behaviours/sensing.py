"""Sensing: capture a frame of a container for the leaves after it. The arm is first moved out
of the camera's view when it is in the way, the sensing latency is waited on the cell's clock,
and a capture that times out or comes back with too many depth holes is taken again a bounded
number of times (trees.recovery) before the leaf safe-stops. The frame goes to the key the leaf
was built with: the bin's frame, or one tray-camera frame that shows both trays. Each frame
also registers its camera against the container floor it sees (`perception.container_registration`),
correcting the tilt and height of the camera's pose in the views the later leaves read.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from py_trees.common import Status

from cell.base.errors import CellError, DeviceFaultError, DeviceTimeoutError
from cell.base.geometry import yaw_of_pose
from cell.base.hal import Pose
from cell.runtime.motions import MotionRunner, RunState, transfer_to
from perception.container_registration import registered, with_camera_pose
from trees import keys, recovery
from trees.behaviours.base import FAULT_WRITES, STAGE_WRITES, CellBehaviour, cancel_motion
from trees.context import CycleContext, camera_of_view
from trees.geometry import arm_occludes

logger = logging.getLogger(__name__)


class Sense(CellBehaviour):
    """Capture a frame of a container: move the arm out of the view first if it is in the way,
    wait the sensing latency (sim time), then capture. Writes `frame_key`.

    `watched`: the views the frame must show unoccluded (default: both trays for the tray camera,
    whose one frame serves the tray and the placing tray; the bin for the bin camera).
    `clear_pose(ctx)`: where the arm goes when it is in the way (default: the camera's
    `clear_pose_in_base`). With `look_on_the_way` (the pipelined cycle) the exposure starts as
    soon as the arm has left the watched views, while it is still moving, and the leaf ends when
    the frame is taken and the move is done."""

    WRITES = (*STAGE_WRITES, *FAULT_WRITES)

    def __init__(
        self,
        name: str,
        view_name: str,
        frame_key: str,
        *,
        watched: tuple[str, ...] | None = None,
        clear_pose: Callable[[CycleContext], Pose] | None = None,
        look_on_the_way: bool = False,
    ) -> None:
        tray_camera = camera_of_view(view_name) == "tray_camera"
        self.watched = watched or (("tray", "placing") if tray_camera else (view_name,))
        # A frame that shows the manipulation tray is the latest look at it.
        super().__init__(
            name, writes=(frame_key, keys.TRAY_LOOK_CURRENT) if "tray" in self.watched else (frame_key,)
        )
        self.view_name = view_name
        self.frame_key = frame_key
        self.clear_pose = clear_pose
        self.look_on_the_way = look_on_the_way
        self.runner: MotionRunner | None = None
        self._t0: float | None = 0.0
        self._tries = 0
        self._exc: CellError | None = None
        self._captured = False

    def initialise(self) -> None:
        self.stage(f"sense {self.view_name}")
        self.runner, self._tries, self._exc, self._captured = None, 0, None, False
        try:
            self._clear_view()
        except CellError as exc:
            self._exc = exc
        # Sequential: the exposure starts once the arm has stopped out of the view.
        self._t0 = self.ctx.cell.clock.now_s() if self.runner is None else None

    def _occluded(self) -> bool:
        return any(arm_occludes(self.ctx, v) for v in self.watched)

    def _clear_view(self) -> None:
        if not self._occluded():
            return
        if self.clear_pose is not None:
            clear = self.clear_pose(self.ctx)
        else:
            cam_cfg = self.ctx.cell.config.cameras[camera_of_view(self.view_name)]
            clear = Pose.from_list(cam_cfg.clear_pose_in_base or self.ctx.cell.config.geometry.home_pose)
        steps = transfer_to(self.ctx.cell, clear.x, clear.y, yaw_of_pose(clear), self.ctx.speeds)
        self.runner = MotionRunner(
            self.ctx.cell, steps, name=f"{self.name}: clear view", blend_m=self.ctx.speeds.blend_m
        )
        try:
            self.runner.start()
        except CellError as exc:
            self.feedback_message = str(exc)

    def update(self) -> Status:
        if self._exc is not None:
            return self.fault(self._exc)
        try:
            moving = self.runner is not None and self.runner.poll() is RunState.RUNNING
            if not moving:
                self.runner = None
            if self._captured:
                return Status.RUNNING if moving else Status.SUCCESS
            now = self.ctx.cell.clock.now_s()
            if self._t0 is None:
                if moving and not (self.look_on_the_way and not self._occluded()):
                    self.feedback_message = self.runner.feedback if self.runner else ""
                    return Status.RUNNING
                self._t0 = now
            if now - self._t0 < self.ctx.cell.config.sim.sensing_latency_s:
                self.feedback_message = "exposing"
                return Status.RUNNING
            frame = self.ctx.cell.cameras[camera_of_view(self.view_name)].capture()
        except DeviceTimeoutError as exc:
            return self._capture_again(exc, str(exc))
        except CellError as exc:
            return self.fault(exc)
        # Taken on the way, the arm may still be in the frame beside the views it watches.
        region = None
        if self.look_on_the_way:
            masks = [self.ctx.views[v].region_mask() for v in self.watched]
            region = np.logical_or.reduce(masks)
        valid = recovery.valid_depth_fraction(frame, region)
        if valid < recovery.MIN_VALID_DEPTH:
            return self._capture_again(
                DeviceFaultError(
                    f"only {valid:.0%} of the depth image is valid (holes): check the lens and the "
                    "IR projector",
                    device=camera_of_view(self.view_name),
                ),
                f"depth {valid:.0%} valid",
            )
        self._register(frame.depth_m)
        self.set(self.frame_key, frame)
        if "tray" in self.watched:
            self.set(keys.TRAY_LOOK_CURRENT, True)
        self._captured = True
        self.feedback_message = f"frame {frame.frame_number} at {frame.timestamp_s:.2f} s"
        return Status.RUNNING if self.runner is not None else Status.SUCCESS

    def _register(self, depth_m: np.ndarray) -> None:
        """Correct the camera's tilt and height in the views it serves from the container floor in
        this frame (`perception.container_registration`): the tray camera's on the manipulation
        tray's floor, for both trays."""
        views = self.ctx.views
        if camera_of_view(self.view_name) == "tray_camera":
            tray = registered(views["tray"], depth_m)
            if tray is not views["tray"]:
                views["tray"] = tray
                views["placing"] = with_camera_pose(views["placing"], tray.t_base_cam)
        else:
            views[self.view_name] = registered(views[self.view_name], depth_m)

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
        if new_status == Status.INVALID:
            cancel_motion(self.name, self.runner)


def SenseBin(name: str = "SenseBin") -> Sense:  # noqa: N802 - a behaviour constructor
    return Sense(name, "bin", keys.BIN_FRAME)


def SenseTray(name: str = "SenseTray") -> Sense:  # noqa: N802
    return Sense(name, "tray", keys.TRAY_FRAME)


def LookAtTrayOnTheWay(name: str) -> Sense:  # noqa: N802
    """The pipelined cycle's look at the manipulation tray: only that tray must be clear (the arm
    may be over the placing tray), and the exposure starts as soon as the arm has left it."""
    return Sense(name, "tray", keys.TRAY_FRAME, watched=("tray",), look_on_the_way=True)


def over_tray_at_transfer_height(ctx: CycleContext) -> Pose:
    """Above the manipulation tray's centre at transfer height, tool down: where the next fine
    pick or push starts, and out of the placing tray's view."""
    x, y, _ = ctx.cell.config.geometry.manipulation_tray.floor_center_m
    return Pose(x, y, ctx.cell.config.motion.transfer_height_m, math.pi, 0.0, 0.0)


def LookAtPlacingOnTheWay(name: str) -> Sense:  # noqa: N802
    """The pipelined cycle's look at the placing tray: the arm leaves it towards the manipulation
    tray (where it works next) and the frame is taken once the placing tray is clear."""
    return Sense(
        name,
        "placing",
        keys.PLACING_FRAME,
        watched=("placing",),
        clear_pose=over_tray_at_transfer_height,
        look_on_the_way=True,
    )
