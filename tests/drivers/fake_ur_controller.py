"""A protocol-level fake UR controller for driver contract tests (run it as a subprocess).

It speaks enough of the real controller's interfaces for the unmodified `ur_rtde` client:
RTDE on 30004 (V, v, O, I, S, P, U packages; header `>HB`), the dashboard server on 29999 and
the script port 30003. It does not run URScript: it plays the part of ur_rtde's control script
(command in `input_int_register_0`, parameters in `input_double_register_*`, handshake in
`output_int_register_0`, async status word in `output_int_register_2`) and moves a simple
stand-in robot: the TCP goes in a straight line to the target at the commanded speed, and the
joints are a "Cartesian robot" (q == TCP pose), so moveJ and moveL stay consistent.

Async moves and the status word: like the real script, an async move runs in a move thread that
starts one cycle after the command is acknowledged, so for one RTDE period the status word still
shows the previous operation. The word is written as the script's
`write_async_progress_register` does (operation id in bits 24-30, a 7-bit write counter in bits
16-22, bit 15 running, progress in bits 0-14), and both counters restart at 0 whenever the
control script is uploaded.

Paths: ur_rtde's path form of moveL / moveJ (`moveL([[x, y, z, rx, ry, rz, v, a, r], ...])`)
does not use registers for the points. It stops the control script (command 255), uploads it
again with the path written into `exec_move_path()` at the line `# inject move path`
(`signal_async_progress(i)` before each `movel(p[...],a=..,v=..,r=..)`, the numbers printed with
6 significant digits) and then sends command 45 (move path; `input_int_register_1` 1 for async).
The fake parses those lines from the uploaded script and runs them as consecutive straight moves
at each segment's speed, through the via points (corners are not rounded: the time model and
the end pose are what a driver sees). A path with a number URScript cannot read (`nan`, `inf`)
fails to compile, as on a controller: the script does not start.

Why a subprocess: ur_rtde's constructors hold the GIL, so a fake in the test process deadlocks.

Programs: besides ur_rtde's control script the controller runs one program at a time, as a
real one does. The dashboard's `load NAME` and `play` start a program (say, the operator's
PolyScope program); uploading a script on the script port (what ur_rtde's control interface
does when it connects) or the dashboard's `stop` stops it; `programState` tells which runs.
Every program that was stopped is logged (`stopped program NAME by REASON`), and the dashboard
command `fake stopped programs` lists them, so a test can prove that a program was, or was not,
interrupted.

Test hooks (not UR commands): the dashboard command `fake protective stop` or SIGUSR1 triggers
a protective stop, as a collision would; `fake stopped programs` answers the stop log;
`fake refuse next script` makes the next script upload fail to start, as a script the
controller cannot compile (or refuses) does.

Run by hand: `python tests/drivers/fake_ur_controller.py` (ports are fixed by ur_rtde).
"""

from __future__ import annotations

import argparse
import logging
import math
import re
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
CMD_MOVE_PATH = 45
# What ur_rtde's Path::toScriptCode writes into exec_move_path(), one line per path entry.
PATH_LINE = re.compile(r"^\s*(movel|movej)\((p?)\[([^\]]*)\]\s*,\s*a=([^,]+),\s*v=([^,]+),\s*r=([^)]+)\)\s*$")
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


@dataclass(frozen=True)
class PathEntry:
    """One `movel` / `movej` line of an injected path."""

    kind: str  # "moveL" or "moveJ"
    target: list[float]
    accel: float
    speed: float
    blend: float


def parse_move_path(script: str) -> list[PathEntry]:
    """The entries ur_rtde injected into `exec_move_path()` (none for the plain control script).

    Raises:
        ValueError: a line URScript would not compile (a non-finite number, an unknown move).
    """
    lines = script.splitlines()
    try:
        first = next(i for i, line in enumerate(lines) if line.strip() == "def exec_move_path():")
    except StopIteration:
        return []
    entries = []
    for line in lines[first + 1 :]:
        text = line.strip()
        if text == "end":
            break
        if not text or text.startswith(("#", "textmsg(", "signal_async_progress(")):
            continue
        m = PATH_LINE.match(line)
        if m is None:
            raise ValueError(f"exec_move_path: cannot run {text!r}")
        kind, _pose_prefix, target_text, *params = m.groups()
        numbers = [float(v) for v in target_text.split(",")] + [float(v) for v in params]
        if not all(math.isfinite(v) for v in numbers) or len(numbers) != 9:
            raise ValueError(f"exec_move_path: syntax error in {text!r}")
        entries.append(PathEntry("moveL" if kind == "movel" else "moveJ", numbers[:6], *numbers[6:]))
    return entries


def move_duration_s(kind: str, start: list[float], target: list[float], speed: float) -> float:
    """The fake's time model: constant speed (m/s for moveL, rad/s for the leading joint)."""
    if kind == "moveL":
        dist = math.dist(start[:3], target[:3])
        if dist < 1e-9:
            dist = math.dist(start[3:], target[3:])  # pure reorientation at `speed` rad/s
    else:
        dist = max(abs(a - b) for a, b in zip(start, target, strict=True))
    return dist / max(speed, 1e-6)


@dataclass
class Motion:
    """Straight moves through `targets`, one after the other (one target for a single move)."""

    start: list[float]
    targets: list[list[float]]
    durations_s: list[float]
    t0_s: float
    asynchronous: bool
    is_path: bool = False

    def segment(self, now_s: float) -> int:
        """The index of the segment that runs at `now_s` (the last one once finished)."""
        elapsed = now_s - self.t0_s
        for i, d in enumerate(self.durations_s):
            if elapsed < d:
                return i
            elapsed -= d
        return len(self.durations_s) - 1

    def at(self, now_s: float) -> list[float]:
        elapsed, start = now_s - self.t0_s, self.start
        for target, d in zip(self.targets, self.durations_s, strict=True):
            if elapsed < d:  # (so d > 0)
                f = elapsed / d
                return [a + (b - a) * f for a, b in zip(start, target, strict=True)]
            elapsed -= d
            start = target
        return list(self.targets[-1])

    def finished(self, now_s: float) -> bool:
        return now_s - self.t0_s >= sum(self.durations_s)


