"""Singulation planning: outsweep, break-off, the random-push baseline and Algorithm 1 (paper §III-D).

Pure planning on the tray's top view: part centres (N×2, base frame, metres) and in-plane radii
(N, the radius of a circle that covers each part) in, a `PushPlan` out. No devices, no images.

Every policy moves the gripper with its closing axis perpendicular to the motion, the fingertips
just above the tray floor:

- **outsweep** approaches the midpoint C0 of the two closest parts C1, C2 along a line
  perpendicular to C1C2, fingers nearly closed, stops at C0 and opens rapidly: the closing axis lies
  along C1C2, so opening drives the fingers into C1 and C2 and spreads them apart;
- **break-off** cuts through the cluster centre with the closed fingers edge-on (a blade), from a
  free point P_i to a free point P_j on the other side;
- **baseline** (modified from Danielczuk et al. 2018): the same blade through a random point of the
  cluster, from a random direction, with a random start point and push distance.

Geometry of the gripper footprint used everywhere: two fingers, each `finger_thickness_m` along
the closing axis and `finger_width_m` across it. With the closing axis perpendicular to the motion,
the footprint is a rectangle `aperture + 2 × thickness` wide (lateral) and `finger_width_m` long
(along the motion).

Algorithm 1 and the choice of k: parts are *touching* when the gap between their covering circles
is too small for a fingertip (`touch_gap_m`, default one finger thickness plus 1 mm). k is the
number of connected components of that touching graph — a data-driven count of the clusters a
human would see — and k-means (scikit-learn, `n_init=1`) starts from the components' centroids, so
it refines rather than invents the partition. (A silhouette-chosen k, which splits touching
blobs into sub-clusters, was tried and was no better in simulation.) Clusters of size 1 are only
sampled when no larger cluster exists (a lone part is ungraspable only because of a wall, and
pushes along the wall do not help it).

The progress check (`PushHistory`, one per tray load): before planning, Algorithm 1 compares the
layout with the one its last push was planned on (`layout_progress`: a part picked, a touching
group split, or the largest group smaller). A push that achieved nothing is not repeated on the
same parts: the other policy goes first and no direction within 35° of a failed one is used;
after two useless pushes a cluster is left alone. Lone parts get no push at all with a history:
in simulation 0 of 8 pushes on a lone part and 0 of 10 random last-resort pushes were followed
by a pick, and such parts are what the cell's reflow is for. When nothing is left to push,
Algorithm 1 says so (`SingulationError`) rather than pushing again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from cell.base.config import Container, GripperConfig
from cell.base.errors import PerceptionError

METHODS = ("baseline", "outsweep", "breakoff", "algorithm1")
MIN_WALL_MARGIN_M = 0.0005
"""The fingers' closest approach to a tray wall in Algorithm 1's last-resort pushes."""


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


def _avoided(d: np.ndarray, avoid: Sequence[np.ndarray]) -> bool:
    return any(float(d @ np.asarray(a, dtype=float)) > math.cos(AVOID_ANGLE_RAD) for a in avoid)


def _unit(angle_rad: float) -> np.ndarray:
    return np.array([math.cos(angle_rad), math.sin(angle_rad)])


def _perp(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def footprint_corners(
    centre_xy_m: Sequence[float], direction: np.ndarray, aperture_m: float, gripper: GripperGeom
) -> np.ndarray:
    """4×2 corners of the fingers' bounding rectangle at a point, moving along `direction`."""
    d = np.asarray(direction, dtype=float)
    lat = _perp(d) * gripper.lateral_half_m(aperture_m)
    lon = d * gripper.along_half_m
    c = np.asarray(centre_xy_m, dtype=float)
    return np.array([c + lon + lat, c + lon - lat, c - lon - lat, c - lon + lat])


def _inside_tray(points: np.ndarray, tray: Container, margin_m: float) -> bool:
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
        if not _inside_tray(start_corners, tray, margin_m):
            return f"{plan.method}: the fingers at the start leave the tray (margin {margin_m * 1e3:.0f} mm)"
        if not _inside_tray(end_corners, tray, margin_m):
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


