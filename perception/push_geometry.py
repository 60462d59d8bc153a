"""Push geometry shared by the singulation planners: the gripper's footprint and where it fits.

A push moves the gripper with its closing axis perpendicular to the motion, the fingertips just
above the tray floor. Its footprint is two fingers, each `finger_thickness_m` along the closing
axis and `finger_width_m` across it: a rectangle `aperture + 2 × thickness` wide (lateral) and
`finger_width_m` long (along the motion). This module holds that footprint (`GripperGeom`,
`footprint_corners`), the `PushPlan` a planner returns, the check that a push stays inside the
tray (`check_push`), and the 1-D geometry along a stroke line that the planners use to find free
start and end points between the parts (`line_coords`, `blocked_intervals`, `tray_t_range`,
`free_point`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cell.base.config import Container, GripperConfig
from cell.base.errors import PerceptionError


@dataclass(frozen=True)
class GripperGeom:
    """What singulation planning needs to know about the soft gripper (metres).

    Attributes:
        finger_thickness_m: one finger's size along the closing axis.
        finger_width_m: one finger's size across the closing axis.
        min_aperture_m: the narrowest aperture the fingers reach without pressing on each other.
        max_aperture_m: the widest opening (outsweep spreads to it).
        approach_aperture_m: aperture while pushing. Closed (the minimum) by default: two 2 mm
            fingers make a 4 mm wedge that enters between touching parts, where a 3 mm aperture
            (a 7 mm wedge) bulldozed a touching pair of M6 nuts ahead in simulation (gap after
            outsweep 0.7–1.5 mm, against 13–37 mm closed).
        tip_above_floor_m: fingertip height above the tray floor while pushing (the sim and real
            fingers are vertically compliant, so 0 or slightly below is safe too).
    """

    finger_thickness_m: float
    finger_width_m: float
    min_aperture_m: float
    max_aperture_m: float
    approach_aperture_m: float = 0.0
    tip_above_floor_m: float = 0.0005

    def __post_init__(self) -> None:
        if self.finger_thickness_m <= 0 or self.finger_width_m <= 0:
            raise ValueError("finger_thickness_m and finger_width_m must be positive")
        if not 0.0 <= self.min_aperture_m <= self.approach_aperture_m <= self.max_aperture_m:
            raise ValueError(
                "need 0 ≤ min_aperture_m ≤ approach_aperture_m ≤ max_aperture_m, got "
                f"{self.min_aperture_m}, {self.approach_aperture_m}, {self.max_aperture_m}"
            )

    @classmethod
    def from_config(cls, gripper: GripperConfig, *, approach_aperture_m: float = 0.0) -> GripperGeom:
        """From the cell config's gripper (calibration table in mm, decreasing with pressure)."""
        apertures_m = [a * 1e-3 for _, a in gripper.calibration]
        lo = max(min(apertures_m), 0.0)
        return cls(
            finger_thickness_m=gripper.finger_thickness_m,
            finger_width_m=gripper.finger_width_m,
            min_aperture_m=lo,
            max_aperture_m=max(apertures_m),
            approach_aperture_m=max(approach_aperture_m, lo),
        )

    def lateral_half_m(self, aperture_m: float) -> float:
        """Half the footprint's extent along the closing axis at `aperture_m`."""
        return aperture_m / 2 + self.finger_thickness_m

    @property
    def along_half_m(self) -> float:
        """Half the footprint's extent across the closing axis (along the push)."""
        return self.finger_width_m / 2


@dataclass(frozen=True)
class PushPlan:
    """One singulation action.

    Attributes:
        method: "outsweep", "breakoff" or "baseline".
        start_xy_m: where the fingertips go down (free space).
        end_xy_m: where the stroke stops.
        yaw_rad: yaw of the closing axis in the base frame (`cell.base.geometry.pose_from_xyz_yaw`).
        aperture_start_m: aperture during the approach and the stroke.
        aperture_end_m: aperture commanded at the end (≠ start for outsweep: open rapidly).
        tip_z_m: fingertip height during the stroke (base frame).
        cluster: indices (into the input arrays) of the parts the plan works on.
        reason: why this plan, in words.
    """

    method: str
    start_xy_m: tuple[float, float]
    end_xy_m: tuple[float, float]
    yaw_rad: float
    aperture_start_m: float
    aperture_end_m: float
    tip_z_m: float
    cluster: tuple[int, ...]
    reason: str

    @property
    def length_m(self) -> float:
        return math.dist(self.start_xy_m, self.end_xy_m)

    @property
    def direction(self) -> np.ndarray:
        """Unit vector of the stroke (start → end)."""
        d = np.subtract(self.end_xy_m, self.start_xy_m)
        n = float(np.linalg.norm(d))
        return d / n if n > 0 else np.array([-math.sin(self.yaw_rad), math.cos(self.yaw_rad)])


