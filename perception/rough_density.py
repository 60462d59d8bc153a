"""Rough grasp points from the density U-Net: where an open gripper closing would take the most parts.

The predicted density (counts per pixel) is convolved, at several closing-axis angles, with the
open gripper's footprint seen from above:

- the *gap* between the open fingers (aperture × finger width): its integral is the expected
  number of parts the closing fingers sweep in;
- the two *landing zones* under the fingertips (finger thickness + clearance × finger width):
  parts there are what the fingers land on instead of reaching down, so they are penalised.

Only points whose whole footprint stays `wall_clearance_m` inside the bin walls are kept. The
fingertips descend 0.7 part size below the local top of the pile (from depth; the 90th
percentile of the height within one part size of the grasp centre), never closer to the floor
than `min_tip_above_floor_m`, and with `land_on_top` never below what lies under the landing
zones (+ 0.5 mm). 0.7 part size rather than half of one: in the sim cell (`cell eval
density-grabs`) the deeper descent holds more parts per grab and comes up empty less often,
without stopping the arm; docs/density.md has the figures.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cell.base.geometry import image_angle_to_base_yaw
from cell.base.hal import RGBDFrame
from perception.count_calibration import DepthUnusableError
from perception.density import DensityModel, DensityResult
from perception.density_checkpoint import load_checkpoint
from perception.rough import RoughGrasp
from perception.views import ContainerView

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FootprintSettings:
    finger_thickness_m: float = 0.002
    finger_width_m: float = 0.010
    landing_clearance_m: float = 0.001
    landing_penalty: float = 3.0
    wall_clearance_m: float = 0.004
    angles: int = 6
    descend_part_sizes: float = 0.7
    min_tip_above_floor_m: float = 0.001
    min_expected_count: float = 0.3
    land_on_top: bool = False
    landing_tip_clearance_m: float = 0.0005
    body_length_m: float = 0.048
    body_width_m: float = 0.024


def _rect_kernel(
    mpp: float, half_len_m: float, half_wid_m: float, offset_m: float, angle_rad: float, half_px: int
) -> np.ndarray:
    """Fraction of each pixel covered by a rectangle (centred `offset_m` along the axis), supersampled."""
    ss = 4
    n = 2 * half_px + 1
    g = (np.arange(n * ss) + 0.5) / ss - n / 2
    xx, yy = np.meshgrid(g * mpp, g * mpp)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    along = xx * c + yy * s - offset_m
    across = -xx * s + yy * c
    inside = (np.abs(along) <= half_len_m) & (np.abs(across) <= half_wid_m)
    return inside.reshape(n, ss, n, ss).mean(axis=(1, 3)).astype(np.float32)


def footprint_kernels(
    metres_per_px: float, aperture_m: float, angle_rad: float, fp: FootprintSettings
) -> tuple[np.ndarray, np.ndarray]:
    """(gap, landing) coverage kernels for a closing axis at `angle_rad` in the image."""
    land_len = fp.finger_thickness_m + 2 * fp.landing_clearance_m
    reach = aperture_m / 2 + land_len
    half_px = int(math.ceil(math.hypot(reach, fp.finger_width_m / 2) / metres_per_px)) + 1
    gap = _rect_kernel(metres_per_px, aperture_m / 2, fp.finger_width_m / 2, 0.0, angle_rad, half_px)
    off = aperture_m / 2 + land_len / 2
    land = _rect_kernel(metres_per_px, land_len / 2, fp.finger_width_m / 2, off, angle_rad, half_px)
    land += _rect_kernel(metres_per_px, land_len / 2, fp.finger_width_m / 2, -off, angle_rad, half_px)
    return gap, land


def _height_percentile(
    heights: np.ndarray,
    view: ContainerView,
    u: float,
    v: float,
    offset_m: float,
    half_len_m: float,
    half_wid_m: float,
    angle_rad: float,
    metres_per_px: float,
    q: float = 90.0,
) -> float:
    """Percentile of the height above the floor over a rectangle in the image (0 where nothing)."""
    n = 7
    a, b = np.meshgrid(
        np.linspace(-half_len_m, half_len_m, n) + offset_m, np.linspace(-half_wid_m, half_wid_m, n)
    )
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    uu = np.round(u + (a * c - b * s) / metres_per_px).astype(int)
    vv = np.round(v + (a * s + b * c) / metres_per_px).astype(int)
    h, w = heights.shape
    ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    vals = heights[vv[ok], uu[ok]]
    vals = vals[(vals > 0) & (vals < view.wall_height_m + 0.05)]
    return float(np.percentile(vals, q)) if vals.size else 0.0


def _floor_xy(view: ContainerView, u: np.ndarray, v: np.ndarray, z_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame x, y where the rays through frame pixels (u, v) meet the plane z = `z_m`."""
    intr = view.intrinsics
    rays = (
        np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
        @ view.t_base_cam[:3, :3].T
    )
    origin = view.t_base_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z_m - origin[2]) / rays[..., 2]
    return origin[0] + s * rays[..., 0], origin[1] + s * rays[..., 1]


