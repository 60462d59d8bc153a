"""Synthetic bin scenes for density training (paper §III-B): piles of 100–300 parts, randomised.

Each scene builds its own MJCF (independent of the cell's sim world): a bin with random size,
colour and wall height on a random background, 1–3 random lights, a camera with a jittered
pose around the cell's bin camera, and N copies of one part type dropped from random poses and
settled by physics. A scene writes:

- `scene_NNNNN_rgb.png`    640×480 colour,
- `scene_NNNNN_depth.png`  uint16 depth in 0.1 mm (0 = invalid),
- `scene_NNNNN.npz`        `dots_uv` (N×2 px, all parts), `weight` (N, how much each counts),
                           `visible` (weight > 0), `visible_px` and `silhouette_px` (N),
                           `density` (H×W float32 GT, see `gt_density`),
- `scene_NNNNN.json`       the scene's metadata, written last: a scene whose JSON exists is done,
                           so an interrupted run resumes where it stopped.

`manifest.json` (all scene records plus the generator settings) is rewritten at the end.

Ground truth: a part *counts* by how much of it the camera sees: the fraction of its own
silhouette (the part drawn alone, `silhouette_px`) that is visible in the segmentation render of
the pile, through the ramp of `counted_weight` (0 up to 25 %, 1 from 75 %). Parts buried under
the pile cannot be counted from an image, and the rough grab only cares about the top. The GT
density puts a Gaussian of σ = `SIGMA_PER_SIZE` × (part size in px at the bin floor) on each
counted dot, each kernel summing to its weight, so the density integrates to the count.

`mujoco.Renderer` binds one model, and every scene here is a new model, so a worker holds ONE
`OffscreenRenderer`: one EGL context and framebuffer for the process (the expensive part),
with only the model's small render context rebuilt per scene.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import cv2
import mujoco
import numpy as np

import sim_backend  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from cell.app.workers import exit_with_parent
from cell.base.errors import ConfigError
from cell.base.parts import (
    MM,
    PartSpec,
    Primitive,
    VisualMesh,
    hex_outline_radius,
    hex_prism,
    ring_mesh,
    round_outline_radius,
)
from perception.density import RANDOM_SHAPE, SIGMA_PER_SIZE, splat_gaussians
from sim_backend.mjcf_parts import COLLISION_ONLY_GROUP, part_assets, part_body, physical_part_dynamics
from sim_backend.scene import part_frame_extents_m

log = logging.getLogger(__name__)

COUNTED_FRACTION_RAMP = (0.25, 0.75)
"""A part counts 0 when at most 25 % of its own silhouette is visible, 1 from 75 %, linearly between."""
HIDDEN_GEOM_GROUP = 5
DEPTH_UNIT_M = 1e-4
HOLED_FRACTION = 0.5
"""Share of the round and hexagonal random shapes (plates, discs, hex prisms) drawn with a hole."""
RANDOM_FAMILIES = ("box", "cylinder", "capsule", "sphere", "hex", "plate", "L", "cross", "dumbbell", "headed")
"""What `random_shape` draws from, uniformly. `data/density_train` was rendered before "headed"
existed: its scenes come from the first nine (`cell synth density --random-families`)."""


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


def random_shape(
    rng: np.random.Generator, name: str = RANDOM_SHAPE, families: Sequence[str] = RANDOM_FAMILIES
) -> RandomShape:
    """A random generic shape, 5–20 mm, of one of `families`: box, rod/disc, capsule, ball, hex
    prism, flat plate, a 2–3-body compound, or a headed rod.

    None is built from the bolt or washer parameterisations of `cell.base.parts`, so the held-out
    library types stay unseen as part types. The flat plates (discs, squares, hexagons 5–20 % as
    thick as they are long) exist because flat parts lie overlapping like scales, a look no
    thicker shape gives: without them the washer, the library's one flat part, was under-counted
    by a third. Half of the round and hexagonal ones (plates, discs and short tubes, hex prisms)
    have a round through-hole, 30–70 % of their width, drawn as a ring mesh over the solid
    collider as for the library's nuts (`HOLED_FRACTION`): small parts often have a bore, and
    without any thin ring in training the washer was over-counted by 11–33 %.
    The headed rods (a shank with a round or hexagonal head of random width and height) exist
    because a fastener's head sets how much of the floor one part covers at the same bounding box:
    with the M3 screw the only headed part in training, a model under-counted dense piles of the
    held-out M4 bolt and of headed rods alike (docs/density.md, *Headed rods*).
    """
    unknown = sorted(set(families) - set(RANDOM_FAMILIES))
    if unknown or not families:
        choices = ", ".join(RANDOM_FAMILIES)
        raise ValueError(f"random shape families {unknown or '(none)'}: choose from {choices}")
    size = rng.uniform(5.0, 20.0) * MM
    family = str(rng.choice(list(families)))
    prims: list[Primitive]
    # A round or hexagonal prism may get a hole: (outline radius at an angle, apothem, height).
    holeable: tuple[Callable[[float], float], float, float] | None = None
    if family == "plate":
        half_t = max(size / 2 * rng.uniform(0.05, 0.2), 0.4 * MM)  # thinner ones tunnel
        outline = rng.integers(3)
        if outline == 0:
            prims = [Primitive("cylinder", (size / 2, half_t))]
            holeable = (round_outline_radius(size / 2), size / 2, 2 * half_t)
        elif outline == 1:
            prims = [Primitive("box", (size / 2, size / 2 * rng.uniform(0.5, 1.0), half_t))]
        else:
            af = size * math.sqrt(3.0) / 2
            prims = [hex_prism(af, 2 * half_t)]
            holeable = (hex_outline_radius(af), af / 2, 2 * half_t)
    elif family == "box":
        a = size / 2
        prims = [Primitive("box", (a, a * rng.uniform(0.25, 1.0), a * rng.uniform(0.15, 0.8)))]
    elif family == "cylinder":
        if rng.random() < 0.5:  # rod
            prims = [Primitive("cylinder", (size / 2 * rng.uniform(0.15, 0.5), size / 2))]
        else:  # disc or short tube
            half_h = size / 2 * rng.uniform(0.25, 0.9)
            prims = [Primitive("cylinder", (size / 2, half_h))]
            holeable = (round_outline_radius(size / 2), size / 2, 2 * half_h)
    elif family == "capsule":
        r = size / 2 * rng.uniform(0.15, 0.45)
        prims = [Primitive("capsule", (r, size / 2 - r))]
    elif family == "sphere":
        size = min(size, 12 * MM)
        prims = [Primitive("sphere", (size / 2,))]
    elif family == "hex":
        af = size * math.sqrt(3.0) / 2
        height = af * rng.uniform(0.2, 1.2)
        prims = [hex_prism(af, height)]
        holeable = (hex_outline_radius(af), af / 2, height)
    elif family == "L":
        t = size * rng.uniform(0.12, 0.3) / 2
        a = size / 2
        b = a * rng.uniform(0.4, 1.0)
        prims = [
            Primitive("box", (a, t, t), (0.0, 0.0, 0.0)),
            Primitive("box", (t, b, t), (a - t, b - t, 0.0)),
        ]
    elif family == "cross":
        t = size * rng.uniform(0.1, 0.25) / 2
        a = size / 2
        prims = [Primitive("box", (a, t, t)), Primitive("box", (t, a * rng.uniform(0.4, 1.0), t))]
    elif family == "headed":  # a shank under a round or hexagonal head, along z
        head_w = size * rng.uniform(0.3, 0.7)
        head_h = min(head_w * rng.uniform(0.25, 0.7), 0.4 * size)
        shank_r = head_w / 2 * rng.uniform(0.35, 0.75)
        z_head = size / 2 - head_h / 2
        shank = Primitive("cylinder", (shank_r, (size - head_h) / 2), (0.0, 0.0, -head_h / 2))
        if rng.random() < 0.5:
            head = Primitive("cylinder", (head_w / 2, head_h / 2), (0.0, 0.0, z_head))
        else:
            head = hex_prism(head_w, head_h, z_head)
        prims = [head, shank]
    else:  # dumbbell: a capsule rod with a square plate at one or both ends
        r_rod = size * rng.uniform(0.08, 0.18)
        a_end = r_rod * rng.uniform(1.5, 2.8)
        h_end = size * rng.uniform(0.08, 0.2) / 2
        half = size / 2 - h_end
        prims = [Primitive("capsule", (r_rod, max(half - r_rod, r_rod)))]
        ends = (1.0, -1.0) if rng.random() < 0.5 else (1.0,)
        prims += [Primitive("box", (a_end, a_end, h_end), (0.0, 0.0, s * half)) for s in ends]
    visuals: tuple[VisualMesh, ...] = ()
    if holeable is not None and rng.random() < HOLED_FRACTION:
        outline_at, apothem, height = holeable
        visuals = (ring_mesh(outline_at, apothem * rng.uniform(0.3, 0.7), height),)
        family = f"{family}_holed"
    shape = RandomShape(name=name, family=family, prims=tuple(prims), mass_kg=0.0, visuals=visuals)
    e = shape.extents_m
    mass = float(np.prod(e)) * 0.5 * rng.uniform(2700.0, 8000.0)
    return dataclasses.replace(shape, mass_kg=max(mass, 2e-4))


@dataclass(frozen=True)
class NominalCell:
    """The cell's bin and bin camera, around which scenes are randomised (from config/cell.yaml)."""

    bin_inner_size_m: tuple[float, float] = (0.13, 0.10)
    bin_wall_height_m: float = 0.06
    camera_height_m: float = 0.36
    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 320.0
    cy: float = 240.0


