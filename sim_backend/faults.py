"""Fault injection around the sim devices and world (`sim.faults` in the config).

Each fault has a hook (an *opportunity*: the Nth time the hook is reached) and fires at the
opportunities its `at:` lists and/or with its `probability` at each one, from its own seeded
stream (so adding one fault does not shift another's draws). The wrappers raise the project's
errors exactly as the real drivers do, so the tree's recovery is tested on the same paths:

    slip                 during a horizontal transfer with parts held, the fingers lose the
                         grip for a moment (the parts fall wherever the arm is)
    drop_at_pick         the same on the lift right after a grasp (parts fall back)
    empty_bin            at a bin capture, every part leaves the bin (held back for a refill)
    tray_overflow        at a tray capture, `overflow_parts` parts from the bin pour onto the tray
    camera_timeout       capture() raises DeviceTimeoutError (`repeat` captures)
    depth_corruption     the depth image gets holes (zeros) and Gaussian noise
    regulator_timeout    set_pressure()/pressure() raise DeviceTimeoutError (`repeat` calls)
    regulator_exception  ... raise DeviceFaultError (a Modbus exception response)
    pressure_drift       the regulator's output drifts `drift_kpa` off every setpoint
    protective_stop      half-way through a move the arm protective-stops
    arm_disconnect       half-way through a move the connection drops (every call raises
                         DeviceNotConnectedError until connect())
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from cell.base.config import FaultsConfig, FaultSpec
from cell.base.devices import DeviceWrapper
from cell.base.errors import DeviceFaultError, DeviceNotConnectedError, DeviceTimeoutError
from cell.base.hal import (
    ArmMode,
    ArmStatus,
    CameraStatus,
    Intrinsics,
    PathPoint,
    Pose,
    RegulatorStatus,
    RGBDFrame,
)
from sim_backend import truth

if TYPE_CHECKING:
    from sim_backend.devices import SimArm, SimCamera, SimRegulator
    from sim_backend.world import SimWorld

logger = logging.getLogger(__name__)

FAULTS = (
    "slip",
    "drop_at_pick",
    "empty_bin",
    "tray_overflow",
    "camera_timeout",
    "depth_corruption",
    "regulator_timeout",
    "regulator_exception",
    "pressure_drift",
    "protective_stop",
    "arm_disconnect",
)

_RELEASE_S = 0.4  # how long the fingers lose their grip in a slip or drop
_MID_MOVE = 0.5  # fraction of a move after which a mid-move fault fires


@dataclass
class FaultEvent:
    fault: str
    opportunity: int
    sim_time_s: float
    detail: str = ""


@dataclass
class FaultInjector:
    """Decides when each configured fault fires and records what fired."""

    config: FaultsConfig
    world: SimWorld
    events: list[FaultEvent] = field(default_factory=list)
    held_back: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list)
    _opportunities: dict[str, int] = field(default_factory=dict)
    _rngs: dict[str, np.random.Generator] = field(default_factory=dict)
    _restore: tuple[float, float] | None = None  # setpoint to give back after a slip, and when

    def reconfigure(self, config: FaultsConfig) -> None:
        """Start over with other faults (counts and records cleared); the devices' own fault
        state clears on their next connect()."""
        self.config = config
        self.events.clear()
        self._opportunities.clear()
        self._rngs.clear()
        self._restore = None

    def spec(self, fault: str) -> FaultSpec | None:
        return getattr(self.config, fault)

    def fires(self, fault: str, detail: str = "") -> bool:
        """Count one opportunity of `fault`; True (and recorded) when it fires."""
        spec = self.spec(fault)
        if spec is None:
            return False
        k = self._opportunities.get(fault, 0)
        self._opportunities[fault] = k + 1
        fire = k in spec.at
        if spec.probability > 0.0:
            rng = self._rngs.setdefault(
                fault, np.random.default_rng((self.config.seed, zlib.crc32(fault.encode())))
            )
            fire = bool(rng.random() < spec.probability) or fire
        if fire:
            self.events.append(FaultEvent(fault, k, round(self.world.time_s, 3), detail))
            logger.warning("injected fault %s (opportunity %d) %s", fault, k, detail)
        return fire

    def fired(self, fault: str | None = None) -> list[FaultEvent]:
        return [e for e in self.events if fault is None or e.fault == fault]

    # ------------------------------------------------------------------ world-level faults

    def empty_bin(self) -> int:
        """Take every part out of the bin (kept aside for `refill_bin`); returns how many."""
        states = [s for s in self.world.part_states() if s.container == "bin"]
        self.held_back.extend((s.index, s.position_m.copy(), s.quat_wxyz.copy()) for s in states)
        self.world.park_parts([s.index for s in states])
        return len(states)

    def refill_bin(self) -> int:
        """Put the parts `empty_bin` took back where they lay (the operator refilled the bin)."""
        n = len(self.held_back)
        for index, pos, quat in self.held_back:
            self.world.put_part(index, pos + np.array([0.0, 0.0, 0.002]), quat)
        self.held_back.clear()
        return n

    def overflow_tray(self, count: int) -> int:
        """Pour up to `count` parts from the bin onto the manipulation tray and let them settle."""
        states = [s for s in self.world.part_states() if s.container == "bin"]
        states.sort(key=lambda s: -s.position_m[2])  # off the top of the pile
        tray = self.world.config.geometry.manipulation_tray
        cx, cy, cz = tray.floor_center_m
        rng = np.random.default_rng((self.config.seed, len(self.events)))
        hx, hy = tray.inner_size_m[0] / 2 - 0.012, tray.inner_size_m[1] / 2 - 0.012
        moved = 0
        for s in states[:count]:
            pos = np.array(
                [cx + rng.uniform(-hx, hx), cy + rng.uniform(-hy, hy), cz + 0.008 + 0.003 * (moved % 6)]
            )
            quat = rng.normal(size=4)
            self.world.put_part(s.index, pos, quat / np.linalg.norm(quat))
            moved += 1
        self.world.step_for(1.0)  # they pour and come to rest (one second of sim time)
        return moved

    def release_grip(self) -> None:
        """The fingers open for a moment (a slip): whatever they hold falls."""
        pn = self.world.pneumatics
        restore_kpa = pn.state.setpoint_kpa
        open_kpa = float(self.world.config.gripper.calibration[0][0])
        pn.state.setpoint_kpa = open_kpa
        self._restore = (restore_kpa, self.world.time_s + _RELEASE_S)

    def grip_commanded(self) -> None:
        """The controller sent a setpoint of its own: a slip in progress no longer restores one."""
        self._restore = None

    def service(self) -> None:
        """Give the grip back once a slip is over (called from every wrapped device call)."""
        if self._restore is not None and self.world.time_s >= self._restore[1]:
            self.world.pneumatics.state.setpoint_kpa = self._restore[0]
            self._restore = None


class FaultyArm(DeviceWrapper):
    """A SimArm with slips, drops at pick, protective stops and connection losses mid-move."""

    def __init__(self, inner: SimArm, faults: FaultInjector) -> None:
        self.inner = inner
        self.name = inner.name
        self.faults = faults
        self.world = inner.world
        self._lost = False
        self._pending: tuple[str, np.ndarray, np.ndarray] | None = None  # fault, start, goal

    def _check(self) -> None:
        self.faults.service()
        if self._lost:
            raise DeviceNotConnectedError(
                "connection lost (RTDE: no data from the controller)", device=self.name
            )
        if self._pending is not None:
            fault, start, goal = self._pending
            here = self.world.carriage_point()[:3]
            span = float(np.linalg.norm(goal - start))
            done = float(np.linalg.norm(here - start)) / span if span > 1e-6 else 1.0
            if done >= _MID_MOVE or not self.world.carriage.moving:
                self._pending = None
                self._fire(fault)

    def _fire(self, fault: str) -> None:
        if fault in ("slip", "drop_at_pick"):
            self.faults.release_grip()
        elif fault == "protective_stop":
            st = self.world.carriage.state
            st.protective_stop = True
            st.fault = "protective stop: joint torque limit exceeded (injected mid-move)"
            self.world.carriage.hold(self.world.carriage_point(), self.world.time_s)
            st.settled = True
        elif fault == "arm_disconnect":
            self.inner.stop(4.0)  # a UR stops when its control script loses the connection
            self._lost = True

    def connect(self) -> None:
        self._lost, self._pending = False, None
        self.inner.connect()

    def close(self) -> None:
        self._lost = False
        self.inner.close()

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> None:
        self._check()
        self.inner.move_linear(pose, speed_mps, accel_mps2)
        start = self.world.carriage_point()[:3].copy()
        goal = np.array([pose.x, pose.y, pose.z])
        self._arm_fault(start, goal)

    def move_path(self, points: Sequence[PathPoint]) -> None:
        """A blended path: each of its segments may draw a fault as a single move would."""
        self._check()
        start = self.world.carriage_point()[:3].copy()
        self.inner.move_path(points)
        for p in points:
            goal = np.array([p.pose.x, p.pose.y, p.pose.z])
            self._arm_fault(start, goal)
            start = goal

    def _arm_fault(self, start: np.ndarray, goal: np.ndarray) -> None:
        if self._pending is not None:
            return
        held = truth.held_parts(self.world)
        dz = goal[2] - start[2]
        horizontal = float(np.linalg.norm(goal[:2] - start[:2]))
        where = f"move to ({goal[0]:.3f}, {goal[1]:.3f}, {goal[2]:.3f})"
        if held and horizontal > 0.02 and abs(dz) < 0.005 and self.faults.fires("slip", where):
            self._pending = ("slip", start, goal)
        elif held and dz > 0.01 and horizontal < 0.005 and self.faults.fires("drop_at_pick", where):
            self._pending = ("drop_at_pick", start, goal)
        elif self.faults.fires("protective_stop", where):
            self._pending = ("protective_stop", start, goal)
        elif self.faults.fires("arm_disconnect", where):
            self._pending = ("arm_disconnect", start, goal)

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        self._check()
        self.inner.move_joint(q_rad, speed_radps, accel_radps2)

    def stop(self, decel_mps2: float = 2.0) -> None:
        self._check()
        self._pending = None
        self.inner.stop(decel_mps2)

    def is_moving(self) -> bool:
        self._check()
        return self.inner.is_moving()

    def tcp_pose(self) -> Pose:
        self._check()
        return self.inner.tcp_pose()

    def joint_positions(self) -> list[float]:
        self._check()
        return self.inner.joint_positions()

    def status(self) -> ArmStatus:
        if self._lost:
            return ArmStatus(ArmMode.DISCONNECTED, connected=False, fault="connection lost")
        return self.inner.status()

    def unlock_protective_stop(self) -> None:
        self.inner.unlock_protective_stop()


class FaultyRegulator(DeviceWrapper):
    """A SimRegulator whose link times out or answers with an exception, or whose output drifts."""

    def __init__(self, inner: SimRegulator, faults: FaultInjector) -> None:
        self.inner = inner
        self.name = inner.name
        self.faults = faults
        self._failing: tuple[str, int] | None = None  # fault, calls left
        self._drift_kpa = 0.0

    def _check(self) -> None:
        self.faults.service()
        if self._failing is None:
            return
        fault, left = self._failing
        self._failing = (fault, left - 1) if left > 1 else None
        if fault == "regulator_timeout":
            raise DeviceTimeoutError("no Modbus response within 0.5 s (slave 1)", device=self.name)
        raise DeviceFaultError(
            "Modbus exception response 0x04 (slave device failure) to write register 0", device=self.name
        )

    def connect(self) -> None:
        self._failing, self._drift_kpa = None, 0.0
        self.inner.connect()

    def close(self) -> None:
        self._failing = None
        self.inner.close()

    def set_pressure(self, pressure_kpa: float) -> None:
        for fault in ("regulator_timeout", "regulator_exception"):
            if self._failing is None and self.faults.fires(fault, f"set_pressure({pressure_kpa:.1f} kPa)"):
                spec = self.faults.spec(fault)
                self._failing = (fault, spec.repeat if spec is not None else 1)
        if self._drift_kpa == 0.0 and self.faults.fires("pressure_drift", f"at {pressure_kpa:.1f} kPa"):
            self._drift_kpa = self.faults.config.drift_kpa
        self._check()
        self.faults.grip_commanded()
        self.inner.set_pressure(pressure_kpa + self._drift_kpa if pressure_kpa != 0.0 else 0.0)

    def pressure(self) -> float:
        self._check()
        return self.inner.pressure()

    def vent(self) -> None:
        self._check()
        self.faults.grip_commanded()
        self.inner.vent()

    def status(self) -> RegulatorStatus:
        st = self.inner.status()
        fault = f"output drifts {self._drift_kpa:+.1f} kPa" if self._drift_kpa else ""
        if self._failing is not None:
            fault = self._failing[0]
        return replace(st, fault=fault)


class FaultyCamera(DeviceWrapper):
    """A SimCamera that drops frames, returns depth with holes and noise, and hosts the bin- and
    tray-level faults that show at a capture (empty bin, tray overflow)."""

    def __init__(self, inner: SimCamera, faults: FaultInjector) -> None:
        self.inner = inner
        self.name = inner.name
        self.faults = faults
        self._timeouts_left = 0
        self._rng = np.random.default_rng((faults.config.seed, zlib.crc32(inner.name.encode())))

    def connect(self) -> None:
        self._timeouts_left = 0
        self.inner.connect()

    def intrinsics(self) -> Intrinsics:
        return self.inner.intrinsics()

    def status(self) -> CameraStatus:
        return self.inner.status()

    def capture(self) -> RGBDFrame:
        self.faults.service()
        if self.name == "bin_camera" and self.faults.fires("empty_bin"):
            n = self.faults.empty_bin()
            self.faults.events[-1].detail = f"{n} parts taken out of the bin"
        if self.name == "tray_camera" and self.faults.fires("tray_overflow"):
            n = self.faults.overflow_tray(self.faults.config.overflow_parts)
            self.faults.events[-1].detail = f"{n} parts poured onto the tray"
        if self._timeouts_left == 0 and self.faults.fires("camera_timeout", self.name):
            spec = self.faults.spec("camera_timeout")
            self._timeouts_left = spec.repeat if spec is not None else 1
        if self._timeouts_left > 0:
            self._timeouts_left -= 1
            raise DeviceTimeoutError("frame didn't arrive within 1000 ms", device=self.name)
        frame = self.inner.capture()
        if self.faults.fires("depth_corruption", self.name):
            return replace(frame, depth_m=self._corrupt(frame.depth_m))
        return frame

    def _corrupt(self, depth_m: np.ndarray) -> np.ndarray:
        cfg = self.faults.config
        out = depth_m + self._rng.normal(0.0, cfg.depth_noise_m, depth_m.shape).astype(np.float32)
        h, w = out.shape
        holes = np.zeros(out.shape, dtype=bool)
        side = max(4, int(math.sqrt(h * w * 0.02)))
        while holes.mean() < cfg.depth_hole_fraction:
            v, u = int(self._rng.integers(0, h)), int(self._rng.integers(0, w))
            holes[v : v + side, u : u + side] = True
        out[holes | (depth_m <= 0)] = 0.0
        return out.astype(np.float32)
