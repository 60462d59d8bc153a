"""The MuJoCo work cell: one shared world that every sim device drives, stepped lock-step.

`SimWorld.build` generates the MJCF from the cell config (see `scene.py`), drops a settled
pile into the bin and returns the world. Between ticks the clock calls `step_for(dt)`; inside,
every controller (carriage trajectory, pneumatic lag, finger actuators) updates once per
physics step, so a run is deterministic for a seed.

Arm model: a carriage (a free body welded to a mocap target) that executes UR-style moves.
The mocap target follows the commanded path exactly; the weld (solref 4 ms) makes the body
lag it by ~v × 8 ms and lets contacts push back, so the arm is stiff but never teleports.
"""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from cell.base.config import CellConfig
from cell.base.errors import ConfigError
from cell.base.geometry import pose_from_xyz_yaw, wrap_angle, yaw_of_pose
from cell.base.hal import Pose
from cell.base.parts import PartSpec, part_from_library
from sim_backend import truth
from sim_backend.mjcf_parts import PART_ARMATURE, PART_DAMPING, physical_part_dynamics
from sim_backend.scene import SceneLayout, build_mjcf, flat_rotation, part_frame_extents_m, quat_from_matrix

log = logging.getLogger(__name__)

SETTLE_POS_TOL_M = 5e-4
SETTLE_YAW_TOL_RAD = 5e-3
SETTLE_SPEED_TOL_MPS = 5e-3
BLOCKED_AFTER_S = 0.25
# A UR arm protective-stops when the force at the tool exceeds its limit (150 N by default);
# here the force is the one the carriage weld exerts to hold the commanded path.
PSTOP_FORCE_N = 150.0
PSTOP_AFTER_S = 0.02
# Solver switching by awake size (measured: a 300-nut heap woken by the gripper is one island of
# ~1,800 dofs; Newton took ~740 ms/step there, CG ~30 ms; on a 20-part tray CG picked 0/4 M6
# nuts where Newton picked all, SIM_NOTES). Hysteresis keeps the choice from flapping.
BIG_ISLAND_DOF = 180
SMALL_ISLAND_DOF = 120
BIG_ISLAND_ITERATIONS = 50
# Parts on a tray get physical damping, elsewhere the model's heavy one
# (`SimWorld._update_part_damping`), checked every this many steps (10 ms).
DAMPING_CHECK_STEPS = 5
TRAY_PHYSICS_BAND_M = 0.05


# --------------------------------------------------------------------------- trajectories


@dataclass
class Profile:
    """A 1-D motion s(t) of piecewise-constant acceleration, from (t0, s0, v0)."""

    t0_s: float
    s0: float
    v0: float
    phases: list[tuple[float, float]]  # (duration_s, accel)

    @property
    def end_s(self) -> float:
        return self.t0_s + sum(d for d, _ in self.phases)

    def at(self, t_s: float) -> tuple[float, float]:
        """(s, ds/dt) at time `t_s` (held at the end value after the last phase)."""
        s, v, t = self.s0, self.v0, t_s - self.t0_s
        if t <= 0.0:
            return s, v
        for dur, acc in self.phases:
            if t <= dur:
                return s + v * t + 0.5 * acc * t * t, v + acc * t
            s += v * dur + 0.5 * acc * dur * dur
            v += acc * dur
            t -= dur
        return s, 0.0

    @classmethod
    def trapezoid(cls, t0_s: float, speed: float, accel: float) -> Profile:
        """Rest-to-rest over s ∈ [0, 1] with peak speed `speed` and acceleration `accel`."""
        ta = speed / accel
        if accel * ta * ta >= 1.0:
            ta = math.sqrt(1.0 / accel)
            return cls(t0_s, 0.0, 0.0, [(ta, accel), (ta, -accel)])
        cruise = (1.0 - accel * ta * ta) / speed
        return cls(t0_s, 0.0, 0.0, [(ta, accel), (cruise, 0.0), (ta, -accel)])


@dataclass
class Segment:
    """A straight line in carriage space [x, y, z, yaw] between two points, timed by a profile."""

    start: np.ndarray
    end: np.ndarray
    profile: Profile
    kind: str  # "linear" | "joint" | "stop"

    def point(self, t_s: float) -> tuple[np.ndarray, float]:
        s, v = self.profile.at(t_s)
        return self.start + s * (self.end - self.start), v