@dataclass(frozen=True)
class SynthSettings:
    """What `generate` renders. `parts` are library names; `random_fraction` of scenes use random shapes."""

    parts: tuple[str, ...]
    random_fraction: float = 0.4
    random_families: tuple[str, ...] = RANDOM_FAMILIES
    count_range: tuple[int, int] = (100, 300)
    nominal: NominalCell = field(default_factory=NominalCell)
    settle_s: float = 1.0
    frozen_fraction: float = 0.0
    """Share of scenes settled with `mjcf_parts`' heavy part damping instead of physical values
    (`use_physical_part_dynamics`): parts freeze mid-fall, leaning and on edge, as in the sim cell's
    bin. Not for training; a count calibration fit on both kinds of pile holds on both."""


def use_physical_part_dynamics(model: mujoco.MjModel, data: mujoco.MjData, body_ids: np.ndarray) -> None:
    """Give the parts' free joints physical damping and armature, as the sim cell's trays do.

    `mjcf_parts` writes heavy values (they stand in for soft fingers in the cell's bin), with which
    a tipping part freezes mid-fall: 80 % of dropped washers ended up on edge or leaning, a pile no
    real bin shows. With `mjcf_parts.physical_part_dynamics` (and the compiler's derived constants
    recomputed) 61–65 % lie flat and layered.
    """
    from cell.base.config import SimPhysics

    damping, armature = physical_part_dynamics(
        model.body_inertia[body_ids], SimPhysics().part_rotation_damping_tau_s
    )
    dofs = model.body_dofadr[body_ids][:, None] + np.arange(6)
    model.dof_damping[dofs] = damping[:, None]
    model.dof_armature[dofs] = armature[:, None]
    mujoco.mj_setConst(model, data)


