"""One randomised synthetic bin scene as MJCF: a bin, a camera, lights and a pile of one part type.

The density model is trained on scenes built independently of the cell's sim world, randomised
around the cell's bin and bin camera (`NominalCell`) so that the network sees many bins, colours,
lights and viewpoints: a bin with random size, colour and wall height on a random background,
1–3 random lights, a camera with a jittered pose around the nominal one, and N copies of one part
(a library part or a `random_shapes.RandomShape`) spawned in a rising column and settled by
physics (`settle_pile`). Every random number is drawn from the scene's generator in a fixed
order, so a seed names one scene. `build_scene_xml` also returns the scene's parameters (bin,
camera, lights) for the scene's metadata.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass

import mujoco
import numpy as np

from cell.base.parts import PartSpec
from sim_backend.mjcf_parts import COLLISION_ONLY_GROUP, part_assets, part_body, physical_part_dynamics
from sim_backend.random_shapes import RandomShape

WALL_THICKNESS_M = 0.005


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
class _BinAndCamera:
    """The drawn bin (inner size, wall height) and camera (pose, vertical field of view)."""

    bx: float
    by: float
    wall_h: float
    t_base_cam: np.ndarray
    fovy_deg: float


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


def _draw_bin_and_camera(rng: np.random.Generator, nominal: NominalCell) -> _BinAndCamera:
    """The bin's size and wall height, and a camera looking down at it from a jittered pose."""
    bx = nominal.bin_inner_size_m[0] * rng.uniform(0.85, 1.15)
    by = nominal.bin_inner_size_m[1] * rng.uniform(0.85, 1.15)
    wall_h = nominal.bin_wall_height_m * rng.uniform(0.8, 1.2)
    cam_h = nominal.camera_height_m * rng.uniform(0.85, 1.15)
    eye = np.array([rng.uniform(-0.012, 0.012), rng.uniform(-0.012, 0.012), cam_h])
    target = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    roll = math.pi / 2 + rng.uniform(-0.35, 0.35) + (math.pi if rng.random() < 0.5 else 0.0)
    fovy_deg = math.degrees(2 * math.atan(nominal.height / 2 / nominal.fy))
    return _BinAndCamera(bx, by, wall_h, look_at_t_base_cam(eye, target, roll), fovy_deg)


def _draw_part_look(
    spec: PartSpec | RandomShape, rng: np.random.Generator
) -> tuple[PartSpec | RandomShape, float]:
    """The part as drawn in this scene (its colour jittered, sometimes painted) and its metallic."""
    jitter = rng.uniform(-0.08, 0.08, size=3)
    base_rgb = np.clip(np.array(spec.rgba[:3]) * rng.uniform(0.7, 1.15) + jitter, 0.05, 1.0)
    if rng.random() < 0.15:  # painted / plastic parts
        base_rgb = _rgb(rng, 0.1, 0.95)
    metallic = float(rng.uniform(0.2, 1.0))
    if isinstance(spec, PartSpec):
        return spec.model_copy(update={"rgba": (*base_rgb, 1.0), "metallic": metallic}), metallic
    return dataclasses.replace(spec, rgba=(*base_rgb, 1.0), metallic=metallic), metallic


def _draw_lights(rng: np.random.Generator) -> list[str]:
    """1–3 lights above the bin, each pointing roughly at it."""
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
    return lights


