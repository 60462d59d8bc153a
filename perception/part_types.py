"""Part-type classification of one segmented instance from size and shape descriptors.

The tray camera looks straight down, so a part lying on the tray shows a silhouette whose
minimum-area rectangle (length × width), area and height above the floor follow from how it
lies. Each library part gets one expected descriptor per plausible resting pose, computed from its
geometry (`PartSpec.resting_poses`: a spacer may stand on its end or roll onto its side, a nut
lie flat or stand on a side flat); an instance is labelled with the nearest one in a
tolerance-scaled distance. No training data: a user's new part YAML is
classified as soon as it exists.

Depth (height) carries most of the information and does not depend on colour or shininess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cell.base.hal import RGBDFrame
from cell.base.parts import PartSpec
from cell.base.resting_poses import primitive_mesh
from perception.views import ContainerView

# One standard deviation of the measurement, in mm: a silhouette edge is good to about ±1 px
# (0.43 mm at the tray) on each side, plus perspective growth of tall parts away from the centre.
_SIGMA_LENGTH_MM = 0.8
_SIGMA_HEIGHT_MM = 0.45
_SIGMA_SQRT_AREA_MM = 0.6
_RELATIVE_SIGMA = 0.05

# A partly covered part shows less than its silhouette: for an occluded instance a measured
# length or area short of the expected one counts this many times less (σ scaled).
_OCCLUDED_SIGMA_SCALE = 3.0

# Squared distance above which an instance matches no library part in any pose (it is likely
# several parts merged, a part resting on another, or something foreign).
UNRECOGNISED_D2 = 9.0


@dataclass(frozen=True)
class Descriptor:
    """What the tray camera sees of a part: silhouette rectangle, area, height (all mm), and
    whether the pose shows a flat top (a nut or washer lying flat, a spacer on its end). A
    `rare` pose (a nut standing on a side flat) names a part but does not justify splitting or
    merging blobs: thin strips fit fragments of other parts too well."""

    length_mm: float
    width_mm: float
    height_mm: float
    area_mm2: float
    flat_top: bool = False
    rare: bool = False


@dataclass(frozen=True)
class TypeMatch:
    """The classifier's answer for one instance.

    Attributes:
        part_type: library name, or None when no part matches (see `UNRECOGNISED_D2`).
        confidence: posterior of the best type over the library's types (uniform prior).
        distance2: tolerance-scaled squared distance to the best type's nearest pose.
        expected: the matched pose's descriptor (None when unrecognised).
    """

    part_type: str | None
    confidence: float
    distance2: float
    expected: Descriptor | None


MIN_POSE_PROBABILITY = 0.02
"""Resting poses less likely than this (a screw balanced on its head) are left out of the
library's descriptors: the tray shows them too seldom to be worth the confusions they invite."""

FLAT_TOP_SHARE = 0.75
"""A pose has a flat top when the face looking straight up covers at least this share of its
silhouette: a nut or washer lying flat, a tube on its end (not a nut on a side flat, whose top
strip is half its silhouette, nor anything round or sloping)."""


def expected_descriptors(spec: PartSpec) -> list[Descriptor]:
    """The descriptors of `spec` in each resting pose the tray plausibly shows, from its computed
    resting poses (`PartSpec.resting_poses`), most probable first.

    A pose other than the most probable one that stands taller than its footprint is narrow
    (a nut on a side flat, a pin on its end, a washer on its rim) is `rare`: it topples at a
    tilt below 45°, so a drop or a push seldom leaves a part so, and a thin strip of that shape
    fits fragments of other parts too well to justify splitting or merging blobs.
    """
    poses = spec.resting_poses
    descriptors = []
    for k, pose in enumerate(poses):
        if k > 0 and pose.probability < MIN_POSE_PROBABILITY:
            continue
        length_m, width_m = pose.footprint_m
        descriptors.append(
            Descriptor(
                length_mm=length_m * 1e3,
                width_mm=width_m * 1e3,
                height_mm=pose.height_m * 1e3,
                area_mm2=pose.silhouette_area_m2 * 1e6,
                flat_top=pose.top_area_m2 >= FLAT_TOP_SHARE * pose.silhouette_area_m2,
                rare=k > 0 and pose.height_m > width_m,
            )
        )
    return descriptors


