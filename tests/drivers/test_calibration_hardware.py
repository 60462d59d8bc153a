"""`cell calibrate cameras` on its hardware path: the `ur_rtde` arm against the fake UR controller,
the `modbus_tcp` regulator against its emulator and the `realsense` bin camera playing a `.db3`
of the board rendered by the sim at every pose the procedure visits
(`tests.drivers.calibration_recording`), with the sim camera 20 mm / 3° off its configured pose.
"""

from __future__ import annotations

import ast
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import Result
from typer.testing import CliRunner

import cell.app.commands.calibration  # noqa: F401  (registers `cell calibrate` on the app)
from cell.app.calibration.procedure import CalibrationRefused
from cell.app.calibration.run import pose_error
from cell.app.cli import app
from cell.base.geometry import pose_matrix
from cell.base.hal import Pose
from cell.runtime.calibration_file import read_calibration, utc_now
from cell.runtime.config_loading import load_config
from tests.drivers.calibration_recording import CalibrationRecording, record_calibration
from tests.drivers.conftest import REPO, FakeUR, emulated_device_file
from tests.drivers.regulator_emulator import EmulatorServer, RegulatorModel
from tests.drivers.synthetic_realsense import record, step_scene

VIEWS = 8  # planned views; the procedure captures one more (the centring view) and the home frame
WARMUP_FRAMES = 2
BIN_SERIAL = "BIN01"
# The calibrated pose against the rendering's true camera pose: the rig itself (the same
# procedure on the sim world, arm poses exact) measures 0.17 mm / 0.036° from 9 views; the
# hardware path must reproduce the rig's result, so the bounds only allow for the solve.
MAX_ERROR_MM = 0.5
MAX_ERROR_DEG = 0.1
# Hardware vs rig: the same pixels and, through RTDE's doubles, the same arm poses.
SAME_AS_RIG_MM = 1e-3
MOVE_LINE = re.compile(r"moveL to (\[[^\]]*\]) at ")


@pytest.fixture(autouse=True)
def _quiet_pymodbus() -> None:
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


def _sim_device_file(tmp_path: Path) -> Path:
    """config/sim.yaml with the cameras 20 mm / 3° off (the rig that renders the recordings)."""
    data = yaml.safe_load((REPO / "config/sim.yaml").read_text())
    data["include"] = str(REPO / "config/cell.yaml")
    data["parts_dir"] = str(REPO / "config/parts")
    data["models"] = {"density": str(REPO / "models/density.pt")}
    data["sim"]["calibration_error"] = {"translation_mm": 20.0, "rotation_deg": 3.0, "seed": 0}
    path = tmp_path / "sim.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _record(tmp: Path, name: str, *, board: bool) -> CalibrationRecording:
    loaded = load_config(_sim_device_file(tmp), calibration_missing_ok=True)
    return record_calibration(
        loaded,
        "bin_camera",
        tmp / f"{name}.db3",
        views=VIEWS,
        warmup_frames=WARMUP_FRAMES,
        serial=BIN_SERIAL,
        board=board,
    )


@pytest.fixture(scope="module")
def board_recording(tmp_path_factory: pytest.TempPathFactory) -> CalibrationRecording:
    return _record(tmp_path_factory.mktemp("board"), "bin_calibration", board=True)


@pytest.fixture(scope="module")
def no_board_recording(tmp_path_factory: pytest.TempPathFactory) -> CalibrationRecording:
    return _record(tmp_path_factory.mktemp("no_board"), "bin_no_board", board=False)