@dataclass
class Controller:
    """The robot and ur_rtde's control script, shared by every connection (guarded by `lock`)."""

    lock: threading.RLock = field(default_factory=threading.RLock)
    t0_s: float = field(default_factory=time.monotonic)
    pose: list[float] = field(default_factory=lambda: [0.45, -0.035, 0.25, math.pi, 0.0, 0.0])
    motion: Motion | None = None
    pending: Motion | None = None  # an async move whose move thread starts on the next cycle
    progress_written: int = 0  # the last `signal_async_progress` value of the running path
    path: list[PathEntry] = field(default_factory=list)  # exec_move_path() of the uploaded script
    program_running: bool = False  # ur_rtde's control script
    loaded_program: str = ""
    user_program_running: bool = False  # `loaded_program`, started with the dashboard's `play`
    stopped_programs: list[str] = field(default_factory=list)
    protective_stop: bool = False
    refuse_scripts: int = 0  # test hook: this many next uploads do not start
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
    def _write_async(self, value: int) -> None:
        """The script's `write_async_progress_register`: 0 starts a new operation, > 0 is its
        progress, < 0 means it finished."""
        self.async_change_count = 0 if self.async_change_count >= 127 else self.async_change_count + 1
        if value == 0:
            self.async_op_id = 0 if self.async_op_id >= 127 else self.async_op_id + 1
        word = self.async_op_id << 24 | self.async_change_count << 16
        self.out_int[2] = word + (min(value, 32767) + 0x8000 if value >= 0 else 0)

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
        elif cmd == CMD_MOVE_PATH:
            self._start_path()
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
        kind = "moveL" if cmd == CMD_MOVEL else "moveJ"
        self._finish_motion()
        duration = move_duration_s(kind, self.pose, target, speed)
        log.info("%s to %s at %.3f (%.2f s)", kind, target, speed, duration)
        self._begin(Motion(list(self.pose), [target], [duration], self.now_s(), asynchronous))

    def _start_path(self) -> None:
        """Command 45: run exec_move_path(), in a move thread if async, else in the main loop."""
        asynchronous = int(self.regs_in.get("input_int_register_1", 0)) == 1  # type: ignore[call-overload]
        self._finish_motion()
        start, targets, durations = list(self.pose), [], []
        log.info("moveL path of %d points (%s)", len(self.path), "async" if asynchronous else "sync")
        for e in self.path:
            durations.append(move_duration_s(e.kind, start, e.target, e.speed))
            targets.append(e.target)
            log.info(
                "%s path to %s at %.3f a=%.3f r=%.4f (%.2f s)",
                e.kind,
                e.target,
                e.speed,
                e.accel,
                e.blend,
                durations[-1],
            )
            start = e.target
        if not targets:  # an empty exec_move_path(): nothing moves, nothing is signalled
            self.out_int[0] = DONE
            return
        self._begin(Motion(list(self.pose), targets, durations, self.now_s(), asynchronous, is_path=True))

    def _begin(self, motion: Motion) -> None:
        if motion.asynchronous:
            # `move_thrd = run move_thread()`, then the command is acknowledged; the thread
            # signals its start on the next cycle.
            self.pending = motion
            self.out_int[0] = DONE
        else:
            self._run(motion)

    def _run(self, motion: Motion) -> None:
        motion.t0_s = self.now_s()
        if motion.asynchronous:
            self._write_async(0)  # move_thread: signal_async_operation_started()
        if motion.is_path:
            self._write_async(0)  # exec_move_path(): signal_async_progress(0)
            self.progress_written = 0
        self.motion = motion

    def _finish_motion(self) -> None:
        """The running move ends here (stop, a new command, the script stopping)."""
        if self.pending is not None:
            self.pending = None
            self._write_async(-1)  # stop_async_move() killed the thread before it ran
        if self.motion is None:
            return
        self.pose = self.motion.at(self.now_s())
        if self.motion.asynchronous:
            self._write_async(-1)
        self.motion = None

    def step(self) -> None:
        if self.pending is not None:
            motion, self.pending = self.pending, None
            self._run(motion)
        if self.motion is None:
            return
        now = self.now_s()
        self.pose = self.motion.at(now)
        if self.motion.is_path:
            while self.progress_written < self.motion.segment(now):
                self.progress_written += 1
                self._write_async(self.progress_written)  # signal_async_progress(i)
        if self.motion.finished(now):
            # A sync path never signals its end: exec_move_path() has no finished signal.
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

    def script_uploaded(self, script: str) -> None:
        if self.protective_stop:
            log.warning("script ignored: protective stop")
            return
        self.stop_programs("a script upload")
        if self.refuse_scripts > 0:
            self.refuse_scripts -= 1
            log.warning("script refused (fake refuse next script)")
            return
        try:
            self.path = parse_move_path(script)
        except ValueError as exc:
            log.warning("script does not compile: %s", exc)
            self.path = []
            return
        # The script's globals start again: async_wr_count = 0, async_op_id = 0, and the main
        # loop begins with reset_async_progress().
        self.async_op_id = self.async_change_count = 0
        self._write_async(-1)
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
                elif low == "fake refuse next script":
                    ctl.refuse_scripts += 1
                    reply("fake: the next script upload will not start")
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
                    ctl.script_uploaded(buf)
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
