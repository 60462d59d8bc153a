"""The obstacle map of fine-stage grasp detection (`perception.grasps`, step 3 and the isolation
test): around each part, which pixels a finger may not touch (another part, anything standing
higher than `GraspParams.obstacle_height_m` that is not the part itself) and which lie off the tray
floor, as a small uint8 code map the finger footprints are rasterised against; plus the test for a
neighbour within the minimum gap of a part's silhouette and the names of the parts under a
colliding footprint for the reason text. It lives apart from the contact and candidate geometry
because it depends only on the segmentation (labels, heights, tray region), not on the fingers:
`ObstacleMap` builds the codes for the whole frame once and slices each part's crop from it, and
`obstacle_crop` is the per-instance reference it must equal (and the fallback for crops it cannot
serve).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from perception.segmentation import Instance, Segmentation

if TYPE_CHECKING:
    from perception.grasps import GraspParams


def near_neighbour(inst: Instance, labels: np.ndarray, gap_px: float) -> int | None:
    """Another instance within `gap_px` of this one's mask, if any (the nearest label found)."""
    r = int(math.ceil(gap_px))
    x0, y0, bw, bh = inst.bbox_px
    hgt, wid = labels.shape
    ys0, ys1, xs0, xs1 = max(y0 - r, 0), min(y0 + bh + r, hgt), max(x0 - r, 0), min(x0 + bw + r, wid)
    lab = labels[ys0:ys1, xs0:xs1]
    other = (lab >= 0) & (lab != inst.index)
    if not other.any():  # nothing else anywhere near (the common case): no dilation needed
        return None
    own = (lab == inst.index).astype(np.uint8)
    others = lab[cv2.dilate(own, _disk(r)).astype(bool) & other]
    return int(np.bincount(others).argmax()) if others.size else None


@functools.lru_cache(maxsize=16)
def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


@dataclass(frozen=True)
class ObstacleMap:
    """`obstacle_crop`'s codes for the whole frame at once: over the segmentation's region of
    interest, grown by `pad` pixels that hold 2 (outside the ROI nothing is labelled and nothing
    stands up, and it is off the floor). A crop is sliced from it and the instance's own mask
    cleared of bit 1: exactly `obstacle_crop`'s map, since inside the ROI the labels equal the
    masks (`Segmentation.roi_px`). Crops wider than `pad` fall back to `obstacle_crop`."""

    codes: np.ndarray
    x0: int
    y0: int

    pad = 48

    @classmethod
    def build(cls, segmentation: Segmentation, params: GraspParams) -> ObstacleMap | None:
        if segmentation.roi_px is None:
            return None
        x0, y0, x1, y1 = segmentation.roi_px
        if x1 <= x0 or y1 <= y0:
            return None
        pad = cls.pad
        codes = np.full((y1 - y0 + 2 * pad, x1 - x0 + 2 * pad), 2, np.uint8)
        lab = segmentation.labels[y0:y1, x0:x1]
        occupied = (lab >= 0) | (segmentation.height_m[y0:y1, x0:x1] > params.obstacle_height_m)
        off_floor = ~segmentation.region[y0:y1, x0:x1]
        np.bitwise_or(occupied.view(np.uint8), off_floor.view(np.uint8) << 1, out=codes[pad:-pad, pad:-pad])
        return cls(codes, x0 - pad, y0 - pad)

    def crop(self, inst: Instance, pad_px: int) -> tuple[np.ndarray, int, int] | None:
        bx, by, bw, bh = inst.bbox_px
        ox, oy = bx - pad_px, by - pad_px
        cx0, cy0 = ox - self.x0, oy - self.y0
        cx1, cy1 = cx0 + bw + 2 * pad_px, cy0 + bh + 2 * pad_px
        if cx0 < 0 or cy0 < 0 or cx1 > self.codes.shape[1] or cy1 > self.codes.shape[0]:
            return None
        codes = self.codes[cy0:cy1, cx0:cx1].copy()
        # The part itself blocks nothing (its pixels keep the off-floor bit).
        codes[pad_px : pad_px + bh, pad_px : pad_px + bw][inst.mask] &= 2
        return codes, ox, oy


def obstacle_crop(
    inst: Instance,
    labels: np.ndarray,
    height: np.ndarray,
    region: np.ndarray,
    *,
    pad_px: int,
    params: GraspParams,
) -> tuple[np.ndarray, int, int]:
    """Around the instance's box (padded), a uint8 map: bit 1 where a finger is blocked
    (another part, or anything taller than `obstacle_height_m` but the part itself), bit 2
    off the tray floor (pixels beyond the image included). Returns it and its origin (u, v)."""
    x0, y0, bw, bh = inst.bbox_px
    hgt, wid = labels.shape
    ox, oy = x0 - pad_px, y0 - pad_px
    cw, ch = bw + 2 * pad_px, bh + 2 * pad_px
    codes = np.full((ch, cw), 2, np.uint8)
    fx0, fy0 = max(ox, 0), max(oy, 0)
    fx1, fy1 = min(ox + cw, wid), min(oy + ch, hgt)
    if fx1 > fx0 and fy1 > fy0:
        lab = labels[fy0:fy1, fx0:fx1]
        tall = height[fy0:fy1, fx0:fx1] > params.obstacle_height_m
        blocked = (lab != inst.index) & ((lab >= 0) | tall)
        off_floor = ~region[fy0:fy1, fx0:fx1]
        codes[fy0 - oy : fy1 - oy, fx0 - ox : fx1 - ox] = blocked.astype(np.uint8) | (
            off_floor.astype(np.uint8) << 1
        )
    return codes, ox, oy


def blocker_names(inst: Instance, labels: np.ndarray, footprint: np.ndarray, ox: int, oy: int) -> str:
    """Which parts lie under a footprint (a mask whose origin is (ox, oy)), for the reason text."""
    ys, xs = np.nonzero(footprint)
    ys, xs = ys + oy, xs + ox
    inside = (ys >= 0) & (ys < labels.shape[0]) & (xs >= 0) & (xs < labels.shape[1])
    found = np.unique(labels[ys[inside], xs[inside]])
    parts = [f"part {x}" for x in found.tolist() if x >= 0 and x != inst.index]
    return ", ".join(parts) if parts else "an unlabelled obstacle"
