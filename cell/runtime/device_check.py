"""`cell check`: connect to every configured device, one at a time, and take one live reading.

Each device is built through the registry on its own (so one broken device never hides the
others), connected, read, and closed again. The check only connects and never calls
`activate()`: a device is read, never moved, actuated or stopped (a UR arm gets RTDE receive
and the dashboard, never RTDE control, so a program running on it keeps running). It works
with whatever backend the registry builds: real drivers report their firmware / software
version through an optional `version()`; sim devices simply say which class they are.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.base.config import LoadedConfig
from cell.base.devices import DeviceContext
from cell.base.errors import CellError
from cell.base.hal import Arm, Camera, PressureRegulator
from cell.runtime.factory import device_context
from cell.runtime.registry import BACKENDS, device_options

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DeviceCheck:
    device: str
    backend: str
    connected: bool
    version: str = ""
    reading: str = ""
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.connected and not self.error


def _reading(device: Any) -> str:
    if isinstance(device, Arm):
        pose = device.tcp_pose()
        status = device.status()
        xyz = ", ".join(f"{v:.4f}" for v in pose.position_m)
        return f"TCP [{xyz}] m, {status.mode.value}"
    if isinstance(device, PressureRegulator):
        return f"{device.pressure():.2f} kPa"
    if isinstance(device, Camera):
        frame = device.capture()
        valid = frame.depth_m[frame.depth_m > 0]
        depth = f"median depth {float(np.median(valid)):.3f} m" if valid.size else "no valid depth"
        return f"{frame.color.shape[1]}×{frame.color.shape[0]}, {depth}"
    raise CellError(f"{type(device).__name__} implements no HAL protocol")


def _version(device: Any) -> str:
    version = getattr(device, "version", None)
    try:
        return str(version()) if callable(version) else type(device).__name__
    except Exception as exc:
        return f"? ({_text(exc)})"


def check_device(name: str, loaded: LoadedConfig, ctx: DeviceContext) -> DeviceCheck:
    """Build, connect (never activate), read and close `devices.<name>`; never raises."""
    backend = getattr(loaded.config.devices, name).backend
    # A bug in one backend (not only a CellError) must not hide the state of the others.
    try:
        cls, options = device_options(loaded, name)
        device = cls.create(name, options, ctx)
    except Exception as exc:
        return DeviceCheck(name, backend, connected=False, error=_text(exc))
    try:
        device.connect()
    except Exception as exc:
        _close(device, name)
        return DeviceCheck(name, backend, connected=False, version=_version(device), error=_text(exc))
    try:
        return DeviceCheck(name, backend, connected=True, version=_version(device), reading=_reading(device))
    except Exception as exc:
        return DeviceCheck(name, backend, connected=True, version=_version(device), error=_text(exc))
    finally:
        _close(device, name)


def _text(exc: Exception) -> str:
    return str(exc) if isinstance(exc, CellError) else f"{type(exc).__name__}: {exc}"


def _close(device: Any, name: str) -> None:
    try:
        device.close()
    except Exception as exc:
        log.warning("%s: closing after the check: %s", name, _text(exc))


def check_devices(loaded: LoadedConfig, devices: Iterable[str] | None = None) -> list[DeviceCheck]:
    """Check `devices` (default: all of `devices:`) in config order; never raises for a device."""
    ctx = device_context(loaded)
    return [check_device(name, loaded, ctx) for name in (devices or BACKENDS)]