def _line_coords(points: np.ndarray, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, l): coordinates of `points` along `d` and to its left, relative to `origin`."""
    rel = np.asarray(points, dtype=float) - origin
    return rel @ d, rel @ _perp(d)


def _blocked_intervals(
    t: np.ndarray, lat: np.ndarray, radii: np.ndarray, half_lat: float, half_lon: float, clear: float
) -> list[tuple[float, float, int]]:
    """Intervals of footprint positions t (along the line) that touch part j, with j."""
    out = []
    for j, (tj, lj, rj) in enumerate(zip(t, lat, radii, strict=True)):
        if abs(lj) < half_lat + rj + clear:
            out.append((tj - rj - half_lon - clear, tj + rj + half_lon + clear, j))
    return out


def _tray_t_range(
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


def _free_point(t_limit: float, intervals: list[tuple[float, float, int]], *, forward: bool) -> float:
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


def _cluster_indices(n: int, cluster: Sequence[int] | None) -> tuple[int, ...]:
    idx = tuple(range(n)) if cluster is None else tuple(int(i) for i in cluster)
    if not idx:
        raise ValueError("the cluster is empty")
    return idx


def _tip_z(tray: Container, gripper: GripperGeom) -> float:
    return tray.floor_center_m[2] + gripper.tip_above_floor_m


# --- policies --------------------------------------------------------------------------------


def closest_pair(centres_xy_m: np.ndarray, idx: Sequence[int]) -> tuple[int, int]:
    """The two parts of `idx` whose centres are closest (paper: C1, C2)."""
    pts = np.asarray(centres_xy_m, dtype=float)[list(idx)]
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    np.fill_diagonal(dist, np.inf)
    a, b = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return idx[int(a)], idx[int(b)]


def plan_outsweep(
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    *,
    cluster: Sequence[int] | None = None,
    margin_m: float | None = None,
    clearance_m: float = 0.001,
    avoid_directions: Sequence[np.ndarray] = (),
) -> PushPlan | None:
    """Outsweep on the two closest parts of `cluster` (all parts when None); None if infeasible.

    The approach comes from the side of C1C2 where the cluster's other parts lie (on average),
    and starts at the first point behind them where the fingers are clear of every part: the
    fingers come in between the rest of the cluster and the pair, so the opening at C0 drives the
    pair apart and the stroke has already pushed through the rest. (On 20 random three-part
    clusters in simulation this took 0.95 outsweeps per cluster, against 1.7 approaching from the
    side without them, which leaves the third part touching.) Ties — a pair, or the rest on
    C1C2 — go to the side with fewer other parts in the fingers' corridor, then the shorter
    approach, then chance. The end aperture is the widest that keeps the opened
    fingers inside the tray less the margin. Approach directions within `AVOID_ANGLE_RAD` of one
    in `avoid_directions` (pushes that achieved nothing, see `PushHistory`) are not used.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    idx = _cluster_indices(len(pts), cluster)
    if len(idx) < 2:
        return None
    margin = default_margin_m(radii) if margin_m is None else margin_m
    i1, i2 = closest_pair(pts, idx)
    c1, c2 = pts[i1], pts[i2]
    c0 = (c1 + c2) / 2
    sep = c2 - c1
    if np.linalg.norm(sep) < 1e-9:
        return None
    u = sep / np.linalg.norm(sep)
    yaw = math.atan2(u[1], u[0])
    g = gripper_geom
    ap0 = g.approach_aperture_m
    half_lat, half_lon = g.lateral_half_m(ap0), g.along_half_m
    # Widest opening whose outer finger edges stay in the tray (less margin), along C1C2.
    lo_t, hi_t = _tray_t_range(c0, u, tray, margin, g.along_half_m, 0.0)
    room = min(-lo_t, hi_t)  # distance from C0 to the tray limit along ±u (finger edge)
    ap_end = min(g.max_aperture_m, 2 * (room - g.finger_thickness_m) - 1e-6)
    min_spread = ap0 + 0.008
    if ap_end < min_spread:
        return None
    rest = [j for j in idx if j not in (i1, i2)]
    candidates = []
    for sign in (1.0, -1.0):
        d = sign * _perp(u)  # approach direction: P_i → C0
        if _avoided(d, avoid_directions):
            continue
        t, lat = _line_coords(pts, c0, d)
        intervals = _blocked_intervals(t, lat, radii, half_lat, half_lon, clearance_m)
        in_way = [j for a, b, j in intervals if a + b < 0.0 and j not in (i1, i2)]
        t_start = _free_point(-(half_lon + clearance_m), intervals, forward=False)
        t_lo, t_hi = _tray_t_range(c0, d, tray, margin, half_lat, half_lon)
        if not (t_lo <= t_start <= 0.0 <= t_hi):
            continue
        # Where the cluster's other parts lie along the approach (< 0: on the approach side),
        # to 0.1 mm so that parts on C1C2 tie.
        rest_ahead_m = round(float(np.mean((pts[rest] - c0) @ d)), 4) if rest else 0.0
        candidates.append((rest_ahead_m, len(in_way), -t_start, rng.random(), d, t_start))
    if not candidates:
        return None
    _, n_way, _, _, d, t_start = min(candidates, key=lambda c: c[:4])
    start = c0 + t_start * d
    return PushPlan(
        method="outsweep",
        start_xy_m=(float(start[0]), float(start[1])),
        end_xy_m=(float(c0[0]), float(c0[1])),
        yaw_rad=yaw,
        aperture_start_m=ap0,
        aperture_end_m=float(ap_end),
        tip_z_m=_tip_z(tray, g),
        cluster=idx,
        reason=(
            f"outsweep parts {i1},{i2} (closest, {np.linalg.norm(sep) * 1e3:.1f} mm apart), approach "
            f"{-t_start * 1e3:.0f} mm, {n_way} other part(s) in the way, open to {ap_end * 1e3:.0f} mm"
        ),
    )


