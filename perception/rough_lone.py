"""Rough grasps for a bin that holds only a few scattered parts.

The density model is trained on piles; on a bin with a handful of parts left its expected count
at any one footprint falls below what makes a grab worth it, and the rough stage would call the
bin empty with parts still in it. There the fine stage's detector (segmentation, contour + PCA
grasps with their collision checks) finds the lone parts instead, and each collision-free grasp
whose open fingers and gripper body clear the bin's walls becomes a rough candidate that opens
only as wide as the detector planned. The part then goes to the tray as any rough grab's parts
do, so the fine stage still checks that exactly one is picked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cell.base.config import GripperConfig
from cell.base.hal import RGBDFrame
from cell.base.parts import PartSpec
from perception.grasps import GripperModel, detect_grasps
from perception.rough import RoughGrasp
from perception.segmentation import segment
from perception.views import ContainerView


@dataclass(frozen=True)
class WallPart:
    """A part closer to a bin wall than a grasp can be centred: where it is, how high its top is,
    and its distance to each wall (the walls' inward normals in the base frame, nearest first)."""

    x_m: float
    y_m: float
    top_m: float  # height of its top above the floor
    radius_m: float  # half its silhouette's length: how far it reaches from its centre
    walls: tuple[tuple[float, float, float], ...]  # (distance_m, inward normal x, inward normal y)


@dataclass(frozen=True)
class LonePartSearch:
    """What the detector found in the bin: how many parts it segmented, the rough grasps at the
    lone, reachable ones (best first), and the parts against the walls."""

    parts_seen: int
    grasps: list[RoughGrasp]
    wall_parts: list[WallPart]

    @property
    def against_walls(self) -> int:
        return len(self.wall_parts)


def body_clears_walls(
    view: ContainerView,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    aperture_m: float,
    gripper_config: GripperConfig,
    clearance_m: float = 0.004,
) -> bool:
    """Whether the open fingers and the gripper body above them stay `clearance_m` inside the
    container's walls for a grasp at (x, y) with its closing axis at `yaw_rad` (base frame)."""
    g = gripper_config
    body_len, body_wid = g.body_footprint_m
    reach_len = max(aperture_m / 2 + g.finger_thickness_m, body_len / 2) + clearance_m
    reach_wid = max(g.finger_width_m / 2, body_wid / 2) + clearance_m
    c, s = abs(math.cos(yaw_rad)), abs(math.sin(yaw_rad))
    hx, hy = c * reach_len + s * reach_wid, s * reach_len + c * reach_wid
    cx, cy, _ = view.floor_center_m
    return abs(x_m - cx) <= view.inner_size_m[0] / 2 - hx and abs(y_m - cy) <= view.inner_size_m[1] / 2 - hy


def lone_part_grasps(
    frame: RGBDFrame,
    view: ContainerView,
    known_parts: dict[str, PartSpec],
    gripper: GripperModel,
    gripper_config: GripperConfig,
) -> LonePartSearch:
    """The bin's lone parts as rough candidates (see the module docstring)."""
    seg = segment(frame, view, known_parts)
    grasps = detect_grasps(frame, view, seg, gripper, gripper_config, known_parts)
    out: list[RoughGrasp] = []
    for g in grasps:
        if not g.feasible:
            continue
        if not body_clears_walls(view, g.pose.x, g.pose.y, g.yaw_rad, g.open_aperture_m, gripper_config):
            continue
        out.append(
            RoughGrasp(
                x_m=g.pose.x,
                y_m=g.pose.y,
                tip_z_m=g.pose.z,
                yaw_rad=g.yaw_rad,
                expected_count=1.0,
                score=g.score,
                pixel=g.center_px,
                open_aperture_m=g.open_aperture_m,
                # As the fine pick closes: a rigid part pinched to the fingers' full close is
                # squeezed into them and flies when they open.
                close_aperture_m=max(g.width_m - gripper_config.squeeze_m, gripper.min_aperture_m),
            )
        )
    # Against a wall: no yaw lets even the closed fingers and the body clear it.
    wall_parts = [
        _wall_part(
            view, inst.centre_base_m[0], inst.centre_base_m[1], inst.height_m, inst.descriptor.length_mm / 2e3
        )
        for inst in seg.instances
        if not any(
            body_clears_walls(view, inst.centre_base_m[0], inst.centre_base_m[1], yaw, 0.0, gripper_config)
            for yaw in (0.0, math.pi / 2)
        )
    ]
    return LonePartSearch(parts_seen=len(seg.instances), grasps=out, wall_parts=wall_parts)


def _wall_part(view: ContainerView, x_m: float, y_m: float, top_m: float, radius_m: float) -> WallPart:
    cx, cy, _ = view.floor_center_m
    hx, hy = view.inner_size_m[0] / 2, view.inner_size_m[1] / 2
    walls = [
        (hx - (x_m - cx), -1.0, 0.0),  # the +x wall: inward is -x
        (hx + (x_m - cx), 1.0, 0.0),
        (hy - (y_m - cy), 0.0, -1.0),
        (hy + (y_m - cy), 0.0, 1.0),
    ]
    return WallPart(float(x_m), float(y_m), float(top_m), float(radius_m), tuple(sorted(walls)))


@dataclass(frozen=True)
class WallDrag:
    """Drag a part away from a wall: the gripper opens fully with its closing axis across the
    wall, lowers the wall-side fingertip onto the part (its vertical compliance presses it
    there), and closes: that finger slides inwards and drags the part with it by friction."""

    x_m: float  # the gripper's centre
    y_m: float
    yaw_rad: float  # closing axis, pointing from the wall into the bin
    tip_z_m: float
    part_xy_m: tuple[float, float]


def plan_wall_drag(
    view: ContainerView,
    part: WallPart,
    gripper_config: GripperConfig,
    open_aperture_m: float,
    *,
    clearance_m: float = 0.001,
    press_m: float = 0.0015,
) -> WallDrag | None:
    """The drag for `part` from the nearest wall it can be dragged from, or None when the
    wall-side fingertip cannot reach it (the gripper body keeps it further from the wall than the
    part reaches). The gripper's centre keeps the body `clearance_m` inside the walls; the
    fingertip is lowered `press_m` below the part's top."""
    g = gripper_config
    body_len, body_wid = g.body_footprint_m
    finger_off = open_aperture_m / 2 + g.finger_thickness_m / 2  # gripper centre to a finger's centre
    part_r = part.radius_m
    cx, cy, _ = view.floor_center_m
    hx, hy = view.inner_size_m[0] / 2, view.inner_size_m[1] / 2
    for dist_m, nx, ny in part.walls[:2]:
        # Along the inward normal: the body's end must clear this wall.
        centre_dist = max(dist_m + finger_off, body_len / 2 + clearance_m)
        finger_dist = centre_dist - finger_off
        if finger_dist - g.finger_thickness_m / 2 > dist_m + part_r * 0.9:
            continue  # the fingertip would land beside the part, not on it
        # Along the wall: the body's side must clear the walls across.
        wall_x, wall_y = part.x_m - nx * dist_m, part.y_m - ny * dist_m
        gx, gy = wall_x + nx * centre_dist, wall_y + ny * centre_dist
        if nx != 0.0:
            gy = min(max(gy, cy - hy + body_wid / 2 + clearance_m), cy + hy - body_wid / 2 - clearance_m)
        else:
            gx = min(max(gx, cx - hx + body_wid / 2 + clearance_m), cx + hx - body_wid / 2 - clearance_m)
        along = abs(gy - part.y_m) if nx != 0.0 else abs(gx - part.x_m)
        if along > g.finger_width_m / 2 + part_r * 0.5:
            continue  # a corner: the finger would miss the part along the wall
        tip_z = view.floor_z_m + max(part.top_m - press_m, 0.0005)
        return WallDrag(float(gx), float(gy), math.atan2(ny, nx), float(tip_z), (part.x_m, part.y_m))
    return None
