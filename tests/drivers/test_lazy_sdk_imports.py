"""Without the hardware SDKs, configs still load and a real backend fails with the install hint."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import pytest

from cell.base.errors import ConfigError
from drivers.modbus_regulator import ModbusRegulator
from drivers.realsense_camera import RealSenseCamera
from drivers.ur_arm import URArm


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
    import subprocess

    from tests.drivers.conftest import REPO

    code = (
        "import sys; sys.modules.update(dict.fromkeys(['rtde_control', 'rtde_receive', 'pyrealsense2']));"
        "from cell.runtime.config_loading import load_config; import cell.runtime.device_check;"
        "loaded = load_config('config/hil.yaml'); print(loaded.config.devices.arm.backend)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ur_rtde"