@dataclass
class CarriageState:
    """The arm controller's state (copied by save_state)."""

    target: np.ndarray  # commanded [x, y, z, yaw] right now
    segment: Segment | None = None
    traj_end_s: float = 0.0
    settled: bool = True
    blocked: bool = False
    protective_stop: bool = False
    pstop_since_s: float | None = None
    fault: str = ""


class CarriageController:
    """UR-style moves for the carriage: moveL (straight TCP line + yaw), moveJ (per-axis
    synchronised trapezoid), stop (decelerate along the path)."""

    def __init__(self, start: np.ndarray, *, max_yaw_rate_radps: float, max_yaw_accel_radps2: float) -> None:
        self.state = CarriageState(target=np.array(start, dtype=float))
        self.max_yaw_rate_radps = max_yaw_rate_radps
        self.max_yaw_accel_radps2 = max_yaw_accel_radps2

    @property
    def moving(self) -> bool:
        return self.state.segment is not None or not self.state.settled

    def move_linear(self, goal: np.ndarray, speed_mps: float, accel_mps2: float, now_s: float) -> None:
        start = self.state.target.copy()
        goal = np.array(goal, dtype=float)
        goal[3] = start[3] + wrap_angle(goal[3] - start[3])
        dist_m = float(np.linalg.norm(goal[:3] - start[:3]))
        dyaw = abs(goal[3] - start[3])
        # Normalised path speed: the tighter of the linear and the tool-rotation limits.
        v_s, a_s = math.inf, math.inf
        if dist_m > 1e-9:
            v_s, a_s = speed_mps / dist_m, accel_mps2 / dist_m
        if dyaw > 1e-9:
            v_s = min(v_s, self.max_yaw_rate_radps / dyaw)
            a_s = min(a_s, self.max_yaw_accel_radps2 / dyaw)
        self._start(start, goal, v_s, a_s, "linear", now_s)

    def move_joint(self, goal: np.ndarray, speed: float, accel: float, now_s: float) -> None:
        start = self.state.target.copy()
        goal = np.array(goal, dtype=float)
        # The leading axis runs its own trapezoid at (speed, accel); the others are scaled to
        # arrive together, as UR's moveJ does.
        delta = float(np.max(np.abs(goal - start)))
        v_s = speed / delta if delta > 1e-9 else math.inf
        a_s = accel / delta if delta > 1e-9 else math.inf
        self._start(start, goal, v_s, a_s, "joint", now_s)

    def _start(
        self, start: np.ndarray, goal: np.ndarray, v_s: float, a_s: float, kind: str, now_s: float
    ) -> None:
        st = self.state
        st.blocked = False
        if not math.isfinite(v_s):
            st.target = goal
            st.segment = None
            st.settled = False
            st.traj_end_s = now_s
            return
        seg = Segment(start, goal, Profile.trapezoid(now_s, v_s, a_s), kind)
        st.segment = seg
        st.settled = False
        st.traj_end_s = seg.profile.end_s

    def stop(self, decel: float, now_s: float) -> None:
        """Decelerate along the current path at `decel` (m/s², or rad/s² for pure rotation)."""
        st = self.state
        seg = st.segment
        if seg is None:
            return
        s, v = seg.profile.at(now_s)
        span = seg.end - seg.start
        dist_m = float(np.linalg.norm(span[:3]))
        a_s = decel / dist_m if dist_m > 1e-9 else decel / max(abs(float(span[3])), 1e-9)
        if v <= 1e-12:
            st.segment = None
            st.traj_end_s = now_s
            return
        seg.profile = Profile(now_s, s, v, [(v / a_s, -a_s)])
        seg.kind = "stop"
        st.traj_end_s = seg.profile.end_s

    def hold(self, point: np.ndarray, now_s: float) -> None:
        """Abandon any move and hold `point` (after a protective stop)."""
        self.state.segment = None
        self.state.target = np.array(point, dtype=float)
        self.state.traj_end_s = now_s

    def update(self, now_s: float) -> np.ndarray:
        """The commanded carriage point at `now_s`."""
        st = self.state
        if st.segment is not None:
            point, _ = st.segment.point(now_s)
            st.target = point
            if now_s >= st.traj_end_s:
                st.segment = None
        return st.target