def _wall_room_m(xy: np.ndarray, tray: Container) -> float:
    """Distance from a point to the nearest tray wall (the open reflow edge counts)."""
    cx, cy, _ = tray.floor_center_m
    hx, hy = tray.inner_size_m[0] / 2, tray.inner_size_m[1] / 2
    return float(min(hx - abs(xy[0] - cx), hy - abs(xy[1] - cy)))


def _principal_angle(pts: np.ndarray) -> float:
    if len(pts) < 2:
        return 0.0
    cov = np.cov((pts - pts.mean(axis=0)).T)
    w, v = np.linalg.eigh(cov)
    major = v[:, int(np.argmax(w))]
    return math.atan2(major[1], major[0])


def _stroke_through(
    point: np.ndarray,
    d: np.ndarray,
    pts: np.ndarray,
    radii: np.ndarray,
    idx: Sequence[int],
    tray: Container,
    g: GripperGeom,
    margin: float,
    clearance: float,
) -> tuple[float, float] | None:
    """(t_start, t_end) of a blade stroke along d through `point`, from free space before the
    cluster's parts in the corridor to free space after them; None if it does not fit."""
    half_lat, half_lon = g.lateral_half_m(g.approach_aperture_m), g.along_half_m
    t, lat = _line_coords(pts, point, d)
    intervals = _blocked_intervals(t, lat, radii, half_lat, half_lon, clearance)
    members = set(idx)
    mine = [(a, b) for a, b, j in intervals if j in members]
    first = min([a for a, _ in mine], default=-(half_lon + clearance))
    last = max([b for _, b in mine], default=half_lon + clearance)
    t_start = _free_point(min(first, -(half_lon + clearance)), intervals, forward=False)
    t_end = _free_point(max(last, half_lon + clearance), intervals, forward=True)
    t_lo, t_hi = _tray_t_range(point, d, tray, margin, half_lat, half_lon)
    if not (t_lo <= t_start and t_end <= t_hi):
        return None
    return t_start, t_end


