"""Without the hardware SDKs, configs still load and a real backend fails with the install hint;
validating a config imports only the drivers' options modules, never a driver or its SDK."""

from __future__ import annotations

import importlib
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import pytest

from cell.base.errors import ConfigError
from cell.runtime.registry import BACKENDS
from drivers.modbus_regulator.regulator import ModbusRegulator
from drivers.realsense.camera import RealSenseCamera
from drivers.ur.arm import URArm
from tests.drivers.conftest import REPO

VENDOR_SDKS = ("rtde_control", "rtde_receive", "pyrealsense2", "pymodbus")
DRIVER_MODULES = (
    "drivers.ur.arm",
    "drivers.ur.dashboard",
    "drivers.modbus_regulator.regulator",
    "drivers.realsense.camera",
)
REAL_BACKENDS = sorted(
    {b for table in BACKENDS.values() for b in table.values() if b.device.startswith("drivers.")}
)


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)


def _loaded_modules_after(statement: str) -> set[str]:
    out = _run(f"import sys\n{statement}\nprint(' '.join(sorted(sys.modules)))")
    assert out.returncode == 0, out.stderr
    return set(out.stdout.split())


@pytest.mark.parametrize(
    ("modules", "device"),
    [
        (("rtde_control", "rtde_receive"), lambda: URArm("arm", URArm.Options(host="127.0.0.1"))),
        (("pyrealsense2",), lambda: RealSenseCamera("bin_camera", RealSenseCamera.Options())),
        (
            ("pymodbus", "pymodbus.client", "pymodbus.exceptions"),
            lambda: ModbusRegulator("regulator", ModbusRegulator.Options(transport="tcp", host="127.0.0.1")),
        ),
    ],
)
def test_missing_sdk_is_a_config_error_naming_the_extra(
    monkeypatch: pytest.MonkeyPatch, modules: tuple[str, ...], device: Callable[[], Any]
) -> None:
    for name in modules:
        monkeypatch.setitem(sys.modules, name, None)  # makes `import name` raise ImportError
    dev = device()  # building the device and its Options needs no SDK
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[hardware\]'"):
        dev.connect()


def test_hil_config_loads_without_any_sdk() -> None:
    blocked = ", ".join(repr(m) for m in VENDOR_SDKS)
    out = _run(
        f"import sys; sys.modules.update(dict.fromkeys([{blocked}]));"
        "from cell.runtime.config_loading import load_config; import cell.runtime.device_check;"
        "loaded = load_config('config/hil.yaml'); print(loaded.config.devices.arm.backend)"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ur_rtde"


def test_validating_the_hil_config_imports_no_driver_and_no_sdk() -> None:
    # The SDKs are installed here: had validation imported them, they would show in sys.modules.
    loaded = _loaded_modules_after(
        "from cell.runtime.config_loading import load_config; load_config('config/hil.yaml')"
    )
    assert {"drivers.ur.options", "drivers.modbus_regulator.options", "drivers.realsense.options"} <= loaded
    imported = sorted(m for m in loaded if m.split(".")[0] in VENDOR_SDKS or m in DRIVER_MODULES)
    assert imported == [], f"validating a config imported {imported}"


@pytest.mark.parametrize("backend", REAL_BACKENDS, ids=lambda b: b.options)
def test_each_options_module_imports_no_sdk_and_not_its_driver(backend: Any) -> None:
    module = backend.options.partition(":")[0]
    loaded = _loaded_modules_after(f"import {module}")
    imported = sorted(m for m in loaded if m.split(".")[0] in VENDOR_SDKS or m in DRIVER_MODULES)
    assert imported == [], f"{module} imported {imported}"


@pytest.mark.parametrize(
    "backend", sorted({b for table in BACKENDS.values() for b in table.values()}), ids=lambda b: b.device
)
def test_the_registry_options_are_the_device_classes_options(backend: Any) -> None:
    def load(ref: str) -> Any:
        module, _, attr = ref.partition(":")
        obj: Any = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj

    assert load(backend.device).Options is load(backend.options)
