"""Hardware abstraction layer: the device protocols and the data types they exchange.

Every backend (MuJoCo in `sim_backend/`, real devices in `drivers/`) implements these
protocols. Motions are non-blocking: `move_linear` starts a move and returns at once, the
caller polls `is_moving()`, and `stop()` cancels. Units: metres, radians, seconds, kPa
(gauge). Poses are UR's `[x, y, z, rx, ry, rz]` (metres + rotation vector) in the robot base
frame.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Pose:
    """A TCP or frame pose in UR convention: position (m) and rotation vector (rad)."""

    x: float
    y: float
    z: float
    rx: float
    ry: float
    rz: float

    @classmethod
    def from_list(cls, values: Sequence[float]) -> Pose:
        if len(values) != 6:
            raise ValueError(f"a pose needs 6 numbers [x, y, z, rx, ry, rz], got {len(values)}")
        return cls(*(float(v) for v in values))

    def as_list(self) -> list[float]:
        return [self.x, self.y, self.z, self.rx, self.ry, self.rz]

    @property
    def position_m(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    @property
    def rotvec(self) -> np.ndarray:
        return np.array([self.rx, self.ry, self.rz])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a colour image (depth is aligned to colour), in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RGBDFrame:
    """One aligned colour + depth capture.

    Attributes:
        color: uint8 H×W×3, RGB.
        depth_m: float32 H×W, metres along the optical axis; 0 where depth is invalid.
        intrinsics: of both images (depth is aligned to colour).
        timestamp_s: capture time on the cell's clock (sim time in simulation).
        camera: the camera's name in the cell config.
    """

    color: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    timestamp_s: float
    camera: str = ""
    frame_number: int = 0


class ArmMode(enum.Enum):
    DISCONNECTED = "disconnected"
    IDLE = "idle"
    MOVING = "moving"
    PROTECTIVE_STOP = "protective_stop"
    FAULT = "fault"


@dataclass(frozen=True)
class ArmStatus:
    """What an arm reports about itself; never raises to be read.

    Attributes:
        mode: what the arm does now.
        connected: the link is open and live.
        protective_stop: the controller holds a protective stop (`cell recover` clears it).
        fault: why the arm cannot move, or "".
        active: control is taken (`activate()`): only then does the arm accept motion.
        robot_mode: the controller's robot mode as RTDE reports it (UR: 7 = running), or None.
        safety_mode: the controller's safety mode (UR: 1 normal, 3 protective stop), or None.
        program_running: a program (ours or another) runs on the controller, or None if unknown.
        software_version: the controller's software version, or "".
        serial: the controller's serial number, or "".
        blocked: the last move was stopped by contact before its end (simulated arm).
    """

    mode: ArmMode
    connected: bool
    protective_stop: bool = False
    fault: str = ""
    active: bool = False
    robot_mode: int | None = None
    safety_mode: int | None = None
    program_running: bool | None = None
    software_version: str = ""
    serial: str = ""
    blocked: bool = False


@dataclass(frozen=True)
class RegulatorStatus:
    """What a pressure regulator reports about itself; never raises to be read.

    Attributes:
        connected: the link is open and the device answers.
        setpoint_kpa: the last setpoint this cell sent (kPa gauge).
        pressure_kpa: the measured pressure (kPa gauge; NaN when it could not be read).
        fault: the device's fault or the link's error, or "".
        active: control is taken (`activate()`): only then are setpoints sent.
        register_map: the name of the register map the driver speaks, or "".
        endpoint: where the device is (host:port, serial port@baud), or "".
        status_word / warning_word / error_word: the raw 16-bit words, where the map has them.
        busy / target_reached: bits of the status word, where the map names them.
    """

    connected: bool
    setpoint_kpa: float
    pressure_kpa: float
    fault: str = ""
    active: bool = False
    register_map: str = ""
    endpoint: str = ""
    status_word: int | None = None
    warning_word: int | None = None
    error_word: int | None = None
    busy: bool | None = None
    target_reached: bool | None = None


@dataclass(frozen=True)
class CameraStatus:
    """What a camera reports about itself; never raises to be read.

    Attributes:
        connected: streaming.
        frames: frames captured through `capture()` since connect.
        fault: the last capture's error, or "".
        model / serial / firmware: as the device reports them, or "".
        depth_scale_m: metres per raw depth unit, or None before connect / for a rendered camera.
        frames_dropped: gaps in the device's frame numbers between captures since connect.
    """

    connected: bool
    frames: int
    fault: str = ""
    model: str = ""
    serial: str = ""
    firmware: str = ""
    depth_scale_m: float | None = None
    frames_dropped: int = 0


@dataclass(frozen=True)
class PathPoint:
    """One via point of a blended moveL path: the pose, the segment's speed and acceleration
    towards it, and the radius within which the path may round it (0: stop there)."""

    pose: Pose
    speed_mps: float
    accel_mps2: float
    blend_m: float = 0.0


@runtime_checkable
class Arm(Protocol):
    """A robot arm with UR RTDE semantics. Moves start and return at once; poll `is_moving`."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> None:
        """Start a straight-line TCP move to `pose`; returns immediately."""
        ...

    def move_path(self, points: Sequence[PathPoint]) -> None:
        """Start straight-line TCP moves through `points` as one motion, each via point rounded
        within its blend radius (UR's moveL path); returns immediately."""
        ...

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        """Start a joint-space move to `q_rad`; returns immediately."""
        ...

    def stop(self, decel_mps2: float = 2.0) -> None:
        """Decelerate and abandon the current move."""
        ...

    def is_moving(self) -> bool:
        """True while a move runs. Raises ProtectiveStopError / DeviceNotConnectedError."""
        ...

    def tcp_pose(self) -> Pose: ...

    def joint_positions(self) -> list[float]: ...

    def status(self) -> ArmStatus: ...


@runtime_checkable
class PressureRegulator(Protocol):
    """A ± pressure regulator feeding the soft gripper (kPa gauge; negative opens the fingers)."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def set_pressure(self, pressure_kpa: float) -> None: ...

    def pressure(self) -> float:
        """The measured pressure in kPa."""
        ...

    def vent(self) -> None:
        """Go to atmospheric pressure (0 kPa): the safe state."""
        ...

    def status(self) -> RegulatorStatus: ...


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera (RealSense-like). Extrinsics come from config (hand–eye calibration)."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def capture(self) -> RGBDFrame:
        """The next aligned frame. Raises DeviceTimeoutError if none arrives in time."""
        ...

    def intrinsics(self) -> Intrinsics: ...

    def status(self) -> CameraStatus: ...