def plan_breakoff(
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    *,
    cluster: Sequence[int] | None = None,
    margin_m: float | None = None,
    clearance_m: float = 0.001,
    n_directions: int = 12,
    avoid_directions: Sequence[np.ndarray] = (),
) -> PushPlan | None:
    """Break-off through the centre C_i of `cluster` (all parts when None); None if infeasible.

    Of `n_directions` lines through C_i (both senses each), those whose free end points P_i, P_j
    keep the fingers in the tray are candidates; the one that splits the cluster's other parts
    most evenly between its two sides wins (ties: shorter stroke, then at random), so each
    stroke halves the cluster. Directions within
    `AVOID_ANGLE_RAD` of one in `avoid_directions` are not used.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    idx = _cluster_indices(len(pts), cluster)
    margin = default_margin_m(radii) if margin_m is None else margin_m
    g = gripper_geom
    ci = pts[list(idx)].mean(axis=0)
    base = _principal_angle(pts[list(idx)])
    half_lat = g.lateral_half_m(g.approach_aperture_m)
    candidates = []
    for k in range(2 * n_directions):
        d = _unit(base + k * math.pi / n_directions)
        if _avoided(d, avoid_directions):
            continue
        stroke = _stroke_through(ci, d, pts, radii, idx, tray, g, margin, clearance_m)
        if stroke is None:
            continue
        _, lat = _line_coords(pts[list(idx)], ci, d)
        left = int(np.sum(lat > half_lat))
        right = int(np.sum(lat < -half_lat))
        length = stroke[1] - stroke[0]
        end_room_m = _wall_room_m(ci + stroke[1] * d, tray)
        # Strokes within 5 mm of the shortest tie; then the end with more room to the walls.
        candidates.append((abs(left - right), round(length / 0.005), -end_room_m, rng.random(), d, stroke))
    if not candidates:
        return None
    imbalance, _, _, _, d, (t0, t1) = min(candidates, key=lambda c: c[:4])
    length = t1 - t0
    start, end = ci + t0 * d, ci + t1 * d
    return PushPlan(
        method="breakoff",
        start_xy_m=(float(start[0]), float(start[1])),
        end_xy_m=(float(end[0]), float(end[1])),
        yaw_rad=math.atan2(d[1], d[0]) + math.pi / 2,
        aperture_start_m=g.approach_aperture_m,
        aperture_end_m=g.approach_aperture_m,
        tip_z_m=_tip_z(tray, g),
        cluster=idx,
        reason=(
            f"break-off through the centre of {len(idx)} part(s), {length * 1e3:.0f} mm stroke, "
            f"split imbalance {imbalance}"
        ),
    )


def plan_baseline(
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    *,
    cluster: Sequence[int] | None = None,
    margin_m: float | None = None,
    clearance_m: float = 0.001,
    max_start_m: float = 0.04,
    max_overshoot_m: float = 0.05,
    tries: int = 200,
) -> PushPlan | None:
    """The random-push baseline: a blade through a random point of the cluster.

    A random part of the cluster, a random point on it, a random direction; the start point a
    random distance (up to `max_start_m`) before that point, the push a random distance (up to
    `max_overshoot_m`) past it. Draws that put the start on a part or the fingers outside the tray
    are drawn again (up to `tries`), so every returned plan is as checked as the others.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    idx = _cluster_indices(len(pts), cluster)
    margin = default_margin_m(radii) if margin_m is None else margin_m
    g = gripper_geom
    half_lat, half_lon = g.lateral_half_m(g.approach_aperture_m), g.along_half_m
    for _ in range(tries):
        j = idx[int(rng.integers(len(idx)))]
        rho, phi = radii[j] * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
        point = pts[j] + rho * _unit(phi)
        d = _unit(rng.uniform(0, 2 * math.pi))
        t_start = -rng.uniform(half_lon + clearance_m, max_start_m)
        t_end = rng.uniform(0.0, max_overshoot_m)
        t, lat = _line_coords(pts, point, d)
        intervals = _blocked_intervals(t, lat, radii, half_lat, half_lon, clearance_m)
        if any(a < t_start < b for a, b, _ in intervals):
            continue
        t_lo, t_hi = _tray_t_range(point, d, tray, margin, half_lat, half_lon)
        if not (t_lo <= t_start and t_end <= t_hi):
            continue
        start, end = point + t_start * d, point + t_end * d
        return PushPlan(
            method="baseline",
            start_xy_m=(float(start[0]), float(start[1])),
            end_xy_m=(float(end[0]), float(end[1])),
            yaw_rad=math.atan2(d[1], d[0]) + math.pi / 2,
            aperture_start_m=g.approach_aperture_m,
            aperture_end_m=g.approach_aperture_m,
            tip_z_m=_tip_z(tray, g),
            cluster=idx,
            reason=f"random push through part {j}, {(t_end - t_start) * 1e3:.0f} mm",
        )
    return None


