"""The tray as the cell's perception sees it, for `--perception` trials: the tray camera's frame
through the fine stage's own segmentation and grasp check, and how that look compares with the
ground truth (which only scores).

A look does what the cell's leaves do, in their order: `Sense` moves the arm out of the camera's
view, waits the sensing latency and captures, then registers the view against the tray floor
(`perception.container_registration.registered`); `DetectGrasps` segments the frame
(`perception.segmentation.segment`) and detects grasps (`perception.grasps.detect_grasps`), and
the best feasible one is the pick (`perception.grasps.best_feasible`); `ChooseSingulation` plans
on the instances' centres and radii (`trees.geometry.instance_centres`). The differences: the
clusters here are of mixed part types, so segmentation and the grasp check know the whole
library (the cell's tree knows the bin's one type), as `cell eval grasps` does; and the arm goes
to the camera's clear pose before every look, where `Sense` moves it only when it is in the way
(it costs sim time only, and no look is ever occluded).

The scoring matches a perceived grasp to the true part nearest its centre (`true_target`); the
bench then asks the ground-truth check (`layout.feasible_grasp`) whether that part was really
singulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.app.experiments.singulation.layout import TrayPart
from cell.base.geometry import yaw_of_pose
from cell.base.hal import Pose
from cell.runtime.factory import Cell
from cell.runtime.motions import Speeds, Step, transfer_to
from perception.container_registration import registered
from perception.grasps import Grasp, best_feasible, detect_grasps
from perception.part_types import PartClassifier
from perception.segmentation import Segmentation, segment
from perception.views import ContainerView, view_of
from trees.geometry import instance_centres

TRAY_CAMERA = "tray_camera"
MATCH_SLACK_M = 0.003
"""A perceived grasp belongs to the nearest true part when its centre lies within that part's
covering radius plus this (position error of a registered camera, ~1 mm, with room)."""


@dataclass(frozen=True)
class PerceivedTray:
    """One look at the tray through the cell's perception.

    Attributes:
        segmentation: `segment` of the frame, in the registered view.
        grasps: `detect_grasps` on it, feasible first.
        centres_xy_m: N×2 instance centres, base frame (what the push planners get).
        radii_m: N covering radii (half the silhouette's length, as the tree's planner gets).
    """

    segmentation: Segmentation
    grasps: list[Grasp]
    centres_xy_m: np.ndarray
    radii_m: np.ndarray

    @property
    def count(self) -> int:
        return len(self.segmentation.instances)

    @property
    def pick(self) -> Grasp | None:
        """The grasp the cell would pick with: the best-scored feasible one (DetectGrasps)."""
        return best_feasible(self.grasps)


class TrayEyes:
    """The tray camera and the fine stage's perception, as the cell's leaves run them."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        cfg = cell.config
        cam = cfg.cameras[TRAY_CAMERA]
        self.camera = cell.cameras[TRAY_CAMERA]
        self.view: ContainerView = view_of(
            cam.intrinsics.to_intrinsics(), cam.t_base_cam, cfg.geometry.manipulation_tray
        )
        self.clear_pose = Pose.from_list(cam.clear_pose_in_base or cfg.geometry.home_pose)
        self.library = cell.library
        self.classifier = PartClassifier(self.library)

    def reseed(self, seed: int) -> None:
        """Restart the camera's noise from `seed`, so a trial's frames do not depend on the trials
        this process ran before (the ideal profile has no noise to restart)."""
        sensor = getattr(getattr(self.camera, "inner", self.camera), "sensor_model", None)
        if sensor is not None:
            sensor.rng = np.random.default_rng([seed, 2])

    def clear_view_steps(self, speeds: Speeds) -> list[Step]:
        """The move out of the camera's view (the Sense leaf's, to the camera's clear pose); no
        steps when the arm is there already."""
        here = self.cell.arm.tcp_pose()
        if abs(here.x - self.clear_pose.x) < 1e-3 and abs(here.y - self.clear_pose.y) < 1e-3:
            return []
        clear = self.clear_pose
        return transfer_to(self.cell, clear.x, clear.y, yaw_of_pose(clear), speeds)

    def look(self) -> PerceivedTray:
        """Capture (the arm is out of the view and the latency waited: the caller's job, on the
        cell's clock), register, segment and detect grasps."""
        frame = self.camera.capture()
        view = registered(self.view, frame.depth_m)
        seg = segment(frame, view, self.library, classifier=self.classifier)
        grasps = detect_grasps(frame, view, seg, self.cell.gripper, self.cell.config.gripper, self.library)
        centres, radii = instance_centres(seg)
        return PerceivedTray(seg, grasps, centres, radii)


def true_target(grasp: Grasp, truth: list[TrayPart]) -> int | None:
    """Position in `truth` of the part the grasp is on: the nearest whose covering circle (plus
    `MATCH_SLACK_M`) holds the grasp's centre; None when it is on no part."""
    if not truth:
        return None
    xy = np.array([grasp.pose.x, grasp.pose.y])
    dist = [float(np.linalg.norm(p.xy_m - xy)) for p in truth]
    k = int(np.argmin(dist))
    return k if dist[k] <= truth[k].radius_m + MATCH_SLACK_M else None
