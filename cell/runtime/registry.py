"""The backend registry: the only place that names the classes behind each device's `backend:`.

Each device of `devices:` names a `backend`; `BACKENDS` maps it to a class with an `Options`
pydantic model (its extra keys) and a `create(name, options, ctx)` classmethod. Modules are
imported only when a backend is asked for, and driver options import no vendor SDK, so
validating a config never needs `ur_rtde` or `pyrealsense2`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from cell.base.config import LoadedConfig
from cell.base.devices import DeviceContext
from cell.base.errors import ConfigError
from cell.base.yaml_files import format_validation_error

if TYPE_CHECKING:
    from sim_backend.simulator import Simulator

SIM_BACKEND = "sim"

_CAMERAS = {
    "sim": "sim_backend.devices:SimCamera",
    "realsense": "drivers.realsense_camera:RealSenseCamera",
}
BACKENDS: dict[str, dict[str, str]] = {
    "arm": {"sim": "sim_backend.devices:SimArm", "ur_rtde": "drivers.ur_arm:URArm"},
    "regulator": {
        "sim": "sim_backend.devices:SimRegulator",
        "modbus_tcp": "drivers.modbus_regulator:ModbusRegulator",
        "modbus_rtu": "drivers.modbus_regulator:ModbusRegulator",
    },
    "bin_camera": _CAMERAS,
    "tray_camera": _CAMERAS,
}


def backend_class(device: str, backend: str) -> Any:
    known = BACKENDS[device]
    if backend not in known:
        raise ConfigError(
            f"devices.{device}.backend: unknown backend '{backend}'; known backends: {', '.join(known)}"
        )
    module_name, class_name = known[backend].split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"devices.{device}.backend: '{backend}' cannot be loaded ({exc}); "
            "install the hardware extras: pip install -e '.[hardware]'"
        ) from None
    return getattr(module, class_name)


def device_options(loaded: LoadedConfig, device: str) -> tuple[Any, BaseModel]:
    dev = getattr(loaded.config.devices, device)
    cls = backend_class(device, dev.backend)
    options = dict(dev.options)
    if device == "regulator" and dev.backend.startswith("modbus_"):
        options.setdefault("transport", dev.backend.removeprefix("modbus_"))
    try:
        parsed = cls.Options.model_validate(options)
    except ValidationError as exc:
        src = loaded.sources.get("devices", loaded.path)
        raise format_validation_error(exc, cls.Options, src, key_prefix=f"devices.{device}.") from None
    return cls, parsed


def validate_devices(loaded: LoadedConfig) -> None:
    for device in BACKENDS:
        device_options(loaded, device)


def simulator_of(ctx: DeviceContext) -> Simulator | None:
    """The simulator the sim devices of this build share, if any device is simulated."""
    from sim_backend.simulator import Simulator

    return ctx.find_shared(Simulator)
