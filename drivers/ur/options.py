"""The `ur_rtde` arm's config keys. Imports no SDK and not the driver, so validating a config
never loads `rtde_control` / `rtde_receive`."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class URArmOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field(min_length=1, description="controller IP address or host name")
    rtde_frequency_hz: float = Field(
        default=125.0, gt=0.0, le=500.0, description="RTDE update rate (CB3: at most 125)"
    )
    connect_timeout_s: float = Field(
        default=3.0, gt=0.0, le=60.0, description="for the socket probes before ur_rtde connects"
    )
    stale_after_s: float = Field(
        default=0.5, gt=0.0, le=10.0, description="RTDE timestamp frozen this long: connection lost"
    )
    unlock_timeout_s: float = Field(
        default=10.0, gt=0.0, le=60.0, description="`cell recover`: wait for the safety mode to clear"
    )
