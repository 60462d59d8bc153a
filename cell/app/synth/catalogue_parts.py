"""Random catalogue parts: parts a user could take from a fastener catalogue and describe in one
part file, drawn from a seed, to measure the cell beyond the library it was developed on.

Each part is drawn from one family's schema in `cell.base.parts` (hex nut, washer, pin, spacer,
bolt, screw) at a metric thread size M2–M10. The sizes that follow from the thread (across
flats, head sizes, hole and clearance diameters, washer rings) start from the usual ISO
proportions (`ISO_SIZES`) and are varied from there; the part's length along its axis is drawn
from 0.3× to 4× its width (`LENGTH_OVER_WIDTH`; a washer's thickness from its own range), so
long hex prisms, stubby pins, thick washers and screws whose head is barely wider than the
shank all occur. The material is brass, steel or nylon, with its density and a matching colour
and gloss (`MATERIALS`).

Every draw is a validated `PartSpec` named `gen_NN_<family>`. A draw the schema refuses, one
whose dimensions come within `LIBRARY_TOLERANCE` of a library part of the same family, or one
the caller's check refuses (the gripper cannot hold it, the camera cannot see it) is drawn
again; each refusal is kept with its reason. Part `i`'s draws depend on the seed and `i` only,
so the first parts of a longer draw are the parts of a shorter one.

`write_library` and `config_with_library` put drawn parts where the cell reads parts: a
library folder (the parts of another folder and the drawn ones) and a cell config that names
it (`parts_dir`), as a user adds a part.
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from cell.base.config import CellConfig
from cell.base.errors import ConfigError
from cell.base.parts import PartSpec
from cell.base.yaml_files import deep_merge, read_yaml

FAMILIES = ("hex_nut", "washer", "pin", "spacer", "bolt", "screw")
"""Every shape family of `cell.base.parts`, in the order part `i` takes them (`i` mod 6)."""
NAME_PREFIX = "gen_"
LENGTH_OVER_WIDTH = (0.3, 4.0)
"""The axial length over the width (a nut's thickness over its across flats, a pin's length
over its diameter, a headed fastener's overall length over its head), drawn log-uniformly."""
WASHER_THICKNESS_OVER_WIDTH = (0.04, 0.3)
"""A washer's thickness over its outer diameter (ISO 7089: 0.06–0.13); thicker is a spacer."""
LIBRARY_TOLERANCE = 0.03
"""A draw of a library part's family whose every dimension is within 3 % of that part's is drawn
again: the catalogue parts are never the library's own."""
MAX_ATTEMPTS = 60


@dataclass(frozen=True)
class IsoSize:
    """The ISO proportions of one metric thread size (mm) the draws start from."""

    thread: float
    nut_across_flats: float  # ISO 4032 s (also the ISO 4017 bolt head's)
    nut_thickness: float  # ISO 4032 m
    washer_outer: float  # ISO 7089 d2
    washer_inner: float  # ISO 7089 d1
    washer_thickness: float  # ISO 7089 h
    bolt_head_height: float  # ISO 4017 k
    screw_head_diameter: float  # ISO 1207 dk (cheese head)
    screw_head_height: float  # ISO 1207 k
    clearance_hole: float  # ISO 273, medium series (a spacer's bore)


ISO_SIZES = (
    IsoSize(2.0, 4.0, 1.6, 5.0, 2.2, 0.3, 1.4, 3.8, 1.3, 2.4),
    IsoSize(2.5, 5.0, 2.0, 6.0, 2.7, 0.5, 1.7, 4.5, 1.6, 2.9),
    IsoSize(3.0, 5.5, 2.4, 7.0, 3.2, 0.5, 2.0, 5.5, 2.0, 3.4),
    IsoSize(4.0, 7.0, 3.2, 9.0, 4.3, 0.8, 2.8, 7.0, 2.6, 4.5),
    IsoSize(5.0, 8.0, 4.7, 10.0, 5.3, 1.0, 3.5, 8.5, 3.3, 5.5),
    IsoSize(6.0, 10.0, 5.2, 12.0, 6.4, 1.6, 4.0, 10.0, 3.9, 6.6),
    IsoSize(8.0, 13.0, 6.8, 16.0, 8.4, 1.6, 5.3, 13.0, 5.0, 9.0),
    IsoSize(10.0, 16.0, 8.4, 20.0, 10.5, 2.0, 6.4, 16.0, 6.0, 11.0),
)


@dataclass(frozen=True)
class Finish:
    """One material's density and a look it comes in (colour, specular strength)."""

    material: str
    density_kg_m3: float
    finish: str
    rgb: tuple[float, float, float]
    metallic: float


MATERIALS = (
    Finish("brass", 8500.0, "bare", (0.85, 0.68, 0.30), 0.8),
    Finish("steel", 7850.0, "zinc-plated", (0.77, 0.78, 0.80), 0.9),
    Finish("steel", 7850.0, "stainless", (0.70, 0.71, 0.73), 0.95),
    Finish("steel", 7850.0, "black oxide", (0.22, 0.22, 0.24), 0.5),
    Finish("nylon", 1150.0, "natural", (0.92, 0.92, 0.88), 0.1),
    Finish("nylon", 1150.0, "black", (0.13, 0.13, 0.14), 0.1),
)
"""Drawn by material first (brass, steel, nylon equally often), then one of its finishes."""


@dataclass(frozen=True)
class CataloguePart:
    """One drawn part and what it was drawn as."""

    spec: PartSpec
    family: str
    thread_mm: float
    material: str
    finish: str
    attempts: int  # draws it took (refusals + 1)

    @property
    def aspect_ratios(self) -> dict[str, float]:
        """`axial`: the length along the part's axis over its width (as drawn, see
        `LENGTH_OVER_WIDTH`); `mid_over_long`, `short_over_long`: its bounding box's middle and
        shortest extents over its longest."""
        e = self.spec.extents_m
        return {
            "axial": round(axial_over_width(self.spec), 3),
            "mid_over_long": round(float(e[1] / e[0]), 3),
            "short_over_long": round(float(e[2] / e[0]), 3),
        }

    def to_json(self) -> dict[str, Any]:
        """What the part is, for a result record (its dimensions in mm, its mass in g)."""
        dims = self.spec.dimensions_mm.model_dump()
        dims = {"shape": dims.pop("shape"), **dims}
        return {
            "part": self.spec.name,
            "family": self.family,
            "thread_mm": self.thread_mm,
            "material": self.material,
            "finish": self.finish,
            "dimensions_mm": dims,
            "extents_mm": [round(1e3 * float(v), 2) for v in self.spec.extents_m],
            "aspect_ratios": self.aspect_ratios,
            "density_kg_m3": self.spec.density_kg_m3,
            "mass_g": round(1e3 * self.spec.mass_kg, 3),
            "attempts": self.attempts,
        }


@dataclass
class Refusal:
    """A draw that was drawn again, and why."""

    index: int
    attempt: int
    family: str
    reason: str


@dataclass
class CatalogueDraw:
    parts: list[CataloguePart]
    refusals: list[Refusal] = field(default_factory=list)

    def refusal_counts(self) -> dict[str, int]:
        """Refusals by reason, numbers blanked so alike reasons group (most frequent first)."""
        counts: dict[str, int] = {}
        for r in self.refusals:
            key = f"{r.family}: {_blank_numbers(r.reason)}"
            counts[key] = counts.get(key, 0) + 1
        return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def _blank_numbers(text: str) -> str:
    return re.sub(r"[-+]?\d+(?:\.\d+)?", "#", text)


def axial_over_width(spec: PartSpec) -> float:
    """The length along the part's axis over its width, per family (see `LENGTH_OVER_WIDTH`)."""
    d = spec.dimensions_mm
    if d.shape == "hex_nut":
        return d.thickness / d.across_flats
    if d.shape == "washer":
        return d.thickness / d.outer_diameter
    if d.shape == "pin":
        return d.length / d.diameter
    if d.shape == "spacer":
        return d.length / d.outer_diameter
    head = d.head_across_flats if d.shape == "bolt" else d.head_diameter
    return (d.head_height + d.length) / head


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _mm(x: float) -> float:
    """A catalogue's precision: 0.1 mm."""
    return round(float(x), 1)


def _draw_dimensions(rng: np.random.Generator, family: str, iso: IsoSize) -> dict[str, Any]:
    """One family's dimensions (mm) at thread size `iso`: ISO proportions, varied, and the axial
    length drawn over the width; kept inside the schema's bounds and the 40 mm largest extent."""
    d = iso.thread
    ratio = _log_uniform(rng, *LENGTH_OVER_WIDTH)
    if family == "hex_nut":
        af = iso.nut_across_flats * rng.uniform(0.9, 1.15)
        return {
            "shape": family,
            "across_flats": _mm(af),
            "thickness": _mm(np.clip(ratio * af, 0.6, 40.0)),
            "hole_diameter": _mm(d * rng.uniform(0.95, 1.05)),
        }
    if family == "washer":
        outer = iso.washer_outer * rng.uniform(0.9, 1.25)
        t = _log_uniform(rng, *WASHER_THICKNESS_OVER_WIDTH) * outer
        return {
            "shape": family,
            "outer_diameter": _mm(outer),
            "inner_diameter": _mm(iso.washer_inner * rng.uniform(0.97, 1.05)),
            "thickness": _mm(np.clip(t, 0.5, 10.0)),  # ISO 7089's thinnest above M2
        }
    if family == "pin":
        dia = d * rng.uniform(0.97, 1.03)
        shortest = 4.0 if dia < 4.0 else 2.1  # the schema: over 2 mm long, largest extent ≥ 4 mm
        return {"shape": family, "diameter": _mm(dia), "length": _mm(np.clip(ratio * dia, shortest, 40.0))}
    if family == "spacer":
        outer = max(iso.clearance_hole * rng.uniform(1.5, 2.5), 4.0)
        return {
            "shape": family,
            "outer_diameter": _mm(min(outer, 30.0)),
            "inner_diameter": _mm(iso.clearance_hole * rng.uniform(0.97, 1.03)),
            "length": _mm(np.clip(ratio * outer, 1.2, 40.0)),
        }
    if family == "bolt":
        head = iso.nut_across_flats * rng.uniform(0.85, 1.15)
        head_h = iso.bolt_head_height * rng.uniform(0.7, 1.4)
        key = "head_across_flats"
    else:  # screw: a head from barely wider than the shank to the ISO cheese head and more
        head = max(iso.screw_head_diameter * rng.uniform(0.7, 1.2), 1.15 * d)
        head_h = iso.screw_head_height * rng.uniform(0.7, 1.4)
        key = "head_diameter"
    shank = ratio * head - head_h
    return {
        "shape": family,
        key: _mm(head),
        "head_height": _mm(head_h),
        "shank_diameter": _mm(d),
        "length": _mm(np.clip(shank, 2.1, 40.0 - head_h)),
    }


def _like_library_part(spec: PartSpec, library: Mapping[str, PartSpec]) -> str:
    """The name of a library part of the same family whose every dimension is within
    `LIBRARY_TOLERANCE` of `spec`'s, or ''."""
    mine = spec.dimensions_mm.model_dump()
    for name, other in library.items():
        theirs = other.dimensions_mm.model_dump()
        if theirs["shape"] != mine["shape"]:
            continue
        keys = [k for k in mine if k != "shape"]
        if all(abs(mine[k] - theirs[k]) <= LIBRARY_TOLERANCE * max(abs(theirs[k]), 1e-9) for k in keys):
            return name
    return ""


def _describe(family: str, d: dict[str, Any], thread: float, finish: Finish) -> str:
    if family == "hex_nut":
        words = f"hex nut M{thread:g}, {d['across_flats']} mm across flats, {d['thickness']} mm thick"
    elif family == "washer":
        words = f"washer M{thread:g}, {d['outer_diameter']} mm × {d['thickness']} mm"
    elif family == "pin":
        words = f"pin {d['diameter']} mm × {d['length']} mm"
    elif family == "spacer":
        words = f"spacer M{thread:g}, {d['outer_diameter']} mm × {d['length']} mm"
    else:
        words = f"{'hex bolt' if family == 'bolt' else 'cheese-head screw'} M{thread:g} × {d['length']} mm"
    return f"Catalogue draw: {words}, {finish.finish} {finish.material}"


def draw_part(
    seed: int, index: int, attempt: int, family: str | None = None
) -> tuple[PartSpec, str, float, Finish]:
    """Draw `index`'s `attempt`-th candidate (family: `FAMILIES[index % 6]` unless given).

    Returns the validated spec, its family, thread size and finish. Raises ConfigError when the
    schema refuses the draw (its message names the field)."""
    rng = np.random.default_rng([seed, index, attempt])
    family = family or FAMILIES[index % len(FAMILIES)]
    iso = ISO_SIZES[int(rng.integers(len(ISO_SIZES)))]
    material = ("brass", "steel", "nylon")[int(rng.integers(3))]
    finishes = [f for f in MATERIALS if f.material == material]
    finish = finishes[int(rng.integers(len(finishes)))]
    dims = _draw_dimensions(rng, family, iso)
    jitter = rng.uniform(-0.03, 0.03, 3)
    rgb = tuple(round(float(np.clip(c + j, 0.0, 1.0)), 3) for c, j in zip(finish.rgb, jitter, strict=True))
    data = {
        "name": f"{NAME_PREFIX}{index:02d}_{family}",
        "description": _describe(family, dims, iso.thread, finish),
        "dimensions_mm": dims,
        "density_kg_m3": finish.density_kg_m3,
        "rgba": [*rgb, 1.0],
        "metallic": finish.metallic,
    }
    try:
        spec = PartSpec.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "part"
        raise ConfigError(f"schema: {where}: {first['msg']}") from None
    return spec, family, iso.thread, finish


def draw_catalogue_parts(
    n: int,
    seed: int,
    *,
    library: Mapping[str, PartSpec] | None = None,
    check: Callable[[PartSpec], None] | None = None,
    families: Sequence[str] = FAMILIES,
    max_attempts: int = MAX_ATTEMPTS,
    start: int = 0,
) -> CatalogueDraw:
    """`n` random catalogue parts for `seed`: parts `start` … `start + n - 1` of the seed's
    sequence, part `i` of family `families[i % len(families)]`.

    A draw is drawn again (and the refusal kept) when the schema refuses it, when it is a
    `library` part's name or within `LIBRARY_TOLERANCE` of its dimensions, or when `check`
    raises ConfigError (e.g. `cell.runtime.part_limits.check_part_fits`).

    Raises:
        ConfigError: an unknown family, or a part still refused after `max_attempts` draws.
    """
    unknown = [f for f in families if f not in FAMILIES]
    if unknown or not families:
        raise ConfigError(f"families {unknown or '(none)'}: choose from {', '.join(FAMILIES)}")
    library = library or {}
    out = CatalogueDraw(parts=[])
    for i in range(start, start + n):
        family = families[i % len(families)]
        for attempt in range(max_attempts):
            try:
                spec, family, thread, finish = draw_part(seed, i, attempt, family)
                if spec.name in library:
                    raise ConfigError(f"the name '{spec.name}' is a library part's")
                if like := _like_library_part(spec, library):
                    raise ConfigError(f"within {LIBRARY_TOLERANCE:.0%} of library part {like}")
                if check is not None:
                    check(spec)
            except ConfigError as exc:
                out.refusals.append(Refusal(i, attempt, family, str(exc)))
                continue
            out.parts.append(CataloguePart(spec, family, thread, finish.material, finish.finish, attempt + 1))
            break
        else:
            last = out.refusals[-1].reason if out.refusals else ""
            raise ConfigError(
                f"catalogue part {i} ({family}): every one of {max_attempts} draws was refused, the last"
                f" because {last}"
            )
    return out


def part_limits_check(config: CellConfig) -> Callable[[PartSpec], None]:
    """`cell.runtime.part_limits.check_part_fits` on `config`: refuses a part the gripper cannot
    hold or the tray camera cannot see."""
    from cell.runtime.part_limits import check_part_fits

    return lambda spec: check_part_fits(spec, config)


def part_yaml(spec: PartSpec) -> str:
    """The part's file, as a user writes one (`config/parts/*.yaml`)."""
    data = spec.model_dump(mode="json", exclude_none=True)
    dims = data["dimensions_mm"]
    data["dimensions_mm"] = {"shape": dims.pop("shape"), **dims}
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True)