def _drop_column(
    shown: PartSpec | RandomShape, size_m: float, count: int, rng: np.random.Generator, bx: float, by: float
) -> tuple[list[str], float]:
    """The parts' bodies spawned at random xy in a rising column, and the column's top height.

    Each spawn point rejects overlaps with the parts just below it, so the settled pile shows no
    grid pattern; the bin's invisible wall extensions (`_walls`) keep the column in the bin."""
    spacing = size_m * 1.08
    per_layer = max(1, int((bx - 0.004) // spacing) * int((by - 0.004) // spacing))
    dz = spacing / per_layer
    half_x, half_y = max(bx / 2 - spacing / 2, 0.001), max(by / 2 - spacing / 2, 0.001)
    placed = np.zeros((count, 3))
    bodies = []
    for i in range(count):
        z = size_m * 0.6 + i * dz
        recent = placed[max(0, i - 2 * per_layer) : i]
        for _ in range(40):
            p = np.array([rng.uniform(-half_x, half_x), rng.uniform(-half_y, half_y), z])
            if not len(recent) or np.min(np.linalg.norm(recent - p, axis=1)) >= spacing:
                break
        placed[i] = p
        bodies.append(part_body(shown, f"p{i}", p, _random_quat(rng)))
    return bodies, float(placed[:, 2].max()) + spacing + 0.02


def _walls(geo: _BinAndCamera, top_z: float) -> list[str]:
    """The bin's four walls, each extended by a collision-only box up to `top_z`."""
    bx, by, wall_h, wall_t = geo.bx, geo.by, geo.wall_h, WALL_THICKNESS_M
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
    return walls


def _draw_assets(
    rng: np.random.Generator,
    bg_builtin: str,
    bin_rgb: np.ndarray,
    floor_rgb: np.ndarray,
    shown: PartSpec | RandomShape,
) -> str:
    """The `<asset>` block: background texture and material, bin and floor materials, the part's assets."""
    return f"""  <asset>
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
  </asset>"""


def build_scene_xml(
    spec: PartSpec | RandomShape, count: int, rng: np.random.Generator, nominal: NominalCell
) -> tuple[str, dict]:
    """MJCF of one randomised scene, and its parameters (bin, camera, lights) for the manifest."""
    geo = _draw_bin_and_camera(rng, nominal)
    shown, metallic = _draw_part_look(spec, rng)
    bg_builtin = str(rng.choice(["checker", "gradient", "flat"]))
    bin_rgb = _rgb(rng, 0.05, 0.95)
    floor_rgb = np.clip(bin_rgb * rng.uniform(0.6, 1.3) + rng.uniform(-0.1, 0.1, 3), 0, 1)
    lights = _draw_lights(rng)
    head_amb = rng.uniform(0.05, 0.35)
    head_dif = rng.uniform(0.1, 0.5)
    bodies, top_z = _drop_column(shown, spec.size_m, count, rng, geo.bx, geo.by)
    walls = _walls(geo, top_z)
    assets = _draw_assets(rng, bg_builtin, bin_rgb, floor_rgb, shown)
    background_z = rng.uniform(0.0, 0.05)
    wall_t = WALL_THICKNESS_M
    t_base_cam = geo.t_base_cam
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
{assets}
  <worldbody>
    {"".join(lights)}
    <geom name="background" type="plane" pos="0 0 -{background_z:.4g}" size="1 1 0.01"
          material="bg_mat" contype="0" conaffinity="0"/>
    <geom name="bin_floor" type="box" pos="0 0 -0.025"
          size="{geo.bx / 2 + wall_t:.5g} {geo.by / 2 + wall_t:.5g} 0.025" material="floor_mat"/>
    {"".join(walls)}
    <camera name="cam" pos="{_fmt(t_base_cam[:3, 3])}" xyaxes="{_fmt(x_cv)} {_fmt(-y_cv)}"
            fovy="{geo.fovy_deg:.6g}"/>
    {"".join(bodies)}
  </worldbody>
</mujoco>"""
    params = {
        "bin_inner_size_m": [geo.bx, geo.by],
        "bin_wall_height_m": geo.wall_h,
        "floor_center_m": [0.0, 0.0, 0.0],
        "t_base_cam": t_base_cam.tolist(),
        "lights": len(lights),
        "background": bg_builtin,
        "metallic": metallic,
    }
    return xml, params


def use_physical_part_dynamics(model: mujoco.MjModel, data: mujoco.MjData, body_ids: np.ndarray) -> None:
    """Give the parts' free joints physical damping and armature, as the sim cell's trays do.

    `mjcf_parts` writes heavy values (they stand in for soft fingers in the cell's bin), with which
    a tipping part freezes mid-fall: most dropped washers end up on edge or leaning, a pile no real
    bin shows. With `mjcf_parts.physical_part_dynamics` (and the compiler's derived constants
    recomputed) most lie flat and layered.
    """
    from cell.base.config import SimPhysics

    damping, armature = physical_part_dynamics(
        model.body_inertia[body_ids], SimPhysics().part_rotation_damping_tau_s
    )
    dofs = model.body_dofadr[body_ids][:, None] + np.arange(6)
    model.dof_damping[dofs] = damping[:, None]
    model.dof_armature[dofs] = armature[:, None]
    mujoco.mj_setConst(model, data)


def settle_pile(model: mujoco.MjModel, data: mujoco.MjData, settle_s: float) -> None:
    """Step the dropped parts for up to `settle_s`, stopping early once every part sleeps.

    The scene's options (PGS at 4 ms with a loose sleep tolerance) suffice because only plausible
    resting poses are needed here, not grasp physics, and they settle a large drop several times
    faster than CG or Newton at a 2 ms step."""
    for step in range(int(settle_s / model.opt.timestep)):
        mujoco.mj_step(model, data)
        if step % 10 == 9 and data.nbody_awake <= 1:
            break