# --- Algorithm 1 -----------------------------------------------------------------------------


def touching_components(centres_xy_m: np.ndarray, radii_m: np.ndarray, touch_gap_m: float) -> np.ndarray:
    """Component label per part of the graph "gap between covering circles < touch_gap_m"."""
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    n = len(pts)
    dist = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    adj = dist - radii[:, None] - radii[None, :] < touch_gap_m
    labels = np.full(n, -1)
    k = 0
    for s in range(n):
        if labels[s] >= 0:
            continue
        stack = [s]
        labels[s] = k
        while stack:
            i = stack.pop()
            for j in np.flatnonzero(adj[i] & (labels < 0)):
                labels[j] = k
                stack.append(int(j))
        k += 1
    return labels


def _touch_gap(gripper_geom: GripperGeom, touch_gap_m: float | None) -> float:
    return gripper_geom.finger_thickness_m + 0.001 if touch_gap_m is None else touch_gap_m


def cluster_parts(
    centres_xy_m: np.ndarray, radii_m: np.ndarray, gripper_geom: GripperGeom, touch_gap_m: float | None = None
) -> np.ndarray:
    """k-means labels over the part centres; k = number of touching components (module doc)."""
    from sklearn.cluster import KMeans

    pts = np.asarray(centres_xy_m, dtype=float)
    gap = _touch_gap(gripper_geom, touch_gap_m)
    components = touching_components(pts, radii_m, gap)
    k = int(components.max()) + 1
    if k == len(pts) or k == 1:
        return components
    init = np.array([pts[components == c].mean(axis=0) for c in range(k)])
    km = KMeans(n_clusters=k, init=init, n_init=1, random_state=0).fit(pts)
    return km.labels_.astype(int)


Attempts = tuple[tuple[str, tuple[float, float]], ...]
"""(method, unit direction) of pushes, oldest first."""


@dataclass(frozen=True)
class FailedPush:
    """Pushes on one group of parts after which the layout was no less clustered.

    Attributes:
        members_xy_m: k×2, where the target's parts lay when the failure was seen (they are
            recognised again by position, within `PushHistory.match_tol_m`).
        attempts: (method, unit direction) of every push on them that achieved nothing, in order.
    """

    members_xy_m: np.ndarray
    attempts: Attempts


def layout_progress(
    before_xy_m: np.ndarray,
    before_radii_m: np.ndarray,
    after_xy_m: np.ndarray,
    after_radii_m: np.ndarray,
    touch_gap_m: float,
) -> bool:
    """Did the layout get less clustered between two looks at the tray?

    Progress is: a different number of parts (one was picked, or left the tray), more touching
    components (something was split off), or a smaller largest component. A push that only slid
    parts around — a lone part along a wall, a cluster shoved whole — is no progress.
    """
    if len(after_xy_m) != len(before_xy_m):
        return True
    if len(after_xy_m) == 0:
        return False
    cb = touching_components(before_xy_m, before_radii_m, touch_gap_m)
    ca = touching_components(after_xy_m, after_radii_m, touch_gap_m)
    if ca.max() > cb.max():
        return True
    return int(np.bincount(ca).max()) < int(np.bincount(cb).max())