def write_library(folder: Path, parts: Sequence[PartSpec], *, base: Path | None = None) -> Path:
    """A part library folder: `base`'s part files (if given) and one file per part of `parts`.

    Raises:
        ConfigError: a part's name is already one of `base`'s parts.
    """
    folder.mkdir(parents=True, exist_ok=True)
    if base is not None:
        for path in sorted(base.glob("*.yaml")):
            shutil.copyfile(path, folder / path.name)
    for spec in parts:
        if base is not None and (base / f"{spec.name}.yaml").exists():
            raise ConfigError(f"{base}: already has a part '{spec.name}'; a drawn part needs a new name")
        (folder / f"{spec.name}.yaml").write_text(part_yaml(spec), encoding="utf-8")
    return folder


def merged_config_data(path: Path) -> dict[str, Any]:
    """A config file's keys with its `include:` merged in, as `load_config` reads them."""
    data = read_yaml(path)
    include = data.pop("include", None)
    if isinstance(include, str):
        data = deep_merge(read_yaml((path.parent / include).resolve()), data)
    return data


def config_with_library(
    config: Path,
    out: Path,
    parts_dir: Path,
    *,
    density_model: Path | None = None,
    bin_part: str | None = None,
) -> Path:
    """Write `out`: the cell config `config` (its include merged) with the part library
    `parts_dir` and, if given, the density checkpoint `density_model` and the sim's bin part.

    The other paths it names (models, the calibration file) are made absolute, so they resolve
    from `out` as they did from `config`."""
    data = merged_config_data(config)
    here = config.resolve().parent

    def absolute(p: str) -> str:
        return str(Path(p) if Path(p).is_absolute() else (here / p).resolve())

    data["parts_dir"] = str(parts_dir.resolve())
    models = {k: absolute(v) for k, v in (data.get("models") or {}).items()}
    if density_model is not None:
        models["density"] = str(density_model.resolve())
    if models:
        data["models"] = models
    calibration = data.get("calibration")
    if isinstance(calibration, dict) and calibration.get("file"):
        calibration["file"] = absolute(calibration["file"])
    if bin_part is not None:
        data.setdefault("sim", {})["bin_part"] = bin_part
    out.parent.mkdir(parents=True, exist_ok=True)
    header = f"# {config} with the part library {parts_dir} (written by cell.app.synth.catalogue_parts)\n"
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, allow_unicode=True)
    out.write_text(header + text, encoding="utf-8")
    return out