# --------------------------------------------------------------------------- pneumatics


@dataclass
class PneumaticState:
    setpoint_kpa: float = 0.0
    pressure_kpa: float = 0.0


class PneumaticFingers:
    """First-order pneumatic lag on the regulator's pressure, and the sim's *true* pressure →
    aperture calibration driving the two finger position actuators."""

    def __init__(
        self, calibration: list[tuple[float, float]], lag_tau_s: float, neutral_aperture_m: float
    ) -> None:
        table = np.array(calibration, dtype=float)
        self.cal_kpa = table[:, 0]
        self.cal_aperture_m = table[:, 1] * 1e-3
        self.lag_tau_s = lag_tau_s
        self.neutral_aperture_m = neutral_aperture_m
        self.state = PneumaticState()

    def aperture_for(self, pressure_kpa: float) -> float:
        return float(np.interp(pressure_kpa, self.cal_kpa, self.cal_aperture_m))

    def update(self, dt_s: float) -> float:
        """Advance the lag by `dt_s`; returns the finger actuator target (m, per finger)."""
        st = self.state
        st.pressure_kpa += (st.setpoint_kpa - st.pressure_kpa) * (1.0 - math.exp(-dt_s / self.lag_tau_s))
        return (self.aperture_for(st.pressure_kpa) - self.neutral_aperture_m) / 2.0


# --------------------------------------------------------------------------- rendering


