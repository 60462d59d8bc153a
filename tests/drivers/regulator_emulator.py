"""A Modbus pressure-regulator emulator on pymodbus 3.16's simulator (`SimDevice` + action).

The register layout comes from a `drivers.register_maps.RegisterMap` (Festo PGVA by default), so
the emulator and the driver agree only through the wire protocol. The action callback models
the device: setpoint writes outside the device range are refused with exception code 3, the
measured pressure follows the setpoint through a first-order lag, and the status word shows
busy / target reached. `mute = True` makes it stop answering (a dead RS-485 node).

Served over Modbus TCP on loopback or Modbus RTU on a pseudo-terminal "null-modem cable"
(two pty pairs joined by a relay thread; no socat needed).

By hand:
    python -m tests.drivers.regulator_emulator --tcp 127.0.0.1:5020
    python -m tests.drivers.regulator_emulator --rtu          # logs the client's serial port
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass, field

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.modbus_regulator.register_maps import BUILTIN_MAPS, FESTO_PGVA, RegisterMap

log = logging.getLogger("regulator_emulator")

HOLDING_FCS = (3, 6, 16, 23)
INPUT_FCS = (4,)


@dataclass
class RegulatorModel:
    """The pneumatics: measured pressure follows the setpoint with time constant `tau_s`."""

    regmap: RegisterMap = FESTO_PGVA
    tau_s: float = 0.05
    tolerance_kpa: float = 0.5
    setpoint_kpa: float = 0.0
    pressure_kpa: float = 0.0
    enabled: bool = True
    mute: bool = False
    error_word: int = 0
    warning_word: int = 0
    writes: list[float] = field(default_factory=list)
    _t_s: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.enabled = self.regmap.enable is None

    def update(self) -> None:
        now = time.monotonic()
        target = self.setpoint_kpa if self.enabled else 0.0
        self.pressure_kpa = target + (self.pressure_kpa - target) * math.exp(-(now - self._t_s) / self.tau_s)
        self._t_s = now

    def status_word(self) -> int:
        m = self.regmap
        reached = abs(self.pressure_kpa - (self.setpoint_kpa if self.enabled else 0.0)) <= self.tolerance_kpa
        word = 0
        if m.busy_bit is not None and not reached:
            word |= 1 << m.busy_bit
        if m.target_reached_bit is not None and reached:
            word |= 1 << m.target_reached_bit
        return word

    # --- the SimDevice action ---------------------------------------------------------------
    async def action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        while self.mute:
            await asyncio.sleep(0.05)  # never answers while muted; the client must time out
        self.update()
        m = self.regmap
        if function_code in HOLDING_FCS and set_values is not None:
            values = [int(v) for v in set_values]
            sp = m.setpoint
            if address <= sp.address and sp.address + sp.words <= address + len(values):
                i = sp.address - address
                kpa = sp.decode_kpa(values[i : i + sp.words])
                if not m.device_min_kpa - 1e-9 <= kpa <= m.device_max_kpa + 1e-9:
                    log.info("setpoint %.2f kPa refused (exception 3)", kpa)
                    return ExcCodes.ILLEGAL_VALUE
                self.setpoint_kpa = kpa
                self.writes.append(kpa)
            if m.enable is not None and address <= m.enable.address < address + len(values):
                self.enabled = values[m.enable.address - address] == m.enable.on_value
        if function_code in INPUT_FCS or function_code in HOLDING_FCS:
            table = "input" if function_code in INPUT_FCS else "holding"
            self._refresh(table, start_address, registers)
        return None

    def _refresh(self, table: str, start: int, registers: list[int]) -> None:
        m = self.regmap

        def put(address: int, words: list[int]) -> None:
            for i, w in enumerate(words):
                if 0 <= address - start + i < len(registers):
                    registers[address - start + i] = w

        if m.actual.table == table:
            put(m.actual.address, m.actual.encode_kpa(self.pressure_kpa))
        for word, value in (
            (m.status, self.status_word()),
            (m.warning, self.warning_word),
            (m.error, self.error_word),
        ):
            if word is not None and word.table == table:
                put(word.address, [value])

    def device(self, device_id: int = 1) -> SimDevice:
        m = self.regmap
        holding = [(m.setpoint.address, m.setpoint.words)]
        inputs: list[tuple[int, int]] = []
        (holding if m.actual.table == "holding" else inputs).append((m.actual.address, m.actual.words))
        for word in (m.status, m.warning, m.error):
            if word is not None:
                (holding if word.table == "holding" else inputs).append((word.address, 1))
        if m.enable is not None:
            holding.append((m.enable.address, 1))

        def block(spans: list[tuple[int, int]]) -> list[SimData]:
            if not spans:
                return [SimData(0, count=1, values=0, datatype=DataType.REGISTERS)]
            lo = min(a for a, _ in spans)
            hi = max(a + n for a, n in spans)
            return [SimData(lo, count=hi - lo, values=0, datatype=DataType.REGISTERS)]

        bits = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        return SimDevice(
            id=device_id, simdata=(bits, bits, block(holding), block(inputs)), action=self.action
        )


class PtyCable:
    """Two pseudo-terminal pairs joined by a relay thread: a null-modem cable with two paths."""

    def __init__(self) -> None:
        self._a_master, a_slave = os.openpty()
        self._b_master, b_slave = os.openpty()
        for fd in (a_slave, b_slave):
            tty.setraw(fd)
        self.server_path = os.ttyname(a_slave)
        self.client_path = os.ttyname(b_slave)
        self._slaves = (a_slave, b_slave)  # held open so the masters never see a hang-up
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        peer = {self._a_master: self._b_master, self._b_master: self._a_master}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if data:
                    os.write(peer[fd], data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self._a_master, self._b_master, *self._slaves):
            os.close(fd)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class EmulatorServer:
    """Serves a RegulatorModel over TCP (`host`, `port`) or RTU (a PtyCable), in its own thread."""

    def __init__(
        self,
        model: RegulatorModel,
        *,
        transport: str = "tcp",
        host: str = "127.0.0.1",
        port: int | None = None,
        baudrate: int = 115200,
        device_id: int = 1,
    ) -> None:
        self.model = model
        self.transport = transport
        self.host = host
        self.port = port if port is not None else free_tcp_port()
        self.baudrate = baudrate
        self.device_id = device_id
        self.cable: PtyCable | None = PtyCable() if transport == "rtu" else None
        self._loop = asyncio.new_event_loop()
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)

    @property
    def client_port(self) -> str:
        """The serial port the driver opens (RTU only)."""
        assert self.cable is not None
        return self.cable.client_path

    async def _start(self) -> None:
        device = self.model.device(self.device_id)
        if self.cable is not None:
            self._server = ModbusSerialServer(device, port=self.cable.server_path, baudrate=self.baudrate)
        else:
            self._server = ModbusTcpServer(device, address=(self.host, self.port))
        await self._server.serve_forever(background=True)

    def start(self) -> EmulatorServer:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(10)
        if self.cable is None:
            deadline = time.monotonic() + 10
            while True:
                try:
                    socket.create_connection((self.host, self.port), timeout=0.5).close()
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.02)
        return self

    def stop(self) -> None:
        if self._server is not None:
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        self._loop.close()
        if self.cable is not None:
            self.cable.close()

    def __enter__(self) -> EmulatorServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description="Modbus pressure-regulator emulator (pymodbus simulator)")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve Modbus TCP, e.g. 127.0.0.1:5020")
    where.add_argument("--rtu", action="store_true", help="serve Modbus RTU on a pty pair")
    parser.add_argument("--map", default="festo_pgva", choices=sorted(BUILTIN_MAPS))
    parser.add_argument("--tau-s", type=float, default=0.2, help="pneumatic time constant")
    parser.add_argument("--device-id", type=int, default=1)
    parser.add_argument("--baudrate", type=int, default=115200)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    model = RegulatorModel(regmap=BUILTIN_MAPS[args.map], tau_s=args.tau_s)
    if args.tcp:
        host, _, port = args.tcp.rpartition(":")
        server = EmulatorServer(model, host=host or "127.0.0.1", port=int(port), device_id=args.device_id)
    else:
        server = EmulatorServer(model, transport="rtu", baudrate=args.baudrate, device_id=args.device_id)
    server.start()
    if server.cable is not None:
        log.info(
            "Modbus RTU (%s map, id %d) — point the driver at serial_port: %s",
            args.map,
            args.device_id,
            server.client_port,
        )
    else:
        log.info("Modbus TCP (%s map, id %d) on %s:%d", args.map, args.device_id, server.host, server.port)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


if __name__ == "__main__":
    main()
