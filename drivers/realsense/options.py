"""The `realsense` camera's config keys. Imports no SDK and not the driver, so validating a
config never loads `pyrealsense2`."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class RealSenseOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    serial: str | None = Field(
        default=None, min_length=1, description="pick this camera; default: the only one"
    )
    playback_file: str | None = Field(
        default=None, min_length=1, description="play a .db3 recording instead of a live camera"
    )
    repeat_playback: bool = False
    width: int = Field(default=640, gt=0, le=4096)
    height: int = Field(default=480, gt=0, le=4096)
    fps: int = Field(default=30, ge=1, le=300)
    warmup_frames: int = Field(default=15, ge=0, le=300, description="dropped at start (auto-exposure)")
    frame_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
