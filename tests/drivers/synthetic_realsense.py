"""Synthetic RealSense recordings: frames built on `rs.software_device`, recorded to `.db3`.

pyrealsense2 2.59 cannot put a software device into a pipeline, but it can record one; the
recording then plays back through the driver's own pipeline code path. `record` repeats one
scene; `record_sequence` records one scene per frame, numbered from 0 in order (the driver plays
each frame once, in that order: `drivers.realsense.camera`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from cell.base.hal import RGBDFrame

DEPTH_UNITS_M = 0.001


@dataclass(frozen=True)
class SyntheticScene:
    """What goes into the recording: colour (RGB), depth (device units) and intrinsics.

    The depth stream has the colour intrinsics with focal lengths × `depth_focal_scale`
    (1.0: the two images coincide pixel for pixel; identity extrinsics either way); the device
    reports `depth_units_m` metres per depth unit.
    """

    color: np.ndarray
    depth_units: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    serial: str = "SW0001"
    firmware: str = "5.16.0.1"
    depth_focal_scale: float = 1.0
    depth_units_m: float = DEPTH_UNITS_M

    @property
    def height(self) -> int:
        return int(self.depth_units.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth_units.shape[1])


def step_scene(width: int = 64, height: int = 48) -> SyntheticScene:
    """A 0.6 m floor with a 0.5 m box on it, and a colour ramp to tell pixels apart."""
    depth = np.full((height, width), 600, np.uint16)
    depth[height // 4 : height // 2, width // 4 : width // 2] = 500
    color = np.zeros((height, width, 3), np.uint8)
    color[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    color[..., 1] = np.linspace(0, 255, height, dtype=np.uint8)[:, None]
    color[..., 2] = 77
    return SyntheticScene(color, depth, fx=52.0, fy=51.0, cx=31.5, cy=23.25)


def scene_of_frame(
    frame: RGBDFrame, *, serial: str = "SW0001", depth_units_m: float = DEPTH_UNITS_M
) -> SyntheticScene:
    """A HAL frame (a sim camera's, say) as a scene: its colour, its depth in device units
    (invalid stays 0) and its intrinsics."""
    k = frame.intrinsics
    depth = np.rint(np.nan_to_num(frame.depth_m, nan=0.0) / depth_units_m)
    units = np.clip(depth, 0, np.iinfo(np.uint16).max).astype(np.uint16)
    return SyntheticScene(
        np.ascontiguousarray(frame.color, dtype=np.uint8),
        units,
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        serial=serial,
        depth_units_m=depth_units_m,
    )


def _intrinsics(scene: SyntheticScene, focal_scale: float = 1.0) -> rs.intrinsics:
    i = rs.intrinsics()
    i.width, i.height = scene.width, scene.height
    i.fx, i.fy, i.ppx, i.ppy = scene.fx * focal_scale, scene.fy * focal_scale, scene.cx, scene.cy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def record(scene: SyntheticScene, path: Path, frames: int = 4) -> Path:
    """Record `frames` identical depth + colour pairs of `scene` to `path` (.db3)."""
    return record_sequence([scene] * frames, path)


def record_sequence(scenes: Sequence[SyntheticScene], path: Path) -> Path:
    """Record frame n = `scenes[n]` (depth + colour, numbered n) to `path` (.db3). The device
    (size, intrinsics, depth units, serial) is the first scene's; every scene must match its size."""
    if not scenes:
        raise ValueError("record_sequence needs at least one scene")
    first = scenes[0]
    for n, scene in enumerate(scenes):
        if (scene.width, scene.height) != (first.width, first.height):
            raise ValueError(
                f"scene {n} is {scene.width}×{scene.height}, the device {first.width}×{first.height}"
            )
    dev = rs.software_device()
    depth_sensor = dev.add_sensor("Depth")
    color_sensor = dev.add_sensor("Color")
    streams = []
    for sensor, kind, uid, bpp, fmt, focal_scale in (
        (depth_sensor, rs.stream.depth, 0, 2, rs.format.z16, first.depth_focal_scale),
        (color_sensor, rs.stream.color, 1, 3, rs.format.rgb8, 1.0),
    ):
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = first.width, first.height, 30, bpp, fmt
        vs.intrinsics = _intrinsics(first, focal_scale)
        streams.append(sensor.add_video_stream(vs))
    depth_sensor.add_read_only_option(rs.option.depth_units, first.depth_units_m)
    identity = rs.extrinsics()
    identity.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    identity.translation = [0.0, 0.0, 0.0]
    streams[0].register_extrinsics_to(streams[1], identity)
    dev.create_matcher(rs.matchers.dlr_c)
    dev.register_info(rs.camera_info.name, "Software D415")
    dev.register_info(rs.camera_info.serial_number, first.serial)
    dev.register_info(rs.camera_info.firmware_version, first.firmware)
    recorder = rs.recorder(str(path), dev)
    sensors = recorder.query_sensors()
    for s in sensors:
        s.open(s.get_stream_profiles()[0])
        s.start(lambda f: None)
    for n, scene in enumerate(scenes):
        pixels = (np.ascontiguousarray(scene.depth_units), np.ascontiguousarray(scene.color))
        for sensor, profile, data, bpp in zip(
            (depth_sensor, color_sensor), streams, pixels, (2, 3), strict=True
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = data, bpp, first.width * bpp
            f.timestamp, f.domain, f.frame_number = n * 33.3, rs.timestamp_domain.hardware_clock, n
            f.profile = profile.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = first.depth_units_m
            sensor.on_video_frame(f)
        time.sleep(0.02)
    for s in sensors:
        s.stop()
        s.close()
    del recorder  # flushes and closes the file
    return path


def main() -> None:
    """Write a synthetic recording for a by-hand `cell check` (`playback_file:` in the config)."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("path", type=Path, help="output .db3 file")
    parser.add_argument("--frames", type=int, default=60, help="framesets (warm-up frames count too)")
    parser.add_argument("--serial", default="SW0001")
    args = parser.parse_args()
    record(replace(step_scene(), serial=args.serial), args.path, frames=args.frames)


if __name__ == "__main__":
    main()
