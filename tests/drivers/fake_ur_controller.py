"""A protocol-level fake UR controller for driver contract tests (run it as a subprocess).

It speaks enough of the real controller's interfaces for the unmodified `ur_rtde` client:
RTDE on 30004 (V, v, O, I, S, P, U packages; header `>HB`), the dashboard server on 29999 and
the script port 30003. It does not run URScript: it plays the part of ur_rtde's control script
(command in `input_int_register_0`, parameters in `input_double_register_*`, handshake in
`output_int_register_0`, async status word in `output_int_register_2`) and moves a simple
stand-in robot: the TCP goes in a straight line to the target at the commanded speed, and the
joints are a "Cartesian robot" (q == TCP pose), so moveJ and moveL stay consistent.

Why a subprocess: ur_rtde's constructors hold the GIL, so a fake in the test process deadlocks.

Programs: besides ur_rtde's control script the controller runs one program at a time, as a
real one does. The dashboard's `load NAME` and `play` start a program (say, the operator's
PolyScope program); uploading a script on the script port (what ur_rtde's control interface
does when it connects) or the dashboard's `stop` stops it; `programState` tells which runs.
Every program that was stopped is logged (`stopped program NAME by REASON`), and the dashboard
command `fake stopped programs` lists them, so a test can prove that a program was, or was not,
interrupted.

Test hooks (not UR commands): the dashboard command `fake protective stop` or SIGUSR1 triggers
a protective stop, as a collision would; `fake stopped programs` answers the stop log.

Run by hand: `python tests/drivers/fake_ur_controller.py` (ports are fixed by ur_rtde).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger("fake_ur")

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
CONTROLLER_VERSION = (5, 15, 0, 1234)
POLYSCOPE_TEXT = "URSoftware 5.15.0.1234 (Dec 01 2023)"
SERIAL_NUMBER = "20235500001"

# ur_rtde's handshake values in output_int_register_0
READY, DONE = 1, 2
CMD_MOVEJ, CMD_MOVEL, CMD_PROTECTIVE_STOP, CMD_STOPL, CMD_STOPJ, CMD_STOP_SCRIPT = 1, 3, 31, 33, 34, 255
ROBOT_MODE_RUNNING = 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP = 1, 3
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
PROTECTIVE_STOP_BIT = 1 << 2
FIELD_FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
_V6 = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_current "
    "joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force target_TCP_pose "
    "target_TCP_speed joint_temperatures actual_joint_voltage payload_inertia ft_raw_wrench "
    "external_force_torque actual_current_window"
)
_D = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
    "actual_main_voltage actual_robot_voltage actual_robot_current standard_analog_input0 "
    "standard_analog_input1 standard_analog_output0 standard_analog_output1 io_current "
    "tool_analog_input0 tool_analog_input1 tool_output_current tool_temperature tcp_force_scalar "
    "payload speed_slider_fraction standard_analog_output_0 standard_analog_output_1 "
    "joint_position_deviation_ratio collision_detection_ratio target_payload"
)
_U32 = (
    "runtime_state robot_status_bits safety_status_bits analog_io_types tool_mode "
    "tool_analog_input_types output_bit_registers0_to_31 output_bit_registers32_to_63 "
    "speed_slider_mask input_bit_registers0_to_31 input_bit_registers32_to_63 script_control_line"
)
_U8 = (
    "standard_digital_output_mask standard_digital_output configurable_digital_output_mask "
    "configurable_digital_output tool_digital_output_mask tool_digital_output standard_analog_output_mask "
    "standard_analog_output_type tool_output_mode tool_digital_output0_mode tool_digital_output1_mode"
)
TYPES: dict[str, str] = {
    **dict.fromkeys(_V6.split(), "VECTOR6D"),
    **dict.fromkeys(_D.split(), "DOUBLE"),
    **dict.fromkeys(_U32.split(), "UINT32"),
    **dict.fromkeys(_U8.split(), "UINT8"),
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "robot_mode": "INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "tool_output_voltage": "INT32",
    "joint_mode": "VECTOR6INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "payload_cog": "VECTOR3D",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
}


def field_type(name: str) -> str:
    for prefix, kind in (
        ("input_int_register_", "INT32"),
        ("output_int_register_", "INT32"),
        ("input_double_register_", "DOUBLE"),
        ("output_double_register_", "DOUBLE"),
        ("input_bit_register_", "BOOL"),
        ("output_bit_register_", "BOOL"),
    ):
        if name.startswith(prefix) and name[len(prefix) :].isdigit():
            return kind
    return TYPES.get(name, "NOT_FOUND")


def pack(kind: str, value: object) -> bytes:
    fmt = FIELD_FORMATS[kind]
    if fmt[0].isdigit():
        return struct.pack(">" + fmt, *value)  # type: ignore[misc]
    return struct.pack(">" + fmt, value)


def package(kind: str, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), ord(kind)) + payload


@dataclass
class Motion:
    start: list[float]
    target: list[float]
    t0_s: float
    duration_s: float
    asynchronous: bool

    def at(self, now_s: float) -> list[float]:
        f = 1.0 if self.duration_s <= 0 else min(1.0, (now_s - self.t0_s) / self.duration_s)
        return [a + (b - a) * f for a, b in zip(self.start, self.target, strict=True)]

    def finished(self, now_s: float) -> bool:
        return now_s - self.t0_s >= self.duration_s


@dataclass
class Controller:
    """The robot and ur_rtde's control script, shared by every connection (guarded by `lock`)."""

    lock: threading.RLock = field(default_factory=threading.RLock)
    t0_s: float = field(default_factory=time.monotonic)
    pose: list[float] = field(default_factory=lambda: [0.45, -0.035, 0.25, math.pi, 0.0, 0.0])
    motion: Motion | None = None
    program_running: bool = False  # ur_rtde's control script
    loaded_program: str = ""
    user_program_running: bool = False  # `loaded_program`, started with the dashboard's `play`
    stopped_programs: list[str] = field(default_factory=list)
    protective_stop: bool = False
    regs_in: dict[str, object] = field(default_factory=dict)
    out_int: dict[int, int] = field(default_factory=lambda: {0: 0, 1: 0, 2: 0})
    async_op_id: int = 0
    async_change_count: int = 0

    def now_s(self) -> float:
        return time.monotonic() - self.t0_s

    @property
    def any_program_running(self) -> bool:
        return self.program_running or self.user_program_running

    # --- programs ---------------------------------------------------------------------------
    def play(self) -> str:
        if not self.loaded_program:
            return "Failed to execute: play"
        if self.protective_stop:
            return "Failed to execute: play"
        self.stop_programs("play")
        self.user_program_running = True
        log.info("playing program %s", self.loaded_program)
        return "Starting program"

    def stop_programs(self, reason: str) -> None:
        """Stop whatever program runs, as the controller does before it runs another one."""
        self._finish_motion()
        if self.user_program_running:
            self.user_program_running = False
            self.stopped_programs.append(self.loaded_program)
            log.info("stopped program %s by %s", self.loaded_program, reason)
        if self.program_running:
            self.program_running = False
            self.out_int[0] = 0
            self.stopped_programs.append("rtde_control")
            log.info("stopped program rtde_control by %s", reason)

    def program_state(self) -> str:
        if self.program_running:
            return "PLAYING rtde_control"
        if self.user_program_running:
            return f"PLAYING {self.loaded_program}"
        return f"STOPPED {self.loaded_program or '<unnamed>'}"

    # --- what the RTDE outputs report -------------------------------------------------------
    def value(self, name: str) -> object:
        kind = field_type(name)
        if name == "timestamp":
            return self.now_s()
        if name in ("actual_TCP_pose", "target_TCP_pose", "actual_q", "target_q"):
            return list(self.pose)
        if name == "robot_mode":
            return ROBOT_MODE_RUNNING
        if name == "safety_mode":
            return SAFETY_PROTECTIVE_STOP if self.protective_stop else SAFETY_NORMAL
        if name == "runtime_state":
            return RUNTIME_PLAYING if self.any_program_running else RUNTIME_STOPPED
        if name == "robot_status_bits":
            return 1 | (2 if self.any_program_running else 0)  # power on | program running
        if name == "safety_status_bits":
            return PROTECTIVE_STOP_BIT if self.protective_stop else 1
        if name == "speed_scaling" or name == "target_speed_fraction":
            return 1.0
        if name.startswith("output_int_register_"):
            return self.out_int.get(int(name.rsplit("_", 1)[1]), 0)
        if name == "joint_mode":
            return [253] * 6  # JOINT_RUNNING_MODE
        fmt = FIELD_FORMATS[kind]
        zero: object = False if kind == "BOOL" else (0.0 if "d" in fmt else 0)
        return [zero] * int(fmt[0]) if fmt[0].isdigit() else zero

    # --- the control script -----------------------------------------------------------------
    def _set_async(self, running: bool) -> None:
        self.async_change_count = (self.async_change_count + 1) & 0xFF
        word = (self.async_op_id & 0x7F) << 24 | self.async_change_count << 16
        self.out_int[2] = word | (0x8000 if running else 0)

    def on_input(self, values: dict[str, object]) -> None:
        """One RTDE input package; every one is processed, in order (a stop must never be lost)."""
        self.regs_in.update(values)
        if not self.program_running or "input_int_register_0" not in values:
            return
        cmd = int(values["input_int_register_0"])  # type: ignore[call-overload]
        if cmd == 0:
            if self.out_int[0] == DONE:
                self.out_int[0] = READY
            return
        if self.out_int[0] != READY:
            return
        if cmd in (CMD_MOVEL, CMD_MOVEJ):
            self._start_move(cmd)
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            self._finish_motion()
            self.out_int[0] = DONE
        elif cmd == CMD_PROTECTIVE_STOP:
            self.trigger_protective_stop()
        elif cmd == CMD_STOP_SCRIPT:
            self._finish_motion()
            self.program_running = False
            self.out_int[0] = 0
        else:
            log.warning("command %d is not modelled; acknowledged without effect", cmd)
            self.out_int[0] = DONE

    def _start_move(self, cmd: int) -> None:
        target = [float(self.regs_in.get(f"input_double_register_{i}", 0.0)) for i in range(6)]  # type: ignore[arg-type]
        speed = float(self.regs_in.get("input_double_register_6", 0.1))  # type: ignore[arg-type]
        asynchronous = int(self.regs_in.get("input_int_register_1", 0)) == 1  # type: ignore[call-overload]
        self._finish_motion()
        if cmd == CMD_MOVEL:
            dist = math.dist(self.pose[:3], target[:3])
            if dist < 1e-9:
                dist = math.dist(self.pose[3:], target[3:])  # pure reorientation at `speed` rad/s
        else:
            dist = max(abs(a - b) for a, b in zip(self.pose, target, strict=True))
        duration = dist / max(speed, 1e-6)
        log.info(
            "%s to %s at %.3f (%.2f s)", "moveL" if cmd == CMD_MOVEL else "moveJ", target, speed, duration
        )
        self.motion = Motion(list(self.pose), target, self.now_s(), duration, asynchronous)
        if asynchronous:
            self.async_op_id = (self.async_op_id + 1) & 0x7F
            self._set_async(True)
            self.out_int[0] = DONE

    def _finish_motion(self) -> None:
        if self.motion is None:
            return
        self.pose = self.motion.at(self.now_s())
        if self.motion.asynchronous:
            self._set_async(False)
        self.motion = None

    def step(self) -> None:
        if self.motion is None:
            return
        now = self.now_s()
        self.pose = self.motion.at(now)
        if self.motion.finished(now):
            sync = not self.motion.asynchronous
            self._finish_motion()
            if sync:
                self.out_int[0] = DONE

    def trigger_protective_stop(self) -> None:
        log.info("protective stop")
        self._finish_motion()
        self.protective_stop = True
        # As on a real controller, the program does not survive a protective stop.
        self.program_running = False
        self.user_program_running = False
        self.out_int[0] = 0

    def unlock_protective_stop(self) -> str:
        if not self.protective_stop:
            return "Protective stop releasing"
        self.protective_stop = False
        return "Protective stop releasing"

    def script_uploaded(self) -> None:
        if self.protective_stop:
            log.warning("script ignored: protective stop")
            return
        self.stop_programs("a script upload")
        self.program_running = True
        self.out_int[0] = READY


