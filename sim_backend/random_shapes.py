"""Procedurally generated training shapes for the density model, drawn from a seeded generator.

The density network must count part types it never saw, so most synthetic piles are of shapes
that are no library part: boxes, rods and discs, capsules, balls, hex prisms, flat plates, small
compounds (an L, a cross, a dumbbell) and headed rods. `random_shape` draws one of a chosen set
of families at a random size and proportion; a `RandomShape` is duck-typed like `PartSpec`, so
the MJCF writers of `mjcf_parts` build its bodies as they build a library part's. Every random
number is drawn in a fixed order, so a seed names one shape.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from cell.base.parts import (
    MM,
    Primitive,
    VisualMesh,
    hex_outline_radius,
    hex_prism,
    ring_mesh,
    round_outline_radius,
)
from sim_backend.scene import part_frame_extents_m

RANDOM_SHAPE_NAME = "random_shape"
"""The default name of a random shape (its MJCF assets are named after it)."""
HOLED_FRACTION = 0.5
"""Share of the round and hexagonal random shapes (plates, discs, hex prisms) drawn with a hole."""
RANDOM_FAMILIES = ("box", "cylinder", "capsule", "sphere", "hex", "plate", "L", "cross", "dumbbell", "headed")
"""What `random_shape` draws from, uniformly. A folder's `generator.json` records the families
its scenes were drawn from (`cell synth density --random-families`)."""


@dataclass(frozen=True)
class RandomShape:
    """A procedurally generated training shape (not a library part), duck-typed like `PartSpec`."""

    name: str
    family: str
    prims: tuple[Primitive, ...]
    mass_kg: float
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.72, 1.0)
    metallic: float = 0.8
    visuals: tuple[VisualMesh, ...] = ()
    """What the camera sees instead of `prims` (a shape with a hole); empty: the prims themselves."""

    def primitives(self) -> list[Primitive]:
        return list(self.prims)

    def visual_meshes(self) -> list[VisualMesh]:
        return list(self.visuals)

    @property
    def extents_m(self) -> np.ndarray:
        """Sorted bounding-box extents (largest first), as `PartSpec.extents_m`."""
        return np.sort(part_frame_extents_m(self))[::-1]  # type: ignore[arg-type]

    @property
    def size_m(self) -> float:
        return float(self.extents_m[0])


Holeable = tuple[Callable[[float], float], float, float]
"""A round or hexagonal prism that may get a hole: (outline radius at an angle, apothem, height)."""
Drawn = tuple[list[Primitive], Holeable | None]


def _plate(rng: np.random.Generator, size: float) -> Drawn:
    half_t = max(size / 2 * rng.uniform(0.05, 0.2), 0.4 * MM)  # thinner ones tunnel
    outline = rng.integers(3)
    if outline == 0:
        return [Primitive("cylinder", (size / 2, half_t))], (
            round_outline_radius(size / 2),
            size / 2,
            2 * half_t,
        )
    if outline == 1:
        return [Primitive("box", (size / 2, size / 2 * rng.uniform(0.5, 1.0), half_t))], None
    af = size * math.sqrt(3.0) / 2
    return [hex_prism(af, 2 * half_t)], (hex_outline_radius(af), af / 2, 2 * half_t)


def _box(rng: np.random.Generator, size: float) -> Drawn:
    a = size / 2
    return [Primitive("box", (a, a * rng.uniform(0.25, 1.0), a * rng.uniform(0.15, 0.8)))], None


def _cylinder(rng: np.random.Generator, size: float) -> Drawn:
    if rng.random() < 0.5:  # rod
        return [Primitive("cylinder", (size / 2 * rng.uniform(0.15, 0.5), size / 2))], None
    half_h = size / 2 * rng.uniform(0.25, 0.9)  # disc or short tube
    return [Primitive("cylinder", (size / 2, half_h))], (round_outline_radius(size / 2), size / 2, 2 * half_h)


def _capsule(rng: np.random.Generator, size: float) -> Drawn:
    r = size / 2 * rng.uniform(0.15, 0.45)
    return [Primitive("capsule", (r, size / 2 - r))], None


def _sphere(rng: np.random.Generator, size: float) -> Drawn:
    size = min(size, 12 * MM)
    return [Primitive("sphere", (size / 2,))], None


def _hex(rng: np.random.Generator, size: float) -> Drawn:
    af = size * math.sqrt(3.0) / 2
    height = af * rng.uniform(0.2, 1.2)
    return [hex_prism(af, height)], (hex_outline_radius(af), af / 2, height)


def _l_shape(rng: np.random.Generator, size: float) -> Drawn:
    t = size * rng.uniform(0.12, 0.3) / 2
    a = size / 2
    b = a * rng.uniform(0.4, 1.0)
    return [
        Primitive("box", (a, t, t), (0.0, 0.0, 0.0)),
        Primitive("box", (t, b, t), (a - t, b - t, 0.0)),
    ], None


def _cross(rng: np.random.Generator, size: float) -> Drawn:
    t = size * rng.uniform(0.1, 0.25) / 2
    a = size / 2
    return [Primitive("box", (a, t, t)), Primitive("box", (t, a * rng.uniform(0.4, 1.0), t))], None


def _headed(rng: np.random.Generator, size: float) -> Drawn:
    """A shank under a round or hexagonal head, along z."""
    head_w = size * rng.uniform(0.3, 0.7)
    head_h = min(head_w * rng.uniform(0.25, 0.7), 0.4 * size)
    shank_r = head_w / 2 * rng.uniform(0.35, 0.75)
    z_head = size / 2 - head_h / 2
    shank = Primitive("cylinder", (shank_r, (size - head_h) / 2), (0.0, 0.0, -head_h / 2))
    if rng.random() < 0.5:
        head = Primitive("cylinder", (head_w / 2, head_h / 2), (0.0, 0.0, z_head))
    else:
        head = hex_prism(head_w, head_h, z_head)
    return [head, shank], None


def _dumbbell(rng: np.random.Generator, size: float) -> Drawn:
    """A capsule rod with a square plate at one or both ends."""
    r_rod = size * rng.uniform(0.08, 0.18)
    a_end = r_rod * rng.uniform(1.5, 2.8)
    h_end = size * rng.uniform(0.08, 0.2) / 2
    half = size / 2 - h_end
    prims = [Primitive("capsule", (r_rod, max(half - r_rod, r_rod)))]
    ends = (1.0, -1.0) if rng.random() < 0.5 else (1.0,)
    prims += [Primitive("box", (a_end, a_end, h_end), (0.0, 0.0, s * half)) for s in ends]
    return prims, None


_FAMILY_DRAWS: dict[str, Callable[[np.random.Generator, float], Drawn]] = {
    "plate": _plate,
    "box": _box,
    "cylinder": _cylinder,
    "capsule": _capsule,
    "sphere": _sphere,
    "hex": _hex,
    "L": _l_shape,
    "cross": _cross,
    "headed": _headed,
    "dumbbell": _dumbbell,
}


def random_shape(
    rng: np.random.Generator, name: str = RANDOM_SHAPE_NAME, families: Sequence[str] = RANDOM_FAMILIES
) -> RandomShape:
    """A random generic shape, 5–20 mm, of one of `families`: box, rod/disc, capsule, ball, hex
    prism, flat plate, a 2–3-body compound, or a headed rod.

    None is built from the bolt or washer parameterisations of `cell.base.parts`, so the held-out
    library types stay unseen as part types. The flat plates (discs, squares, hexagons 5–20 % as
    thick as they are long) exist because flat parts lie overlapping like scales, a look no
    thicker shape gives: without them the washer, the library's one flat part, is under-counted.
    Half of the round and hexagonal ones (plates, discs and short tubes, hex prisms) have a round
    through-hole, 30–70 % of their width, drawn as a ring mesh over the solid collider as for the
    library's nuts (`HOLED_FRACTION`): small parts often have a bore, and without any thin ring
    in training the washer is over-counted. The headed rods (a shank with a round or hexagonal
    head of random width and height) exist because a fastener's head sets how much of the floor
    one part covers at the same bounding box: with the M3 screw the only headed part in
    training, dense piles of the held-out M4 bolt and of headed rods alike are under-counted
    (docs/density.md, *Headed rods*).
    """
    unknown = sorted(set(families) - set(RANDOM_FAMILIES))
    if unknown or not families:
        choices = ", ".join(RANDOM_FAMILIES)
        raise ValueError(f"random shape families {unknown or '(none)'}: choose from {choices}")
    size = rng.uniform(5.0, 20.0) * MM
    family = str(rng.choice(list(families)))
    prims, holeable = _FAMILY_DRAWS[family](rng, size)
    visuals: tuple[VisualMesh, ...] = ()
    if holeable is not None and rng.random() < HOLED_FRACTION:
        outline_at, apothem, height = holeable
        visuals = (ring_mesh(outline_at, apothem * rng.uniform(0.3, 0.7), height),)
        family = f"{family}_holed"
    shape = RandomShape(name=name, family=family, prims=tuple(prims), mass_kg=0.0, visuals=visuals)
    e = shape.extents_m
    mass = float(np.prod(e)) * 0.5 * rng.uniform(2700.0, 8000.0)
    return dataclasses.replace(shape, mass_kg=max(mass, 2e-4))