def descriptor_distance2(measured: Descriptor, expected: Descriptor) -> float:
    """Tolerance-scaled squared distance between a measured and an expected descriptor."""

    def term(m: float, e: float, sigma: float) -> float:
        s = sigma + _RELATIVE_SIGMA * e
        return ((m - e) / s) ** 2

    return (
        term(measured.length_mm, expected.length_mm, _SIGMA_LENGTH_MM)
        + term(measured.width_mm, expected.width_mm, _SIGMA_LENGTH_MM)
        + term(measured.height_mm, expected.height_mm, _SIGMA_HEIGHT_MM)
        + term(math.sqrt(measured.area_mm2), math.sqrt(expected.area_mm2), _SIGMA_SQRT_AREA_MM)
    )


class PartClassifier:
    """Nearest-descriptor classifier over a part library (built once, reused per frame)."""

    def __init__(self, library: dict[str, PartSpec]) -> None:
        entries = [(name, desc) for name, spec in library.items() for desc in expected_descriptors(spec)]
        self._names = sorted(library)
        self._entry_type = np.array([self._names.index(name) for name, _ in entries])
        self._entry_desc = [desc for _, desc in entries]
        self._rare = np.array([desc.rare for desc in self._entry_desc])
        e = np.array(
            [[d.length_mm, d.width_mm, d.height_mm, math.sqrt(d.area_mm2)] for d in self._entry_desc]
        )
        sigma0 = np.array([_SIGMA_LENGTH_MM, _SIGMA_LENGTH_MM, _SIGMA_HEIGHT_MM, _SIGMA_SQRT_AREA_MM])
        self._expected = e
        self._sigma = sigma0 + _RELATIVE_SIGMA * e
        # Only length and area are relaxed: a covered part still shows its top and, most often,
        # its full width (a pin under a bolt).
        relax = np.array([_OCCLUDED_SIGMA_SCALE, 1.0, 1.0, _OCCLUDED_SIGMA_SCALE])
        self._sigma_occluded = self._sigma * relax
        # Entries sorted by type, for a per-type minimum with `np.minimum.reduceat`.
        order = np.argsort(self._entry_type, kind="stable")
        self._order = order
        self._type_starts = np.searchsorted(self._entry_type[order], np.arange(len(self._names)))

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def min_width_mm(self) -> float:
        return min(desc.width_mm for desc in self._entry_desc)

    def min_area_mm2(self) -> float:
        return min(desc.area_mm2 for desc in self._entry_desc)

    def classify(
        self,
        measured: Descriptor,
        *,
        common_only: bool = False,
        occluded: bool = False,
    ) -> TypeMatch:
        """The nearest part and pose; with `common_only`, rare poses are left out.

        With `occluded` (another part lies over this one's edge), the silhouette is a lower
        bound: a length or area short of a pose's costs `_OCCLUDED_SIGMA_SCALE` times less.
        """
        m = np.array(
            [measured.length_mm, measured.width_mm, measured.height_mm, math.sqrt(measured.area_mm2)]
        )
        diff = m - self._expected
        sigma = np.where(diff < 0, self._sigma_occluded, self._sigma) if occluded else self._sigma
        # ((diff / sigma) ** 2).sum(axis=1), in place.
        d2 = np.square(np.divide(diff, sigma, out=diff), out=diff).sum(axis=1)
        if common_only:
            d2[self._rare] = np.inf
        best_entry = int(np.argmin(d2))
        best = float(d2[best_entry])
        if best > UNRECOGNISED_D2:
            return TypeMatch(None, 0.0, best, None)
        per_type = np.minimum.reduceat(d2[self._order], self._type_starts)
        confidence = float(1.0 / np.exp(-0.5 * (per_type - best)).sum())
        return TypeMatch(
            self._names[self._entry_type[best_entry]], confidence, best, self._entry_desc[best_entry]
        )


@lru_cache(maxsize=64)
def _top_view_triangles_m(spec: PartSpec) -> np.ndarray:
    """The part's drawn surface (its visual meshes, else its collision primitives) as T×3×3
    triangles laid in its most probable resting pose: x along the footprint's length, y across,
    both from the footprint's centre, z above the floor. Triangles seen edge-on are left out."""
    meshes = spec.visual_meshes()
    if meshes:
        tris = np.concatenate([np.array(m.vertices_m)[np.array(m.faces)] for m in meshes])
    else:
        tris = np.concatenate([primitive_mesh(p, _DRAWN_ROUND_SECTIONS).triangles for p in spec.primitives()])
    pose = spec.resting_poses[0]
    tris = tris @ np.array(pose.rotation).T
    tris[..., 2] += pose.origin_height_m
    xy = tris[..., :2].reshape(-1, 2)
    tris[..., :2] -= (xy.min(axis=0) + xy.max(axis=0)) / 2
    e1, e2 = tris[:, 1, :2] - tris[:, 0, :2], tris[:, 2, :2] - tris[:, 0, :2]
    seen = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 1e-12
    return tris[seen]


