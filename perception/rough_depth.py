"""A depth heuristic for the rough grab: grab where the pile is highest under the open gripper.

The height map above the bin floor is averaged over the open gripper's footprint (the gap between
the fingers) at several yaw angles; the score is the mean height inside the gap minus the mean
height under the two finger landing zones (a finger landing on a tall heap jams or tilts the
part). Candidates are score maxima kept at least a footprint apart, away from the walls. The
expected count is the pile area inside the gap (pixels higher than 0.3 × the part size) divided
by one part's footprint (0.7 × size²) — a crude estimate that the density U-Net replaces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from cell.base.geometry import image_angle_to_base_yaw, pixel_to_plane
from cell.base.hal import RGBDFrame
from perception.rough import RoughGrasp
from perception.views import ContainerView


def footprint_kernels(
    gap_px: float, finger_thickness_px: float, finger_width_px: float, angle_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (gap, fingers) kernels for a gripper whose closing axis is at `angle_rad` in the image."""
    half = int(math.ceil(gap_px / 2 + finger_thickness_px + 2))
    ys, xs = np.mgrid[-half : half + 1, -half : half + 1].astype(float)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    along = xs * c + ys * s  # along the closing axis
    across = -xs * s + ys * c
    in_width = np.abs(across) <= finger_width_px / 2
    gap = in_width & (np.abs(along) <= gap_px / 2)
    fingers = in_width & (np.abs(along) > gap_px / 2) & (np.abs(along) <= gap_px / 2 + finger_thickness_px)
    return gap / max(gap.sum(), 1), fingers / max(fingers.sum(), 1)


class DepthPeakEstimator:
    """Rough grasps from the depth image alone (no learning)."""

    name = "depth-peak"

    def __init__(
        self,
        *,
        finger_thickness_m: float,
        finger_width_m: float,
        angles_deg: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0),
        finger_penalty: float = 0.7,
        wall_clearance_m: float = 0.004,
    ) -> None:
        self.finger_thickness_m = finger_thickness_m
        self.finger_width_m = finger_width_m
        self.angles_deg = angles_deg
        self.finger_penalty = finger_penalty
        self.wall_clearance_m = wall_clearance_m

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
        mpp = view.metres_per_pixel()
        height = view.height_above_floor_m(frame.depth_m)
        height = np.clip(np.where(frame.depth_m > 0, height, 0.0), 0.0, view.wall_height_m).astype(np.float32)
        margin_m = open_aperture_m / 2 + self.finger_thickness_m + self.wall_clearance_m
        reach = view.region_mask(margin_m=margin_m)
        if not reach.any():
            return []
        gap_px = open_aperture_m / mpp
        best = np.full(height.shape, -np.inf, np.float32)
        best_angle = np.zeros(height.shape, np.float32)
        coverage = np.zeros(height.shape, np.float32)
        pile = (height > 0.3 * part_size_m).astype(np.float32)
        for deg in self.angles_deg:
            k_gap, k_fing = footprint_kernels(
                gap_px, self.finger_thickness_m / mpp, self.finger_width_m / mpp, math.radians(deg)
            )
            g = cv2.filter2D(height, -1, k_gap.astype(np.float32), borderType=cv2.BORDER_CONSTANT)
            f = cv2.filter2D(height, -1, k_fing.astype(np.float32), borderType=cv2.BORDER_CONSTANT)
            score = g - self.finger_penalty * f
            better = score > best
            best = np.where(better, score, best)
            best_angle = np.where(better, math.radians(deg), best_angle)
            cov = cv2.filter2D(pile, -1, k_gap.astype(np.float32), borderType=cv2.BORDER_CONSTANT)
            coverage = np.where(better, cov, coverage)
        best = np.where(reach, best, -np.inf)
        # Anything not clearly above the floor is no pile.
        occupied = cv2.filter2D(
            (height > 0.3 * part_size_m).astype(np.float32), -1, np.ones((5, 5), np.float32) / 25
        )
        best = np.where(occupied > 0.2, best, -np.inf)
        sep_px = max(3, int(gap_px * 0.8))
        candidates: list[RoughGrasp] = []
        work = best.copy()
        part_area_px = (part_size_m / mpp) ** 2 * 0.7
        gap_area_px = gap_px * self.finger_width_m / mpp
        while len(candidates) < max_candidates:
            idx = int(np.argmax(work))
            v, u = divmod(idx, work.shape[1])
            if not np.isfinite(work[v, u]):
                break
            surface_m = float(np.percentile(height[max(0, v - 3) : v + 4, max(0, u - 3) : u + 4], 90))
            # Half a part deep into the pile: deeper, the open fingers jam on parts below (force stop).
            tip_z = view.floor_z_m + max(0.001, surface_m - 0.5 * part_size_m)
            xyz = pixel_to_plane(u, v, view.floor_z_m, view.intrinsics, view.t_base_cam)
            angle = float(best_angle[v, u])
            expected = float(coverage[v, u]) * gap_area_px / part_area_px
            candidates.append(
                RoughGrasp(
                    x_m=float(xyz[0]),
                    y_m=float(xyz[1]),
                    tip_z_m=float(tip_z),
                    yaw_rad=image_angle_to_base_yaw(angle, view.t_base_cam),
                    expected_count=expected,
                    score=float(work[v, u]),
                    pixel=(float(u), float(v)),
                )
            )
            cv2.circle(work, (u, v), sep_px, -np.inf, thickness=-1)
        return candidates
