"""The tray as the singulation experiment senses it: part footprints, the grasp check, and the random
touching clusters each trial starts from.

Footprints are rectangles in the base frame; a grasp is feasible when both open fingertips,
with a safety margin, clear every other part's footprint and stay inside the tray walls, the same
check the fine-stage detector makes on pixels. Clusters are laid by sliding each new part towards
one already placed until it touches, so every layout is a single touching group.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cell.base.config import Container
from cell.base.errors import CellError
from cell.base.parts import PartSpec
from perception.push_geometry import GripperGeom
from perception.singulation import MIN_WALL_MARGIN_M

GRASP_CLEARANCE_M = 0.002
"""Gap left between each open fingertip and the part it grasps."""
GRASP_SAFETY_M = 0.002
"""Margin around each fingertip that must be free of other parts (positioning and sensing error),
as the detector's fingerprint check dilates the fingers."""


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
    """(length, width) of a part's footprint in its most probable resting pose, as the sim lays it."""
    length_m, width_m = spec.flat_footprint_m
    return float(length_m), float(width_m)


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
