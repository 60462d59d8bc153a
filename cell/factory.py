"""The device factory: the only place that knows which backend a config names.

Each device of `devices:` names a `backend`; the registry below maps it to a class that has
an `Options` pydantic model (its extra keys) and a `create(name, options, ctx)` classmethod.
Driver modules import their hardware SDKs lazily, so a sim-only machine never needs them.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from cell.clock import Clock, SimClock, WallClock
from cell.config import CellConfig, LoadedConfig, format_validation_error
from cell.errors import CellError, ConfigError
from cell.gripper import SoftGripper
from cell.hal import Camera
from cell.parts import PartSpec, load_library
from cell.safety import SafeArm, SafeRegulator

if TYPE_CHECKING:
    from sim_backend.world import SimWorld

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


@dataclass
class BuildContext:
    loaded: LoadedConfig
    library: dict[str, PartSpec]
    seed: int
    bin_part: str
    bin_count: int
    _world: SimWorld | None = None

    @property
    def config(self) -> CellConfig:
        return self.loaded.config

    def world(self) -> SimWorld:
        """The one MuJoCo world shared by every sim device (built on first use)."""
        if self._world is None:
            from sim_backend.world import SimWorld

            self._world = SimWorld.build(
                self.config, self.library, seed=self.seed, bin_part=self.bin_part, bin_count=self.bin_count
            )
        return self._world


@dataclass
class Cell:
    """Everything the tree drives: devices (behind safety wrappers), the gripper model, the clock."""

    loaded: LoadedConfig
    library: dict[str, PartSpec]
    arm: SafeArm
    regulator: SafeRegulator
    gripper: SoftGripper
    cameras: dict[str, Camera]
    clock: Clock
    world: SimWorld | None = None
    backends: dict[str, str] = field(default_factory=dict)
    faults: Any = None  # sim_backend.faults.FaultInjector when `sim.faults` is configured

    @property
    def config(self) -> CellConfig:
        return self.loaded.config

    def connect(self) -> None:
        for dev in (self.arm, self.regulator, *self.cameras.values()):
            dev.connect()

    def close(self) -> None:
        """Leave the cell safe: vent the gripper, stop the arm, close every device."""
        errors: list[str] = []
        for action in (self.regulator.vent, self.arm.stop):
            try:
                action()
            except CellError as exc:
                errors.append(str(exc))
        for dev in (self.arm, self.regulator, *self.cameras.values()):
            try:
                dev.close()
            except CellError as exc:
                errors.append(str(exc))
        if errors:
            raise CellError("closing the cell: " + "; ".join(errors))

    def __enter__(self) -> Cell:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_cell(
    loaded: LoadedConfig,
    *,
    seed: int | None = None,
    bin_part: str | None = None,
    bin_count: int | None = None,
) -> Cell:
    """Build (not connect) every device the config names, sharing one sim world if any is sim."""
    cfg = loaded.config
    library = load_library(loaded.resolve(cfg.parts_dir))
    part = bin_part or cfg.sim.bin_part
    if part not in library:
        raise ConfigError(
            f"sim.bin_part: unknown part '{part}'; the library has: {', '.join(sorted(library))}"
        )
    ctx = BuildContext(
        loaded,
        library,
        seed=cfg.sim.seed if seed is None else seed,
        bin_part=part,
        bin_count=cfg.sim.bin_count if bin_count is None else bin_count,
    )
    devices: dict[str, Any] = {}
    backends: dict[str, str] = {}
    for name in BACKENDS:
        cls, options = device_options(loaded, name)
        devices[name] = cls.create(name, options, ctx)
        backends[name] = getattr(cfg.devices, name).backend
    any_real = any(b != "sim" for b in backends.values())
    world = ctx._world
    faults = None
    if world is not None and cfg.sim.faults is not None:
        from sim_backend.faults import wrap_devices

        faults = wrap_devices(devices, world, cfg.sim.faults)
    clock: Clock = SimClock(world, realtime=any_real) if world is not None else WallClock()
    arm = SafeArm(devices["arm"], cfg.safety)
    regulator = SafeRegulator(devices["regulator"], cfg.safety)
    return Cell(
        loaded=loaded,
        library=library,
        arm=arm,
        regulator=regulator,
        gripper=SoftGripper(regulator, cfg.gripper),
        cameras={"bin_camera": devices["bin_camera"], "tray_camera": devices["tray_camera"]},
        clock=clock,
        world=world,
        backends=backends,
        faults=faults,
    )
