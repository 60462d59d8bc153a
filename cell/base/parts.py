"""The part library: one YAML file per part type in `config/parts/`, built from its dimensions.

Each shape family turns its dimensions (mm) into collision primitives in the part frame
(origin at the body's centre, z along the part's axis), a mass, and the sizes perception needs.
Parts with a hole (nuts, washers, spacers) also give a visual mesh with the hole: MuJoCo collides
convex hulls, so the collision shape stays solid while the cameras see the hole. How a part lies
on a floor is computed from those primitives (`PartSpec.resting_poses`), never assumed from its
family. A user adds a part by writing one YAML file; nothing else changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from cell.base.errors import ConfigError
from cell.base.yaml_files import format_validation_error, read_yaml

if TYPE_CHECKING:
    from cell.base.resting_poses import RestingPose

MM = 1e-3


@dataclass(frozen=True)
class Primitive:
    """A collision shape in the part frame. `size_m` follows MuJoCo's half-size conventions."""

    kind: Literal["box", "cylinder", "capsule", "mesh"]
    size_m: tuple[float, ...]
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vertices_m: tuple[tuple[float, float, float], ...] = ()


@dataclass(frozen=True)
class VisualMesh:
    """A shape that is drawn but does not collide (a hole the convex collision hull cannot have)."""

    vertices_m: tuple[tuple[float, float, float], ...]
    faces: tuple[tuple[int, int, int], ...]


RING_SEGMENTS = 24  # around a hole: a multiple of 6, so a hex outline keeps its corners


def ring_mesh(
    outer_radius_at: Callable[[float], float], inner_radius_m: float, height_m: float
) -> VisualMesh:
    """A closed prism with a round through-hole: `outer_radius_at(angle)` gives the outline.

    Vertices: outer top, outer bottom, inner top, inner bottom, `RING_SEGMENTS` each; faces wound
    counter-clockwise seen from outside (MuJoCo computes normals from them).
    """
    n = RING_SEGMENTS
    verts = []
    for radius_at in (outer_radius_at, round_outline_radius(inner_radius_m)):
        for z in (height_m / 2, -height_m / 2):
            for k in range(n):
                a = 2 * math.pi * k / n
                r = radius_at(a)
                verts.append((r * math.cos(a), r * math.sin(a), z))
    ot, ob, it, ib = 0, n, 2 * n, 3 * n
    faces = []
    for k in range(n):
        j = (k + 1) % n
        faces += [(ot + k, ot + j, it + j), (ot + k, it + j, it + k)]  # top, facing +z
        faces += [(ob + k, ib + j, ob + j), (ob + k, ib + k, ib + j)]  # bottom, facing -z
        faces += [(ob + k, ob + j, ot + j), (ob + k, ot + j, ot + k)]  # outer wall, facing out
        faces += [(ib + k, it + j, ib + j), (ib + k, it + k, it + j)]  # hole wall, facing in
    return VisualMesh(tuple(verts), tuple(faces))


def round_outline_radius(radius_m: float) -> Callable[[float], float]:
    """A circle's outline radius at any angle (the round counterpart of `hex_outline_radius`)."""
    return lambda _angle: radius_m


def hex_outline_radius(across_flats_m: float) -> Callable[[float], float]:
    """The hexagon's outline radius at an angle, flats facing 0°, 60°, ... (corners at 30° + k·60°)."""
    apothem = across_flats_m / 2

    def radius_at(angle: float) -> float:
        off = (angle + math.pi / 6) % (math.pi / 3) - math.pi / 6
        return apothem / math.cos(off)

    return radius_at


def hex_prism(across_flats_m: float, height_m: float, z0_m: float = 0.0) -> Primitive:
    """A hexagonal prism along z (corners at 30° + k·60°) as a convex mesh primitive."""
    r = across_flats_m / math.sqrt(3.0)  # circumradius
    verts = []
    for z in (z0_m - height_m / 2, z0_m + height_m / 2):
        for k in range(6):
            a = math.pi / 6 + k * math.pi / 3
            verts.append((r * math.cos(a), r * math.sin(a), z))
    return Primitive("mesh", (), (0.0, 0.0, 0.0), tuple(verts))