def plan_from_density(
    res: DensityResult,
    depth_m: np.ndarray | None,
    view: ContainerView,
    *,
    part_size_m: float,
    open_aperture_m: float,
    max_candidates: int = 5,
    settings: FootprintSettings | None = None,
) -> list[RoughGrasp]:
    """Rough grasps, best first, from a density estimate (a pure function of arrays).

    1. `_best_footprints`: at every net pixel, the closing-axis angle whose footprint scores best
       (expected count in the gap less the landing penalty), among the angles that keep the open
       fingers and the gripper's body inside the bin walls;
    2. the candidates: the best-scoring pixel, again and again, each suppressing its
       neighbourhood (half the aperture), until `max_candidates` or the expected count falls
       below `min_expected_count`;
    3. `_tip_height`: each candidate's fingertip height from the depth, where there is one.
    """
    fp = settings or FootprintSettings()
    dens = res.density.astype(np.float32)
    h, w = dens.shape
    rel = np.asarray(view.floor_center_m, float) - view.t_base_cam[:3, 3]
    depth_floor_m = float(rel @ view.t_base_cam[:3, 2])
    mpp = depth_floor_m / view.intrinsics.fx / res.scale

    u_net, v_net = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    u_fr, v_fr = res.net_to_frame(u_net, v_net)
    x, y = _floor_xy(view, u_fr, v_fr, view.floor_z_m + part_size_m)
    best_score, best_count, best_angle = _best_footprints(dens, x, y, view, mpp, open_aperture_m, fp)

    heights = view.height_above_floor_m(depth_m) if depth_m is not None else None
    nms_px = max(1, int(round(open_aperture_m / 2 / mpp)))
    work = best_score.copy()
    out: list[RoughGrasp] = []
    while len(out) < max_candidates:
        idx = int(np.argmax(work))
        vi, ui = divmod(idx, w)
        if not np.isfinite(work[vi, ui]) or best_count[vi, ui] < fp.min_expected_count:
            break
        work[max(0, vi - nms_px) : vi + nms_px + 1, max(0, ui - nms_px) : ui + nms_px + 1] = -np.inf
        u, v = float(u_fr[vi, ui]), float(v_fr[vi, ui])
        tip_z = _tip_height(
            heights, view, u, v, float(best_angle[vi, ui]), mpp * res.scale, part_size_m, open_aperture_m, fp
        )
        gx, gy = _floor_xy(view, np.array(u), np.array(v), tip_z)
        out.append(
            RoughGrasp(
                x_m=float(gx),
                y_m=float(gy),
                tip_z_m=float(tip_z),
                yaw_rad=image_angle_to_base_yaw(float(best_angle[vi, ui]), view.t_base_cam),
                expected_count=float(best_count[vi, ui]),
                score=float(best_score[vi, ui]),
                pixel=(u, v),
            )
        )
    return out


