"""Fine-stage grasp detection on the manipulation tray (paper §III-C).

Per segmented instance:

1. **Orientation.** PCA of the mask's pixels gives the principal axis p. Parts that are not
   elongated (eigenvalue ratio below `round_aspect`: nuts, washers, spacers on end) have no
   meaningful p; for them the closing axis starts at the narrow side of the minimum-area
   rectangle (across a nut's flats).
2. **Contacts.** s1, s2 are the extreme mask points on the line through the centroid (shifted
   along p for the extra candidates) along the closing axis, so p · s1s2 = 0; ζ and θ follow
   eqs. 3–4 (θ = arccos(s1s2 · ι / |s1s2|) with s1, s2 ordered so s1s2 points towards +v,
   hence θ ∈ [0, π)).
3. **Fingerprint collision check.** Each finger is a `finger_thickness_m` × `finger_width_m`
   rectangle (plus `lateral_margin_m` on each side) that sweeps from its open position to the
   part: from the part's outermost pixel inside the finger's band, out by the opening clearance
   plus the finger thickness. Every pixel it covers must lie on the tray floor (inside the
   tray region) and hold nothing taller than `obstacle_height_m` that is not the part itself.
4. **Candidates.** If the PCA grasp collides, the closing axis is turned in 15° steps (all the
   way round for round parts, at most ±30° for elongated ones, whose grasp across the length
   is the stable one) and, for elongated parts, the contact line is shifted along p by ±20 % of
   the length. The first collision-free candidate in that order is the part's grasp; for a round
   part, only one whose band across the part is within `max_corner_excess` of the part's
   narrowest width (across a nut's flats, not its corners).
5. **Actuation.** The gripper opens to the band width plus twice the clearance and closes on
   |s1s2| − `squeeze_m`; both pressures come from the gripper's calibration table (linear
   between entries, as the paper maps pressure linearly from |s1s2|).
6. **Pose.** ζ's ray meets the plane at half the part's height (x, y); the fingertips go
   `tip_below_floor_m` below the tray surface: a vertical finger face pinches every library
   part (1.6–8 mm high, fingers 25 mm long) at or below its widest section, and the tip's
   vertical compliance absorbs the rest. A part taller than the fingers is infeasible.

With a library, an instance is never marked feasible when its shape matches no part, or fits
its part only loosely (`max_match_d2`: likely several parts the segmentation could not split),
or when its top should be flat but is tilted more than `max_tilt_deg` (a nut or washer leaning
on another part). As in the paper, only isolated parts survive: another instance within
`min_gap_m` of the silhouette (touching, or lying on it) makes a part infeasible, whatever the
fingers' orientation — touching parts were measured to come up in pairs or jam.

One grasp per instance comes back, feasible first, best score first. The score prefers the
PCA axis (turns cost cos θ for elongated parts, nothing for round ones), an unshifted contact
line, a confident type, and +0.3 when nothing lies within `isolation_margin_m` of the fingers.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from cell.base.config import GripperConfig
from cell.base.errors import SafetyLimitError
from cell.base.geometry import image_angle_to_base_yaw, pixel_to_plane, pose_from_xyz_yaw
from cell.base.hal import Pose, RGBDFrame
from cell.base.parts import PartSpec
from perception.grasp_fingers import Fingers, FingerScale
from perception.grasp_obstacles import ObstacleMap, blocker_names, near_neighbour, obstacle_crop
from perception.segmentation import Instance, Segmentation
from perception.views import ContainerView

# Finger footprints are rasterised with `cv2.fillConvexPoly` at 1/4 px vertex precision.


class GripperModel(Protocol):
    """What grasp detection needs of `cell.runtime.gripper.SoftGripper`."""

    @property
    def min_aperture_m(self) -> float: ...

    @property
    def max_aperture_m(self) -> float: ...

    def pressure_for_aperture(self, aperture_m: float) -> float: ...


@dataclass(frozen=True)
class GraspParams:
    """Tunables of the detector (defaults measured in `cell eval grasps`)."""

    open_clearance_m: float = 0.003
    min_open_clearance_m: float = 0.0015
    lateral_margin_m: float = 0.001
    isolation_margin_m: float = 0.002
    obstacle_height_m: float = 0.0008
    tip_below_floor_m: float = 0.0005
    round_aspect: float = 1.3
    max_match_d2: float = 4.0
    max_tilt_deg: float = 12.0
    min_gap_m: float = 0.002
    angle_step_deg: float = 15.0
    max_turn_elongated_deg: float = 30.0
    shift_fraction: float = 0.2
    max_corner_excess: float = 0.05
    band_tolerance_px: float = 1.5


@dataclass(frozen=True)
class Grasp:
    """A two-finger grasp of one instance.

    Attributes:
        instance: the instance's index in the segmentation.
        center_px: ζ (u, v), eq. 3.
        theta_img_rad: θ of s1s2 from the image's +u axis towards +v, in [0, π), eq. 4.
        contacts_px: (s1, s2) on the mask boundary, s1s2 ⟂ the principal axis.
        width_m: |s1s2| in metres at the part's mid-height.
        yaw_rad: the closing axis's yaw in the base frame, in (−π/2, π/2].
        pose: tool-down TCP pose for the pinch (fingertips at the grasp height).
        open_aperture_m: the aperture to open to before descending.
        open_pressure_kpa: pressure for `open_aperture_m` (calibration).
        close_pressure_kpa: pressure for `width_m − squeeze_m` (calibration).
        feasible: collision-free, inside the tray, within the gripper's range, a known part.
        reason: "ok", or why not.
        score: higher is better; feasible grasps sort first regardless.
        part_type: the instance's type, if known.
        fingers_px: two 4×2 arrays, the corners (u, v) of each finger's swept footprint.
    """

    instance: int
    center_px: tuple[float, float]
    theta_img_rad: float
    contacts_px: tuple[tuple[float, float], tuple[float, float]]
    width_m: float
    yaw_rad: float
    pose: Pose
    open_aperture_m: float
    open_pressure_kpa: float
    close_pressure_kpa: float
    feasible: bool
    reason: str
    score: float
    part_type: str | None = None
    fingers_px: tuple[np.ndarray, np.ndarray] = field(
        default=(np.zeros((4, 2)), np.zeros((4, 2))), repr=False
    )


def best_feasible(grasps: Sequence[Grasp]) -> Grasp | None:
    """The highest-scoring feasible grasp, or None."""
    feasible = [g for g in grasps if g.feasible]
    return max(feasible, key=lambda g: g.score) if feasible else None


def _principal_axes(
    mask: np.ndarray, central_moments: tuple[float, float, float] | None = None
) -> tuple[np.ndarray, float]:
    """Unit principal axis p (u, v) of a mask's pixels and the ratio of the standard deviations
    (≥ 1), from its central second moments (mu20, mu02, mu11; measured when not given)."""
    if central_moments is None:
        m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
        central_moments = (m["mu20"], m["mu02"], m["mu11"])
    sxx, syy, sxy = central_moments
    # Closed form for the 2×2 covariance: the major axis is at ½·atan2(2sxy, sxx − syy).
    angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    half_trace, root = (sxx + syy) / 2.0, math.hypot((sxx - syy) / 2.0, sxy)
    ratio = math.sqrt(max(half_trace + root, 1e-9) / max(half_trace - root, 1e-9))
    return np.array([math.cos(angle), math.sin(angle)]), ratio


def _narrow_axis(
    contour: np.ndarray, min_rect: tuple[float, float, float] | None = None
) -> tuple[float, float]:
    """Direction (u, v) of the minimum-area rectangle's shorter side (`min_rect`: its width,
    height and angle in degrees when already measured)."""
    if min_rect is None:
        (_, _), (w, h), angle_deg = cv2.minAreaRect(contour.astype(np.float32))
    else:
        w, h, angle_deg = min_rect
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return (c, s) if w <= h else (-s, c)


@functools.lru_cache(maxsize=8)
def _turn_pattern(round_part: bool, step_deg: float, max_turn_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Turns (rad) from the first closing axis and shift signs (−1, 0, +1) along p, in the
    order the candidates are tried: 0, +1, −1, +2, … steps."""
    step = math.radians(step_deg)
    if round_part:
        n_turns = int(round(math.pi / step))
        k = np.arange(n_turns)
        turns = np.where(k % 2 == 1, (k + 1) // 2, -(k // 2)) * step
        # Turns past ±90° would repeat an axis.
        turns = turns[np.abs(turns) <= math.pi / 2 + 1e-9][:n_turns]
        return turns, np.zeros(turns.size)
    n_side = int(math.floor(math.radians(max_turn_deg) / step + 1e-9))
    k = np.arange(2 * n_side + 1)
    one = np.where(k % 2 == 1, (k + 1) // 2, -(k // 2)) * step
    return np.tile(one, 3), np.repeat([0.0, 1.0, -1.0], one.size)


def _candidates(
    p: np.ndarray, aspect: float, instance: Instance, length_px: float, params: GraspParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closing axes (K×2 unit vectors), shifts of the contact line along p (K) and turns from the
    first axis (K, rad), in the order they are tried."""
    round_part = aspect < params.round_aspect
    base = (
        _narrow_axis(instance.contour_px, instance.min_rect_px) if round_part else (-float(p[1]), float(p[0]))
    )
    turns, shift_sign = _turn_pattern(round_part, params.angle_step_deg, params.max_turn_elongated_deg)
    angles = math.atan2(base[1], base[0]) + turns
    # (cos, sin) of the whole contiguous vector: numpy's strided path can round differently.
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return dirs, shift_sign * (params.shift_fraction * length_px), turns


def detect_grasps(
    frame: RGBDFrame,
    view: ContainerView,
    segmentation: Segmentation,
    gripper: GripperModel,
    gripper_config: GripperConfig,
    library: dict[str, PartSpec] | None = None,
    *,
    params: GraspParams | None = None,
) -> list[Grasp]:
    """One grasp per instance: its first collision-free candidate, else its PCA grasp marked
    infeasible with the reason. Sorted feasible first, best score first.

    Args:
        frame: the tray frame the segmentation came from (its depth is already in
            `segmentation.height_m`).
        view: the tray camera's view of the manipulation tray.
        segmentation: `perception.segmentation.segment` of `frame`.
        gripper: the calibration (apertures ↔ pressures) and aperture range.
        gripper_config: finger geometry and the squeeze past the part's width.
        library: when given, instances of no known type are not graspable.
        params: detector tunables.
    """
    del frame  # the segmentation carries the height map; kept for the documented call shape
    params = params or GraspParams()
    labels = segmentation.labels
    height = segmentation.height_m
    region = segmentation.region
    cam_above_floor_m = float(view.t_base_cam[2, 3] - view.floor_z_m)
    obstacles = ObstacleMap.build(segmentation, params) if segmentation.instances else None
    grasps = [
        _grasp_instance(
            inst,
            labels,
            height,
            region,
            obstacles,
            view,
            cam_above_floor_m,
            gripper,
            gripper_config,
            library,
            params,
        )
        for inst in segmentation.instances
    ]
    grasps.sort(key=lambda g: (not g.feasible, -g.score))
    return grasps


def _grasp_instance(
    inst: Instance,
    labels: np.ndarray,
    height: np.ndarray,
    region: np.ndarray,
    obstacles: ObstacleMap | None,
    view: ContainerView,
    cam_above_floor_m: float,
    gripper: GripperModel,
    gcfg: GripperConfig,
    library: dict[str, PartSpec] | None,
    params: GraspParams,
) -> Grasp:
    """The grasp of one instance: the module docstring's steps 1–6 in order."""
    rel, p, aspect, along_p = _orientation(inst)
    low_p, high_p = along_p.min(), along_p.max()
    length_px = float(high_p - low_p + 1.0)
    scale = FingerScale.at(inst, view, cam_above_floor_m, gcfg, params)
    base_reason = _shape_reason(inst, labels, gcfg, library, params, scale.m_per_px)
    dirs, offsets, turns = _candidates(p, aspect, inst, length_px, params)
    # The obstacle map around the part, padded for the widest opening and the isolation ring.
    max_reach_px = params.open_clearance_m / scale.m_per_px + scale.thickness_px
    pad_px = int(math.ceil(max_reach_px + scale.iso_px + scale.half_w_px + 3.0))
    crop = obstacles.crop(inst, pad_px) if obstacles is not None else None
    if crop is None:
        crop = obstacle_crop(inst, labels, height, region, pad_px=pad_px, params=params)
    cand = Fingers(rel, p, np.array(inst.centroid_px), dirs, offsets, scale, crop)
    max_band_px = _max_band_px(inst, aspect, params)
    k = cand.search(base_reason, gripper.max_aperture_m, params, max_band_px)
    if not cand.meets_part(k):
        # No candidate tested meets the part: draw this one's fingers at its closing line's ends.
        cand.band_lo[k], cand.band_hi[k] = cand.t1[k], cand.t2[k]
        base_reason = "no closing axis meets the part between the fingers"
    m_per_px = scale.m_per_px
    band_m_k = (cand.band_hi[k] - cand.band_lo[k]) * m_per_px
    clearance_k = max(float(cand.clearance_m[k]), 0.0)
    reach = clearance_k / m_per_px + scale.thickness_px
    # The search drew candidate k with this reach when it tested it last.
    tried = cand.tried
    fingers = tried[1] if tried is not None and tried[0] == k else cand.fingers_at(k, reach, 0.0)
    reason = _footprint_reason(cand, k, base_reason, band_m_k, fingers, inst, labels, gripper, params)
    if reason == "ok" and cand.band_hi[k] - cand.band_lo[k] > max_band_px:
        reason = "every clear closing axis meets the part across its corners"
    s1, s2, theta, zeta, chord_px = _contact_chord(cand, k)
    width_m = chord_px * m_per_px
    open_aperture_m, open_kpa, close_kpa, limit = _actuation(gripper, gcfg, band_m_k, clearance_k, width_m)
    if limit is not None:
        reason = limit
    yaw, pose = _grasp_pose(zeta, theta, inst, view, gcfg, params)
    half_len = max(1.0, float(max(-low_p, high_p)))  # the largest |along p|
    score = math.cos(turns[k]) if aspect >= params.round_aspect else 1.0
    score += -0.1 * abs(offsets[k]) / half_len + 0.2 * inst.type_confidence
    # Nothing within the isolation margin of the fingers' footprints (only a feasible grasp's
    # score ranks it against others).
    if reason == "ok" and not cand.under(cand.fingers_at(k, reach, scale.iso_px)) & 1:
        score += 0.3
    fingers_px = np.array(fingers)
    return Grasp(
        instance=inst.index,
        center_px=(float(zeta[0]), float(zeta[1])),
        theta_img_rad=theta,
        contacts_px=((float(s1[0]), float(s1[1])), (float(s2[0]), float(s2[1]))),
        width_m=width_m,
        yaw_rad=yaw,
        pose=pose,
        open_aperture_m=open_aperture_m,
        open_pressure_kpa=open_kpa,
        close_pressure_kpa=close_kpa,
        feasible=reason == "ok",
        reason=reason,
        score=score,
        part_type=inst.part_type,
        fingers_px=(fingers_px[0], fingers_px[1]),
    )


def _orientation(inst: Instance) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Step 1: the mask's pixels as (u, v) offsets from the centroid (N×2), the principal axis p,
    the eigenvalue ratio, and each pixel's coordinate along p."""
    x0, y0, _, _ = inst.bbox_px
    ys, xs = np.nonzero(inst.mask)
    centroid = np.array(inst.centroid_px)
    # N×2 (u, v) offsets from the centroid. Projections are N×2 @ 2×k products, as ever: BLAS
    # rounds a product of another layout (2×N rows, a matrix–vector product) differently in
    # the last bit, which can move a band edge by one ulp.
    rel = np.empty((xs.size, 2))
    np.add(xs, x0 - centroid[0], out=rel[:, 0])
    np.add(ys, y0 - centroid[1], out=rel[:, 1])
    p, aspect = _principal_axes(inst.mask, inst.central_moments_px)
    return rel, p, aspect, rel @ p


def _max_band_px(inst: Instance, aspect: float, params: GraspParams) -> float:
    """The widest band a round part's fingers may close across: its narrowest width (the short
    side of its minimum-area rectangle) plus `max_corner_excess`. Fingers closing across a hex
    nut's corners touch two edges that let it turn out of the grasp at the slightest offset;
    across its flats, or across a washer in any direction, the band is the narrowest width.
    Elongated parts are limited by their turns instead (step 4)."""
    if aspect >= params.round_aspect or inst.min_rect_px is None:
        return math.inf
    narrowest_px = min(inst.min_rect_px[0], inst.min_rect_px[1])
    return narrowest_px * (1.0 + params.max_corner_excess) + params.band_tolerance_px


def _shape_reason(
    inst: Instance,
    labels: np.ndarray,
    gcfg: GripperConfig,
    library: dict[str, PartSpec] | None,
    params: GraspParams,
    m_per_px: float,
) -> str:
    """Why the part is not graspable whatever the fingers do ("ok" if nothing rules it out): no or
    a loose library match, a tilted flat top, a neighbour too close, taller than the fingers."""
    if library is not None and inst.part_type is None:
        return "shape matches no library part (several parts merged, or stacked)"
    if library is not None and inst.match_distance2 > params.max_match_d2:
        return (
            f"shape fits {inst.part_type} only loosely (d² {inst.match_distance2:.1f}): may be several parts"
        )
    if inst.flat_top and inst.tilt_rad > math.radians(params.max_tilt_deg):
        return f"part tilted {math.degrees(inst.tilt_rad):.0f}°: leaning on another part"
    if (near := near_neighbour(inst, labels, params.min_gap_m / m_per_px)) is not None:
        return f"part {near} touches it or lies within {params.min_gap_m * 1e3:.0f} mm (not isolated)"
    if inst.height_m > gcfg.finger_length_m:
        return f"part {inst.height_m * 1e3:.1f} mm tall: taller than the fingers"
    return "ok"


def _footprint_reason(
    cand: Fingers,
    k: int,
    base_reason: str,
    band_m_k: float,
    fingers: list[list[tuple[float, float]]],
    inst: Instance,
    labels: np.ndarray,
    gripper: GripperModel,
    params: GraspParams,
) -> str:
    """Why candidate k is not graspable ("ok" if it is): the shape's reason, else the gripper's
    opening, else what its finger footprints land on."""
    if base_reason != "ok":
        return base_reason
    if cand.clearance_m[k] < params.min_open_clearance_m:
        opens_mm = gripper.max_aperture_m * 1e3
        return f"part {band_m_k * 1e3:.1f} mm wide: the gripper opens only {opens_mm:.0f} mm"
    if cand.bits[k] & 2:
        return "a finger would land outside the tray floor"
    if cand.bits[k] & 1:
        cand.under(fingers, whole=True)  # leaves candidate k's footprint on the canvas
        return f"a finger collides with {blocker_names(inst, labels, cand.canvas, cand.ox, cand.oy)}"
    return "ok"


def _contact_chord(
    cand: Fingers, k: int
) -> tuple[tuple[float, float], tuple[float, float], float, tuple[float, float], float]:
    """Step 2's contacts of candidate k: (s1, s2 ordered so s1s2 points towards +v, θ, ζ, |s1s2|)."""
    du, dv = float(cand.dirs[k, 0]), float(cand.dirs[k, 1])
    ou, ov = float(cand.origins[k, 0]), float(cand.origins[k, 1])
    a1, a2 = float(cand.t1[k]), float(cand.t2[k])
    s1, s2 = (ou + a1 * du, ov + a1 * dv), (ou + a2 * du, ov + a2 * dv)
    if s2[1] < s1[1] or (s2[1] == s1[1] and s2[0] < s1[0]):
        s1, s2 = s2, s1
    chord = (s2[0] - s1[0], s2[1] - s1[1])
    chord_px = math.hypot(chord[0], chord[1])
    theta = math.acos(min(max(chord[0] / max(chord_px, 1e-9), -1.0), 1.0))
    if theta >= math.pi - 1e-12:
        theta = 0.0
    zeta = ((s1[0] + s2[0]) / 2.0, (s1[1] + s2[1]) / 2.0)
    return s1, s2, theta, zeta, chord_px


def _actuation(
    gripper: GripperModel, gcfg: GripperConfig, band_m: float, clearance_m: float, width_m: float
) -> tuple[float, float, float, str | None]:
    """Step 5: (open aperture, open and close pressures, the calibration's refusal or None)."""
    open_aperture_m = min(max(band_m + 2 * clearance_m, gripper.min_aperture_m), gripper.max_aperture_m)
    close_aperture_m = max(width_m - gcfg.squeeze_m, gripper.min_aperture_m)
    try:
        open_kpa = gripper.pressure_for_aperture(open_aperture_m)
        close_kpa = gripper.pressure_for_aperture(close_aperture_m)
    except SafetyLimitError as exc:
        return open_aperture_m, 0.0, 0.0, str(exc)
    return open_aperture_m, open_kpa, close_kpa, None


def _grasp_pose(
    zeta: tuple[float, float],
    theta: float,
    inst: Instance,
    view: ContainerView,
    gcfg: GripperConfig,
    params: GraspParams,
) -> tuple[float, Pose]:
    """Step 6: the base yaw (in (−π/2, π/2]) and the TCP pose of a grasp at ζ, θ."""
    centre = pixel_to_plane(
        float(zeta[0]), float(zeta[1]), view.floor_z_m + inst.height_m / 2.0, view.intrinsics, view.t_base_cam
    )
    yaw = image_angle_to_base_yaw(theta, view.t_base_cam)
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    if yaw <= -math.pi / 2 + 1e-12:
        yaw += math.pi
    tip_z = view.floor_z_m - params.tip_below_floor_m
    return yaw, pose_from_xyz_yaw(float(centre[0]), float(centre[1]), tip_z + gcfg.tcp_to_tip_m, yaw)
