"""Part-type classification of one segmented instance from size and shape descriptors.

The tray camera looks straight down, so a part lying on the tray shows a silhouette whose
minimum-area rectangle (length × width), area and height above the floor follow from its
dimensions in the part library. Each library part gets one expected descriptor per plausible
resting pose (a spacer may stand on its end or roll onto its side); an instance is labelled with
the nearest one in a tolerance-scaled distance. No training data: a user's new part YAML is
classified as soon as it exists.

Depth (height) carries most of the information and does not depend on colour or shininess.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.base.hal import RGBDFrame
from cell.base.parts import Bolt, HexNut, PartSpec, Pin, Screw, Spacer, Washer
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


def _hex_area_mm2(across_flats_mm: float) -> float:
    return math.sqrt(3.0) / 2.0 * across_flats_mm**2


def expected_descriptors(spec: PartSpec) -> list[Descriptor]:
    """The descriptors of `spec` in each resting pose the tray plausibly shows."""
    d = spec.dimensions_mm
    if isinstance(d, HexNut):
        across_corners = d.across_flats * 2.0 / math.sqrt(3.0)
        flat = Descriptor(across_corners, d.across_flats, d.thickness, _hex_area_mm2(d.across_flats), True)
        # Standing on one of its six side flats, a stable pose a dropped nut often lands in: seen
        # from above a thickness-wide strip as long as the corners, as high as the flats.
        on_side = Descriptor(
            across_corners, d.thickness, d.across_flats, across_corners * d.thickness, rare=True
        )
        return [flat, on_side]
    if isinstance(d, Washer):
        return [
            Descriptor(
                d.outer_diameter, d.outer_diameter, d.thickness, math.pi / 4 * d.outer_diameter**2, True
            )
        ]
    if isinstance(d, Pin):
        return [Descriptor(d.length, d.diameter, d.diameter, d.length * d.diameter)]
    if isinstance(d, Spacer):
        on_end = Descriptor(
            d.outer_diameter, d.outer_diameter, d.length, math.pi / 4 * d.outer_diameter**2, True
        )
        on_side = Descriptor(
            max(d.length, d.outer_diameter),
            min(d.length, d.outer_diameter),
            d.outer_diameter,
            d.length * d.outer_diameter,
        )
        return [on_end, on_side]
    if isinstance(d, Bolt):
        # Lying on its side, on a flat of the hex head, which props up the shank: seen from
        # above the head is as wide as its corners, and stands as high as its flats.
        across_corners = d.head_across_flats * 2.0 / math.sqrt(3.0)
        total = d.head_height + d.length
        area = d.head_height * across_corners + d.length * d.shank_diameter
        return [Descriptor(total, across_corners, d.head_across_flats, area)]
    if isinstance(d, Screw):
        total = d.head_height + d.length
        area = d.head_height * d.head_diameter + d.length * d.shank_diameter
        return [Descriptor(total, d.head_diameter, d.head_diameter, area)]
    raise TypeError(f"no descriptor for shape {type(d).__name__}")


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


def top_view_height_m(spec: PartSpec, a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
    """Height above the floor of `spec` lying in its resting pose, at part-frame points.

    `a_m` runs along the part's length (its first extent), `b_m` across it, both from the
    silhouette's centre. The forward model of this classifier: it draws synthetic tray frames
    for tests and benchmarks (bores included, which the sim's solid hulls do not have).
    """
    d = spec.dimensions_mm
    mm = 1e-3
    zero = np.zeros(np.broadcast(a_m, b_m).shape, np.float32)
    r = np.hypot(a_m, b_m)
    if isinstance(d, HexNut):
        half = d.across_flats / 2 * mm
        inside = np.ones_like(zero, bool)
        for k in range(3):
            ang = k * math.pi / 3
            inside &= np.abs(a_m * math.cos(ang) + b_m * math.sin(ang)) <= half
        return np.where(inside & (r > d.hole_diameter / 2 * mm), d.thickness * mm, zero)
    if isinstance(d, Washer):
        ring = (r <= d.outer_diameter / 2 * mm) & (r > d.inner_diameter / 2 * mm)
        return np.where(ring, d.thickness * mm, zero)
    if isinstance(d, Spacer):
        if d.length < d.outer_diameter:
            ring = (r <= d.outer_diameter / 2 * mm) & (r > d.inner_diameter / 2 * mm)
            return np.where(ring, d.length * mm, zero)
        radius = d.outer_diameter / 2 * mm
        inside = (np.abs(a_m) <= d.length / 2 * mm) & (np.abs(b_m) <= radius)
        return np.where(inside, radius + np.sqrt(np.clip(radius**2 - b_m**2, 0, None)), zero)
    if isinstance(d, Pin):
        radius = d.diameter / 2 * mm
        inside = (np.abs(a_m) <= d.length / 2 * mm) & (np.abs(b_m) <= radius)
        return np.where(inside, radius + np.sqrt(np.clip(radius**2 - b_m**2, 0, None)), zero)
    if isinstance(d, Bolt | Screw):
        head_w = d.head_across_flats if isinstance(d, Bolt) else d.head_diameter
        axis_z = head_w / 2 * mm
        total = (d.head_height + d.length) * mm
        a0 = a_m + total / 2
        head = (a0 >= 0) & (a0 <= d.head_height * mm) & (np.abs(b_m) <= head_w / 2 * mm)
        shank_r = d.shank_diameter / 2 * mm
        shank = (a0 > d.head_height * mm) & (a0 <= total) & (np.abs(b_m) <= shank_r)
        head_h = axis_z + np.sqrt(np.clip(axis_z**2 - b_m**2, 0, None))
        shank_h = axis_z + np.sqrt(np.clip(shank_r**2 - b_m**2, 0, None))
        return np.where(head, head_h, np.where(shank, shank_h, zero)).astype(np.float32)
    raise TypeError(f"no top view for shape {type(d).__name__}")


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