def scene_seed(seed: int, index: int) -> int:
    h = hashlib.sha256(f"{seed}:{index}".encode()).digest()
    return int.from_bytes(h[:8], "little")


def look_at_t_base_cam(eye_m: np.ndarray, target_m: np.ndarray, roll_rad: float) -> np.ndarray:
    """4×4 OpenCV optical frame (z forward, y down) at `eye_m` looking at `target_m`, rolled about z."""
    z = target_m - eye_m
    z = z / np.linalg.norm(z)
    ref = np.array([1.0, 0.0, 0.0])
    x0 = ref - z * (ref @ z)
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(z, x0)
    x = math.cos(roll_rad) * x0 + math.sin(roll_rad) * y0
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye_m
    return t


def _fmt(v: Iterable[float]) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _rgb(rng: np.random.Generator, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    return rng.uniform(lo, hi, size=3)


def build_scene_xml(
    spec: PartSpec | RandomShape, count: int, rng: np.random.Generator, nominal: NominalCell
) -> tuple[str, dict]:
    """MJCF of one randomised scene, and its parameters (bin, camera, lights) for the manifest."""
    bx = nominal.bin_inner_size_m[0] * rng.uniform(0.85, 1.15)
    by = nominal.bin_inner_size_m[1] * rng.uniform(0.85, 1.15)
    wall_h = nominal.bin_wall_height_m * rng.uniform(0.8, 1.2)
    wall_t = 0.005
    cam_h = nominal.camera_height_m * rng.uniform(0.85, 1.15)
    eye = np.array([rng.uniform(-0.012, 0.012), rng.uniform(-0.012, 0.012), cam_h])
    target = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    roll = math.pi / 2 + rng.uniform(-0.35, 0.35) + (math.pi if rng.random() < 0.5 else 0.0)
    t_base_cam = look_at_t_base_cam(eye, target, roll)
    fovy_deg = math.degrees(2 * math.atan(nominal.height / 2 / nominal.fy))

    jitter = rng.uniform(-0.08, 0.08, size=3)
    base_rgb = np.clip(np.array(spec.rgba[:3]) * rng.uniform(0.7, 1.15) + jitter, 0.05, 1.0)
    if rng.random() < 0.15:  # painted / plastic parts
        base_rgb = _rgb(rng, 0.1, 0.95)
    metallic = float(rng.uniform(0.2, 1.0))
    if isinstance(spec, PartSpec):
        shown = spec.model_copy(update={"rgba": (*base_rgb, 1.0), "metallic": metallic})
    else:
        shown = dataclasses.replace(spec, rgba=(*base_rgb, 1.0), metallic=metallic)

    bg_builtin = str(rng.choice(["checker", "gradient", "flat"]))
    bin_rgb = _rgb(rng, 0.05, 0.95)
    floor_rgb = np.clip(bin_rgb * rng.uniform(0.6, 1.3) + rng.uniform(-0.1, 0.1, 3), 0, 1)
    lights = []
    for k in range(int(rng.integers(1, 4))):
        pos = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.25, 0.7)])
        direction = -pos + rng.uniform(-0.05, 0.05, 3)
        lights.append(
            f'<light name="l{k}" pos="{_fmt(pos)}" dir="{_fmt(direction)}" '
            f'directional="{"true" if rng.random() < 0.3 else "false"}" '
            f'diffuse="{_fmt(_rgb(rng, 0.25, 0.8))}" specular="{_fmt(_rgb(rng, 0.1, 0.5))}" '
            f'castshadow="{"true" if rng.random() < 0.6 else "false"}"/>'
        )
    head_amb = rng.uniform(0.05, 0.35)
    head_dif = rng.uniform(0.1, 0.5)

    # Spawn at random xy in a rising column (rejecting overlaps with the parts just below) so the
    # settled pile has no grid pattern; tall invisible walls (group 3) keep the column in the bin.
    spacing = spec.size_m * 1.08
    per_layer = max(1, int((bx - 0.004) // spacing) * int((by - 0.004) // spacing))
    dz = spacing / per_layer
    half_x, half_y = max(bx / 2 - spacing / 2, 0.001), max(by / 2 - spacing / 2, 0.001)
    placed = np.zeros((count, 3))
    bodies = []
    for i in range(count):
        z = spec.size_m * 0.6 + i * dz
        recent = placed[max(0, i - 2 * per_layer) : i]
        for _ in range(40):
            p = np.array([rng.uniform(-half_x, half_x), rng.uniform(-half_y, half_y), z])
            if not len(recent) or np.min(np.linalg.norm(recent - p, axis=1)) >= spacing:
                break
        placed[i] = p
        bodies.append(part_body(shown, f"p{i}", p, _random_quat(rng)))
    top_z = float(placed[:, 2].max()) + spacing + 0.02

    hx, hy = bx / 2 + wall_t / 2, by / 2 + wall_t / 2
    walls = []
    for k, (pos, size) in enumerate(
        [
            ((hx, 0.0), (wall_t / 2, by / 2 + wall_t)),
            ((-hx, 0.0), (wall_t / 2, by / 2 + wall_t)),
            ((0.0, hy), (bx / 2 + wall_t, wall_t / 2)),
            ((0.0, -hy), (bx / 2 + wall_t, wall_t / 2)),
        ]
    ):
        walls.append(
            f'<geom name="wall{k}" type="box" pos="{pos[0]:.5g} {pos[1]:.5g} {wall_h / 2:.5g}" '
            f'size="{size[0]:.5g} {size[1]:.5g} {wall_h / 2:.5g}" material="bin_mat"/>'
        )
        if top_z > wall_h:
            ext = (top_z - wall_h) / 2
            walls.append(
                f'<geom name="wall{k}_ext" type="box" pos="{pos[0]:.5g} {pos[1]:.5g} {wall_h + ext:.5g}" '
                f'size="{size[0]:.5g} {size[1]:.5g} {ext:.5g}" group="{COLLISION_ONLY_GROUP}"'
                ' rgba="0 0 0 0"/>'
            )

    x_cv, y_cv = t_base_cam[:3, 0], t_base_cam[:3, 1]
    xml = f"""
<mujoco model="synth_density">
  <compiler angle="radian"/>
  <option timestep="0.004" solver="PGS" iterations="10" sleep_tolerance="0.05">
    <flag sleep="enable"/>
  </option>
  <statistic extent="1" center="0 0 0"/>
  <visual>
    <global offwidth="{nominal.width}" offheight="{nominal.height}"/>
    <map znear="0.02" zfar="5"/>
    <headlight ambient="{head_amb:.3g} {head_amb:.3g} {head_amb:.3g}"
               diffuse="{head_dif:.3g} {head_dif:.3g} {head_dif:.3g}" specular="0.1 0.1 0.1"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <geom condim="3" friction="0.4 0.005 0.0001"/>
    <default class="part"/>
  </default>
  <asset>
    <texture name="bg_tex" type="2d" builtin="{bg_builtin}" rgb1="{_fmt(_rgb(rng))}" rgb2="{_fmt(_rgb(rng))}"
             width="256" height="256" mark="random" random="{rng.uniform(0, 0.05):.3g}"
             markrgb="{_fmt(_rgb(rng))}"/>
    <material name="bg_mat" texture="bg_tex" texrepeat="{rng.uniform(2, 12):.3g} {rng.uniform(2, 12):.3g}"
              specular="{rng.uniform(0, 0.4):.3g}"/>
    <material name="bin_mat" rgba="{_fmt(bin_rgb)} 1" specular="{rng.uniform(0, 0.6):.3g}"
              shininess="{rng.uniform(0.1, 0.8):.3g}"/>
    <material name="floor_mat" rgba="{_fmt(floor_rgb)} 1" specular="{rng.uniform(0, 0.5):.3g}"
              shininess="{rng.uniform(0.1, 0.8):.3g}"/>
    {part_assets(shown)}
  </asset>
  <worldbody>
    {"".join(lights)}
    <geom name="background" type="plane" pos="0 0 -{rng.uniform(0.0, 0.05):.4g}" size="1 1 0.01"
          material="bg_mat" contype="0" conaffinity="0"/>
    <geom name="bin_floor" type="box" pos="0 0 -0.025"
          size="{bx / 2 + wall_t:.5g} {by / 2 + wall_t:.5g} 0.025" material="floor_mat"/>
    {"".join(walls)}
    <camera name="cam" pos="{_fmt(t_base_cam[:3, 3])}" xyaxes="{_fmt(x_cv)} {_fmt(-y_cv)}"
            fovy="{fovy_deg:.6g}"/>
    {"".join(bodies)}
  </worldbody>
</mujoco>"""
    params = {
        "bin_inner_size_m": [bx, by],
        "bin_wall_height_m": wall_h,
        "floor_center_m": [0.0, 0.0, 0.0],
        "t_base_cam": t_base_cam.tolist(),
        "lights": len(lights),
        "background": bg_builtin,
        "metallic": metallic,
    }
    return xml, params


class OffscreenRenderer:
    """One EGL context + offscreen framebuffer per process, reused for every scene's model."""

    def __init__(self, width: int, height: int) -> None:
        from mujoco.rendering.classic import gl_context

        self.width, self.height = width, height
        self._gl = gl_context.GLContext(width, height)
        self._gl.make_current()
        self._ctx: mujoco.MjrContext | None = None
        self._model: mujoco.MjModel | None = None
        self._scene: mujoco.MjvScene | None = None
        self._option = mujoco.MjvOption()
        self._option.geomgroup[COLLISION_ONLY_GROUP] = 0
        self._rect = mujoco.MjrRect(0, 0, width, height)

    def bind(self, model: mujoco.MjModel) -> None:
        self._gl.make_current()
        if self._ctx is not None:
            self._ctx.free()
        self._model = model
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, model.ngeom + 100))
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR

    def render(self, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB uint8 H×W×3, depth float32 metres H×W, geom id int32 H×W (-1 = none)."""
        assert self._model is not None and self._scene is not None and self._ctx is not None
        model = self._model
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        mujoco.mjv_updateScene(model, data, self._option, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        h, w = self.height, self.width
        rgb = np.empty((h, w, 3), np.uint8)
        depth_raw = np.empty((h, w), np.float32)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(rgb, depth_raw, self._rect, self._ctx)

        extent = model.stat.extent
        near, far = model.vis.map.znear * extent, model.vis.map.zfar * extent
        c = -0.5 * (-(far + near) / (far - near)) - 0.5
        d = -0.5 * (-(2 * far * near) / (far - near))
        depth = (d / (depth_raw.astype(np.float64) + c)).astype(np.float32)
        depth[depth_raw >= 1.0] = 0.0

        geom_id = self._segmentation()
        return np.flipud(rgb).copy(), np.flipud(depth).copy(), geom_id

    def _segmentation(self) -> np.ndarray:
        """Geom id per pixel (-1 = none) of the scene as last updated, top row first."""
        assert self._scene is not None and self._ctx is not None
        h, w = self.height, self.width
        flags = self._scene.flags.copy()
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        seg_rgb = np.empty((h, w, 3), np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(seg_rgb, None, self._rect, self._ctx)
        np.copyto(self._scene.flags, flags)
        s = seg_rgb.astype(np.uint32)
        segimage = s[..., 0] + s[..., 1] * 256 + s[..., 2] * 65536
        lut = np.full(self._scene.ngeom + 2, -1, np.int32)
        for g in self._scene.geoms[: self._scene.ngeom]:
            if g.segid != -1 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return np.flipud(lut[np.minimum(segimage, len(lut) - 1)]).copy()

    def segmentation_of_geoms(self, data: mujoco.MjData, camera: str, shown: np.ndarray) -> np.ndarray:
        """Geom id per pixel when only the geoms where `shown` (bool per geom) are drawn."""
        assert self._model is not None and self._scene is not None
        model = self._model
        groups = model.geom_group.copy()
        # a part's collision-only geoms stay hidden: its visual meshes stand for it
        model.geom_group[:] = np.where(shown & (groups != COLLISION_ONLY_GROUP), 0, HIDDEN_GEOM_GROUP)
        option = mujoco.MjvOption()
        option.geomgroup[:] = 1
        option.geomgroup[HIDDEN_GEOM_GROUP] = 0
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        try:
            mujoco.mjv_updateScene(model, data, option, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            return self._segmentation()
        finally:
            model.geom_group[:] = groups


def silhouette_px(
    renderer: OffscreenRenderer,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    body_ids: np.ndarray,
    uv: np.ndarray,
    radius_px: np.ndarray,
) -> np.ndarray:
    """Each part's unoccluded silhouette in pixels (inside the frame): what the camera would see of it alone.

    Parts are drawn alone in batches whose image discs (`radius_px` around `uv`) do not overlap,
    one segmentation render per batch; a 300-part pile needs ~10–30 renders.
    """
    n = len(body_ids)
    batches: list[list[int]] = []
    for i in range(n):
        for batch in batches:
            d = np.hypot(*(uv[batch] - uv[i]).T)
            if np.all(d > radius_px[batch] + radius_px[i]):
                batch.append(i)
                break
        else:
            batches.append([i])
    full_px = np.zeros(n, np.int64)
    for batch in batches:
        shown = np.isin(model.geom_bodyid, body_ids[batch])
        geom_id = renderer.segmentation_of_geoms(data, camera, shown)
        body = model.geom_bodyid[geom_id[geom_id >= 0]]
        full_px[batch] = np.bincount(body, minlength=model.nbody)[body_ids[batch]]
    return full_px


def part_px_at_floor(
    size_m: float, fx: float, t_base_cam: np.ndarray, floor_center_m: Sequence[float]
) -> float:
    """The part's size in pixels when lying at the container floor's centre."""
    p = np.asarray(floor_center_m, float) - t_base_cam[:3, 3]
    depth = float(p @ t_base_cam[:3, 2])
    return size_m * fx / depth


def counted_weight(visible_px: np.ndarray, silhouette_px: np.ndarray) -> np.ndarray:
    """How much each part counts (0–1): a ramp over the visible fraction of its own silhouette.

    The fraction is the same measure for every shape, so a part type the network never saw is
    counted by the same rule (a threshold on pixels relative to w², the first rule, counted a washer
    from 57 % of it visible but a pin from 8 %). The ramp (`COUNTED_FRACTION_RAMP`) instead of a
    hard threshold keeps the label a smooth function of the image: a part half hidden counts ½.
    """
    lo, hi = COUNTED_FRACTION_RAMP
    fraction = np.asarray(visible_px, float) / np.maximum(np.asarray(silhouette_px, float), 1.0)
    return np.clip((fraction - lo) / (hi - lo), 0.0, 1.0)


def gt_density(
    dots_uv: np.ndarray, shape_hw: tuple[int, int], size_px: float, weights: np.ndarray | None = None
) -> np.ndarray:
    """The ground-truth density of `dots_uv` for parts `size_px` wide: σ = SIGMA_PER_SIZE × size_px."""
    return splat_gaussians(dots_uv, shape_hw, SIGMA_PER_SIZE * size_px, weights)


class SceneWriter:
    """Renders and writes scenes in one process, holding its one `OffscreenRenderer`."""

    def __init__(self, out_dir: Path, settings: SynthSettings, library: dict[str, PartSpec]) -> None:
        self.out_dir = out_dir
        self.settings = settings
        self.library = library
        self.renderer = OffscreenRenderer(settings.nominal.width, settings.nominal.height)

    def write(self, index: int, seed: int) -> dict:
        st = self.settings
        rng = np.random.default_rng(scene_seed(seed, index))
        if st.random_fraction <= 0.0 and st.parts:  # an evaluation set: balanced over the parts
            part_name = st.parts[index % len(st.parts)]
            spec = self.library[part_name]
            family = spec.dimensions_mm.shape
        elif not st.parts or rng.random() < st.random_fraction:
            spec: PartSpec | RandomShape = random_shape(rng, families=st.random_families)
            part_name, family = RANDOM_SHAPE, spec.family  # type: ignore[union-attr]
        else:
            part_name = str(rng.choice(list(st.parts)))
            spec = self.library[part_name]
            family = spec.dimensions_mm.shape
        count = int(rng.integers(st.count_range[0], st.count_range[1] + 1))
        xml, params = build_scene_xml(spec, count, rng, st.nominal)
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        body_ids = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"p{i}") for i in range(count)]
        )
        # its own stream, so a folder without frozen piles renders as before
        frozen = st.frozen_fraction > 0 and np.random.default_rng([scene_seed(seed, index), 1]).random() < (
            st.frozen_fraction
        )
        if not frozen:
            use_physical_part_dynamics(model, data, body_ids)
        # PGS at 4 ms with a loose sleep tolerance: only plausible resting poses are needed here
        # (not grasp physics), and it settles a 300-part drop ~5× faster than CG/Newton at 2 ms.
        for step in range(int(st.settle_s / model.opt.timestep)):
            mujoco.mj_step(model, data)
            if step % 10 == 9 and data.nbody_awake <= 1:
                break

        self.renderer.bind(model)
        rgb, depth, geom_id = self.renderer.render(data, "cam")
        nom = st.nominal
        t_base_cam = np.array(params["t_base_cam"])
        centres = data.xpos[body_ids]
        t_cam_base = np.linalg.inv(t_base_cam)
        cam = centres @ t_cam_base[:3, :3].T + t_cam_base[:3, 3]
        uv = np.stack([nom.fx * cam[:, 0] / cam[:, 2] + nom.cx, nom.fy * cam[:, 1] / cam[:, 2] + nom.cy], 1)

        body_of_pixel = np.where(geom_id >= 0, model.geom_bodyid[np.maximum(geom_id, 0)], -1)
        px_per_body = np.bincount(body_of_pixel[body_of_pixel >= 0].ravel(), minlength=model.nbody)
        visible_px = px_per_body[body_ids]
        size_px_at_depth = spec.size_m * nom.fx / np.maximum(cam[:, 2], 1e-3)
        silhouette = silhouette_px(self.renderer, model, data, "cam", body_ids, uv, size_px_at_depth)
        weight = counted_weight(visible_px, silhouette)
        visible = weight > 0.0
        in_bin = (
            (np.abs(centres[:, 0]) < params["bin_inner_size_m"][0] / 2 + 0.003)
            & (np.abs(centres[:, 1]) < params["bin_inner_size_m"][1] / 2 + 0.003)
            & (centres[:, 2] > -0.01)
        )

        size_px = part_px_at_floor(spec.size_m, nom.fx, t_base_cam, params["floor_center_m"])
        density = gt_density(uv[visible], (nom.height, nom.width), size_px, weight[visible])

        stem = f"scene_{index:05d}"
        cv2.imwrite(str(self.out_dir / f"{stem}_rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        depth_u16 = np.clip(np.round(depth / DEPTH_UNIT_M), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(self.out_dir / f"{stem}_depth.png"), depth_u16)
        np.savez_compressed(
            self.out_dir / f"{stem}.npz",
            dots_uv=uv.astype(np.float32),
            visible=visible,
            weight=weight.astype(np.float32),
            visible_px=visible_px.astype(np.int32),
            silhouette_px=silhouette.astype(np.int32),
            in_bin=in_bin,
            density=density.astype(np.float32),
        )
        record = {
            "index": index,
            "stem": stem,
            "part": part_name,
            "family": family,
            "size_m": spec.size_m,
            "extents_m": [float(x) for x in spec.extents_m],
            "count_total": count,
            "count_in_bin": int(in_bin.sum()),
            "count_visible": float(weight.sum()),
            "pile": "frozen" if frozen else "settled",
            "part_px_at_floor": size_px,
            "sigma_px": SIGMA_PER_SIZE * size_px,
            "intrinsics": {
                "width": nom.width,
                "height": nom.height,
                "fx": nom.fx,
                "fy": nom.fy,
                "cx": nom.cx,
                "cy": nom.cy,
            },
            **params,
        }
        tmp = self.out_dir / f"{stem}.json.tmp"
        tmp.write_text(json.dumps(record))
        tmp.replace(self.out_dir / f"{stem}.json")
        return record


_worker: SceneWriter | None = None


def _init_worker(out_dir: str, settings: SynthSettings, library: dict[str, PartSpec]) -> None:
    global _worker
    exit_with_parent()
    _worker = SceneWriter(Path(out_dir), settings, library)


def _work(args: tuple[int, int]) -> dict:
    assert _worker is not None
    return _worker.write(*args)


def generate(
    out_dir: Path,
    scenes: int,
    seed: int,
    settings: SynthSettings,
    library: dict[str, PartSpec],
    *,
    workers: int = 2,
    progress: Callable[[int], None] | None = None,
) -> list[dict]:
    """Render scenes 0…`scenes`-1 into `out_dir` (skipping those already written); write the manifest.

    Args:
        progress: called with the number of scenes finished since the last call (e.g. a bar's update).

    Returns:
        every scene record, in index order.
    """
    _check_same_settings(out_dir, seed, settings)
    todo = [i for i in range(scenes) if not (out_dir / f"scene_{i:05d}.json").exists()]
    if progress is not None and scenes - len(todo):
        progress(scenes - len(todo))
    workers = max(1, min(workers, 2, len(todo)))
    if todo:
        if workers == 1:
            writer = SceneWriter(out_dir, settings, library)
            for i in todo:
                writer.write(i, seed)
                if progress is not None:
                    progress(1)
        else:
            ctx = get_context("spawn")
            with ProcessPoolExecutor(
                max_workers=workers,
                mp_context=ctx,
                initializer=_init_worker,
                initargs=(str(out_dir), settings, library),
            ) as pool:
                for _ in pool.map(_work, [(i, seed) for i in todo]):
                    if progress is not None:
                        progress(1)
    records = [json.loads((out_dir / f"scene_{i:05d}.json").read_text()) for i in range(scenes)]
    manifest = {
        "generator": "sim_backend.synth_density",
        **_generator_record(seed, settings),
        "scenes": scenes,
        "sigma_per_size": SIGMA_PER_SIZE,
        "counted_fraction_ramp": list(COUNTED_FRACTION_RAMP),
        "depth_unit_m": DEPTH_UNIT_M,
        "records": records,
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=1))
    log.info("wrote %d scenes to %s", scenes, out_dir)
    return records


def _generator_record(seed: int, settings: SynthSettings) -> dict:
    """What decides a folder's scenes besides their index (as JSON would read it back)."""
    record = {
        "seed": seed,
        "parts": list(settings.parts),
        "random_fraction": settings.random_fraction,
        "random_families": list(settings.random_families),
        "count_range": list(settings.count_range),
        "nominal": dataclasses.asdict(settings.nominal),
        "settle_s": settings.settle_s,
        "frozen_fraction": settings.frozen_fraction,
    }
    return json.loads(json.dumps(record))


def _check_same_settings(out_dir: Path, seed: int, settings: SynthSettings) -> None:
    """A resumed (or extended) folder must be rendered with the settings it was started with.

    The settings go to `generator.json` before the first scene, so an interrupted run is checked
    too; a folder from before that file existed is checked against its manifest.

    Raises:
        ConfigError: naming the settings that differ.
    """
    new = _generator_record(seed, settings)
    path = out_dir / "generator.json"
    if path.exists():
        old = json.loads(path.read_text())
    elif (out_dir / "manifest.json").exists():
        manifest = json.loads((out_dir / "manifest.json").read_text())
        old = {k: manifest[k] for k in new if k in manifest}
    else:
        old = {}
    if old:
        old.setdefault("frozen_fraction", 0.0)  # folders from before the option have none
    differ = sorted(k for k in old if old[k] != new.get(k))
    if differ:
        was = ", ".join(f"{k} {old[k]} (now {new[k]})" for k in differ)
        raise ConfigError(
            f"{out_dir} holds scenes rendered with other settings: {was}. Render into a new folder,"
            " or repeat the options the folder was made with"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(new, indent=1))


def manifest_hash(manifest_path: Path) -> str:
    return hashlib.sha256(manifest_path.read_bytes()).hexdigest()[:16]