class PushHistory:
    """Algorithm 1's memory of its own pushes on one tray load: the progress check.

    Each call to `algorithm1` first looks at what the previous push did (`layout_progress`
    between the layout it was planned on and the layout now). A push that achieved nothing is
    remembered with the parts it worked on, located where they lie now; the next plan on those
    parts avoids the same push: it takes the other policy first and no direction within
    `AVOID_ANGLE_RAD` of a failed one, and untried clusters are sampled before tried ones.
    After `lone_tries` useless pushes on a lone part (ungraspable beside a wall) or
    `cluster_tries` on a cluster, those parts are left alone — for the cell's reflow — and when
    nothing else is left, Algorithm 1 reports that no push helps instead of repeating one.

    Parts are recognised across looks by position: a remembered part that moved more than
    `match_tol_m` since (pushed by a later action) is a new situation and gets fresh tries.
    """

    def __init__(
        self,
        *,
        lone_tries: int = 0,
        cluster_tries: int = 2,
        match_tol_m: float = 0.003,
        touch_gap_m: float | None = None,
    ) -> None:
        self.lone_tries = lone_tries
        self.cluster_tries = cluster_tries
        self.match_tol_m = match_tol_m
        self.touch_gap_m = touch_gap_m
        self.failed: list[FailedPush] = []
        self.useless_pushes = 0
        self._pending: tuple[np.ndarray, np.ndarray, PushPlan, Attempts] | None = None

    def _gap(self, gripper_geom: GripperGeom) -> float:
        return _touch_gap(gripper_geom, self.touch_gap_m)

    def observe(
        self, centres_xy_m: np.ndarray, radii_m: np.ndarray, gripper_geom: GripperGeom
    ) -> bool | None:
        """Judge the last recorded push against the layout now; None when there was none."""
        if self._pending is None:
            return None
        before, before_r, push, prior = self._pending
        self._pending = None
        after = np.asarray(centres_xy_m, dtype=float)
        after_r = np.asarray(radii_m, dtype=float)
        if layout_progress(before, before_r, after, after_r, self._gap(gripper_geom)):
            return True
        self.useless_pushes += 1
        # Where the target's parts went: the assignment of old to new positions of least motion.
        from scipy.optimize import linear_sum_assignment

        cost = np.linalg.norm(before[:, None, :] - after[None, :, :], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        moved_to = dict(zip(rows.tolist(), cols.tolist(), strict=True))
        members = after[[moved_to[i] for i in push.cluster]]
        d = push.direction
        attempt = (push.method, (float(d[0]), float(d[1])))
        self.failed.append(FailedPush(members, (*prior, attempt)))
        return False

    def attempts_on(self, members_xy_m: np.ndarray) -> Attempts:
        """Useless pushes remembered on any of these parts (by position), oldest first."""
        pts = np.asarray(members_xy_m, dtype=float)
        out: list[tuple[str, tuple[float, float]]] = []
        for f in self.failed:
            dist = np.linalg.norm(f.members_xy_m[:, None, :] - pts[None, :, :], axis=-1)
            if dist.size and float(dist.min()) <= self.match_tol_m:
                out.extend(a for a in f.attempts if a not in out)
        return tuple(out)

    def tries_left(self, members_xy_m: np.ndarray) -> int:
        limit = self.lone_tries if len(members_xy_m) == 1 else self.cluster_tries
        return limit - len(self.attempts_on(members_xy_m))

    def record(self, centres_xy_m: np.ndarray, radii_m: np.ndarray, push: PushPlan) -> None:
        """Remember a push about to be executed, with the layout it was planned on."""
        pts = np.asarray(centres_xy_m, dtype=float)
        prior = self.attempts_on(pts[list(push.cluster)])
        self._pending = (pts.copy(), np.asarray(radii_m, dtype=float).copy(), push, prior)


def algorithm1(
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    threshold: int = 3,
    *,
    margin_m: float | None = None,
    history: PushHistory | None = None,
) -> PushPlan:
    """Algorithm 1: k-means clusters, sample one, size ≤ threshold → outsweep, else break-off.

    When the chosen policy has no feasible push for the sampled cluster, the other policy is
    tried on it, then both on the other clusters; then all of that again with the wall margin
    halved and cut to `MIN_WALL_MARGIN_M` (parts pressed against a wall leave no room for the
    default margin, and the walls themselves keep them in), and last the baseline's random push.

    With a `history` (one per tray load), the progress check runs first and steers the choice
    away from pushes that achieved nothing (`PushHistory`); the returned push is recorded in it.

    Raises:
        SingulationError: no push fits the tray for any cluster, or (with a history) every
            cluster left has had its useless pushes.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    if len(pts) == 0:
        raise SingulationError("no parts on the tray: nothing to singulate")
    if history is not None:
        history.observe(pts, radii, gripper_geom)
    labels = cluster_parts(pts, radii, gripper_geom)
    clusters = [tuple(int(i) for i in np.flatnonzero(labels == c)) for c in np.unique(labels)]
    multi = [c for c in clusters if len(c) >= 2]
    pool = multi or clusters
    order = [pool[i] for i in rng.permutation(len(pool))]
    tried: dict[tuple[int, ...], Attempts] = {}
    if history is not None:
        tried = {c: history.attempts_on(pts[list(c)]) for c in order}
        order = [c for c in order if history.tries_left(pts[list(c)]) > 0]
        order.sort(key=lambda c: len(tried[c]) > 0)  # untried clusters first (stable: still sampled)
        if not order:
            raise SingulationError(
                f"every one of {len(pool)} cluster(s) had pushes that changed nothing: left for reflow"
            )
    for rung, m in enumerate(_margin_ladder(radii, margin_m)):
        for n, members in enumerate(order):
            small = len(members) <= threshold
            first, second = ("outsweep", "breakoff") if small else ("breakoff", "outsweep")
            done = tried.get(members, ())
            if any(meth == first for meth, _ in done):
                first, second = second, first  # the sampled policy already failed here
            for name in (first, second):
                policy = plan_outsweep if name == "outsweep" else plan_breakoff
                avoid = [np.array(d) for meth, d in done if meth == name]
                result = policy(
                    pts, radii, tray, gripper_geom, rng, cluster=members, margin_m=m, avoid_directions=avoid
                )
                if result is not None:
                    why = "sampled" if n == 0 and name == first and not done else "fallback"
                    head = f"algorithm1: {len(clusters)} clusters, {why} size {len(members)}"
                    if done:
                        head += f", {len(done)} useless push(es) here before"
                    if rung:
                        head += f", wall margin cut to {m * 1e3:.1f} mm"
                    result = replace(result, reason=f"{head}; {result.reason}")
                    if history is not None:
                        history.record(pts, radii, result)
                    return result
    result = plan_baseline(pts, radii, tray, gripper_geom, rng, cluster=order[0], margin_m=MIN_WALL_MARGIN_M)
    if result is not None:
        result = replace(result, reason=f"algorithm1: no outsweep/break-off fits; {result.reason}")
        if history is not None:
            history.record(pts, radii, result)
        return result
    raise SingulationError(f"no singulation push fits the tray for any of {len(clusters)} cluster(s)")


def plan(
    method: str,
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    *,
    margin_m: float | None = None,
    history: PushHistory | None = None,
) -> PushPlan | None:
    """Dispatch by method name ("baseline", "outsweep", "breakoff", "algorithm1").

    The single-policy methods work on a cluster sampled as Algorithm 1 samples it and fall back
    over the other clusters and the same wall-margin ladder. `history` (Algorithm 1's progress
    check) is used by Algorithm 1 only: the single policies are the paper's primitives, run
    as they are.
    """
    if method not in METHODS:
        raise ValueError(f"unknown singulation method '{method}'; known: {', '.join(METHODS)}")
    if method == "algorithm1":
        try:
            return algorithm1(
                centres_xy_m, radii_m, tray, gripper_geom, rng, margin_m=margin_m, history=history
            )
        except SingulationError:
            return None
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    if len(pts) == 0:
        return None
    labels = cluster_parts(pts, radii, gripper_geom)
    clusters = [tuple(int(i) for i in np.flatnonzero(labels == c)) for c in np.unique(labels)]
    pool = [c for c in clusters if len(c) >= 2] or clusters
    order = [pool[int(i)] for i in rng.permutation(len(pool))]
    policy = {"baseline": plan_baseline, "outsweep": plan_outsweep, "breakoff": plan_breakoff}[method]
    for m in _margin_ladder(radii, margin_m):
        for members in order:
            result = policy(pts, radii, tray, gripper_geom, rng, cluster=members, margin_m=m)
            if result is not None:
                return result
    return None


def _margin_ladder(radii_m: np.ndarray, margin_m: float | None) -> tuple[float, ...]:
    margin = default_margin_m(radii_m) if margin_m is None else margin_m
    return (margin, margin / 2, MIN_WALL_MARGIN_M)
