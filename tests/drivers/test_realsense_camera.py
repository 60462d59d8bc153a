"""RealSenseCamera: synthetic frames → .db3 recording → the driver's own pipeline (playback)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cell.base.errors import DeviceNotConnectedError, DeviceTimeoutError
from drivers.realsense.camera import RealSenseCamera
from tests.drivers.synthetic_realsense import DEPTH_UNITS_M, record, step_scene


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(step_scene(), tmp_path_factory.mktemp("rs") / "scene.db3", frames=4)


def camera(path: Path, **kw: object) -> RealSenseCamera:
    settings: dict[str, object] = {"warmup_frames": 1, "frame_timeout_s": 2.0, **kw}
    opts = RealSenseCamera.Options(playback_file=str(path), **settings)  # type: ignore[arg-type]
    return RealSenseCamera("bin_camera", opts, path)


def test_the_frame_carries_the_depth_and_intrinsics_that_went_in(recording: Path) -> None:
    scene = step_scene()
    with camera(recording) as cam:
        assert cam.depth_scale_m == pytest.approx(DEPTH_UNITS_M)
        frame = cam.capture()
    k = frame.intrinsics
    assert (k.width, k.height) == (scene.width, scene.height)
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((scene.fx, scene.fy, scene.cx, scene.cy))
    assert frame.camera == "bin_camera"
    assert frame.color.dtype == np.uint8 and frame.color.shape == (scene.height, scene.width, 3)
    assert np.array_equal(frame.color, scene.color)
    assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == (scene.height, scene.width)
    expected_m = scene.depth_units.astype(np.float32) * DEPTH_UNITS_M
    valid = frame.depth_m > 0
    # librealsense's align leaves rounding holes and may shift a depth edge by a pixel.
    assert valid.mean() > 0.9
    same = np.isclose(frame.depth_m, expected_m, atol=1e-6) & valid
    assert same.sum() / valid.sum() > 0.95
    box = (slice(14, 22), slice(18, 30))
    assert np.median(frame.depth_m[box][valid[box]]) == pytest.approx(0.5, abs=1e-6)
    assert np.median(frame.depth_m[40:, 40:][valid[40:, 40:]]) == pytest.approx(0.6, abs=1e-6)


def test_depth_is_aligned_to_the_colour_image(tmp_path: Path) -> None:
    # The depth camera sees twice the field of view: its box (rows 12-23, cols 16-31) lands on
    # about rows 1-24, cols 1-32 of the colour image once aligned.
    scene = replace(step_scene(), depth_focal_scale=0.5)
    path = record(scene, tmp_path / "wide_depth.db3", frames=3)
    with camera(path) as cam:
        frame = cam.capture()
    assert (frame.intrinsics.fx, frame.intrinsics.fy) == pytest.approx((scene.fx, scene.fy))
    corner = frame.depth_m[4:10, 4:14]
    assert scene.depth_units[4:10, 4:14].min() == 600, "floor in the raw depth image"
    assert np.median(corner[corner > 0]) == pytest.approx(0.5, abs=1e-6), "box once aligned to colour"
    floor = frame.depth_m[30:, 40:]
    assert np.median(floor[floor > 0]) == pytest.approx(0.6, abs=1e-6)


def test_warmup_and_frame_timeout(tmp_path: Path) -> None:
    # Recorded through a syncer, the last frameset or two may not reach the file, so record
    # more than the warm-up and two captures need, then read until the recording runs out.
    path = record(step_scene(), tmp_path / "long.db3", frames=10)
    with camera(path, warmup_frames=4, frame_timeout_s=0.5) as cam:
        numbers = [cam.capture().frame_number, cam.capture().frame_number]
        # Frames are numbered from 0. While playback starts, the driver's rewind races the first
        # framesets (frame 0 lost, or one delivered twice); the driver drops the warm-up by
        # number and never returns a frameset twice, so the captures start at frame 4 exactly.
        assert numbers == [4, 5], "warm-up dropped by number, the rest in order"
        with pytest.raises(DeviceTimeoutError, match="no frame within"):
            for _ in range(10):
                numbers.append(cam.capture().frame_number)
        assert numbers == sorted(set(numbers)), "frames come in order, none twice"
        assert cam.status().fault == "frame timeout"
        assert cam.status().frames == len(numbers)
        gaps = sum(b - a - 1 for a, b in zip(numbers, numbers[1:], strict=False))
        assert cam.status().frames_dropped == gaps, "gaps in the frame numbers are counted as drops"


def test_serial_selection(recording: Path) -> None:
    with camera(recording, serial="SW0001") as cam:
        status = cam.status()
        assert status.serial == "SW0001" and status.firmware == "5.16.0.1"
        assert status.depth_scale_m == pytest.approx(DEPTH_UNITS_M)
        assert "fw 5.16.0.1" in cam.version()
    with pytest.raises(DeviceNotConnectedError, match="RealSense WRONG not found"):
        camera(recording, serial="WRONG").connect()


def test_no_camera_and_no_file_are_not_connected(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotConnectedError, match="not found"):
        camera(tmp_path / "missing.db3").connect()
    live = RealSenseCamera("tray_camera", RealSenseCamera.Options(serial="123456789"))
    with pytest.raises(DeviceNotConnectedError, match="RealSense"):
        live.connect()  # no camera on this machine (or not that one)