class SingulationError(PerceptionError):
    """No singulation push fits the tray for this layout."""


AVOID_ANGLE_RAD = math.radians(35.0)
"""A push direction this close to one that achieved nothing counts as the same push."""


def avoided(d: np.ndarray, avoid: Sequence[np.ndarray]) -> bool:
    return any(float(d @ np.asarray(a, dtype=float)) > math.cos(AVOID_ANGLE_RAD) for a in avoid)


def unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def perp(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def footprint_corners(
    centre_xy_m: Sequence[float], direction: np.ndarray, aperture_m: float, gripper: GripperGeom
) -> np.ndarray:
    """4×2 corners of the fingers' bounding rectangle at a point, moving along `direction`."""
    d = np.asarray(direction, dtype=float)
    lat = perp(d) * gripper.lateral_half_m(aperture_m)
    lon = d * gripper.along_half_m
    c = np.asarray(centre_xy_m, dtype=float)
    return np.array([c + lon + lat, c + lon - lat, c - lon - lat, c - lon + lat])


def inside_tray(points: np.ndarray, tray: Container, margin_m: float) -> bool:
    return all(tray.contains_xy(float(x), float(y), margin_m) for x, y in np.atleast_2d(points))


def check_push(
    plan: PushPlan,
    tray: Container,
    margin_m: float,
    *,
    gripper: GripperGeom | None = None,
    workspace_min_m: Sequence[float] | None = None,
    workspace_max_m: Sequence[float] | None = None,
    tcp_to_tip_m: float = 0.0,
) -> str | None:
    """Check a push before it runs. Returns None when it is safe, else the reason in words.

    The fingers' footprint at the start and at the end (at the wider of the two apertures, since
    outsweep opens there) must lie inside the tray walls less `margin_m`: what the fingers push
    stays within about one part diameter of them, so a margin of one part diameter keeps the parts
    on the tray. The tray's open reflow edge counts as a wall. The tips must not dive below the
    floor, and the TCP path must lie in the workspace (reach) when one is given.
    """
    d = plan.direction
    if gripper is not None:
        for name, ap in (("start", plan.aperture_start_m), ("end", plan.aperture_end_m)):
            if not gripper.min_aperture_m - 1e-9 <= ap <= gripper.max_aperture_m + 1e-9:
                return f"{plan.method}: {name} aperture {ap * 1e3:.1f} mm outside the gripper's range"
        start_corners = footprint_corners(plan.start_xy_m, d, plan.aperture_start_m, gripper)
        end_ap = max(plan.aperture_start_m, plan.aperture_end_m)
        end_corners = footprint_corners(plan.end_xy_m, d, end_ap, gripper)
        if not inside_tray(start_corners, tray, margin_m):
            return f"{plan.method}: the fingers at the start leave the tray (margin {margin_m * 1e3:.0f} mm)"
        if not inside_tray(end_corners, tray, margin_m):
            return f"{plan.method}: the fingers at the end leave the tray (margin {margin_m * 1e3:.0f} mm)"
    else:
        for name, p in (("start", plan.start_xy_m), ("end", plan.end_xy_m)):
            if not tray.contains_xy(p[0], p[1], margin_m):
                return (
                    f"{plan.method}: the {name} point lies outside the tray (margin {margin_m * 1e3:.0f} mm)"
                )
    floor_z = tray.floor_center_m[2]
    if plan.tip_z_m < floor_z - 0.002:
        return f"{plan.method}: tip height {plan.tip_z_m:.4f} m is more than 2 mm below the tray floor"
    if plan.tip_z_m > floor_z + tray.wall_height_m:
        return f"{plan.method}: tip height {plan.tip_z_m:.4f} m is above the tray walls: the push would miss"
    if workspace_min_m is not None and workspace_max_m is not None:
        lo, hi = np.asarray(workspace_min_m), np.asarray(workspace_max_m)
        for name, p in (("start", plan.start_xy_m), ("end", plan.end_xy_m)):
            xyz = np.array([p[0], p[1], plan.tip_z_m + tcp_to_tip_m])
            if np.any(xyz < lo) or np.any(xyz > hi):
                return (
                    f"{plan.method}: the {name} pose {np.round(xyz, 3).tolist()} is out of reach (workspace)"
                )
    return None


def default_margin_m(radii_m: np.ndarray) -> float:
    """Wall margin that keeps a part pushed ahead of (or spread by) the fingers on the tray."""
    return 2.0 * float(np.max(radii_m)) if len(radii_m) else 0.0


# --- geometry along a line -------------------------------------------------------------------


def line_coords(points: np.ndarray, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, l): coordinates of `points` along `d` and to its left, relative to `origin`."""
    rel = np.asarray(points, dtype=float) - origin
    return rel @ d, rel @ perp(d)


def blocked_intervals(
    t: np.ndarray, lat: np.ndarray, radii: np.ndarray, half_lat: float, half_lon: float, clear: float
) -> list[tuple[float, float, int]]:
    """Intervals of footprint positions t (along the line) that touch part j, with j."""
    out = []
    for j, (tj, lj, rj) in enumerate(zip(t, lat, radii, strict=True)):
        if abs(lj) < half_lat + rj + clear:
            out.append((tj - rj - half_lon - clear, tj + rj + half_lon + clear, j))
    return out


def tray_t_range(
    origin: np.ndarray, d: np.ndarray, tray: Container, margin_m: float, half_lat: float, half_lon: float
) -> tuple[float, float]:
    """Range of t for which the footprint centred at origin + t·d lies inside the tray less margin."""
    cx, cy, _ = tray.floor_center_m
    hx, hy = tray.inner_size_m[0] / 2 - margin_m, tray.inner_size_m[1] / 2 - margin_m
    # Extent of the rotated footprint along base x and y.
    ex = abs(d[0]) * half_lon + abs(d[1]) * half_lat
    ey = abs(d[1]) * half_lon + abs(d[0]) * half_lat
    lo, hi = -math.inf, math.inf
    for o, di, c, h, e in ((origin[0], d[0], cx, hx, ex), (origin[1], d[1], cy, hy, ey)):
        a, b = c - h + e - o, c + h - e - o
        if a > b:
            return (math.inf, -math.inf)
        if abs(di) < 1e-12:
            if not a <= 0 <= b:
                return (math.inf, -math.inf)
            continue
        t1, t2 = sorted((a / di, b / di))
        lo, hi = max(lo, t1), min(hi, t2)
    return lo, hi


def free_point(t_limit: float, intervals: list[tuple[float, float, int]], *, forward: bool) -> float:
    """The nearest t outside every interval: the largest t ≤ t_limit, or with `forward` the
    smallest t ≥ t_limit."""
    t = t_limit
    moved = True
    while moved:
        moved = False
        for a, b, _ in intervals:
            if a < t < b:
                t, moved = (b if forward else a), True
    return t


def cluster_indices(n: int, cluster: Sequence[int] | None) -> tuple[int, ...]:
    idx = tuple(range(n)) if cluster is None else tuple(int(i) for i in cluster)
    if not idx:
        raise ValueError("the cluster is empty")
    return idx


def tip_z(tray: Container, gripper: GripperGeom) -> float:
    return tray.floor_center_m[2] + gripper.tip_above_floor_m


# --- policies --------------------------------------------------------------------------------


def closest_pair(centres_xy_m: np.ndarray, idx: Sequence[int]) -> tuple[int, int]:
    """The two parts of `idx` whose centres are closest (paper: C1, C2)."""
    pts = np.asarray(centres_xy_m, dtype=float)[list(idx)]
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    a, b = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return idx[int(a)], idx[int(b)]