class CameraRenderer:
    """One offscreen GL context per camera, reused for every frame (creating one is slow).

    Colour and depth come from a single render pass (MuJoCo's `Renderer` renders twice for
    the two); segmentation is a separate pass with MuJoCo's id colours."""

    def __init__(self, model: mujoco.MjModel, camera_id: int, width: int, height: int) -> None:
        self.model = model
        self.width, self.height = width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = camera_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._depth = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        # Reverse-Z (mjDEPTH_ZEROFAR) back to metric z-depth, as mujoco.Renderer does it.
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)

    def _render(self, data: mujoco.MjData, segmentation: bool) -> None:
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self._rect, self._scene, self._ctx)

    def rgbd(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Colour (uint8 RGB) and z-depth (float32 m), from one pass."""
        self._render(data, segmentation=False)
        mujoco.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
        depth = (self._d / (self._depth.astype(np.float64) + self._c)).astype(np.float32)
        return np.flipud(self._rgb).copy(), np.flipud(depth).copy()

    def segmentation(self, data: mujoco.MjData) -> np.ndarray:
        """H×W×2 int32 (object id, object type); (-1, -1) for background."""
        self._render(data, segmentation=True)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        img = self._rgb.astype(np.uint32)
        segid = img[..., 0] + img[..., 1] * 256 + img[..., 2] * 65536
        n = self._scene.ngeom
        lut = np.full((n + 1, 2), -1, dtype=np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid != -1:
                lut[g.segid + 1] = (g.objid, g.objtype)
        return np.flipud(lut[np.minimum(segid, n)]).copy()

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._ctx.free()
            self._gl.free()
            self._gl = None


# --------------------------------------------------------------------------- the world


@dataclass
class SimState:
    """A snapshot of the whole world (physics and controllers) for cheap repeated trials."""

    data: mujoco.MjData
    carriage: CarriageState
    pneumatics: PneumaticState
    in_use: np.ndarray
    time_debt_s: float


@dataclass
class _Ids:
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


class SimWorld:
    """The simulated cell. Build with `SimWorld.build`; see the module docstring."""

    def __init__(
        self,
        config: CellConfig,
        library: dict[str, PartSpec],
        model: mujoco.MjModel,
        layout: SceneLayout,
        pool: dict[str, int],
    ) -> None:
        self.config = config
        self.library = library
        self.model = model
        self.data = mujoco.MjData(model)
        self.layout = layout
        self.pool = dict(pool)
        self.timestep_s = float(model.opt.timestep)
        self._time_debt_s = 0.0
        self._phys = config.sim.physics
        self._big_island_mode = False
        self._renderers: dict[str, CameraRenderer] = {}
        self._ids = self._lookup_ids()
        self.in_use = np.zeros(len(layout.pool), dtype=bool)
        # Each part's free-joint dofs and their physical damping and armature on the trays.
        self._part_dofs = self._ids.part_qvel[:, None] + np.arange(6)
        bodies = self._ids.part_bodies
        self._tray_damping, self._tray_armature = physical_part_dynamics(
            model.body_inertia[bodies], self._phys.part_rotation_damping_tau_s
        )
        # The compiler derives the contacts' softness from each body's inverse weight, which
        # depends on the armature: the trays' values come from a copy compiled with theirs
        # (without them 7 % of washers dropped on the tray lay flat, not 72 %).
        tray_model = copy.copy(model)
        tray_model.dof_damping[self._part_dofs] = self._tray_damping[:, None]
        tray_model.dof_armature[self._part_dofs] = self._tray_armature[:, None]
        mujoco.mj_setConst(tray_model, mujoco.MjData(tray_model))
        dofs = self._part_dofs
        self._derived = {
            on: (m.body_invweight0[bodies].copy(), m.dof_invweight0[dofs].copy(), m.dof_M0[dofs].copy())
            for on, m in ((False, model), (True, tray_model))
        }
        self._on_tray_physics = np.zeros(len(layout.pool), dtype=bool)
        self._steps_to_damping_check = 0
        home = Pose.from_list(config.geometry.home_pose)
        self.carriage = CarriageController(
            np.array([home.x, home.y, home.z, yaw_of_pose(home)]),
            max_yaw_rate_radps=config.safety.max_joint_speed_radps,
            max_yaw_accel_radps2=4.0 * config.safety.max_joint_speed_radps,
        )
        cal = config.sim.gripper.calibration or config.gripper.calibration
        self.pneumatics = PneumaticFingers(cal, config.sim.gripper.lag_tau_s, layout.neutral_aperture_m)
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ construction

    @classmethod
    def build(
        cls,
        config: CellConfig,
        library: dict[str, PartSpec],
        *,
        seed: int,
        bin_part: str,
        bin_count: int,
        tray_pool: dict[str, int] | None = None,
        bin_pool: dict[str, int] | None = None,
    ) -> SimWorld:
        """Generate the cell, drop `bin_count` parts of `bin_part` into the bin and settle them.

        Args:
            tray_pool: extra bodies per part type for `place_on_tray` scenes (default: 6 of
                every library part).
            bin_pool: bodies per part type reserved for piles (default: `bin_count` of
                `bin_part`); `reset_bin(part, count)` can use `bin_pool + tray_pool` bodies.
        """
        part_from_library(library, bin_part)
        tray = {name: 6 for name in library} if tray_pool is None else dict(tray_pool)
        bins = {bin_part: bin_count} if bin_pool is None else dict(bin_pool)
        for name in (*tray, *bins):
            part_from_library(library, name)
        pool = {name: tray.get(name, 0) + bins.get(name, 0) for name in {*tray, *bins}}
        pool = {k: v for k, v in pool.items() if v > 0}
        xml, layout = build_mjcf(config, library, pool)
        model = mujoco.MjModel.from_xml_string(xml)
        world = cls(config, library, model, layout, pool)
        if bin_count > 0:
            world.reset_bin(bin_part, bin_count, seed)
        return world

    def _lookup_ids(self) -> _Ids:
        m = self.model

        def bid(name: str) -> int:
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        part_bodies = np.array([bid(e.body_name) for e in self.layout.pool], dtype=int)
        jnt = np.array([m.body_jntadr[b] for b in part_bodies], dtype=int)
        geom_part = np.full(m.ngeom, -1, dtype=int)
        body_to_index = {int(b): k for k, b in enumerate(part_bodies)}
        for g in range(m.ngeom):
            geom_part[g] = body_to_index.get(int(m.geom_bodyid[g]), -1)
        fl, fr = bid("finger_l"), bid("finger_r")
        slide = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}_slide") for s in "lr"]
        act = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"finger_{s}_act") for s in "lr"]
        geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"finger_{s}_pad") for s in "lr"]
        cams = {name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name) for name in self.config.cameras}
        return _Ids(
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

    # ------------------------------------------------------------------ time

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def step_for(self, dt_s: float) -> None:
        """Advance physics by `dt_s` of sim time (fractions of a step carry over)."""
        if dt_s < 0:
            raise ValueError("step_for needs dt_s >= 0")
        self._time_debt_s += dt_s
        n = int(self._time_debt_s / self.timestep_s + 1e-9)
        self._time_debt_s -= n * self.timestep_s
        self.step(n)

    def step(self, n: int = 1) -> None:
        """`n` physics steps, each preceded by one update of every controller."""
        m, d, ids = self.model, self.data, self._ids
        ts = self.timestep_s
        ctrl_l, ctrl_r = ids.finger_act
        mocap = ids.mocap
        for _ in range(n):
            self._choose_solver()
            now = d.time
            target = self.carriage.update(now)
            d.mocap_pos[mocap, 0] = target[0]
            d.mocap_pos[mocap, 1] = target[1]
            d.mocap_pos[mocap, 2] = target[2]
            half = 0.5 * target[3]
            d.mocap_quat[mocap, 0] = math.cos(half)
            d.mocap_quat[mocap, 1] = 0.0
            d.mocap_quat[mocap, 2] = 0.0
            d.mocap_quat[mocap, 3] = math.sin(half)
            finger = self.pneumatics.update(ts)
            d.ctrl[ctrl_l] = finger
            d.ctrl[ctrl_r] = finger
            if self._steps_to_damping_check == 0:
                self._update_part_damping()
                self._steps_to_damping_check = DAMPING_CHECK_STEPS
            self._steps_to_damping_check -= 1
            mujoco.mj_step(m, d)
            if self.carriage.moving:
                self._monitor_carriage()

    def _update_part_damping(self) -> None:
        """Physical damping for the parts on the trays, the model's heavy one everywhere else.

        On the trays, where the fine stage looks at single parts, a part tips and settles as it
        would: its spin decays with `part_rotation_damping_tau_s` (the smallest principal
        inertia over it) and its armature is `mjcf_parts.PHYSICAL_ARMATURE_PER_INERTIA` × that inertia. With
        the model's values (`mjcf_parts.PART_DAMPING`, 10²–10³× a gram part's inertia) tipping
        parts froze mid-fall: of 60 washers dropped on the tray none lay flat and 58 % stood on
        their edge (77 % flat, 12 % on edge with these). In the bin and in the fingers the heavy
        damping stays (see `PART_DAMPING`). "On a tray": within its walls and less than
        `TRAY_PHYSICS_BAND_M` above its floor (parts carried over it stay in the fingers)."""
        pos = self.data.xpos[self._ids.part_bodies]
        geo = self.config.geometry
        on_tray = truth.inside(geo.manipulation_tray, pos, 0.004, TRAY_PHYSICS_BAND_M) | truth.inside(
            geo.placing_tray, pos, 0.004, TRAY_PHYSICS_BAND_M
        )
        changed = np.flatnonzero(self.in_use & (on_tray != self._on_tray_physics))
        if len(changed) == 0:
            return
        for k in changed:
            dofs = self._part_dofs[k]
            body_w, dof_w, dof_m0 = self._derived[bool(on_tray[k])]
            self.model.body_invweight0[self._ids.part_bodies[k]] = body_w[k]
            self.model.dof_invweight0[dofs] = dof_w[k]
            self.model.dof_M0[dofs] = dof_m0[k]
            if on_tray[k]:
                self.model.dof_damping[dofs] = self._tray_damping[k]
                self.model.dof_armature[dofs] = self._tray_armature[k]
                if self.data.tree_asleep[self._ids.part_tree[k]] >= 0:
                    # Asleep in a pose the heavy damping held it in: wake it (see _set_part_pose).
                    self.data.qvel[dofs[2]] = -1e-6
            else:
                self.model.dof_damping[dofs] = PART_DAMPING
                self.model.dof_armature[dofs] = PART_ARMATURE
        self._on_tray_physics[changed] = on_tray[changed]

    def _choose_solver(self) -> None:
        """Newton (stiff, accurate grasps) for small awake sets; CG when a large pile is awake,
        where Newton's factorisation costs orders of magnitude more. Noslip stays on: without
        it CG held 0 parts in 3 rough grabs into 150 nuts, with it 3-5."""
        awake = self.data.nv_awake
        opt = self.model.opt
        if self._big_island_mode:
            if awake < SMALL_ISLAND_DOF:
                self._big_island_mode = False
                opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
                opt.iterations = self._phys.iterations
        elif awake > BIG_ISLAND_DOF:
            self._big_island_mode = True
            opt.solver = mujoco.mjtSolver.mjSOL_CG
            opt.iterations = BIG_ISLAND_ITERATIONS

    def _monitor_carriage(self) -> None:
        """Settling (is_moving stays True until the body reaches the target) and protective
        stops (the body held far from the target, e.g. driven into a wall)."""
        st = self.carriage.state
        now = self.time_s
        actual = self.carriage_point()
        force_n = self.tool_force_n()
        if force_n > PSTOP_FORCE_N:
            if st.pstop_since_s is None:
                st.pstop_since_s = now
            elif now - st.pstop_since_s >= PSTOP_AFTER_S:
                st.protective_stop = True
                st.fault = f"protective stop: {force_n:.0f} N at the tool (limit {PSTOP_FORCE_N:.0f} N)"
                log.warning("sim arm %s", st.fault)
                self.carriage.hold(actual, now)
                st.settled = True
                return
        else:
            st.pstop_since_s = None
        err_m = float(np.linalg.norm(actual[:3] - st.target[:3]))
        if st.segment is not None:
            return
        yaw_err = abs(wrap_angle(actual[3] - st.target[3]))
        speed = float(np.linalg.norm(self.data.cvel[self._ids.carriage_body, 3:]))
        if err_m < SETTLE_POS_TOL_M and yaw_err < SETTLE_YAW_TOL_RAD and speed < SETTLE_SPEED_TOL_MPS:
            st.settled = True
        elif now - st.traj_end_s > BLOCKED_AFTER_S:
            # Pressed against something (tips on the tray): the move is over even if the body
            # cannot reach the commanded point.
            st.settled = True
            st.blocked = True

    # ------------------------------------------------------------------ arm / gripper state

    def carriage_point(self) -> np.ndarray:
        """The carriage body's actual [x, y, z, yaw]."""
        b = self._ids.carriage_body
        pos = self.data.xpos[b]
        rot = self.data.xmat[b].reshape(3, 3)
        return np.array([pos[0], pos[1], pos[2], math.atan2(rot[1, 0], rot[0, 0])])

    def tool_force_n(self) -> float:
        """Force (N) the carriage weld applies to hold the commanded path: what a UR's force
        monitor would see at the tool. The weld's rows come first (equality constraints lead
        MuJoCo's constraint list)."""
        d = self.data
        if d.nefc < 3 or d.efc_type[0] != mujoco.mjtConstraint.mjCNSTR_EQUALITY:
            return 0.0
        f = d.efc_force[:3]
        return math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])

    def tcp_pose(self) -> Pose:
        p = self.carriage_point()
        return pose_from_xyz_yaw(p[0], p[1], p[2], p[3])

    def finger_aperture_m(self) -> float:
        """The true gap between the fingertips' inner faces."""
        ql, qr = self._ids.finger_slide_qpos
        return self.layout.neutral_aperture_m + float(self.data.qpos[ql] + self.data.qpos[qr])

    # ------------------------------------------------------------------ scene control

    def _indices_of(self, part: str) -> np.ndarray:
        return np.array([e.index for e in self.layout.pool if e.part == part], dtype=int)

    def _park(self, indices: np.ndarray) -> None:
        d = self.data
        for k in indices:
            e = self.layout.pool[int(k)]
            qa, va = self._ids.part_qpos[k], self._ids.part_qvel[k]
            d.qpos[qa : qa + 3] = e.park_pos_m
            d.qpos[qa + 3 : qa + 7] = e.park_quat_wxyz
            d.qvel[va : va + 6] = 0.0
        self.in_use[indices] = False

    def _set_part_pose(self, k: int, pos: np.ndarray, quat: np.ndarray) -> None:
        qa, va = self._ids.part_qpos[k], self._ids.part_qvel[k]
        self.data.qpos[qa : qa + 3] = pos
        self.data.qpos[qa + 3 : qa + 7] = quat
        self.data.qvel[va : va + 6] = 0.0
        # Wake it for a full countdown, or it may sleep where it was put (with lighter damping
        # in the bin, a pile poured after another kept 93 of 150 M8 nuts asleep in mid-air):
        # MuJoCo wakes a sleeping tree whose velocity is not exactly zero (1 µm/s down is
        # nothing physically), and an awake tree that had been still sleeps at its next step
        # unless its countdown restarts.
        self.data.qvel[va + 2] = -1e-6
        tree = self._ids.part_tree[k]
        if self.data.tree_asleep[tree] < 0:
            self.data.tree_asleep[tree] = -(1 + mujoco.mjMINAWAKE)
        self.in_use[k] = True
        self._steps_to_damping_check = 0

    def _settle(self, indices: np.ndarray, max_s: float) -> float:
        """Step until the given parts are asleep (or `max_s`); returns the sim time spent."""
        t0 = self.time_s
        trees = self._ids.part_tree[indices]
        chunk = 25
        while self.time_s - t0 < max_s:
            self.step(chunk)
            if len(trees) == 0 or bool(np.all(self.data.tree_asleep[trees] >= 0)):
                break
        return self.time_s - t0

    def reset_bin(self, part: str, count: int, seed: int) -> float:
        """A new settled pile of `count` parts of `part` in the bin; every other part (tray,
        placing tray, gripper, floor) goes back to the shelf. Deterministic per seed.

        Returns the sim seconds the pile took to settle."""
        spec = part_from_library(self.library, part)
        indices = self._indices_of(part)
        if count > len(indices):
            raise ConfigError(
                f"reset_bin: {count} × {part} requested but the world's pool holds {len(indices)}; "
                "build the world with a larger bin_pool"
            )
        self._park(np.arange(len(self.layout.pool)))
        rng = np.random.default_rng(seed)
        chosen = indices[:count]
        geo = self.config.geometry.bin
        cx, cy, cz = geo.floor_center_m
        size = float(np.linalg.norm(part_frame_extents_m(spec)))  # any orientation fits a cell
        cell_m = size * 1.05
        nx = max(1, int(geo.inner_size_m[0] // cell_m))
        ny = max(1, int(geo.inner_size_m[1] // cell_m))
        layers = math.ceil(count / (nx * ny))
        cells = rng.permutation(nx * ny * layers)[:count]
        jitter = (cell_m - size) / 2
        for k, c in zip(chosen, cells, strict=True):
            layer, rem = divmod(int(c), nx * ny)
            ix, iy = divmod(rem, ny)
            pos = np.array(
                [
                    cx + (ix - (nx - 1) / 2) * cell_m + rng.uniform(-jitter, jitter),
                    cy + (iy - (ny - 1) / 2) * cell_m + rng.uniform(-jitter, jitter),
                    cz + (layer + 0.5) * cell_m + 0.002,
                ]
            )
            quat = rng.normal(size=4)
            self._set_part_pose(int(k), pos, quat / np.linalg.norm(quat))
        mujoco.mj_forward(self.model, self.data)
        return self._settle(chosen, self.config.sim.physics.settle_max_s)

    def place_on_tray(self, layout: list[tuple[str, float, float, float]], *, clear: bool = True) -> float:
        """Lay parts flat on the manipulation tray at (x, y, yaw) in the base frame and settle them.

        `yaw` turns the part's longest footprint axis from base +x. With `clear` (default) the
        tray is emptied first. Parts come from the parked pool. Returns the settle sim time."""
        if clear:
            self.clear_tray()
        floor_z = self.config.geometry.manipulation_tray.floor_center_m[2]
        placed = []
        for name, x, y, yaw in layout:
            spec = part_from_library(self.library, name)
            free = [k for k in self._indices_of(name) if not self.in_use[k]]
            if not free:
                raise ConfigError(
                    f"place_on_tray: no parked {name} left (pool {self.pool.get(name, 0)}); "
                    "build the world with a larger tray_pool"
                )
            k = int(free[0])
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ flat_rotation(spec)
            half_h = float(np.sort(part_frame_extents_m(spec))[0]) / 2
            pos = np.array([x, y, floor_z + half_h + 3e-4])
            self._set_part_pose(k, pos, np.array(quat_from_matrix(rot)))
            placed.append(k)
        mujoco.mj_forward(self.model, self.data)
        return self._settle(np.array(placed, dtype=int), 1.0)

    def clear_tray(self) -> int:
        """Park every part on the manipulation tray; returns how many."""
        return self.clear_container("tray")

    def clear_placing_tray(self) -> int:
        """Park every part in the placing tray (the output taken away between cycles)."""
        return self.clear_container("placing_tray")

    def clear_container(self, container: str) -> int:
        """Park every part whose ground-truth container is `container`; returns how many."""
        found = [s.index for s in self.part_states() if s.container == container]
        self._park(np.array(found, dtype=int))
        mujoco.mj_forward(self.model, self.data)
        return len(found)

    def park_parts(self, indices: list[int]) -> None:
        """Take these parts out of the cell (back to the shelf); a hook for fault injection."""
        self._park(np.array(indices, dtype=int))
        mujoco.mj_forward(self.model, self.data)

    def put_part(self, index: int, position_m: np.ndarray, quat_wxyz: np.ndarray) -> None:
        """Put one pool part at a pose, at rest (it falls from there); a hook for fault injection."""
        self._set_part_pose(index, np.asarray(position_m, dtype=float), np.asarray(quat_wxyz, dtype=float))
        mujoco.mj_forward(self.model, self.data)

    def tray_pool_free(self) -> dict[str, int]:
        """Bodies per part type that `place_on_tray(..., clear=True)` can use now: parked ones
        plus those on the tray (the pool minus what the bin, gripper, placing tray and floor hold)."""
        busy = {s.index for s in self.part_states() if s.container != "tray"}
        free: dict[str, int] = {}
        for e in self.layout.pool:
            if e.index not in busy:
                free[e.part] = free.get(e.part, 0) + 1
        return free

    def save_state(self) -> SimState:
        snap = mujoco.MjData(self.model)
        mujoco.mj_copyData(snap, self.model, self.data)
        return SimState(
            data=snap,
            carriage=copy.deepcopy(self.carriage.state),
            pneumatics=copy.deepcopy(self.pneumatics.state),
            in_use=self.in_use.copy(),
            time_debt_s=self._time_debt_s,
        )

    def restore_state(self, state: SimState) -> None:
        """Back to a snapshot, sim time included."""
        mujoco.mj_copyData(self.data, self.model, state.data)
        self.carriage.state = copy.deepcopy(state.carriage)
        self.pneumatics.state = copy.deepcopy(state.pneumatics)
        self.in_use = state.in_use.copy()
        self._time_debt_s = state.time_debt_s
        self._update_part_damping()
        self._steps_to_damping_check = DAMPING_CHECK_STEPS

    # ------------------------------------------------------------------ rendering

    def renderer(self, camera_name: str) -> CameraRenderer:
        """The one renderer of a camera (creating a renderer is slow; reuse it)."""
        if camera_name not in self._ids.cameras:
            raise ConfigError(f"unknown camera '{camera_name}'; known: {', '.join(self._ids.cameras)}")
        r = self._renderers.get(camera_name)
        if r is None:
            intr = self.config.cameras[camera_name].intrinsics  # type: ignore[index]
            r = CameraRenderer(self.model, self._ids.cameras[camera_name], intr.width, intr.height)
            self._renderers[camera_name] = r
        return r

    def render_rgbd(self, camera_name: str) -> tuple[np.ndarray, np.ndarray]:
        """Colour (uint8 RGB) and z-depth (float32 m) from a camera."""
        return self.renderer(camera_name).rgbd(self.data)

    def render_segmentation(self, camera_name: str) -> np.ndarray:
        """H×W×2 int32 (object id, object type) from MuJoCo's segmentation rendering."""
        return self.renderer(camera_name).segmentation(self.data)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ------------------------------------------------------------------ ground truth

    def part_states(self) -> list[truth.PartState]:
        return truth.part_states(self)

    def count_in(self, container: str) -> int:
        return truth.count_in(self, container)

    def instance_masks(self, camera_name: str) -> np.ndarray:
        return truth.instance_masks(self, camera_name)

    def dot_map(self, camera_name: str) -> tuple[np.ndarray, list[tuple[float, float]]]:
        return truth.dot_map(self, camera_name)

    def camera_t_base_cam(self, camera_name: str) -> np.ndarray:
        return truth.camera_t_base_cam(self, camera_name)
