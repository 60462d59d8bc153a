"""Where the named elements of the generated cell MJCF live in the compiled MuJoCo model.

`scene.build_mjcf` names the carriage, its mocap target, the fingers and their actuators, the
cameras and one body per pool part; the world steps and reads the model by index on every
physics step, so it looks every name up once, after compiling, into a `ModelIds`: the body,
joint address, dof address and kinematic tree of each pool part, the pool index of each geom,
and the finger, carriage and camera ids.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_backend.scene import SceneLayout


@dataclass
class ModelIds:
    """Indices into the compiled model (and its data) of what the world drives and reads."""

    carriage_body: int
    mocap: int
    finger_bodies: tuple[int, int]
    finger_geoms: tuple[int, int]
    finger_slide_qpos: tuple[int, int]
    finger_act: tuple[int, int]
    part_bodies: np.ndarray  # pool index -> body id
    part_qpos: np.ndarray  # pool index -> qpos address of the free joint
    part_qvel: np.ndarray
    part_tree: np.ndarray
    geom_part: np.ndarray  # geom id -> pool index, -1 if not a part
    static_geoms: np.ndarray  # bool per geom: belongs to the world body
    cameras: dict[str, int] = field(default_factory=dict)


def lookup_ids(m: mujoco.MjModel, layout: SceneLayout, camera_names: Iterable[str]) -> ModelIds:
    """Every id the world needs, looked up by the names `scene.build_mjcf` gave them."""

    def bid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

    part_bodies = np.array([bid(e.body_name) for e in layout.pool], dtype=int)
    jnt = np.array([m.body_jntadr[b] for b in part_bodies], dtype=int)
    geom_part = np.full(m.ngeom, -1, dtype=int)
    body_to_index = {int(b): k for k, b in enumerate(part_bodies)}
    for g in range(m.ngeom):
        geom_part[g] = body_to_index.get(int(m.geom_bodyid[g]), -1)
    fl, fr = bid("finger_l"), bid("finger_r")
    slide = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}_slide") for s in "lr"]
    act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"finger_{s}_act") for s in "lr"]
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"finger_{s}_pad") for s in "lr"]
    cams = {name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name) for name in camera_names}
    return ModelIds(
        carriage_body=bid("carriage"),
        mocap=int(m.body_mocapid[bid("tcp_target")]),
        finger_bodies=(fl, fr),
        finger_geoms=(geoms[0], geoms[1]),
        finger_slide_qpos=(int(m.jnt_qposadr[slide[0]]), int(m.jnt_qposadr[slide[1]])),
        finger_act=(act[0], act[1]),
        part_bodies=part_bodies,
        part_qpos=np.array([m.jnt_qposadr[j] for j in jnt], dtype=int),
        part_qvel=np.array([m.jnt_dofadr[j] for j in jnt], dtype=int),
        part_tree=np.array([m.body_treeid[b] for b in part_bodies], dtype=int),
        geom_part=geom_part,
        static_geoms=np.asarray(m.geom_bodyid) == 0,
        cameras=cams,
    )