def top_view_height_m(spec: PartSpec, a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """Height above the floor of `spec` lying in its most probable resting pose, at part-frame
    points: the highest of its drawn triangles over each point (0 off the part).

    `a_m` runs along the pose's footprint length, `b_m` across it, both from the footprint's
    centre. The forward model of this classifier: it draws synthetic tray frames for tests and
    benchmarks (bores included, which the sim's solid collision hulls do not have).
    """
    a = np.asarray(a_m, np.float64)
    b = np.asarray(b_m, np.float64)
    shape = np.broadcast(a, b).shape
    px, py = np.broadcast_to(a, shape).ravel(), np.broadcast_to(b, shape).ravel()
    height = np.zeros(px.size)
    tris = _top_view_triangles_m(spec)
    for lo in range(0, len(tris), _TRIANGLES_PER_CHUNK):
        t = tris[lo : lo + _TRIANGLES_PER_CHUNK]
        x0, y0 = t[:, 0, 0:1], t[:, 0, 1:2]
        ux, uy = t[:, 1, 0:1] - x0, t[:, 1, 1:2] - y0
        vx, vy = t[:, 2, 0:1] - x0, t[:, 2, 1:2] - y0
        den = ux * vy - vx * uy
        wx, wy = px[None, :] - x0, py[None, :] - y0
        l1 = (wx * vy - vx * wy) / den
        l2 = (ux * wy - wx * uy) / den
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -_EDGE_TOLERANCE) & (l1 >= -_EDGE_TOLERANCE) & (l2 >= -_EDGE_TOLERANCE)
        z = l0 * t[:, 0, 2:3] + l1 * t[:, 1, 2:3] + l2 * t[:, 2, 2:3]
        height = np.maximum(height, np.where(inside, z, 0.0).max(axis=0))
    return height.reshape(shape).astype(np.float32)


_DRAWN_ROUND_SECTIONS = 192
"""Sides of a drawn round primitive: its facets stay within a micrometre of the true surface (the
segmentation of two touching rolled pins turns on the groove's shape)."""
_TRIANGLES_PER_CHUNK = 64
_EDGE_TOLERANCE = 1e-9  # barycentric slack, so points on an edge two triangles share count in


def synthetic_tray_frame(
    view: ContainerView, placements: list[tuple[PartSpec, float, float, float]], timestamp_s: float = 0.0
) -> tuple[RGBDFrame, np.ndarray]:
    """A depth frame of parts lying on the tray, drawn from `top_view_height_m`.

    Args:
        view: the camera's view of the tray (its floor plane is where the parts lie).
        placements: (part, x_m, y_m, yaw_rad) in the base frame; yaw turns the part's length.

    Returns:
        The frame (grey colour, depth in metres) and the int32 ground-truth label image
        (−1 background, else the placement's index where it is the topmost part).
    """
    intr = view.intrinsics
    rot, origin = view.t_base_cam[:3, :3], view.t_base_cam[:3, 3]
    u = (np.arange(intr.width) - intr.cx) / intr.fx
    v = (np.arange(intr.height) - intr.cy) / intr.fy
    rays = np.stack([u[None, :] + 0 * v[:, None], v[:, None] + 0 * u[None, :], np.ones((v.size, u.size))], -1)
    rays_base = rays @ rot.T
    s = (view.floor_z_m - origin[2]) / rays_base[..., 2]
    floor_x = origin[0] + s * rays_base[..., 0]
    floor_y = origin[1] + s * rays_base[..., 1]
    height = np.zeros((intr.height, intr.width), np.float32)
    labels = np.full((intr.height, intr.width), -1, np.int32)
    for i, (spec, x, y, yaw) in enumerate(placements):
        dx, dy = floor_x - x, floor_y - y
        near = np.hypot(dx, dy) <= spec.size_m * 0.75
        if not near.any():
            continue
        c, sn = math.cos(yaw), math.sin(yaw)
        h = top_view_height_m(spec, c * dx[near] + sn * dy[near], -sn * dx[near] + c * dy[near])
        current = height[near]
        top = (h > 0) & (h >= current)
        current_labels = labels[near]
        current_labels[top] = i
        labels[near] = current_labels
        height[near] = np.maximum(current, h)
    depth = ((view.floor_z_m + height - origin[2]) / rays_base[..., 2]).astype(np.float32)
    grey = np.full((intr.height, intr.width, 3), 90, np.uint8)
    grey[height > 0] = 180
    return RGBDFrame(grey, depth, intr, timestamp_s, "tray_camera"), labels
