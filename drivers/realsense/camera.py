"""The HAL Camera on an Intel RealSense (pyrealsense2): colour + depth, depth aligned to colour.

The same pipeline code runs a live camera (chosen by serial number) or a `.db3` recording
(`playback_file`), which is how the tests drive it without hardware: frames synthesised on an
`rs.software_device` are recorded and played back through this pipeline. A recording plays each
of its framesets once, in the order of their frame numbers, one per capture (see
`RealSenseCamera._next_playback_frames`), so a recorded sequence pairs frame for frame with the
captures of whatever drives the camera.
"""

from __future__ import annotations

import datetime
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cell.base.devices import DeviceLifecycle
from cell.base.errors import ConfigError, DeviceFaultError, DeviceNotConnectedError, DeviceTimeoutError
from cell.base.hal import CameraStatus, Intrinsics, RGBDFrame
from drivers.realsense.options import RealSenseOptions

if TYPE_CHECKING:
    from cell.base.devices import DeviceContext

log = logging.getLogger(__name__)


def _import_rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise ConfigError(
            f"the realsense backend needs pyrealsense2 ({exc}; on Debian it also needs libusb-1.0-0); "
            "install the hardware extras: pip install -e '.[hardware]'"
        ) from None
    return rs


class RealSenseCamera(DeviceLifecycle):
    """An RGB-D RealSense (D400-like). `capture()` returns colour RGB uint8 and depth in metres.

    `connect()` starts streaming (a camera only reads, so there is no control to take and
    `activate()` is the lifecycle's no-op)."""

    Options = RealSenseOptions

    def __init__(self, name: str, options: RealSenseOptions, playback_path: Path | None = None) -> None:
        self.name = name
        self.options = options
        self.playback_path = playback_path
        self._pipe: Any = None
        self._align: Any = None
        self._depth_scale_m = 0.0
        self._intrinsics: Intrinsics | None = None
        self._frames = 0
        self._dropped = 0
        self._last_frame_number: int | None = None
        self._info: dict[str, str] = {}
        self._fault = ""

    @classmethod
    def create(cls, name: str, options: RealSenseOptions, ctx: DeviceContext) -> RealSenseCamera:
        path = ctx.resolve(options.playback_file) if options.playback_file else None
        return cls(name, options, path)

    @property
    def depth_scale_m(self) -> float:
        """Metres per depth unit, as the device reports it."""
        return self._depth_scale_m

    @property
    def is_connected(self) -> bool:
        return self._pipe is not None

    def connect(self) -> None:
        """Open the camera (or the recording), start the streams and drop the warm-up frames.

        Steps: configure the source (a recording, or the chosen live camera and its two
        streams), start the pipeline, read the device (rewinding a recording, checking the
        serial, taking the depth scale and colour intrinsics; the pipeline stops again if that
        fails), then reset the frame counters and drop the warm-up frames (a live camera's here,
        a recording's by number at its first capture)."""
        if self._pipe is not None:
            return
        rs = _import_rs()
        cfg = self._source_config(rs)
        pipe, profile = self._start_pipeline(rs, cfg)
        try:
            self._read_device(rs, profile)
        except RuntimeError as exc:
            pipe.stop()
            raise DeviceFaultError(
                f"RealSense without usable depth + colour streams: {exc}", device=self.name
            ) from None
        except DeviceNotConnectedError:
            pipe.stop()
            raise
        self._begin_streaming(rs, pipe)

    def _is_playback(self) -> bool:
        return self.playback_path is not None or bool(self.options.playback_file)

    def _source_config(self, rs: Any) -> Any:
        """An `rs.config` for the recording, or for the chosen live camera's depth and colour."""
        o = self.options
        cfg = rs.config()
        if self._is_playback():
            path = self.playback_path or Path(o.playback_file or "")
            if not path.is_file():
                raise DeviceNotConnectedError(f"playback file {path} not found", device=self.name)
            cfg.enable_device_from_file(str(path), repeat_playback=o.repeat_playback)
        else:
            cfg.enable_device(self._live_serial(rs))
            cfg.enable_stream(rs.stream.depth, o.width, o.height, rs.format.z16, o.fps)
            cfg.enable_stream(rs.stream.color, o.width, o.height, rs.format.rgb8, o.fps)
        return cfg

    def _live_serial(self, rs: Any) -> str:
        """The serial of the connected camera to open: `options.serial`, or the only one."""
        o = self.options
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise DeviceNotConnectedError(
                "no RealSense camera found (USB 3 cable? udev rules?)", device=self.name
            )
        if o.serial is None and len(serials) > 1:
            raise ConfigError(
                f"devices.{self.name}: several RealSense cameras are connected ({', '.join(serials)}); "
                "set `serial` to choose one"
            )
        serial = o.serial or serials[0]
        if serial not in serials:
            raise DeviceNotConnectedError(
                f"RealSense {serial} not found; connected: {', '.join(serials)}", device=self.name
            )
        return serial

    def _start_pipeline(self, rs: Any, cfg: Any) -> tuple[Any, Any]:
        """A started `rs.pipeline` and its profile."""
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as exc:
            raise DeviceNotConnectedError(
                f"cannot start the RealSense pipeline: {exc}", device=self.name
            ) from None
        return pipe, profile

    def _read_device(self, rs: Any, profile: Any) -> None:
        """Rewind a recording, read the device info, check the serial, and take the depth scale
        and the colour stream's intrinsics."""
        device = profile.get_device()
        if self._is_playback():
            self._rewind_playback(device)
        self._info = {
            key: device.get_info(info) if device.supports(info) else ""
            for key, info in (
                ("name", rs.camera_info.name),
                ("serial", rs.camera_info.serial_number),
                ("firmware", rs.camera_info.firmware_version),
            )
        }
        o = self.options
        if o.serial is not None and self._info["serial"] != o.serial:
            raise DeviceNotConnectedError(
                f"RealSense {o.serial} not found; the source holds {self._info['serial'] or 'no serial'}",
                device=self.name,
            )
        self._depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = Intrinsics(ci.width, ci.height, ci.fx, ci.fy, ci.ppx, ci.ppy)

    @staticmethod
    def _rewind_playback(device: Any) -> None:
        """Playback starts in real time with pipe.start; rewind once it waits for the reader."""
        playback = device.as_playback()
        playback.pause()
        playback.set_real_time(False)
        playback.seek(datetime.timedelta(0))
        playback.resume()

    def _begin_streaming(self, rs: Any, pipe: Any) -> None:
        """Keep the pipeline, reset the frame counters and drop a live camera's warm-up frames
        (a recording's are dropped by number as it is read: `_next_playback_frames`)."""
        self._pipe = pipe
        self._align = rs.align(rs.stream.color)
        self._frames = 0
        self._dropped = 0
        self._last_frame_number = None
        if not self._is_playback():
            for _ in range(self.options.warmup_frames):
                self._wait()
        log.info(
            "%s: %s %s (firmware %s) streaming",
            self.name,
            self._info["name"],
            self._info["serial"],
            self._info["firmware"] or "?",
        )

    def close(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as exc:
                log.warning("%s: stopping the pipeline: %s", self.name, exc)

    def _wait(self) -> Any:
        if self._pipe is None:
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
        timeout_ms = int(self.options.frame_timeout_s * 1000)
        try:
            ok, frames = self._pipe.try_wait_for_frames(timeout_ms)
        except RuntimeError as exc:
            self._fault = str(exc)
            raise DeviceNotConnectedError(f"RealSense stream failed: {exc}", device=self.name) from None
        if not ok:
            self._fault = "frame timeout"
            raise DeviceTimeoutError(
                f"no frame within {self.options.frame_timeout_s} s (camera unplugged, or recording ended)",
                device=self.name,
            )
        return frames

    def _next_playback_frames(self) -> Any:
        """The recording's next frameset: each one once, in the order of its frame number.

        `pipe.start` plays the file in real time until `_rewind_playback` takes, so its first
        framesets can arrive twice (once from before the rewind) and the first one or two can be
        lost. The warm-up is the framesets numbered below `warmup_frames` (a recording numbers
        its frames from 0, as `rs.software_device` recordings and a stream recorded from its
        start do), and after the first capture a frameset numbered no later than the last one
        captured is dropped: with `warmup_frames` of 2 or more, capture k returns frame
        `warmup_frames + k` whatever the race did. With `repeat_playback` the numbers start
        again at each pass, so nothing is dropped after the first capture."""
        o = self.options
        while True:
            frames = self._wait()
            color = frames.get_color_frame()
            if not color:
                return frames  # capture() reports the incomplete frameset
            number = int(color.get_frame_number())
            last = self._last_frame_number
            if last is None and number < o.warmup_frames:
                continue
            if last is not None and number <= last and not o.repeat_playback:
                continue
            return frames

    def capture(self) -> RGBDFrame:
        frames = self._next_playback_frames() if self._is_playback() else self._wait()
        aligned = self._align.process(frames)
        depth = aligned.get_depth_frame()
        color = aligned.get_color_frame()
        if not depth or not color:
            self._fault = "incomplete frameset"
            raise DeviceFaultError("frameset without both depth and colour", device=self.name)
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._depth_scale_m)
        rgb = np.array(color.get_data(), dtype=np.uint8, copy=True)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise DeviceFaultError(
                f"colour frame of shape {rgb.shape}, expected H×W×3 rgb8", device=self.name
            )
        number = int(color.get_frame_number())
        if self._last_frame_number is not None:
            self._dropped += max(0, number - self._last_frame_number - 1)
        self._last_frame_number = number
        self._frames += 1
        self._fault = ""
        assert self._intrinsics is not None
        return RGBDFrame(
            color=rgb,
            depth_m=depth_m,
            intrinsics=self._intrinsics,
            timestamp_s=time.monotonic(),
            camera=self.name,
            frame_number=number,
        )

    def intrinsics(self) -> Intrinsics:
        if self._intrinsics is None:
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
        return self._intrinsics

    def status(self) -> CameraStatus:
        return CameraStatus(
            connected=self._pipe is not None,
            frames=self._frames,
            fault=self._fault,
            model=self._info.get("name", ""),
            serial=self._info.get("serial", ""),
            firmware=self._info.get("firmware", ""),
            depth_scale_m=self._depth_scale_m or None,
            frames_dropped=self._dropped,
        )

    def version(self) -> str:
        i = self._info
        return " ".join(
            p
            for p in (
                i.get("name", ""),
                i.get("serial", ""),
                f"fw {i['firmware']}" if i.get("firmware") else "",
            )
            if p
        )
