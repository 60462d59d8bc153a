"""What every behaviour gets at `setup(ctx=...)`: the cell, speeds, views and perception."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cell.base.parts import PartSpec
from cell.runtime.factory import Cell
from cell.runtime.motions import Speeds
from perception.rough import RoughGraspEstimator
from perception.views import ContainerView, view_of


@dataclass
class CycleContext:
    """Shared, read-mostly state of a run. Per-cycle state lives on the blackboard instead.

    Attributes:
        cell: devices, gripper model and clock.
        speeds: this run's speeds (nominal × speed fraction).
        part: the bin's part type (known, as in the paper: one part type per bin).
        rough: the rough-grasp estimator (density U-Net or depth heuristic).
        views: "bin", "tray" and "placing" container views of their cameras.
        rng: seeded randomness (Algorithm 1 samples a cluster).
        target_count: parts to place per cycle.
        singulation_method: policy ChooseSingulation uses (default Algorithm 1).
        failed_grabs_xy: where rough grabs came up empty since the pile last changed (a grab
            that brought parts, or a drag from a wall, forgets them): the estimate skips them.
        dragged_xy: where parts were dragged from the walls this run: a part still there is not
            dragged again (the drag could not move it).
    """

    cell: Cell
    speeds: Speeds
    part: PartSpec
    rough: RoughGraspEstimator
    views: dict[str, ContainerView]
    rng: np.random.Generator
    target_count: int = 1
    singulation_method: str = "algorithm1"
    stats: dict[str, float] = field(default_factory=dict)
    failed_grabs_xy: list[tuple[float, float]] = field(default_factory=list)
    dragged_xy: list[tuple[float, float]] = field(default_factory=list)

    @property
    def library(self) -> dict[str, PartSpec]:
        return self.cell.library

    @property
    def known_parts(self) -> dict[str, PartSpec]:
        """What can be on the trays: the bin's part type (one type per bin, as in the paper)."""
        return {self.part.name: self.part}


def container_views(cell: Cell) -> dict[str, ContainerView]:
    cfg = cell.config
    bin_cam = cfg.cameras["bin_camera"]
    tray_cam = cfg.cameras["tray_camera"]
    return {
        "bin": view_of(bin_cam.intrinsics.to_intrinsics(), bin_cam.t_base_cam, cfg.geometry.bin),
        "tray": view_of(
            tray_cam.intrinsics.to_intrinsics(), tray_cam.t_base_cam, cfg.geometry.manipulation_tray
        ),
        "placing": view_of(
            tray_cam.intrinsics.to_intrinsics(), tray_cam.t_base_cam, cfg.geometry.placing_tray
        ),
    }


def camera_of_view(view_name: str) -> str:
    return "bin_camera" if view_name == "bin" else "tray_camera"
