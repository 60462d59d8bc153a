"""Geometry the leaves need about the cell as it stands: whether the gripper hides a container
from its camera, where the segmented parts lie, and the lanes a reflow sweeps.

`arm_occludes` reads the arm's pose through the cycle context, so it stays in the tree layer;
the other two are arithmetic on segmentation results and tray geometry.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cell.base.geometry import project_points
from trees.context import CycleContext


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


def instance_centres(seg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame centres (N×2) and footprint radii (N) of the segmented instances."""
    if not seg.instances:
        return np.zeros((0, 2)), np.zeros(0)
    centres = np.array([inst.centre_base_m[:2] for inst in seg.instances], dtype=float)
    # Half the silhouette's length: a circle that holds the part in any yaw.
    radii = np.array([inst.descriptor.length_mm / 2e3 for inst in seg.instances], dtype=float)
    return centres, radii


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
