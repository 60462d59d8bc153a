"""Safety limits enforced in the HAL, whatever the backend: a command outside the configured
workspace box, speed and acceleration caps or pressure range is refused (SafetyLimitError)
before it reaches a device.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from cell.base.config import SafetyLimits
from cell.base.devices import DeviceWrapper
from cell.base.errors import SafetyLimitError
from cell.base.geometry import tool_tilt_rad
from cell.base.hal import Arm, ArmStatus, PathPoint, Pose, PressureRegulator, RegulatorStatus


class SafeArm(DeviceWrapper):
    """Wraps an Arm; checks every command against the limits first."""

    def __init__(self, arm: Arm, limits: SafetyLimits) -> None:
        self.inner = arm
        self.limits = limits

    def check_pose(self, pose: Pose) -> None:
        lo, hi = self.limits.workspace_min_m, self.limits.workspace_max_m
        for axis, value, a, b in zip("xyz", pose.position_m, lo, hi, strict=True):
            if not a <= value <= b:
                raise SafetyLimitError(
                    f"target {axis}={value:.4f} m is outside the workspace box [{a}, {b}] "
                    "(safety.workspace_min_m / workspace_max_m)"
                )
        tilt_deg = math.degrees(tool_tilt_rad(pose))
        if tilt_deg > self.limits.max_tilt_deg:
            raise SafetyLimitError(
                f"target tool tilt {tilt_deg:.1f}° exceeds safety.max_tilt_deg={self.limits.max_tilt_deg}"
            )

    def _check_speed(self, speed: float, accel: float, max_speed: float, unit: str) -> None:
        if not 0.0 < speed <= max_speed:
            raise SafetyLimitError(f"speed {speed:.3f} {unit} is outside (0, {max_speed}] (safety limits)")
        if not 0.0 < accel <= self.limits.max_accel_mps2 * (max_speed / self.limits.max_speed_mps):
            raise SafetyLimitError(f"acceleration {accel:.3f} is outside the safety.max_accel_mps2 cap")

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> None:
        self.check_pose(pose)
        self._check_speed(speed_mps, accel_mps2, self.limits.max_speed_mps, "m/s")
        self.inner.move_linear(pose, speed_mps, accel_mps2)

    def move_path(self, points: Sequence[PathPoint]) -> None:
        """Every via point inside the workspace and every segment within the speed limits; a path
        rounds its corners within the blend radii, so the radius is bounded by the workspace too."""
        for p in points:
            self.check_pose(p.pose)
            self._check_speed(p.speed_mps, p.accel_mps2, self.limits.max_speed_mps, "m/s")
            if not 0.0 <= p.blend_m <= 0.1:
                raise SafetyLimitError(f"blend radius {p.blend_m} m outside [0, 0.1] m")
        self.inner.move_path(points)

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        self._check_speed(speed_radps, accel_radps2, self.limits.max_joint_speed_radps, "rad/s")
        self.inner.move_joint(q_rad, speed_radps, accel_radps2)

    def stop(self, decel_mps2: float = 2.0) -> None:
        self.inner.stop(decel_mps2)

    def is_moving(self) -> bool:
        return self.inner.is_moving()

    def tcp_pose(self) -> Pose:
        return self.inner.tcp_pose()

    def joint_positions(self) -> list[float]:
        return self.inner.joint_positions()

    def status(self) -> ArmStatus:
        return self.inner.status()


class SafeRegulator(DeviceWrapper):
    """Wraps a PressureRegulator; refuses setpoints outside the configured pressure range."""

    def __init__(self, regulator: PressureRegulator, limits: SafetyLimits) -> None:
        self.inner = regulator
        self.limits = limits

    def set_pressure(self, pressure_kpa: float) -> None:
        lo, hi = self.limits.pressure_min_kpa, self.limits.pressure_max_kpa
        if not (math.isfinite(pressure_kpa) and lo - 1e-9 <= pressure_kpa <= hi + 1e-9):
            raise SafetyLimitError(
                f"pressure setpoint {pressure_kpa} kPa is outside [{lo}, {hi}] kPa "
                "(safety.pressure_min_kpa / pressure_max_kpa)"
            )
        self.inner.set_pressure(pressure_kpa)

    def pressure(self) -> float:
        return self.inner.pressure()

    def vent(self) -> None:
        self.inner.vent()

    def status(self) -> RegulatorStatus:
        return self.inner.status()
