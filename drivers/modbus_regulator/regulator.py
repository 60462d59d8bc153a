"""The HAL PressureRegulator on Modbus (TCP, or RTU over pyserial), driven by a register map.

Lifecycle: `connect()` opens the port and reads the pressure (proves the device answers) but
writes nothing; `activate()` writes the enable register and vents, and only then are setpoints
sent; `deactivate()` and `close()` vent and disable what `activate()` enabled. A regulator that
was only connected (`cell check`) is left as it was found.

Setpoints are clamped to the configured safe range before they are sent (the cell's safety
wrapper refuses out-of-range commands earlier still; this clamp protects a bench setup whose
device range is narrower than the cell's). Every failure becomes the project's error:
exception responses → DeviceFaultError (naming the code), no answer → DeviceTimeoutError,
nothing at the port → DeviceNotConnectedError.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from cell.base.devices import DeviceLifecycle
from cell.base.errors import (
    ConfigError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
)
from cell.base.hal import RegulatorStatus
from drivers.modbus_regulator.options import ModbusRegulatorOptions
from drivers.modbus_regulator.register_maps import Register, Word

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


class ModbusRegulator(DeviceLifecycle):
    """A ± pressure regulator on Modbus; the register map says where everything lives."""

    Options = ModbusRegulatorOptions

    def __init__(self, name: str, options: ModbusRegulatorOptions) -> None:
        self.name = name
        self.options = options
        self.regmap = options.regmap
        self._client: Any = None
        self._active = False
        self._setpoint_kpa = 0.0

    @classmethod
    def create(cls, name: str, options: ModbusRegulatorOptions, ctx: DeviceContext) -> ModbusRegulator:
        return cls(name, options)

    # --- lifecycle -------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._client is not None

    @property
    def is_active(self) -> bool:
        return self._active

    def connect(self) -> None:
        """Open the port and prove the device answers (read the pressure); writes nothing."""
        if self._client is not None:
            return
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
        except DeviceError:
            self._drop()
            raise

    def activate(self) -> None:
        """Take control: write the enable register (where the map has one), then vent."""
        if self._client is None:
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
        if self._active:
            return
        if self.options.enable_on_connect and self.regmap.enable is not None:
            self._write(self.regmap.enable.address, [self.regmap.enable.on_value], "enable register")
        self._active = True
        try:
            self.vent()
        except DeviceError:
            self._active = False
            raise

    def deactivate(self) -> None:
        """Vent and disable; the port stays open. Errors on the way are logged, not raised."""
        if not self._active or self._client is None:
            self._active = False
            return
        try:
            self.vent()
            if self.regmap.enable is not None and self.options.enable_on_connect:
                self._write(self.regmap.enable.address, [self.regmap.enable.off_value], "enable register")
        except DeviceError as exc:
            log.warning("%s: could not vent while giving up control: %s", self.name, exc)
        finally:
            self._active = False

    def close(self) -> None:
        """Vent and disable (if control was taken), then close the port; errors are logged."""
        if self._client is None:
            self._active = False
            return
        try:
            self.deactivate()
        finally:
            self._drop()

    def _drop(self) -> None:
        client, self._client = self._client, None
        self._active = False
        if client is not None:
            client.close()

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
        if not self._active:
            raise DeviceNotConnectedError(
                "setpoints need control of the regulator; call activate() first", device=self.name
            )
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
        """Go to 0 kPa. Before `activate()` it sends nothing: the regulator is not the cell's to command."""
        if not self._active:
            log.debug("%s: vent before activate(): nothing sent", self.name)
            return
        self.set_pressure(0.0)

    def status(self) -> RegulatorStatus:
        """Never raises: a lost device or a fault word is reported in the status."""
        m = self.regmap
        fields: dict[str, Any] = {
            "active": self._active,
            "register_map": m.name,
            "endpoint": self.options.endpoint,
        }
        try:
            pressure = self.pressure()
            faults = []
            if m.status is not None:
                word = self._read_word(m.status, "status word")
                fields["status_word"] = word
                if m.busy_bit is not None:
                    fields["busy"] = bool(word >> m.busy_bit & 1)
                if m.target_reached_bit is not None:
                    fields["target_reached"] = bool(word >> m.target_reached_bit & 1)
            if m.warning is not None:
                fields["warning_word"] = self._read_word(m.warning, "warning word")
            if m.error is not None:
                error = self._read_word(m.error, "error word")
                fields["error_word"] = error
                if error:
                    faults.append(f"error word 0x{error:04x}")
        except DeviceError as exc:
            return RegulatorStatus(
                connected=not isinstance(exc, DeviceNotConnectedError) and self._client is not None,
                setpoint_kpa=self._setpoint_kpa,
                pressure_kpa=float("nan"),
                fault=str(exc),
                **fields,
            )
        return RegulatorStatus(
            connected=True,
            setpoint_kpa=self._setpoint_kpa,
            pressure_kpa=pressure,
            fault="; ".join(faults),
            **fields,
        )

    def version(self) -> str:
        o = self.options
        return f"Modbus {o.transport.upper()} {o.endpoint}, id {o.device_id}, map {self.regmap.name}"
