"""The three singulation policies (paper §III-D), each planning one push on one cluster of parts.

Pure planning on the tray's top view: part centres (N×2, base frame, metres) and in-plane radii
(N, the radius of a circle that covers each part) in, a `PushPlan` (or None where no push of that
kind fits) out.

- **outsweep** (`plan_outsweep`) approaches the midpoint C0 of the two closest parts C1, C2 along
  a line perpendicular to C1C2, fingers nearly closed, stops at C0 and opens rapidly: the closing
  axis lies along C1C2, so opening drives the fingers into C1 and C2 and spreads them apart;
- **break-off** (`plan_breakoff`) cuts through the cluster centre with the closed fingers edge-on
  (a blade), from a free point P_i to a free point P_j on the other side;
- **baseline** (`plan_baseline`, modified from Danielczuk et al. 2018): the same blade through a
  random point of the cluster, from a random direction, with a random start point and push
  distance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cell.base.config import Container
from perception.push_geometry import (
    GripperGeom,
    PushPlan,
    avoided,
    blocked_intervals,
    closest_pair,
    cluster_indices,
    default_margin_m,
    free_point,
    line_coords,
    perp,
    tip_z,
    tray_t_range,
    unit,
)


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

    1. The pair: the two closest parts C1, C2 of the cluster and their midpoint C0; the closing
       axis lies along C1C2.
    2. `_outsweep_end_aperture`: the widest opening that keeps the opened fingers inside the
       tray less the margin; too little room to spread the pair is no outsweep.
    3. `_outsweep_approaches`: the approach from each side of C1C2, perpendicular to it. It
       starts at the first point behind the cluster's other parts where the fingers are clear of
       every part: the fingers come in between the rest of the cluster and the pair, so the
       opening at C0 drives the pair apart and the stroke has already pushed through the rest
       (in simulation this needs fewer outsweeps per cluster than approaching from the side
       without them, which leaves the third part touching). Approach directions within
       `AVOID_ANGLE_RAD` of one in `avoid_directions` (pushes that achieved nothing, see
       `PushHistory`) are not used.
    4. The side where the cluster's other parts lie (on average) wins. Ties (a pair, or the rest
       on C1C2) go to the side with fewer other parts in the fingers' corridor, then the shorter
       approach, then chance.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    idx = cluster_indices(len(pts), cluster)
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
    ap_end = _outsweep_end_aperture(c0, u, tray, margin, g)
    min_spread = ap0 + 0.008
    if ap_end < min_spread:
        return None
    candidates = _outsweep_approaches(
        pts, radii, idx, (i1, i2), c0, u, tray, g, margin, clearance_m, avoid_directions, rng
    )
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
        tip_z_m=tip_z(tray, g),
        cluster=idx,
        reason=(
            f"outsweep parts {i1},{i2} (closest, {np.linalg.norm(sep) * 1e3:.1f} mm apart), approach "
            f"{-t_start * 1e3:.0f} mm, {n_way} other part(s) in the way, open to {ap_end * 1e3:.0f} mm"
        ),
    )


def _outsweep_end_aperture(
    c0: np.ndarray, u: np.ndarray, tray: Container, margin: float, g: GripperGeom
) -> float:
    """Step 2: the widest opening at C0 whose outer finger edges stay in the tray (less the
    margin) along the closing axis u."""
    lo_t, hi_t = tray_t_range(c0, u, tray, margin, g.along_half_m, 0.0)
    room = min(-lo_t, hi_t)  # distance from C0 to the tray limit along ±u (finger edge)
    return min(g.max_aperture_m, 2 * (room - g.finger_thickness_m) - 1e-6)


def _outsweep_approaches(
    pts: np.ndarray,
    radii: np.ndarray,
    idx: Sequence[int],
    pair: tuple[int, int],
    c0: np.ndarray,
    u: np.ndarray,
    tray: Container,
    g: GripperGeom,
    margin: float,
    clearance_m: float,
    avoid_directions: Sequence[np.ndarray],
    rng: np.random.Generator,
) -> list[tuple[float, int, float, float, np.ndarray, float]]:
    """Step 3: the feasible approaches to C0 from either side of C1C2 (+perp(u) first), each as
    its ranking key (the rest's mean position along the approach, the other parts in the way,
    the approach's length, a random draw) followed by its direction d and start t along d."""
    i1, i2 = pair
    half_lat, half_lon = g.lateral_half_m(g.approach_aperture_m), g.along_half_m
    rest = [j for j in idx if j not in (i1, i2)]
    candidates = []
    for sign in (1.0, -1.0):
        d = sign * perp(u)  # approach direction: P_i → C0
        if avoided(d, avoid_directions):
            continue
        t, lat = line_coords(pts, c0, d)
        intervals = blocked_intervals(t, lat, radii, half_lat, half_lon, clearance_m)
        in_way = [j for a, b, j in intervals if a + b < 0.0 and j not in (i1, i2)]
        t_start = free_point(-(half_lon + clearance_m), intervals, forward=False)
        t_lo, t_hi = tray_t_range(c0, d, tray, margin, half_lat, half_lon)
        if not (t_lo <= t_start <= 0.0 <= t_hi):
            continue
        # Where the cluster's other parts lie along the approach (< 0: on the approach side),
        # to 0.1 mm so that parts on C1C2 tie.
        rest_ahead_m = round(float(np.mean((pts[rest] - c0) @ d)), 4) if rest else 0.0
        candidates.append((rest_ahead_m, len(in_way), -t_start, rng.random(), d, t_start))
    return candidates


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
    t, lat = line_coords(pts, point, d)
    intervals = blocked_intervals(t, lat, radii, half_lat, half_lon, clearance)
    members = set(idx)
    mine = [(a, b) for a, b, j in intervals if j in members]
    first = min([a for a, _ in mine], default=-(half_lon + clearance))
    last = max([b for _, b in mine], default=half_lon + clearance)
    t_start = free_point(min(first, -(half_lon + clearance)), intervals, forward=False)
    t_end = free_point(max(last, half_lon + clearance), intervals, forward=True)
    t_lo, t_hi = tray_t_range(point, d, tray, margin, half_lat, half_lon)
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
    idx = cluster_indices(len(pts), cluster)
    margin = default_margin_m(radii) if margin_m is None else margin_m
    g = gripper_geom
    ci = pts[list(idx)].mean(axis=0)
    base = _principal_angle(pts[list(idx)])
    half_lat = g.lateral_half_m(g.approach_aperture_m)
    candidates = []
    for k in range(2 * n_directions):
        d = unit(base + k * math.pi / n_directions)
        if avoided(d, avoid_directions):
            continue
        stroke = _stroke_through(ci, d, pts, radii, idx, tray, g, margin, clearance_m)
        if stroke is None:
            continue
        _, lat = line_coords(pts[list(idx)], ci, d)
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
        tip_z_m=tip_z(tray, g),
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
    idx = cluster_indices(len(pts), cluster)
    margin = default_margin_m(radii) if margin_m is None else margin_m
    g = gripper_geom
    half_lat, half_lon = g.lateral_half_m(g.approach_aperture_m), g.along_half_m
    for _ in range(tries):
        j = idx[int(rng.integers(len(idx)))]
        rho, phi = radii[j] * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
        point = pts[j] + rho * unit(phi)
        d = unit(rng.uniform(0, 2 * math.pi))
        t_start = -rng.uniform(half_lon + clearance_m, max_start_m)
        t_end = rng.uniform(0.0, max_overshoot_m)
        t, lat = line_coords(pts, point, d)
        intervals = blocked_intervals(t, lat, radii, half_lat, half_lon, clearance_m)
        if any(a < t_start < b for a, b, _ in intervals):
            continue
        t_lo, t_hi = tray_t_range(point, d, tray, margin, half_lat, half_lon)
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
            tip_z_m=tip_z(tray, g),
            cluster=idx,
            reason=f"random push through part {j}, {(t_end - t_start) * 1e3:.0f} mm",
        )
    return None


# --- Algorithm 1 -----------------------------------------------------------------------------
