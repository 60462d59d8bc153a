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

from cell.parts import Bolt, HexNut, PartSpec, Pin, Screw, Spacer, Washer

# One standard deviation of the measurement, in mm: a silhouette edge is good to about ±1 px
# (0.43 mm at the tray) on each side, plus perspective growth of tall parts away from the centre.
_SIGMA_LENGTH_MM = 0.8
_SIGMA_HEIGHT_MM = 0.45
_SIGMA_SQRT_AREA_MM = 0.6
_RELATIVE_SIGMA = 0.05

# Squared distance above which an instance matches no library part in any pose (it is likely
# several parts merged, a part resting on another, or something foreign).
UNRECOGNISED_D2 = 16.0


@dataclass(frozen=True)
class Descriptor:
    """What the tray camera sees of a part: silhouette rectangle, area, height (all mm)."""

    length_mm: float
    width_mm: float
    height_mm: float
    area_mm2: float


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
        return [Descriptor(across_corners, d.across_flats, d.thickness, _hex_area_mm2(d.across_flats))]
    if isinstance(d, Washer):
        return [Descriptor(d.outer_diameter, d.outer_diameter, d.thickness, math.pi / 4 * d.outer_diameter**2)]
    if isinstance(d, Pin):
        return [Descriptor(d.length, d.diameter, d.diameter, d.length * d.diameter)]
    if isinstance(d, Spacer):
        on_end = Descriptor(d.outer_diameter, d.outer_diameter, d.length, math.pi / 4 * d.outer_diameter**2)
        on_side = Descriptor(
            max(d.length, d.outer_diameter),
            min(d.length, d.outer_diameter),
            d.outer_diameter,
            d.length * d.outer_diameter,
        )
        return [on_end, on_side]
    if isinstance(d, Bolt):
        # Lying on its side: the hex head (seen between flats and corners) props up the shank.
        head_mean = d.head_across_flats * (1.0 + 2.0 / math.sqrt(3.0)) / 2.0
        total = d.head_height + d.length
        area = d.head_height * head_mean + d.length * d.shank_diameter
        return [Descriptor(total, head_mean, head_mean, area)]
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
        self._entries = [(name, desc) for name, spec in library.items() for desc in expected_descriptors(spec)]
        self._names = sorted(library)

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def min_width_mm(self) -> float:
        return min(desc.width_mm for _, desc in self._entries)

    def classify(self, measured: Descriptor) -> TypeMatch:
        best_per_type: dict[str, tuple[float, Descriptor]] = {}
        for name, desc in self._entries:
            d2 = descriptor_distance2(measured, desc)
            if name not in best_per_type or d2 < best_per_type[name][0]:
                best_per_type[name] = (d2, desc)
        name, (d2, desc) = min(best_per_type.items(), key=lambda item: item[1][0])
        weights = np.array([math.exp(-0.5 * (v[0] - d2)) for v in best_per_type.values()])
        confidence = float(1.0 / weights.sum())
        if d2 > UNRECOGNISED_D2:
            return TypeMatch(None, 0.0, d2, None)
        return TypeMatch(name, confidence, d2, desc)
