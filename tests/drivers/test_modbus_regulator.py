"""ModbusRegulator against the pymodbus simulator emulator, over TCP on loopback and RTU on a pty."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from cell.base.config import SafetyLimits
from cell.base.errors import DeviceFaultError, DeviceNotConnectedError, DeviceTimeoutError, SafetyLimitError
from cell.runtime.safety import SafeRegulator
from drivers.modbus_regulator.register_maps import FESTO_PGVA, GENERIC_DECI_KPA, Register, RegisterMap
from drivers.modbus_regulator.regulator import ModbusRegulator
from tests.drivers.regulator_emulator import EmulatorServer, RegulatorModel, free_tcp_port


@pytest.fixture(autouse=True)
def _quiet_pymodbus() -> None:
    # pymodbus logs every lost frame at ERROR; the tests provoke those on purpose.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


@pytest.fixture(params=["tcp", "rtu"])
def emulator(request: pytest.FixtureRequest) -> Iterator[EmulatorServer]:
    server = EmulatorServer(RegulatorModel(tau_s=0.05), transport=request.param).start()
    try:
        yield server
    finally:
        server.stop()


def options_for(server: EmulatorServer, **kw: object) -> ModbusRegulator.Options:
    if server.transport == "tcp":
        return ModbusRegulator.Options(transport="tcp", host=server.host, port=server.port, **kw)
    return ModbusRegulator.Options(transport="rtu", serial_port=server.client_port, **kw)


def wait_pressure(
    reg: ModbusRegulator, target_kpa: float, tol_kpa: float = 0.2, timeout_s: float = 10.0
) -> float:
    deadline = time.monotonic() + timeout_s
    while True:
        p = reg.pressure()
        if abs(p - target_kpa) <= tol_kpa:
            return p
        assert time.monotonic() < deadline, f"pressure stuck at {p} kPa, wanted {target_kpa}"
        time.sleep(0.02)


def test_setpoint_tracking(emulator: EmulatorServer) -> None:
    reg = ModbusRegulator("regulator", options_for(emulator))
    assert not emulator.model.enabled
    with reg:
        reg.activate()
        assert emulator.model.enabled, "activate must switch the pump on (register 4120)"
        reg.set_pressure(-30.0)
        assert emulator.model.setpoint_kpa == -30.0
        samples = []
        deadline = time.monotonic() + 10.0
        while abs(reg.pressure() + 30.0) > 0.2:
            samples.append(reg.pressure())
            assert time.monotonic() < deadline
        # A first-order response approaches without overshoot.
        assert all(-30.0 - 1e-9 <= p <= 0.0 for p in samples)
        assert samples == sorted(samples, reverse=True)
        status = reg.status()
        assert status.connected and status.fault == ""
        assert status.setpoint_kpa == -30.0
        assert status.target_reached is True and status.busy is False
        assert status.active and status.register_map == "festo_pgva" and status.status_word is not None
        reg.set_pressure(12.5)
        assert emulator.model.setpoint_kpa == pytest.approx(12.5, abs=0.05)  # 1 mbar resolution
        wait_pressure(reg, 12.5)
        reg.vent()
        wait_pressure(reg, 0.0)
    assert emulator.model.setpoint_kpa == 0.0 and not emulator.model.enabled


def test_connect_only_reads_and_setpoints_need_activate(emulator: EmulatorServer) -> None:
    emulator.model.setpoint_kpa = 7.0  # left by whoever had the regulator before
    reg = ModbusRegulator("regulator", options_for(emulator))
    with reg:
        assert reg.is_connected and not reg.is_active
        with pytest.raises(DeviceNotConnectedError, match=r"activate\(\)"):
            reg.set_pressure(-10.0)
        reg.vent()  # not the cell's to command yet: sends nothing
        assert not reg.status().active
        assert emulator.model.writes == [] and not emulator.model.enabled
    assert not reg.is_connected
    assert emulator.model.writes == [] and emulator.model.setpoint_kpa == 7.0, "close without control wrote"
    with reg:
        reg.activate()
        assert emulator.model.enabled and emulator.model.writes == [0.0], "activate enables, then vents"
        reg.set_pressure(-10.0)
        reg.deactivate()
        assert not emulator.model.enabled and emulator.model.writes[-1] == 0.0, "deactivate vents, disables"
        assert reg.is_connected and isinstance(reg.pressure(), float), "the link stays open"
        with pytest.raises(DeviceNotConnectedError, match=r"activate\(\)"):
            reg.set_pressure(-10.0)


def test_setpoints_are_clamped_to_the_safe_range_before_sending(emulator: EmulatorServer) -> None:
    with ModbusRegulator("regulator", options_for(emulator, min_pressure_kpa=-20.0)) as reg:
        reg.activate()
        reg.set_pressure(-70.0)
        reg.set_pressure(80.0)
    assert emulator.model.writes[-3:-1] == [-20.0, 45.0]  # then the vent on close
    assert all(-20.0 <= w <= 45.0 for w in emulator.model.writes)


def test_safety_wrapper_refuses_before_the_device(emulator: EmulatorServer) -> None:
    limits = SafetyLimits(
        workspace_min_m=(0, 0, 0),
        workspace_max_m=(1, 1, 1),
        max_speed_mps=1.0,
        max_accel_mps2=1.0,
        pressure_min_kpa=-40.0,
        pressure_max_kpa=30.0,
    )
    with ModbusRegulator("regulator", options_for(emulator)) as reg:
        safe = SafeRegulator(reg, limits)
        before = list(emulator.model.writes)
        with pytest.raises(SafetyLimitError):
            safe.set_pressure(-41.0)
        assert emulator.model.writes == before


def test_exception_responses_are_device_faults(emulator: EmulatorServer) -> None:
    # A map that believes the device goes to -60 kPa: the device itself answers exception 3.
    too_wide = FESTO_PGVA.model_copy(update={"name": "too_wide", "device_min_kpa": -60.0})
    with ModbusRegulator("regulator", options_for(emulator, register_map=too_wide)) as reg:
        reg.activate()
        with pytest.raises(DeviceFaultError, match="exception 3"):
            reg.set_pressure(-50.0)
        assert emulator.model.setpoint_kpa == 0.0
    wrong_address = FESTO_PGVA.model_copy(
        update={"actual": Register(address=999, table="input", datatype="int16", unit="mbar")}
    )
    reg = ModbusRegulator("regulator", options_for(emulator, register_map=wrong_address))
    with pytest.raises(DeviceFaultError, match="exception 2"):
        reg.connect()
    assert reg.status().connected is False


def test_an_error_word_is_reported_as_a_fault(emulator: EmulatorServer) -> None:
    with ModbusRegulator("regulator", options_for(emulator)) as reg:
        assert reg.status().fault == ""
        emulator.model.error_word = 0x0010
        status = reg.status()
        assert status.connected and status.fault == "error word 0x0010"
        assert status.error_word == 0x0010 and status.warning_word == 0


def test_a_device_that_stops_answering_times_out_and_comes_back(emulator: EmulatorServer) -> None:
    with ModbusRegulator("regulator", options_for(emulator, timeout_s=0.2, retries=1)) as reg:
        reg.activate()
        reg.set_pressure(10.0)
        emulator.model.mute = True
        with pytest.raises(DeviceTimeoutError, match="no answer"):
            reg.pressure()
        status = reg.status()
        assert "no answer" in status.fault
        emulator.model.mute = False
        deadline = time.monotonic() + 10.0
        while True:  # late answers to the muted requests are flushed by the client
            try:
                wait_pressure(reg, 10.0)
                break
            except (DeviceTimeoutError, DeviceFaultError):
                assert time.monotonic() < deadline
        reg.set_pressure(-5.0)
        wait_pressure(reg, -5.0)


def test_dead_port_is_not_connected() -> None:
    tcp = ModbusRegulator(
        "regulator", ModbusRegulator.Options(transport="tcp", host="127.0.0.1", port=free_tcp_port())
    )
    with pytest.raises(DeviceNotConnectedError, match="cannot open Modbus TCP"):
        tcp.connect()
    rtu = ModbusRegulator(
        "regulator", ModbusRegulator.Options(transport="rtu", serial_port="/dev/does-not-exist")
    )
    with pytest.raises(DeviceNotConnectedError, match="cannot open Modbus RTU"):
        rtu.connect()
    with pytest.raises(DeviceNotConnectedError, match="not connected"):
        rtu.pressure()


def test_a_server_that_goes_away_mid_session_is_an_error() -> None:
    server = EmulatorServer(RegulatorModel()).start()
    reg = ModbusRegulator("regulator", options_for(server, timeout_s=0.2, retries=1))
    reg.connect()
    server.stop()
    with pytest.raises((DeviceNotConnectedError, DeviceTimeoutError)):
        reg.pressure()
    reg.close()


def test_generic_map_with_scale_and_sign() -> None:
    model = RegulatorModel(regmap=GENERIC_DECI_KPA, tau_s=0.05)
    with EmulatorServer(model) as server:
        with ModbusRegulator("regulator", options_for(server, register_map=GENERIC_DECI_KPA)) as reg:
            reg.activate()
            reg.set_pressure(-12.34)
            assert model.setpoint_kpa == pytest.approx(-12.3, abs=1e-9)
            assert wait_pressure(reg, -12.3, tol_kpa=0.1) == pytest.approx(-12.3, abs=0.1)


def test_inline_map_from_yaml_keys_and_validation() -> None:
    opts = ModbusRegulator.Options.model_validate(
        {
            "transport": "tcp",
            "host": "10.0.0.5",
            "register_map": {
                "setpoint": {"address": 0, "datatype": "float32", "unit": "bar"},
                "actual": {"address": 2, "table": "input", "datatype": "float32", "unit": "bar"},
                "device_min_kpa": -90.0,
                "device_max_kpa": 200.0,
            },
            "max_pressure_kpa": 60.0,
        }
    )
    assert opts.safe_range_kpa == (-90.0, 60.0)
    with pytest.raises(ValidationError, match="needs `host`"):
        ModbusRegulator.Options(transport="tcp")
    with pytest.raises(ValidationError, match="unknown register_map"):
        ModbusRegulator.Options(transport="rtu", serial_port="/dev/ttyUSB0", register_map="nope")
    with pytest.raises(ValidationError, match="does not fit"):
        RegisterMap(
            setpoint=Register(address=0, datatype="uint16", scale=0.1),
            actual=Register(address=1, table="input"),
            device_min_kpa=-10.0,
            device_max_kpa=10.0,
        )
    with pytest.raises(ValidationError, match="extra"):
        ModbusRegulator.Options(transport="tcp", host="x", slave=1)  # type: ignore[call-arg]


@given(
    datatype=st.sampled_from(["int16", "uint16", "int32", "uint32", "float32"]),
    scale=st.sampled_from([0.01, 0.1, 1.0, 2.5]),
    unit=st.sampled_from(["kPa", "mbar", "bar", "psi"]),
    fraction=st.floats(0.0, 1.0),
)
def test_register_encoding_round_trips_within_resolution(
    datatype: str, scale: float, unit: str, fraction: float
) -> None:
    reg = Register(address=0, datatype=datatype, scale=scale, unit=unit)  # type: ignore[arg-type]
    lo, hi = reg.kpa_range()
    lo, hi = max(lo, -100.0), min(hi, 100.0)
    value = lo + (hi - lo) * fraction
    words = reg.encode_kpa(value)
    assert len(words) == reg.words and all(0 <= w <= 0xFFFF for w in words)
    resolution = reg.scale * {"kPa": 1.0, "mbar": 0.1, "bar": 100.0, "psi": 6.894757}[unit]
    tol = abs(value) * 1e-6 + 1e-9 if datatype == "float32" else resolution / 2 + 1e-9
    assert reg.decode_kpa(words) == pytest.approx(value, abs=tol)
