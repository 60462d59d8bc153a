"""The `modbus_tcp` / `modbus_rtu` regulator's config keys. Imports neither pymodbus nor the
driver, so validating a config never loads them."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.modbus_regulator.register_maps import BUILTIN_MAPS, RegisterMap


class ModbusRegulatorOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    transport: Literal["tcp", "rtu"] = Field(description="set by the backend name (modbus_tcp / modbus_rtu)")
    host: str | None = Field(default=None, min_length=1, description="tcp: device IP address")
    port: int = Field(default=502, ge=1, le=65535, description="tcp: port")
    serial_port: str | None = Field(default=None, min_length=1, description="rtu: e.g. /dev/ttyUSB0")
    baudrate: int = Field(default=115200, ge=1200, le=921600)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    device_id: int = Field(default=1, ge=0, le=247, description="Modbus unit / slave id")
    register_map: str | RegisterMap = Field(
        default="festo_pgva", description=f"a built-in map ({', '.join(BUILTIN_MAPS)}) or an inline map"
    )
    min_pressure_kpa: float | None = Field(default=None, ge=-100.0, le=0.0, description="safe range, low end")
    max_pressure_kpa: float | None = Field(default=None, ge=0.0, le=600.0, description="safe range, high end")
    timeout_s: float = Field(default=0.5, gt=0.0, le=10.0, description="per request")
    retries: int = Field(default=2, ge=0, le=10, description="resends before giving up")
    enable_on_connect: bool = Field(
        default=True,
        description="write the map's enable register at activate (taking control), reset it at close",
    )

    @model_validator(mode="after")
    def _check(self) -> ModbusRegulatorOptions:
        if self.transport == "tcp" and self.host is None:
            raise ValueError("modbus_tcp needs `host`")
        if self.transport == "rtu" and self.serial_port is None:
            raise ValueError("modbus_rtu needs `serial_port`")
        if isinstance(self.register_map, str) and self.register_map not in BUILTIN_MAPS:
            raise ValueError(
                f"unknown register_map '{self.register_map}'; built-in maps: {', '.join(BUILTIN_MAPS)} "
                "(or give a map inline)"
            )
        lo, hi = self.safe_range_kpa
        if lo >= hi:
            raise ValueError(
                f"safe range [{lo}, {hi}] kPa is empty (min_/max_pressure_kpa vs the device range)"
            )
        return self

    @property
    def regmap(self) -> RegisterMap:
        return BUILTIN_MAPS[self.register_map] if isinstance(self.register_map, str) else self.register_map

    @property
    def safe_range_kpa(self) -> tuple[float, float]:
        """The configured range, never wider than what the device accepts."""
        m = self.regmap
        lo = (
            m.device_min_kpa
            if self.min_pressure_kpa is None
            else max(self.min_pressure_kpa, m.device_min_kpa)
        )
        hi = (
            m.device_max_kpa
            if self.max_pressure_kpa is None
            else min(self.max_pressure_kpa, m.device_max_kpa)
        )
        return lo, hi

    @property
    def endpoint(self) -> str:
        return (
            f"{self.host}:{self.port}" if self.transport == "tcp" else f"{self.serial_port}@{self.baudrate}"
        )