def _recv_exact(conn: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("peer closed")
        buf += chunk
    return buf


class RTDEConnection:
    """One RTDE client: its recipes, and once started, its output stream."""

    def __init__(self, ctl: Controller, conn: socket.socket) -> None:
        self.ctl = ctl
        self.conn = conn
        self.outputs: dict[int, tuple[list[str], list[str]]] = {}
        self.inputs: dict[int, tuple[list[str], list[str]]] = {}
        self.frequency_hz = 125.0
        self.started = threading.Event()
        self.closed = threading.Event()
        self.send_lock = threading.Lock()

    def send(self, data: bytes) -> None:
        with self.send_lock:
            self.conn.sendall(data)

    def serve(self) -> None:
        threading.Thread(target=self._stream, daemon=True).start()
        try:
            while True:
                size, kind = struct.unpack(">HB", _recv_exact(self.conn, 3))
                self._handle(chr(kind), _recv_exact(self.conn, size - 3))
        except (ConnectionError, OSError):
            pass
        finally:
            self.closed.set()
            self.conn.close()

    def _handle(self, kind: str, payload: bytes) -> None:
        if kind != "U":
            log.debug("got %s %r", kind, payload[:80])
        if kind == "V":
            self.send(package("V", b"\x01"))
        elif kind == "v":
            self.send(package("v", struct.pack(">IIII", *CONTROLLER_VERSION)))
        elif kind == "O":
            (self.frequency_hz,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [field_type(n) for n in names]
            rid = len(self.outputs) + 1
            self.outputs[rid] = (names, types)
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if missing:
                log.warning("output names not modelled: %s", missing)
            self.send(package("O", bytes([rid]) + ",".join(types).encode()))
        elif kind == "I":
            names = [n for n in payload.decode().split(",") if n]
            types = [field_type(n) for n in names]
            rid = len(self.inputs) + 1
            self.inputs[rid] = (names, types)
            self.send(package("I", bytes([rid]) + ",".join(types).encode()))
        elif kind == "S":
            self.send(package("S", b"\x01"))
            self.started.set()
        elif kind == "P":
            self.started.clear()
            self.send(package("P", b"\x01"))
        elif kind == "U":
            self._on_data(payload)
        else:
            log.warning("package type %r ignored", kind)

    def _on_data(self, payload: bytes) -> None:
        rid = payload[0]
        if rid not in self.inputs:
            log.warning("data for unknown input recipe %d", rid)
            return
        names, types = self.inputs[rid]
        offset, values = 1, {}
        for name, kind in zip(names, types, strict=True):
            fmt = ">" + FIELD_FORMATS[kind]
            vals = struct.unpack_from(fmt, payload, offset)
            offset += struct.calcsize(fmt)
            values[name] = vals if len(vals) > 1 else vals[0]
        with self.ctl.lock:
            self.ctl.on_input(values)

    def _stream(self) -> None:
        while not self.closed.is_set():
            if not self.started.wait(0.05):
                continue
            period = 1.0 / max(1.0, min(self.frequency_hz, 500.0))
            with self.ctl.lock:
                self.ctl.step()
                packets = [
                    package(
                        "U",
                        bytes([rid])
                        + b"".join(pack(t, self.ctl.value(n)) for n, t in zip(*spec, strict=True)),
                    )
                    for rid, spec in self.outputs.items()
                ]
            try:
                for p in packets:
                    self.send(p)
            except OSError:
                return
            time.sleep(period)


def _serve_dashboard(ctl: Controller, conn: socket.socket) -> None:
    def reply(text: str) -> None:
        conn.sendall((text + "\n").encode())

    with conn, conn.makefile("r") as lines:
        reply("Connected: Universal Robots Dashboard Server")
        for raw in lines:
            cmd = raw.strip()
            with ctl.lock:
                low = cmd.lower()
                if low == "polyscopeversion":
                    reply(POLYSCOPE_TEXT)
                elif low == "version":
                    reply("5.15.0.1234")
                elif low == "get serial number":
                    reply(SERIAL_NUMBER)
                elif low == "get robot model":
                    reply("UR5")
                elif low == "is in remote control":
                    reply("true")
                elif low == "stop":
                    ctl.stop_programs("the dashboard's stop")
                    reply("Stopped")
                elif low.startswith("load "):
                    ctl.loaded_program = cmd[5:].strip()
                    reply(f"Loading program: {ctl.loaded_program}")
                elif low == "play":
                    reply(ctl.play())
                elif low == "running":
                    reply(f"Program running: {str(ctl.any_program_running).lower()}")
                elif low == "robotmode":
                    reply("Robotmode: RUNNING")
                elif low == "safetystatus":
                    reply("Safetystatus: " + ("PROTECTIVE_STOP" if ctl.protective_stop else "NORMAL"))
                elif low == "safetymode":
                    reply("Safetymode: " + ("PROTECTIVE_STOP" if ctl.protective_stop else "NORMAL"))
                elif low == "unlock protective stop":
                    reply(ctl.unlock_protective_stop())
                elif low == "close safety popup":
                    reply("closing safety popup")
                elif low == "programstate":
                    reply(ctl.program_state())
                elif low == "fake stopped programs":
                    reply(",".join(ctl.stopped_programs))
                elif low == "fake protective stop":
                    ctl.trigger_protective_stop()
                    reply("fake: protective stop triggered")
                elif low == "quit":
                    reply("Disconnected")
                    return
                else:
                    reply(f"could not understand: '{cmd}'")


def _serve_script(ctl: Controller, conn: socket.socket) -> None:
    buf = ""
    with conn:
        while True:
            try:
                chunk = conn.recv(65536)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk.decode(errors="replace")
            # A program is a `def name():` ... `end` block; run it once it is complete.
            if buf.rstrip().endswith("end") and buf.lstrip().startswith(("def ", "sec ")):
                log.info("script received (%d bytes)", len(buf))
                with ctl.lock:
                    ctl.script_uploaded()
                buf = ""


def _listen(host: str, port: int) -> socket.socket:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, port))
    srv.listen(8)
    return srv


def _accept_loop(srv: socket.socket, handler: Callable[[socket.socket], None]) -> None:
    while True:
        conn, _ = srv.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=handler, args=(conn,), daemon=True).start()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="fake_ur %(message)s"
    )
    ctl = Controller()

    def on_usr1(*_: object) -> None:
        with ctl.lock:
            ctl.trigger_protective_stop()

    signal.signal(signal.SIGUSR1, on_usr1)
    servers = [
        (_listen(args.host, RTDE_PORT), lambda c: RTDEConnection(ctl, c).serve()),
        (_listen(args.host, DASHBOARD_PORT), lambda c: _serve_dashboard(ctl, c)),
        (_listen(args.host, SCRIPT_PORT), lambda c: _serve_script(ctl, c)),
    ]
    threads = [threading.Thread(target=_accept_loop, args=s, daemon=True) for s in servers]
    for t in threads:
        t.start()
    logging.getLogger("fake_ur").warning(
        "listening on %s: RTDE %d, dashboard %d, script %d", args.host, RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    while not stop.wait(0.2):
        pass


if __name__ == "__main__":
    main()
