"""`cell check` against emulated real devices: fake UR, Modbus emulator, RealSense recordings."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

import cell.app.commands.devices  # noqa: F401  (registers check / recover on the app)
from cell.app.cli import app
from cell.base.errors import ConfigError
from cell.runtime.config_loading import load_config
from cell.runtime.device_check import check_devices
from cell.runtime.factory import build_cell
from tests.drivers.conftest import UR_PORTS, FakeUR, emulated_device_file, port_listening, wait_until
from tests.drivers.regulator_emulator import EmulatorServer, RegulatorModel, free_tcp_port
from tests.drivers.synthetic_realsense import record, step_scene


@pytest.fixture(autouse=True)
def _quiet_pymodbus() -> None:
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("rec")
    return {
        "bin_camera": record(replace(step_scene(), serial="BIN01"), out / "bin.db3", frames=4),
        "tray_camera": record(replace(step_scene(), serial="TRAY01"), out / "tray.db3", frames=4),
    }


@pytest.fixture
def regulator() -> Iterator[EmulatorServer]:
    server = EmulatorServer(RegulatorModel()).start()
    try:
        yield server
    finally:
        server.stop()


def write_config(tmp_path: Path, regulator_port: int, recordings: dict[str, Path]) -> Path:
    cams = {
        name: {"backend": "realsense", "playback_file": str(path), "serial": serial, "warmup_frames": 1}
        for (name, path), serial in zip(recordings.items(), ("BIN01", "TRAY01"), strict=True)
    }
    return emulated_device_file(tmp_path / "emulated.yaml", regulator_port, cams)


def run_cli(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "250"})
    return result.exit_code, result.output


@pytest.mark.serial
def test_check_all_emulated_devices(
    tmp_path: Path, fake_ur: FakeUR, regulator: EmulatorServer, recordings: dict[str, Path]
) -> None:
    config = write_config(tmp_path, regulator.port, recordings)
    results = {r.device: r for r in check_devices(load_config(config))}
    assert [r.device for r in results.values()] == ["arm", "regulator", "bin_camera", "tray_camera"]
    assert all(r.ok for r in results.values()), [r.error for r in results.values()]
    assert "URSoftware 5.15" in results["arm"].version and "serial 20235500001" in results["arm"].version
    assert results["arm"].reading.startswith("TCP [0.4500, -0.0350, 0.2500] m, idle")
    assert results["regulator"].reading == "0.00 kPa"
    assert "map festo_pgva" in results["regulator"].version
    assert "BIN01" in results["bin_camera"].version and "TRAY01" in results["tray_camera"].version
    assert results["bin_camera"].reading == "64×48, median depth 0.600 m"
    code, output = run_cli("check", "--config", str(config))
    assert code == 0, output
    assert "all 4 devices answered" in output
    for text in ("ur_rtde", "modbus_tcp", "realsense", "URSoftware", "0.00 kPa"):
        assert text in output


@pytest.mark.serial  # needs the UR ports free
def test_check_names_each_failed_device_and_why(tmp_path: Path, recordings: dict[str, Path]) -> None:
    wait_until(lambda: not any(port_listening(p) for p in UR_PORTS), 15.0, "the UR ports to be free")
    broken = dict(recordings, tray_camera=tmp_path / "unplugged.db3")
    config = write_config(tmp_path, free_tcp_port(), broken)
    results = {r.device: r for r in check_devices(load_config(config))}
    assert results["bin_camera"].ok
    assert not results["arm"].ok and "cannot connect to the RTDE interface" in results["arm"].error
    assert not results["regulator"].ok and "cannot open Modbus TCP" in results["regulator"].error
    assert not results["tray_camera"].ok and "unplugged.db3 not found" in results["tray_camera"].error
    code, output = run_cli("check", "--config", str(config))
    assert code == 1
    for device in ("arm", "regulator", "tray_camera"):
        assert f"FAILED {device}" in output
    assert "FAILED bin_camera" not in output


def test_a_bad_option_is_a_config_error_naming_the_key(tmp_path: Path, recordings: dict[str, Path]) -> None:
    config = write_config(tmp_path, 5020, recordings)
    data = yaml.safe_load(config.read_text())
    data["devices"]["regulator"]["slave"] = 1
    config.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(app, ["check", "--config", str(config)])
    # cell.cli.main turns a CellError into a red message and exit code 2.
    assert isinstance(result.exception, ConfigError)
    assert "devices.regulator.slave" in str(result.exception) and "unknown key" in str(result.exception)


@pytest.mark.serial
def test_recover_command_clears_a_protective_stop(
    tmp_path: Path, fake_ur: FakeUR, recordings: dict[str, Path]
) -> None:
    config = write_config(tmp_path, 5020, recordings)
    assert fake_ur.dashboard("fake protective stop").startswith("fake")
    results = check_devices(load_config(config), ["arm"])
    assert "protective-stopped" in results[0].error
    code, output = run_cli("recover", "--config", str(config), "--yes")
    assert code == 0, output
    assert "Protective stop releasing" in output
    assert fake_ur.dashboard("safetystatus") == "Safetystatus: NORMAL"
    assert check_devices(load_config(config), ["arm"])[0].ok


@pytest.mark.serial
def test_check_never_stops_a_running_program_and_run_takes_control(
    tmp_path: Path, fake_ur: FakeUR, regulator: EmulatorServer, recordings: dict[str, Path]
) -> None:
    config = write_config(tmp_path, regulator.port, recordings)
    assert fake_ur.dashboard("load pick_demo.urp") == "Loading program: pick_demo.urp"
    assert fake_ur.dashboard("play") == "Starting program"
    regulator.model.setpoint_kpa = 5.0  # left by whoever drives the regulator now
    code, output = run_cli("check", "--config", str(config))
    assert code == 0, output
    assert fake_ur.dashboard("programState") == "PLAYING pick_demo.urp", "cell check stopped the program"
    assert fake_ur.dashboard("fake stopped programs") == ""
    assert regulator.model.writes == [] and regulator.model.setpoint_kpa == 5.0, "cell check wrote a setpoint"
    # `cell run`'s path: connect, then activate, takes control (and stops the program, as on a UR).
    cell = build_cell(load_config(config))
    try:
        cell.connect()
        assert fake_ur.dashboard("programState") == "PLAYING pick_demo.urp", "connect alone took control"
        assert not cell.arm.status().active
        cell.activate()
        assert fake_ur.dashboard("programState") == "PLAYING rtde_control"
        assert fake_ur.dashboard("fake stopped programs") == "pick_demo.urp"
        assert cell.arm.status().active and cell.regulator.status().active
        assert regulator.model.writes == [0.0] and regulator.model.enabled
    finally:
        cell.close()
    assert fake_ur.dashboard("programState").startswith("STOPPED")
