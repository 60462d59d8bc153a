"""Modbus register maps of pressure regulators, as config.

A map says where the setpoint, the measured pressure and the status words live, how a
register value converts to kPa (datatype, scale, unit) and what range the device accepts.
Built-in maps are named in YAML (`register_map: festo_pgva`); any other regulator is described
inline with the same keys (`register_map: {setpoint: {address: 10, ...}, ...}`).
"""

from __future__ import annotations

import math
import struct
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# kPa per unit; the regulator HAL speaks kPa (gauge).
UNIT_TO_KPA: dict[str, float] = {"kPa": 1.0, "mbar": 0.1, "bar": 100.0, "Pa": 0.001, "psi": 6.894757}
DATATYPE_WORDS: dict[str, int] = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Register(_Model):
    """One value: `engineering = raw * scale` in `unit`; 32-bit values are big-endian word order."""

    address: int = Field(ge=0, le=65535)
    table: Literal["holding", "input"] = "holding"
    datatype: Literal["int16", "uint16", "int32", "uint32", "float32"] = "int16"
    scale: float = Field(default=1.0, gt=0.0, description="engineering units per raw count")
    unit: Literal["kPa", "mbar", "bar", "Pa", "psi"] = "kPa"

    @property
    def words(self) -> int:
        return DATATYPE_WORDS[self.datatype]

    def raw_range(self) -> tuple[float, float]:
        return {
            "int16": (-32768, 32767),
            "uint16": (0, 65535),
            "int32": (-(2**31), 2**31 - 1),
            "uint32": (0, 2**32 - 1),
            "float32": (-3.4e38, 3.4e38),
        }[self.datatype]

    def kpa_range(self) -> tuple[float, float]:
        lo, hi = self.raw_range()
        k = self.scale * UNIT_TO_KPA[self.unit]
        return lo * k, hi * k

    def encode_kpa(self, value_kpa: float) -> list[int]:
        """kPa to register words (rounded to the register's resolution)."""
        raw = value_kpa / UNIT_TO_KPA[self.unit] / self.scale
        if self.datatype == "float32":
            packed = struct.pack(">f", raw)
        else:
            lo, hi = self.raw_range()
            n = int(min(max(round(raw), lo), hi))
            fmt = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I"}[self.datatype]
            packed = struct.pack(fmt, n)
        return list(struct.unpack(f">{self.words}H", packed))

    def decode_kpa(self, words: list[int]) -> float:
        if len(words) != self.words:
            raise ValueError(f"{self.datatype} needs {self.words} registers, got {len(words)}")
        packed = struct.pack(f">{self.words}H", *words)
        fmt = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I", "float32": ">f"}[self.datatype]
        (raw,) = struct.unpack(fmt, packed)
        return float(raw) * self.scale * UNIT_TO_KPA[self.unit]


class Word(_Model):
    """A 16-bit status / warning / error word."""

    address: int = Field(ge=0, le=65535)
    table: Literal["holding", "input"] = "input"


class EnableRegister(_Model):
    """A register written when the cell takes control (e.g. the pump enable), reset when it gives it back."""

    address: int = Field(ge=0, le=65535)
    on_value: int = Field(default=1, ge=0, le=65535)
    off_value: int = Field(default=0, ge=0, le=65535)


class RegisterMap(_Model):
    name: str = "custom"
    setpoint: Register
    actual: Register
    status: Word | None = None
    busy_bit: int | None = Field(default=None, ge=0, le=15)
    target_reached_bit: int | None = Field(default=None, ge=0, le=15)
    warning: Word | None = None
    error: Word | None = None
    enable: EnableRegister | None = None
    device_min_kpa: float = Field(description="lowest setpoint the device accepts")
    device_max_kpa: float = Field(description="highest setpoint the device accepts")

    @model_validator(mode="after")
    def _consistent(self) -> RegisterMap:
        if self.setpoint.table != "holding":
            raise ValueError("setpoint must be a holding register (it is written)")
        if not (math.isfinite(self.device_min_kpa) and self.device_min_kpa < self.device_max_kpa):
            raise ValueError("device_min_kpa must be below device_max_kpa")
        lo, hi = self.setpoint.kpa_range()
        if self.device_min_kpa < lo - 1e-9 or self.device_max_kpa > hi + 1e-9:
            raise ValueError(
                f"device range [{self.device_min_kpa}, {self.device_max_kpa}] kPa does not fit the setpoint "
                f"register ({self.setpoint.datatype}, scale {self.setpoint.scale} {self.setpoint.unit}: "
                f"[{lo:.6g}, {hi:.6g}] kPa)"
            )
        if (self.busy_bit is not None or self.target_reached_bit is not None) and self.status is None:
            raise ValueError("busy_bit / target_reached_bit need a status word")
        return self


# Festo PGVA-1 (−450…+450 mbar).
FESTO_PGVA = RegisterMap(
    name="festo_pgva",
    setpoint=Register(address=4112, table="holding", datatype="int16", scale=1.0, unit="mbar"),
    actual=Register(address=271, table="input", datatype="int16", scale=1.0, unit="mbar"),
    status=Word(address=262, table="input"),
    busy_bit=0,
    target_reached_bit=6,
    warning=Word(address=281, table="input"),
    error=Word(address=282, table="input"),
    enable=EnableRegister(address=4120, on_value=1, off_value=0),
    device_min_kpa=-45.0,
    device_max_kpa=45.0,
)

# A generic analogue-style regulator: signed 0.1 kPa counts, no status words.
GENERIC_DECI_KPA = RegisterMap(
    name="generic_deci_kpa",
    setpoint=Register(address=10, table="holding", datatype="int16", scale=0.1, unit="kPa"),
    actual=Register(address=20, table="input", datatype="int16", scale=0.1, unit="kPa"),
    device_min_kpa=-90.0,
    device_max_kpa=90.0,
)

BUILTIN_MAPS: dict[str, RegisterMap] = {m.name: m for m in (FESTO_PGVA, GENERIC_DECI_KPA)}