@pytest.fixture(scope="module")
def tray_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tray camera is connected with the cell but not calibrated: any recording will do."""
    return record(replace(step_scene(), serial="TRAY01"), tmp_path_factory.mktemp("tray") / "tray.db3")


@pytest.fixture
def regulator() -> Iterator[EmulatorServer]:
    server = EmulatorServer(RegulatorModel()).start()
    try:
        yield server
    finally:
        server.stop()


def _hardware_device_file(tmp_path: Path, regulator_port: int, bin_db3: Path, tray_db3: Path) -> Path:
    cameras = {
        "bin_camera": {
            "backend": "realsense",
            "playback_file": str(bin_db3),
            "serial": BIN_SERIAL,
            "warmup_frames": WARMUP_FRAMES,
        },
        "tray_camera": {
            "backend": "realsense",
            "playback_file": str(tray_db3),
            "serial": "TRAY01",
            "warmup_frames": 1,
        },
    }
    return emulated_device_file(
        tmp_path / "hardware.yaml", regulator_port, cameras, calibration={"file": "cal.yaml"}
    )


def _calibrate(config: Path) -> Result:
    return CliRunner().invoke(
        app,
        ["calibrate", "cameras", "--config", str(config), "--camera", "bin_camera", "--views", str(VIEWS)],
        input="y\n",  # the real arm's "is the cell clear?"
        env={"COLUMNS": "250"},
    )


def _commanded_moves(fake_ur: FakeUR) -> list[list[float]]:
    """Every moveL target the fake controller received, in order (from its log)."""
    return [ast.literal_eval(m.group(1)) for m in MOVE_LINE.finditer(fake_ur.log_path.read_text())]


@pytest.mark.serial
def test_calibrate_cameras_on_ur_rtde_and_realsense(
    tmp_path: Path,
    fake_ur: FakeUR,
    regulator: EmulatorServer,
    board_recording: CalibrationRecording,
    tray_recording: Path,
) -> None:
    rec = board_recording
    assert rec.run is not None and rec.captures == VIEWS + 2  # centring + planned views + home
    config = _hardware_device_file(tmp_path, regulator.port, rec.path, tray_recording)
    result = _calibrate(config)
    assert result.exit_code == 0, (result.output, result.exception)
    assert f"wrote {tmp_path / 'cal.yaml'}" in result.output

    # The arm went exactly where the recording was rendered: the same poses, in the same order.
    moves = _commanded_moves(fake_ur)
    assert len(moves) == len(rec.commanded)
    assert np.allclose(moves, [p.as_list() for p in rec.commanded], rtol=0.0, atol=1e-12)

    entry = read_calibration(tmp_path / "cal.yaml").cameras["bin_camera"]
    assert (entry.views_used, entry.views_skipped) == (VIEWS + 1, 0)
    assert entry.serial == BIN_SERIAL
    t_cal = pose_matrix(Pose.from_list(entry.pose_in_base))
    configured = load_config(_sim_device_file(tmp_path), calibration_missing_ok=True)
    before = pose_error(configured.config.cameras["bin_camera"].t_base_cam, rec.t_base_cam_true)
    assert before.translation_mm == pytest.approx(20.0, abs=0.01)
    after = pose_error(t_cal, rec.t_base_cam_true)
    assert after.translation_mm < MAX_ERROR_MM and after.rotation_deg < MAX_ERROR_DEG, after
    assert rec.run.result is not None
    same = pose_error(t_cal, rec.run.result.t_base_cam)
    assert same.translation_mm < SAME_AS_RIG_MM and same.rotation_deg < math.degrees(1e-6), same
    assert entry.residual_px == pytest.approx(rec.run.result.residual_px, abs=1e-3)

    # The home frame's depth, through the driver's alignment, registered the empty bin's floor.
    floor = read_calibration(tmp_path / "cal.yaml").containers["bin"]
    assert floor.camera == "bin_camera"
    bin_floor_z = configured.config.geometry.bin.floor_center_m[2]
    assert abs(floor.center_m[2] - bin_floor_z) < 1e-3 and floor.tilt_deg < 0.3, floor


@pytest.mark.serial
def test_a_board_never_seen_on_the_hardware_path_is_refused_and_the_file_in_force_stays(
    tmp_path: Path,
    fake_ur: FakeUR,
    regulator: EmulatorServer,
    no_board_recording: CalibrationRecording,
    tray_recording: Path,
) -> None:
    rec = no_board_recording
    assert rec.run is None and rec.captures == VIEWS + 1
    in_force = tmp_path / "cal.yaml"
    now = utc_now()
    in_force.write_text(
        yaml.safe_dump(
            {
                "created_utc": now,
                "cameras": {
                    "bin_camera": {
                        "serial": BIN_SERIAL,
                        "pose_in_base": [0.451, -0.149, 0.361, math.pi, 0.0, 0.0],
                        "residual_mm": 0.1,
                        "residual_px": 0.2,
                        "views_used": 9,
                        "method": "park",
                        "board_in_tool": [0.03, -0.05, 0.0, 0.0, 0.0, 0.0],
                        "calibrated_utc": now,
                    }
                },
            }
        )
    )
    before = in_force.read_text()
    config = _hardware_device_file(tmp_path, regulator.port, rec.path, tray_recording)
    result = _calibrate(config)
    assert isinstance(result.exception, CalibrationRefused), (result.output, result.exception)
    assert f"bin_camera: the calibration board was never seen in {VIEWS + 1} views" in str(result.exception)
    assert len(_commanded_moves(fake_ur)) == VIEWS + 1, "every view was visited before the refusal"
    assert in_force.read_text() == before
    assert sorted(p.name for p in tmp_path.glob("cal*.yaml")) == ["cal.yaml"], "no backup, nothing written"
