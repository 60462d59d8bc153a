"""The HAL PressureRegulator on Modbus (TCP, or RTU over pyserial), driven by a register map.

Setpoints are clamped to the configured safe range before they are sent (the cell's safety
wrapper refuses out-of-range commands earlier still; this clamp protects a bench setup whose
device range is narrower than the cell's). Every failure becomes the project's error:
exception responses → DeviceFaultError (naming the code), no answer → DeviceTimeoutError,
nothing at the port → DeviceNotConnectedError.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cell.base.errors import (
    ConfigError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
)
from cell.base.hal import RegulatorStatus
from drivers.register_maps import BUILTIN_MAPS, Register, RegisterMap, Word

if TYPE_CHECKING:
    from cell.base.devices import DeviceContext

log = logging.getLogger(__name__)

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value (setpoint out of the device's range?)",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


def _import_pymodbus() -> Any:
    try:
        import pymodbus.client
        import pymodbus.exceptions
    except ImportError as exc:
        raise ConfigError(
            f"the modbus backends need pymodbus ({exc}); install the hardware extras: "
            "pip install -e '.[hardware]'"
        ) from None
    return pymodbus


class ModbusRegulator:
    """A ± pressure regulator on Modbus; the register map says where everything lives."""

    class Options(BaseModel):
        model_config = ConfigDict(extra="forbid", frozen=True)

        transport: Literal["tcp", "rtu"] = Field(
            description="set by the backend name (modbus_tcp / modbus_rtu)"
        )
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
        min_pressure_kpa: float | None = Field(
            default=None, ge=-100.0, le=0.0, description="safe range, low end"
        )
        max_pressure_kpa: float | None = Field(
            default=None, ge=0.0, le=600.0, description="safe range, high end"
        )
        timeout_s: float = Field(default=0.5, gt=0.0, le=10.0, description="per request")
        retries: int = Field(default=2, ge=0, le=10, description="resends before giving up")
        enable_on_connect: bool = Field(
            default=True, description="write the map's enable register at connect"
        )

        @model_validator(mode="after")
        def _check(self) -> ModbusRegulator.Options:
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
            return (
                BUILTIN_MAPS[self.register_map] if isinstance(self.register_map, str) else self.register_map
            )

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
                f"{self.host}:{self.port}"
                if self.transport == "tcp"
                else f"{self.serial_port}@{self.baudrate}"
            )

    def __init__(self, name: str, options: ModbusRegulator.Options) -> None:
        self.name = name
        self.options = options
        self.regmap = options.regmap
        self._client: Any = None
        self._setpoint_kpa = 0.0

    @classmethod
    def create(cls, name: str, options: ModbusRegulator.Options, ctx: DeviceContext) -> ModbusRegulator:
        return cls(name, options)

    # --- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port, prove the device answers (read the pressure), enable it, vent."""
        pymodbus = _import_pymodbus()
        o = self.options
        if o.transport == "tcp":
            client = pymodbus.client.ModbusTcpClient(
                o.host, port=o.port, timeout=o.timeout_s, retries=o.retries
            )
        else:
            client = pymodbus.client.ModbusSerialClient(
                o.serial_port,
                baudrate=o.baudrate,
                parity=o.parity,
                stopbits=o.stopbits,
                bytesize=8,
                timeout=o.timeout_s,
                retries=o.retries,
            )
        if not client.connect():
            client.close()
            raise DeviceNotConnectedError(
                f"cannot open Modbus {o.transport.upper()} at {o.endpoint} (is the device on, the cable in, "
                "the address right?)",
                device=self.name,
            )
        self._client = client
        try:
            self.pressure()
            if o.enable_on_connect and self.regmap.enable is not None:
                self._write(self.regmap.enable.address, [self.regmap.enable.on_value], "enable register")
            self.vent()
        except DeviceError:
            self._drop()
            raise

    def close(self) -> None:
        """Vent and disable, then close the port; errors on the way are logged, not raised."""
        if self._client is None:
            return
        try:
            self.vent()
            if self.regmap.enable is not None and self.options.enable_on_connect:
                self._write(self.regmap.enable.address, [self.regmap.enable.off_value], "enable register")
        except DeviceError as exc:
            log.warning("%s: could not vent while closing: %s", self.name, exc)
        finally:
            self._drop()

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def __enter__(self) -> ModbusRegulator:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- Modbus with the project's errors -----------------------------------------------------
    def _request(self, what: str, fn_name: str, *args: Any, **kwargs: Any) -> Any:
        if self._client is None:
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
        pymodbus = _import_pymodbus()
        exc_mod = pymodbus.exceptions
        try:
            response = getattr(self._client, fn_name)(*args, device_id=self.options.device_id, **kwargs)
        except exc_mod.ConnectionException as exc:
            raise DeviceNotConnectedError(
                f"{what}: connection to {self.options.endpoint} lost ({exc})", device=self.name
            ) from None
        except exc_mod.ModbusIOException:
            tries = self.options.retries + 1
            raise DeviceTimeoutError(
                f"{what}: no answer from device {self.options.device_id} at {self.options.endpoint} "
                f"({tries} tries × {self.options.timeout_s} s)",
                device=self.name,
            ) from None
        except exc_mod.ModbusException as exc:
            raise DeviceFaultError(f"{what}: {exc}", device=self.name) from None
        if response.isError():
            code = getattr(response, "exception_code", None)
            name = EXCEPTION_NAMES.get(code, "unknown") if code is not None else "no exception code"
            raise DeviceFaultError(f"{what}: Modbus exception {code} ({name})", device=self.name)
        return response

    def _read(self, address: int, count: int, table: str, what: str) -> list[int]:
        fn = "read_input_registers" if table == "input" else "read_holding_registers"
        response = self._request(f"reading {what} ({table} {address})", fn, address, count=count)
        registers = list(response.registers)
        if len(registers) != count:
            raise DeviceFaultError(
                f"reading {what}: got {len(registers)} registers, wanted {count}", device=self.name
            )
        return registers

    def _write(self, address: int, words: list[int], what: str) -> None:
        if len(words) == 1:
            self._request(f"writing {what} (holding {address})", "write_register", address, words[0])
        else:
            self._request(f"writing {what} (holding {address})", "write_registers", address, words)

    def _read_value(self, reg: Register, what: str) -> float:
        return reg.decode_kpa(self._read(reg.address, reg.words, reg.table, what))

    def _read_word(self, word: Word, what: str) -> int:
        return self._read(word.address, 1, word.table, what)[0]

    # --- HAL -------------------------------------------------------------------------------
    def set_pressure(self, pressure_kpa: float) -> None:
        lo, hi = self.options.safe_range_kpa
        clamped = min(max(pressure_kpa, lo), hi)
        if clamped != pressure_kpa:
            log.warning(
                "%s: setpoint %.2f kPa clamped to %.2f kPa (safe range [%.1f, %.1f] kPa)",
                self.name,
                pressure_kpa,
                clamped,
                lo,
                hi,
            )
        self._write(self.regmap.setpoint.address, self.regmap.setpoint.encode_kpa(clamped), "setpoint")
        self._setpoint_kpa = clamped

    def pressure(self) -> float:
        return self._read_value(self.regmap.actual, "actual pressure")

    def vent(self) -> None:
        self.set_pressure(0.0)

    def status(self) -> RegulatorStatus:
        """Never raises: a lost device or a fault word is reported in the status."""
        m = self.regmap
        detail: dict[str, object] = {"map": m.name, "endpoint": self.options.endpoint}
        try:
            pressure = self.pressure()
            faults = []
            if m.status is not None:
                word = self._read_word(m.status, "status word")
                detail["status_word"] = word
                if m.busy_bit is not None:
                    detail["busy"] = bool(word >> m.busy_bit & 1)
                if m.target_reached_bit is not None:
                    detail["target_reached"] = bool(word >> m.target_reached_bit & 1)
            for key, w in (("warning", m.warning), ("error", m.error)):
                if w is not None:
                    value = self._read_word(w, f"{key} word")
                    detail[key] = value
                    if value and key == "error":
                        faults.append(f"error word 0x{value:04x}")
        except DeviceError as exc:
            return RegulatorStatus(
                connected=not isinstance(exc, DeviceNotConnectedError) and self._client is not None,
                setpoint_kpa=self._setpoint_kpa,
                pressure_kpa=float("nan"),
                fault=str(exc),
                detail=detail,
            )
        return RegulatorStatus(
            connected=True,
            setpoint_kpa=self._setpoint_kpa,
            pressure_kpa=pressure,
            fault="; ".join(faults),
            detail=detail,
        )

    def version(self) -> str:
        o = self.options
        return f"Modbus {o.transport.upper()} {o.endpoint}, id {o.device_id}, map {self.regmap.name}"