def _best_footprints(
    dens: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    view: ContainerView,
    mpp: float,
    open_aperture_m: float,
    fp: FootprintSettings,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 1: per net pixel (base-frame x, y at one part size above the floor), the best score
    over `fp.angles` closing axes (−inf where none clears the walls), that axis's expected count
    in the gap, and its image angle."""
    h, w = dens.shape
    cx, cy, _ = view.floor_center_m
    # The open fingers and, once they reach into the bin, the gripper's body above them must clear
    # the walls (with the fingers' footprint alone, the body hits the rim at steep yaws).
    reach_len = max(open_aperture_m / 2 + fp.finger_thickness_m, fp.body_length_m / 2) + fp.wall_clearance_m
    reach_wid = max(fp.finger_width_m / 2, fp.body_width_m / 2) + fp.wall_clearance_m

    best_score = np.full((h, w), -np.inf, np.float32)
    best_count = np.zeros((h, w), np.float32)
    best_angle = np.zeros((h, w), np.float32)
    for k in range(fp.angles):
        a = math.pi * k / fp.angles
        gap, land = footprint_kernels(mpp, open_aperture_m, a, fp)
        e_gap = cv2.filter2D(dens, -1, gap, borderType=cv2.BORDER_CONSTANT)
        e_land = cv2.filter2D(dens, -1, land, borderType=cv2.BORDER_CONSTANT)
        score = e_gap - fp.landing_penalty * e_land
        yaw = image_angle_to_base_yaw(a, view.t_base_cam)
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        hx, hy = c * reach_len + s * reach_wid, s * reach_len + c * reach_wid
        ok = (np.abs(x - cx) <= view.inner_size_m[0] / 2 - hx) & (
            np.abs(y - cy) <= view.inner_size_m[1] / 2 - hy
        )
        score = np.where(ok, score, -np.inf)
        better = score > best_score
        best_score = np.where(better, score, best_score)
        best_count = np.where(better, e_gap, best_count)
        best_angle = np.where(better, a, best_angle)
    return best_score, best_count, best_angle


def _tip_height(
    heights: np.ndarray | None,
    view: ContainerView,
    u: float,
    v: float,
    angle_rad: float,
    mpp_frame: float,
    part_size_m: float,
    open_aperture_m: float,
    fp: FootprintSettings,
) -> float:
    """Step 3: the fingertips' z for a grasp at frame pixel (u, v), closing axis at `angle_rad`
    in the image: the module docstring's descent below the local top (`heights`: above the
    floor; None, no depth: from the floor)."""
    top_m = land_m = 0.0
    if heights is not None:
        top_m = _height_percentile(heights, view, u, v, 0.0, part_size_m / 2, part_size_m / 2, 0.0, mpp_frame)
        off = open_aperture_m / 2 + fp.finger_thickness_m / 2
        half = (fp.finger_thickness_m / 2 + fp.landing_clearance_m, fp.finger_width_m / 2)
        land_m = max(
            _height_percentile(heights, view, u, v, sign * off, half[0], half[1], angle_rad, mpp_frame)
            for sign in (1.0, -1.0)
        )
    tip_above = max(
        fp.min_tip_above_floor_m,
        top_m - fp.descend_part_sizes * part_size_m,
        land_m + fp.landing_tip_clearance_m if fp.land_on_top else 0.0,
    )
    return view.floor_z_m + tip_above


class DensityRoughEstimator:
    """`RoughGraspEstimator` on the density U-Net (perception/density.py)."""

    name = "density"

    def __init__(
        self,
        model: DensityModel | None = None,
        *,
        checkpoint: Path | str = "models/density.pt",
        settings: FootprintSettings | None = None,
        half_turn_average: bool = False,
    ) -> None:
        self._model = model
        self._checkpoint = Path(checkpoint)
        self._half_turn_average = half_turn_average  # for the model `model` loads from `checkpoint`
        self.settings = settings or FootprintSettings()
        self.last_result: DensityResult | None = None

    @classmethod
    def from_checkpoint(
        cls,
        path: Path | str,
        *,
        finger_thickness_m: float,
        finger_width_m: float,
        body_footprint_m: tuple[float, float] | None = None,
        half_turn_average: bool = False,
    ) -> DensityRoughEstimator:
        """Load the checkpoint now (a missing or bad one is a `CheckpointError` at start-up).

        `body_footprint_m`: the gripper body's [length, width] from above (`gripper.body_footprint_m`);
        None keeps `FootprintSettings`' defaults. `half_turn_average`: `DensityModel`'s.
        """
        fp = FootprintSettings(finger_thickness_m=finger_thickness_m, finger_width_m=finger_width_m)
        if body_footprint_m is not None:
            fp = dataclasses.replace(fp, body_length_m=body_footprint_m[0], body_width_m=body_footprint_m[1])
        estimator = cls(checkpoint=path, settings=fp, half_turn_average=half_turn_average)
        estimator.model  # noqa: B018  (loads it now)
        return estimator

    @property
    def model(self) -> DensityModel:
        if self._model is None:
            self._model = load_checkpoint(self._checkpoint, half_turn_average=self._half_turn_average)
        return self._model

    def propose(
        self,
        frame: RGBDFrame,
        view: ContainerView,
        *,
        part_size_m: float,
        open_aperture_m: float,
        max_candidates: int = 5,
        part_extents_m: Sequence[float] | None = None,
        part_name: str | None = None,
    ) -> list[RoughGrasp]:
        """Candidates best first; an empty list means the bin looks empty. The model's count
        calibration for `part_name` is applied where it holds one (it scales the density only)."""
        try:
            res = self.model.predict(frame.color, view, part_size_m, part_extents_m, frame.depth_m, part_name)
        except DepthUnusableError as exc:
            # the grasp does not need the calibrated count: a depth frame it cannot read costs the
            # count's accuracy only, not the grab
            log.warning("count calibration for %s skipped: %s", part_name, exc)
            res = self.model.predict(frame.color, view, part_size_m, part_extents_m, frame.depth_m)
        self.last_result = res
        return plan_from_density(
            res,
            frame.depth_m,
            view,
            part_size_m=part_size_m,
            open_aperture_m=open_aperture_m,
            max_candidates=max_candidates,
            settings=self.settings,
        )
