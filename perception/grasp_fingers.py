"""The fingers of one part's grasp candidates (steps 2–4 of `perception.grasps`).

For each candidate closing axis of a segmented part: the contacts where the fingers meet the
mask, the bands the fingers close on, the footprints they sweep from open to closed, and the test
of those footprints against the obstacle map around the part. Kept apart from the detector
because it is the inner loop: everything here is vectorised over the candidates and rasterised
at sub-pixel precision, while `perception.grasps` decides what a candidate means.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from cell.base.config import GripperConfig
from perception.segmentation import Instance
from perception.views import ContainerView

if TYPE_CHECKING:
    from perception.grasps import GraspParams

_SUBPIXEL_BITS = 2
_SUBPIXEL = 1 << _SUBPIXEL_BITS
_TO_NORMAL = np.array([-1.0, 1.0])


@dataclass(frozen=True)
class FingerScale:
    """Metres per pixel at the part's mid-height, and the fingers' sizes in those pixels."""

    m_per_px: float
    half_finger_px: float
    half_w_px: float
    """Half the finger's width plus the lateral margin."""
    thickness_px: float
    iso_px: float

    @classmethod
    def at(
        cls,
        inst: Instance,
        view: ContainerView,
        cam_above_floor_m: float,
        gcfg: GripperConfig,
        params: GraspParams,
    ) -> FingerScale:
        m_per_px = (cam_above_floor_m - inst.height_m / 2.0) / view.intrinsics.fx
        half_finger_px = gcfg.finger_width_m / 2.0 / m_per_px
        return cls(
            m_per_px,
            half_finger_px,
            half_finger_px + params.lateral_margin_m / m_per_px,
            gcfg.finger_thickness_m / m_per_px,
            params.isolation_margin_m / m_per_px,
        )