class _Shape(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def visual_meshes(self) -> list[VisualMesh]:
        """What the cameras see instead of the collision primitives; empty: the primitives themselves."""
        return []


class HexNut(_Shape):
    shape: Literal["hex_nut"]
    across_flats: float = Field(gt=2.0, le=40.0)
    thickness: float = Field(gt=0.5, le=30.0)
    hole_diameter: float = Field(gt=0.0, le=30.0)

    @model_validator(mode="after")
    def _hole_fits(self) -> HexNut:
        if self.hole_diameter >= self.across_flats * 0.9:
            raise ValueError("hole_diameter must be below 0.9 × across_flats")
        return self

    def primitives(self) -> list[Primitive]:
        return [hex_prism(self.across_flats * MM, self.thickness * MM, 0.0)]

    def visual_meshes(self) -> list[VisualMesh]:
        outline = hex_outline_radius(self.across_flats * MM)
        return [ring_mesh(outline, self.hole_diameter / 2 * MM, self.thickness * MM)]

    def volume_m3(self) -> float:
        hexa = math.sqrt(3.0) / 2.0 * self.across_flats**2
        return (hexa - math.pi * self.hole_diameter**2 / 4) * self.thickness * MM**3

    def extents_mm(self) -> tuple[float, float, float]:
        return (self.across_flats * 2 / math.sqrt(3.0), self.across_flats, self.thickness)


class Washer(_Shape):
    shape: Literal["washer"]
    outer_diameter: float = Field(gt=2.0, le=40.0)
    inner_diameter: float = Field(gt=0.0, le=38.0)
    thickness: float = Field(gt=0.3, le=10.0)

    @model_validator(mode="after")
    def _ring(self) -> Washer:
        if self.inner_diameter >= self.outer_diameter:
            raise ValueError("inner_diameter must be below outer_diameter")
        return self

    def primitives(self) -> list[Primitive]:
        return [Primitive("cylinder", (self.outer_diameter / 2 * MM, self.thickness / 2 * MM))]

    def visual_meshes(self) -> list[VisualMesh]:
        outline = round_outline_radius(self.outer_diameter / 2 * MM)
        return [ring_mesh(outline, self.inner_diameter / 2 * MM, self.thickness * MM)]

    def volume_m3(self) -> float:
        return math.pi / 4 * (self.outer_diameter**2 - self.inner_diameter**2) * self.thickness * MM**3

    def extents_mm(self) -> tuple[float, float, float]:
        return (self.outer_diameter, self.outer_diameter, self.thickness)


class Pin(_Shape):
    shape: Literal["pin"]
    diameter: float = Field(gt=1.0, le=20.0)
    length: float = Field(gt=2.0, le=40.0)

    def primitives(self) -> list[Primitive]:
        return [Primitive("cylinder", (self.diameter / 2 * MM, self.length / 2 * MM))]

    def volume_m3(self) -> float:
        return math.pi / 4 * self.diameter**2 * self.length * MM**3

    def extents_mm(self) -> tuple[float, float, float]:
        return (self.length, self.diameter, self.diameter)


class Spacer(_Shape):
    shape: Literal["spacer"]
    outer_diameter: float = Field(gt=2.0, le=30.0)
    inner_diameter: float = Field(gt=0.0, le=28.0)
    length: float = Field(gt=1.0, le=40.0)

    @model_validator(mode="after")
    def _tube(self) -> Spacer:
        if self.inner_diameter >= self.outer_diameter:
            raise ValueError("inner_diameter must be below outer_diameter")
        return self

    def primitives(self) -> list[Primitive]:
        return [Primitive("cylinder", (self.outer_diameter / 2 * MM, self.length / 2 * MM))]

    def visual_meshes(self) -> list[VisualMesh]:
        outline = round_outline_radius(self.outer_diameter / 2 * MM)
        return [ring_mesh(outline, self.inner_diameter / 2 * MM, self.length * MM)]

    def volume_m3(self) -> float:
        return math.pi / 4 * (self.outer_diameter**2 - self.inner_diameter**2) * self.length * MM**3

    def extents_mm(self) -> tuple[float, float, float]:
        if self.length >= self.outer_diameter:
            return (self.length, self.outer_diameter, self.outer_diameter)
        return (self.outer_diameter, self.outer_diameter, self.length)


class _HeadedFastener(_Shape):
    head_height: float = Field(gt=0.5, le=15.0)
    shank_diameter: float = Field(gt=1.0, le=20.0)
    length: float = Field(gt=2.0, le=40.0, description="shank length under the head")

    def _layout(self) -> tuple[float, float]:
        """z of the head's and the shank's centres, with the body origin at the middle."""
        total = self.head_height + self.length
        return total / 2 - self.head_height / 2, -total / 2 + self.length / 2

    def _shank(self) -> Primitive:
        _, zs = self._layout()
        return Primitive(
            "cylinder", (self.shank_diameter / 2 * MM, self.length / 2 * MM), (0.0, 0.0, zs * MM)
        )


class Bolt(_HeadedFastener):
    shape: Literal["bolt"]
    head_across_flats: float = Field(gt=2.0, le=40.0)

    def primitives(self) -> list[Primitive]:
        zh, _ = self._layout()
        return [hex_prism(self.head_across_flats * MM, self.head_height * MM, zh * MM), self._shank()]

    def volume_m3(self) -> float:
        head = math.sqrt(3.0) / 2.0 * self.head_across_flats**2 * self.head_height
        return (head + math.pi / 4 * self.shank_diameter**2 * self.length) * MM**3

    def extents_mm(self) -> tuple[float, float, float]:
        # the bounding box: the hex head is as wide as its corners one way and its flats the other
        across_corners = self.head_across_flats * 2 / math.sqrt(3.0)
        return (self.head_height + self.length, across_corners, self.head_across_flats)


class Screw(_HeadedFastener):
    shape: Literal["screw"]
    head_diameter: float = Field(gt=2.0, le=40.0)

    def primitives(self) -> list[Primitive]:
        zh, _ = self._layout()
        head = Primitive(
            "cylinder", (self.head_diameter / 2 * MM, self.head_height / 2 * MM), (0.0, 0.0, zh * MM)
        )
        return [head, self._shank()]

    def volume_m3(self) -> float:
        return (
            math.pi
            / 4
            * (self.head_diameter**2 * self.head_height + self.shank_diameter**2 * self.length)
            * MM**3
        )

    def extents_mm(self) -> tuple[float, float, float]:
        return (self.head_height + self.length, self.head_diameter, self.head_diameter)


Dimensions = Annotated[HexNut | Washer | Pin | Spacer | Bolt | Screw, Field(discriminator="shape")]


class PartSpec(BaseModel):
    """One part type of the library."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=r"^[a-z0-9_]+$")
    description: str
    dimensions_mm: Dimensions
    density_kg_m3: float = Field(default=7850.0, gt=100.0, le=25000.0)
    mass_g: float | None = Field(default=None, gt=0.0, le=500.0, description="overrides density × volume")
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.72, 1.0)
    metallic: float = Field(default=0.8, ge=0.0, le=1.0, description="specular strength when rendered")

    @model_validator(mode="after")
    def _size_range(self) -> PartSpec:
        largest = max(self.dimensions_mm.extents_mm())
        if not 4.0 <= largest <= 40.0:
            raise ValueError(f"the part's largest extent is {largest:.1f} mm; allowed 4–40 mm")
        return self

    @property
    def mass_kg(self) -> float:
        if self.mass_g is not None:
            return self.mass_g * 1e-3
        return self.dimensions_mm.volume_m3() * self.density_kg_m3

    def primitives(self) -> list[Primitive]:
        return self.dimensions_mm.primitives()

    def visual_meshes(self) -> list[VisualMesh]:
        """Drawn in place of the primitives where a part has a hole (nuts, washers, spacers)."""
        return self.dimensions_mm.visual_meshes()

    @property
    def extents_m(self) -> np.ndarray:
        """Sorted extents (largest first), metres."""
        return np.sort(np.array(self.dimensions_mm.extents_mm()) * MM)[::-1]

    @property
    def size_m(self) -> float:
        """The characteristic size: the largest extent."""
        return float(self.extents_m[0])

    @property
    def resting_poses(self) -> tuple[RestingPose, ...]:
        """The stable poses of the part on a flat floor, most probable first, computed from its
        collision primitives (`cell.base.resting_poses`; cached per shape)."""
        from cell.base.resting_poses import poses_of  # imports trimesh: only where poses are asked for

        return poses_of(tuple(self.primitives()))

    @property
    def flat_footprint_m(self) -> tuple[float, float]:
        """(length, width) seen from above when the part lies in its most probable resting pose."""
        return self.resting_poses[0].footprint_m

    @property
    def rest_height_m(self) -> float:
        """Height of the part when lying in its most probable resting pose."""
        return self.resting_poses[0].height_m


_spec_adapter = TypeAdapter(PartSpec)


def load_part(path: Path) -> PartSpec:
    data = read_yaml(path)
    try:
        spec = _spec_adapter.validate_python(data)
    except ValidationError as exc:
        raise format_validation_error(exc, PartSpec, path) from None
    if spec.name != path.stem:
        raise ConfigError(f"{path}: name: '{spec.name}' must match the file name '{path.stem}'")
    return spec


def load_library(parts_dir: Path) -> dict[str, PartSpec]:
    """Every `*.yaml` under `parts_dir`, by name. Raises ConfigError naming the bad file."""
    if not parts_dir.is_dir():
        raise ConfigError(f"{parts_dir}: the part library folder does not exist (config key parts_dir)")
    library = {p.stem: load_part(p) for p in sorted(parts_dir.glob("*.yaml"))}
    if not library:
        raise ConfigError(f"{parts_dir}: no part files (*.yaml) found")
    return library


def part_from_library(library: dict[str, PartSpec], name: str) -> PartSpec:
    try:
        return library[name]
    except KeyError:
        raise ConfigError(f"unknown part '{name}'; the library has: {', '.join(sorted(library))}") from None