class Fingers:
    """Steps 2–4 for one part: the contacts and finger bands of its candidate closing axes, their
    swept finger footprints, and the test of those against the obstacle map around the part."""

    def __init__(
        self,
        rel: np.ndarray,
        p: np.ndarray,
        centroid: np.ndarray,
        dirs: np.ndarray,
        offsets: np.ndarray,
        scale: FingerScale,
        crop: tuple[np.ndarray, int, int],
    ) -> None:
        self.rel, self.p, self.dirs, self.offsets, self.scale = rel, p, dirs, offsets, scale
        self.normals = dirs[:, ::-1] * _TO_NORMAL  # (−v, u)
        self.origins = centroid[None, :] + offsets[:, None] * p[None, :]
        n_cand = len(offsets)
        self.t1, self.t2, self.band_lo, self.band_hi, self.clearance_m = np.zeros((5, n_cand))
        self.bits = np.full(n_cand, 3)
        """Per candidate: the obstacle map's bits under its footprints (3 where not tested)."""
        self.tried: tuple[int, list[list[tuple[float, float]]]] | None = None
        """The last candidate tested and its footprints."""
        self.codes, self.ox, self.oy = crop
        self.canvas = np.zeros(self.codes.shape, np.uint8)

    def contacts(self, sel: np.ndarray) -> None:
        """s1, s2 (t1, t2 along the closing axis) and the fingers' band edges for `sel`."""
        if sel.size == 1:
            self.contact_one(int(sel[0]))
            return
        rel, dirs, normals, offsets, p = self.rel, self.dirs, self.normals, self.offsets, self.p
        # k×N (along, across) rows, copied contiguous for fast reductions along them.
        t = np.ascontiguousarray((rel @ dirs[sel].T).T)
        off = np.ascontiguousarray((rel @ normals[sel].T).T)
        if offsets[sel].any():
            t -= (offsets[sel] * (dirs[sel] @ p))[:, None]
            off -= (offsets[sel] * (normals[sel] @ p))[:, None]
        off = np.abs(off, out=off)
        # A shifted line may pass between pixel centres of a thin part: take the nearest row.
        on_line = off <= np.maximum(0.5, off.min(axis=1, keepdims=True) + 0.5)
        self.t1[sel] = np.where(on_line, t, np.inf).min(axis=1) - 0.5
        self.t2[sel] = np.where(on_line, t, -np.inf).max(axis=1) + 0.5
        in_band = off <= self.scale.half_finger_px
        self.band_lo[sel] = np.where(in_band, t, np.inf).min(axis=1) - 0.5
        self.band_hi[sel] = np.where(in_band, t, -np.inf).max(axis=1) + 0.5

    def contact_one(self, j: int) -> None:
        """`contacts` of the one candidate j, on 1-D rows (fewer, cheaper calls)."""
        rel, dirs, normals, offsets, p = self.rel, self.dirs, self.normals, self.offsets, self.p
        t, off = (rel @ dirs[j : j + 1].T)[:, 0], (rel @ normals[j : j + 1].T)[:, 0]
        if offsets[j] != 0.0:
            t -= offsets[j] * (dirs[j] @ p)
            off -= offsets[j] * (normals[j] @ p)
        off = np.abs(off, out=off)
        on_line = t[off <= max(0.5, float(off.min()) + 0.5)]
        self.t1[j], self.t2[j] = float(on_line.min()) - 0.5, float(on_line.max()) + 0.5
        in_band = t[off <= self.scale.half_finger_px]
        if in_band.size:
            self.band_lo[j], self.band_hi[j] = float(in_band.min()) - 0.5, float(in_band.max()) + 0.5
        else:  # as the where-min of no pixels
            self.band_lo[j], self.band_hi[j] = math.inf, -math.inf

    def fingers_at(self, k: int, reach_px: float, extra_px: float) -> list[list[tuple[float, float]]]:
        """Corners (u, v) of both fingers' swept footprints for candidate k (2 × 4 points), grown
        by `extra_px` sideways and outwards. Python floats: per-call numpy costs more here."""
        dirs, normals, origins = self.dirs, self.normals, self.origins
        du, dv = float(dirs[k, 0]), float(dirs[k, 1])
        nu, nv = float(normals[k, 0]), float(normals[k, 1])
        cu, cv_ = float(origins[k, 0]), float(origins[k, 1])
        w = self.scale.half_w_px + extra_px
        corners = []
        for sign, edge in ((-1.0, float(self.band_lo[k])), (1.0, float(self.band_hi[k]))):
            near, far = edge, edge + sign * (reach_px + extra_px)
            corners.append(
                [
                    (cu + t * du + s * w * nu, cv_ + t * dv + s * w * nv)
                    for t, s in ((near, -1.0), (far, -1.0), (far, 1.0), (near, 1.0))
                ]
            )
        return corners

    def under(self, fingers: list[list[tuple[float, float]]], whole: bool = False) -> int:
        """The map's bits (1 blocked, 2 off the floor) under the footprints, or-ed together.
        Drawn in the footprints' bounding box only (a shift by whole pixels rasterises the
        same), unless `whole`: then the canvas holds exactly the footprints afterwards (as 3)."""
        codes, canvas, ox, oy = self.codes, self.canvas, self.ox, self.oy
        # round() rounds half to even, as np.rint.
        pts = [(round((u - ox) * _SUBPIXEL), round((v - oy) * _SUBPIXEL)) for f in fingers for u, v in f]
        if whole:
            bx0 = by0 = 0
            by1, bx1 = canvas.shape
        else:
            us, vs = zip(*pts, strict=True)
            bx0, by0 = max((min(us) >> _SUBPIXEL_BITS) - 1, 0), max((min(vs) >> _SUBPIXEL_BITS) - 1, 0)
            bx1, by1 = (max(us) >> _SUBPIXEL_BITS) + 2, (max(vs) >> _SUBPIXEL_BITS) + 2
            if not codes[by0:by1, bx0:bx1].any():
                return 0  # nothing under the footprints' bounding box at all
        sub = canvas[by0:by1, bx0:bx1]
        if sub.size == 0:
            return 0
        sub.fill(0)
        # fillPoly adds the offset (in the points' fixed-point units) before rasterising: the
        # same integers as shifting every vertex by the box's corner. The footprints are drawn
        # as 3 (both bits), so and-ing them with the map keeps its bits under them only.
        offset = (-(bx0 << _SUBPIXEL_BITS), -(by0 << _SUBPIXEL_BITS))
        polys = np.array(pts, np.int32).reshape(len(fingers), -1, 2)
        cv2.fillPoly(sub, polys, 3, cv2.LINE_8, _SUBPIXEL_BITS, offset)
        return int(np.bitwise_or.reduce(np.bitwise_and(codes[by0:by1, bx0:bx1], sub), axis=None))

    def meets_part(self, k: int) -> bool:
        """Whether candidate k's fingers meet the part at all: some of its pixels lie within half
        a finger's width of the closing line (a line shifted along a thin, bent outline can pass
        beside it)."""
        return float(self.band_hi[k]) >= float(self.band_lo[k])

    def search(
        self, base_reason: str, max_aperture_m: float, params: GraspParams, max_band_px: float = math.inf
    ) -> int:
        """Step 4: the first candidate whose footprints are clear and whose band across the part is
        at most `max_band_px` wide, else the first one (index)."""
        n_cand = len(self.offsets)
        m_per_px, thickness_px = self.scale.m_per_px, self.scale.thickness_px
        clearance_m, bits = self.clearance_m, self.bits
        # Most parts take their first candidate: test it alone, then a few more, then the rest.
        chunks = ((0, 1),) if base_reason != "ok" else ((0, 1), (1, 5), (5, n_cand))
        for start, stop in chunks:
            stop = min(stop, n_cand)
            if stop <= start:
                break
            if stop - start == 1:  # Python floats for one candidate: the same arithmetic
                self.contact_one(start)
                band_1 = (float(self.band_hi[start]) - float(self.band_lo[start])) * m_per_px
                clearance_m[start] = min(params.open_clearance_m, (max_aperture_m - band_1) / 2.0)
            else:
                sel = np.arange(start, stop)
                self.contacts(sel)
                band_m = (self.band_hi[sel] - self.band_lo[sel]) * m_per_px
                clearance_m[sel] = np.minimum(params.open_clearance_m, (max_aperture_m - band_m) / 2.0)
            for j in range(start, stop):
                clear_j = float(clearance_m[j])
                if clear_j < params.min_open_clearance_m or not self.meets_part(j):
                    continue
                if float(self.band_hi[j]) - float(self.band_lo[j]) > max_band_px:
                    continue
                self.tried = (j, self.fingers_at(j, max(clear_j, 0.0) / m_per_px + thickness_px, 0.0))
                bits[j] = self.under(self.tried[1])
                if bits[j] == 0:
                    return j
        return 0
