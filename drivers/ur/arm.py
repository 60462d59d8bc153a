"""The HAL Arm on a Universal Robots controller, over `ur_rtde` (RTDE control + receive).

Lifecycle:
- `connect()` probes the controller with plain sockets, reads its versions on the dashboard and
  opens RTDE receive. It reads only: a program running on the controller keeps running.
- `activate()` opens RTDE control. ur_rtde then uploads its control script, which stops any
  program running on the controller. Motion commands before it raise DeviceNotConnectedError.
- `deactivate()` stops the control script and closes RTDE control; receive stays open.
- `close()` does both and closes receive.

Traps of ur_rtde this driver handles:
- Commands return False instead of raising when the arm is protective-stopped or the control
  script is not running: every return is checked and turned into the project's error.
- After a lost peer the getters keep returning the last values: every read checks
  `isConnected()` and that the RTDE timestamp still advances.
- A peer that accepts but never answers hangs the constructors (with the GIL held, so a Python
  watchdog thread cannot help): the RTDE handshake and the dashboard are probed first with
  plain sockets and timeouts (`drivers.ur.dashboard`).
- `RTDEIOInterface` can abort the process on a lost peer: this driver never creates one.
- On a lost connection a command makes ur_rtde reconnect inside the call (and that reconnect
  may hang): commands are only sent after `isConnected()` said yes.
Recovery from a protective stop is an explicit operator action (`cell recover`), never automatic.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from cell.base.devices import DeviceLifecycle
from cell.base.errors import (
    ConfigError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ProtectiveStopError,
)
from cell.base.hal import ArmMode, ArmStatus, PathPoint, Pose
from drivers.ur.dashboard import Dashboard, probe_rtde
from drivers.ur.options import URArmOptions

if TYPE_CHECKING:
    from cell.base.devices import DeviceContext

log = logging.getLogger(__name__)

SAFETY_MODE_NORMAL = 1
SAFETY_MODE_REDUCED = 2
SAFETY_MODE_PROTECTIVE_STOP = 3
ROBOT_MODE_RUNNING = 7
RUNTIME_STATE_PLAYING = 2
RECEIVE_VARIABLES = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "robot_status_bits",
]
# What pybind11 turns ur_rtde's C++ exceptions (std::runtime_error, logic_error, range_error) into.
SDK_ERRORS = (RuntimeError, ValueError, OSError)
# A new async operation may not show in the status word yet when moveL returns.
ASYNC_START_GRACE_S = 0.5
# ur_rtde's limits on a path entry (it raises ValueError "not within [lo;hi]" naming neither the
# point nor the value): speed m/s, acceleration m/s², blend radius m.
PATH_LIMITS = {"speed_mps": (0.0, 3.0), "accel_mps2": (0.0, 150.0), "blend_m": (0.0, 2.0)}
# ur_rtde's moveL path re-uploads the control script and then waits, without a timeout, for it
# to run; its own bound for a control script to start is 5 s.
PATH_START_TIMEOUT_S = 5.0


def _import_sdk() -> tuple[Any, Any]:
    try:
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        raise ConfigError(
            f"the ur_rtde backend needs the ur_rtde package ({exc}); install the hardware extras: "
            "pip install -e '.[hardware]'"
        ) from None
    return rtde_control, rtde_receive


class URArm(DeviceLifecycle):
    """A UR arm (CB3 or e-Series) behind the HAL Arm protocol. Moves are async moveL / moveJ."""

    Options = URArmOptions
    path_start_timeout_s: float = PATH_START_TIMEOUT_S

    def __init__(self, name: str, options: URArmOptions) -> None:
        self.name = name
        self.options = options
        self._rtde_c: Any = None
        self._rtde_r: Any = None
        self._controller_version = ""
        self._polyscope = ""
        self._serial = ""
        self._last_ts = -1.0
        self._last_ts_change_s = 0.0
        self._move_kind = ""
        self._move_started_s = 0.0
        self._op_id_before = -1
        self._seen_running = False
        self._done_after_ts: float | None = None
        self._fault = ""

    @classmethod
    def create(cls, name: str, options: URArmOptions, ctx: DeviceContext) -> URArm:
        return cls(name, options)

    # --- lifecycle -------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        rtde_r = self._rtde_r
        try:
            return rtde_r is not None and bool(rtde_r.isConnected())
        except SDK_ERRORS:
            return False

    @property
    def is_active(self) -> bool:
        """RTDE control is open: the arm accepts motion commands."""
        return self._rtde_c is not None

    def connect(self) -> None:
        """Probe, read the versions on the dashboard and open RTDE receive; moves and stops nothing.

        Raises:
            DeviceTimeoutError / DeviceNotConnectedError: the controller is mute or absent.
            ProtectiveStopError: connected, but an operator must clear a protective stop first.
        """
        _import_sdk()
        self._open_receive()
        if self._protective_stopped():
            raise ProtectiveStopError(
                "the arm is protective-stopped; clear the cause, then run `cell recover`", device=self.name
            )

    def activate(self) -> None:
        """Take control: open RTDE control, whose control script stops any program running on
        the controller, and check that the script runs.

        Raises:
            DeviceNotConnectedError: not connected, or the control interface failed.
            ProtectiveStopError: an operator must clear a protective stop first.
            DeviceFaultError: the control script does not run (remote control? powered on?).
        """
        rtde_control, _ = _import_sdk()
        self._check_alive(control=False)
        if self._protective_stopped():
            raise ProtectiveStopError(
                "the arm is protective-stopped; clear the cause, then run `cell recover`", device=self.name
            )
        if self._rtde_c is None:
            log.warning(
                "%s: connecting RTDE control; this stops any program running on the controller", self.name
            )
            try:
                self._rtde_c = rtde_control.RTDEControlInterface(
                    self.options.host, self.options.rtde_frequency_hz
                )
            except SDK_ERRORS as exc:
                raise DeviceNotConnectedError(
                    f"RTDE control interface failed: {exc}", device=self.name
                ) from None
        if not self._rtde_c.isProgramRunning():
            raise DeviceFaultError(
                "the ur_rtde control script is not running on the controller (is the robot in remote "
                "control and powered on?)",
                device=self.name,
            )
        self._fault = ""

    def deactivate(self) -> None:
        """Stop the control script and close RTDE control; receive stays open."""
        rtde_c, self._rtde_c = self._rtde_c, None
        self._move_kind = ""
        if rtde_c is None:
            return
        self._stop_script(rtde_c)
        self._disconnect(rtde_c, "control")

    def close(self) -> None:
        """Stop the script and drop both RTDE connections; safe to call on a lost connection."""
        rtde_c, rtde_r = self._rtde_c, self._rtde_r
        self._rtde_c = self._rtde_r = None
        self._move_kind = ""
        if rtde_c is not None:
            self._stop_script(rtde_c)
        # Each disconnect sleeps 0.5 s inside ur_rtde (with the GIL released): do both at once.
        closers = [
            threading.Thread(target=self._disconnect, args=(obj, what), daemon=True)
            for obj, what in ((rtde_c, "control"), (rtde_r, "receive"))
            if obj is not None
        ]
        for t in closers:
            t.start()
        for t in closers:
            t.join(30.0)

    def _stop_script(self, rtde_c: Any) -> None:
        try:
            if rtde_c.isConnected():
                rtde_c.stopScript()
        except SDK_ERRORS as exc:
            log.warning("%s: stopping the control script: %s", self.name, exc)

    def _disconnect(self, interface: Any, what: str) -> None:
        try:
            interface.disconnect()
        except SDK_ERRORS as exc:
            log.warning("%s: closing RTDE %s: %s", self.name, what, exc)

    def _open_receive(self) -> None:
        """Probe the controller, then open (or keep) RTDE receive and wait for live data."""
        _, rtde_receive = _import_sdk()
        if self._rtde_r is not None and not self._rtde_r.isConnected():
            self.close()  # a connection lost earlier: start again from scratch
        self._probe()
        if self._rtde_r is None:
            try:
                self._rtde_r = rtde_receive.RTDEReceiveInterface(
                    self.options.host, self.options.rtde_frequency_hz, RECEIVE_VARIABLES
                )
            except SDK_ERRORS as exc:
                raise DeviceNotConnectedError(
                    f"RTDE receive interface failed: {exc}", device=self.name
                ) from None
        self._last_ts, self._last_ts_change_s = -1.0, time.monotonic()
        self._wait_for_fresh_data()

    def _probe(self) -> None:
        major, minor, bugfix, build = probe_rtde(self.options.host, self.options.connect_timeout_s, self.name)
        self._controller_version = f"{major}.{minor}.{bugfix}.{build}"
        with Dashboard(self.options.host, self.options.connect_timeout_s, self.name) as dash:
            self._polyscope = dash.command("PolyscopeVersion")
            if major >= 5:
                self._serial = dash.command("get serial number")

    def _wait_for_fresh_data(self) -> None:
        deadline = time.monotonic() + self.options.connect_timeout_s
        first = self._rtde_r.getTimestamp()
        while self._rtde_r.getTimestamp() == first:
            if time.monotonic() > deadline:
                raise DeviceTimeoutError(
                    f"RTDE connected but no data arrived within {self.options.connect_timeout_s} s",
                    device=self.name,
                )
            time.sleep(0.005)

    # --- liveness --------------------------------------------------------------------------
    def _check_alive(self, *, control: bool = True) -> None:
        """Raise DeviceNotConnectedError unless RTDE (receive, and control if asked) is live."""
        if self._rtde_r is None:
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
        if control and self._rtde_c is None:
            raise DeviceNotConnectedError(
                "no control of the arm; call activate() first (connect() only reads)", device=self.name
            )
        if not (self._rtde_r.isConnected() and (not control or self._rtde_c.isConnected())):
            self._fault = "RTDE connection lost"
            raise DeviceNotConnectedError(
                "lost the RTDE connection to the controller (cable, power, or controller restart)",
                device=self.name,
            )
        ts = self._rtde_r.getTimestamp()
        now = time.monotonic()
        if ts != self._last_ts:
            self._last_ts, self._last_ts_change_s = ts, now
        elif now - self._last_ts_change_s > self.options.stale_after_s:
            self._fault = "RTDE data stale"
            raise DeviceNotConnectedError(
                f"RTDE data has not changed for {now - self._last_ts_change_s:.2f} s: connection lost",
                device=self.name,
            )

    def _protective_stopped(self) -> bool:
        return bool(
            self._rtde_r.isProtectiveStopped() or self._rtde_r.getSafetyMode() == SAFETY_MODE_PROTECTIVE_STOP
        )

    def _raise_if_stopped(self) -> None:
        if self._protective_stopped():
            self._fault = "protective stop"
            raise ProtectiveStopError(
                "the arm is protective-stopped; clear the cause, then run `cell recover`", device=self.name
            )
        if self._rtde_r.isEmergencyStopped():
            self._fault = "emergency stop"
            raise DeviceFaultError("the arm is emergency-stopped; release the e-stop", device=self.name)

    def _catch_up_receive(self) -> None:
        """Wait (a few ms) for receive data newer than what control just saw.

        Control and receive are separate RTDE connections: when control sees the script stop, the
        receive side may not show the protective stop that stopped it yet.
        """
        period_s = 1.0 / self.options.rtde_frequency_hz
        start = self._rtde_r.getTimestamp()
        deadline = time.monotonic() + max(0.1, 5 * period_s)
        while self._rtde_r.getTimestamp() < start + 2 * period_s and time.monotonic() < deadline:
            time.sleep(period_s / 4)

    def _refused(self, what: str) -> DeviceError:
        """The error for a command that ur_rtde answered with False."""
        try:
            self._check_alive()
            self._catch_up_receive()
            self._raise_if_stopped()
        except DeviceError as exc:
            return exc
        if not self._rtde_c.isProgramRunning():
            self._fault = "control script not running"
            return DeviceFaultError(
                f"{what} refused: the control script is not running (run `cell recover`)", device=self.name
            )
        return DeviceFaultError(f"{what} refused by the controller", device=self.name)

    def _call(self, what: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except SDK_ERRORS as exc:
            raise DeviceFaultError(f"{what} failed: {exc}", device=self.name) from None

    # --- motion ----------------------------------------------------------------------------
    def _start(self, kind: str, target: list[float], speed: float, accel: float) -> None:
        self._check_alive()
        self._raise_if_stopped()
        for v in (*target, speed, accel):
            if not math.isfinite(v):
                raise DeviceFaultError(f"{kind} with a non-finite value {target} refused", device=self.name)
        self._op_id_before = self._call(
            "async status", self._rtde_c.getAsyncOperationProgressEx
        ).operationId()
        fn = self._rtde_c.moveL if kind == "moveL" else self._rtde_c.moveJ
        if not self._call(kind, fn, target, speed, accel, True):
            raise self._refused(kind)
        self._move_kind = kind
        self._move_started_s = time.monotonic()
        self._seen_running = False
        self._done_after_ts = None

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> None:
        self._start("moveL", pose.as_list(), speed_mps, accel_mps2)

    def move_path(self, points: Sequence[PathPoint]) -> None:
        """One moveL through `points`, each via point rounded within its blend radius (the last
        point's radius is sent as 0: the path stops there).

        ur_rtde's path form of moveL (`moveL(rows, True)`, rows [x, y, z, rx, ry, rz, speed,
        accel, blend]) sends no registers: it stops the control script (any move in progress
        ends with it), uploads the script again with one `movel(p[...], a=, v=, r=)` line per
        point injected into `exec_move_path()`, the numbers printed with 6 significant digits
        (pi arrives as 3.14159), and then starts the path in the script's move thread. The
        call returns once the path started, after the upload: it takes longer than a moveL.

        Raises:
            DeviceFaultError: a value that is not finite or outside ur_rtde's limits (naming
                the point and the value; nothing is sent), or the controller refused the path.
            DeviceTimeoutError: the uploaded script did not start within
                `path_start_timeout_s`. ur_rtde would wait forever, and would run the path
                whenever a control script next runs: the control interface is dropped, so the
                arm needs `cell recover`.
        """
        self._check_alive()
        self._raise_if_stopped()
        rows = self._path_rows(points)
        rtde_c = self._rtde_c
        outcome: list[Any] = []

        def send() -> None:
            try:
                outcome.append(rtde_c.moveL(rows, True))
            except SDK_ERRORS as exc:
                outcome.append(exc)

        worker = threading.Thread(target=send, name=f"{self.name} moveL path", daemon=True)
        worker.start()
        worker.join(self.path_start_timeout_s)
        if worker.is_alive():
            self._rtde_c = None
            self._move_kind = ""
            self._fault = "moveL path: the re-uploaded control script did not start"
            self._disconnect(rtde_c, "control")
            raise DeviceTimeoutError(
                f"moveL path: the control script ur_rtde re-uploaded did not start within "
                f"{self.path_start_timeout_s} s (refused, or did not compile); control dropped, "
                "run `cell recover`",
                device=self.name,
            )
        if isinstance(outcome[0], BaseException):
            raise DeviceFaultError(f"moveL path failed: {outcome[0]}", device=self.name) from None
        if not outcome[0]:
            raise self._refused("moveL path")
        self._move_kind = "moveL"
        self._move_started_s = time.monotonic()
        self._seen_running = False
        self._done_after_ts = None
        # The re-uploaded script counts its async operations from 0 again (the path is 1 or 2):
        # an id read before the call would be the old script's.
        self._op_id_before = 0

    def _path_rows(self, points: Sequence[PathPoint]) -> list[list[float]]:
        """ur_rtde's rows for `points`, or DeviceFaultError naming the first bad value."""
        if not points:
            raise DeviceFaultError("moveL path refused: no points", device=self.name)
        rows = []
        for k, p in enumerate(points):
            blend = p.blend_m if k < len(points) - 1 else 0.0
            values = [float(v) for v in (*p.pose.as_list(), p.speed_mps, p.accel_mps2, blend)]
            for what, v in zip(("x", "y", "z", "rx", "ry", "rz", *PATH_LIMITS), values, strict=True):
                if not math.isfinite(v):
                    problem = "is not finite"
                elif what in PATH_LIMITS and not PATH_LIMITS[what][0] <= v <= PATH_LIMITS[what][1]:
                    problem = "is outside [{}, {}]".format(*PATH_LIMITS[what])
                elif what in ("speed_mps", "accel_mps2") and v == 0.0:
                    problem = "must be > 0"
                else:
                    continue
                raise DeviceFaultError(
                    f"moveL path refused: point {k} {what} = {v} {problem}", device=self.name
                )
            rows.append(values)
        return rows

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        if len(q_rad) != 6:
            raise DeviceFaultError(f"moveJ needs 6 joint angles, got {len(q_rad)}", device=self.name)
        self._start("moveJ", [float(q) for q in q_rad], speed_radps, accel_radps2)

    def stop(self, decel_mps2: float = 2.0) -> None:
        """Decelerate the move this driver started. Before `activate()` it sends nothing: a
        program the cell does not control is not the cell's to stop."""
        self._check_alive(control=False)
        if self._rtde_c is None:
            return
        self._check_alive()
        if self._protective_stopped():
            return  # already stopped by the controller
        if self._move_kind == "moveJ":
            self._call("stopJ", self._rtde_c.stopJ, decel_mps2, False)
        else:
            self._call("stopL", self._rtde_c.stopL, decel_mps2, False)
        self._move_kind = ""

    def is_moving(self) -> bool:
        """True while a move this driver started runs (always False before `activate()`)."""
        self._check_alive(control=self._rtde_c is not None)
        self._raise_if_stopped()
        if not self._move_kind or self._rtde_c is None:
            return False
        status = self._call("async status", self._rtde_c.getAsyncOperationProgressEx)
        if status.isAsyncOperationRunning():
            self._seen_running = True
            return True
        if (
            not self._seen_running
            and status.operationId() == self._op_id_before
            and time.monotonic() - self._move_started_s < ASYNC_START_GRACE_S
        ):
            return True
        if not self._rtde_c.isProgramRunning():
            self._move_kind = ""
            raise self._refused("the move")
        # Control and receive are separate RTDE connections, out of sync by up to a period: the
        # move is over once the receive side has data from after the control side said so.
        ts = self._rtde_r.getTimestamp()
        if self._done_after_ts is None:
            self._done_after_ts = ts + 1.5 / self.options.rtde_frequency_hz
        if ts < self._done_after_ts:
            return True
        self._move_kind = ""
        self._done_after_ts = None
        return False

    # --- state -----------------------------------------------------------------------------
    def tcp_pose(self) -> Pose:
        self._check_alive(control=self._rtde_c is not None)
        return Pose.from_list(self._rtde_r.getActualTCPPose())

    def joint_positions(self) -> list[float]:
        self._check_alive(control=self._rtde_c is not None)
        return [float(q) for q in self._rtde_r.getActualQ()]

    def status(self) -> ArmStatus:
        """Never raises: a lost connection or a stop is reported in the status."""
        info: dict[str, Any] = {
            "active": self._rtde_c is not None,
            "software_version": self._polyscope or self._controller_version,
            "serial": self._serial,
        }
        try:
            self._check_alive(control=self._rtde_c is not None)
        except DeviceError as exc:
            return ArmStatus(ArmMode.DISCONNECTED, connected=False, fault=str(exc), **info)
        try:
            info.update(
                robot_mode=int(self._rtde_r.getRobotMode()),
                safety_mode=int(self._rtde_r.getSafetyMode()),
                program_running=int(self._rtde_r.getRuntimeState()) == RUNTIME_STATE_PLAYING,
            )
        except SDK_ERRORS as exc:
            return ArmStatus(ArmMode.DISCONNECTED, connected=False, fault=str(exc), **info)
        if self._protective_stopped():
            return ArmStatus(
                ArmMode.PROTECTIVE_STOP, connected=True, protective_stop=True, fault="protective stop", **info
            )
        try:
            moving = self.is_moving()
        except DeviceError as exc:
            return ArmStatus(ArmMode.FAULT, connected=True, fault=str(exc), **info)
        if self._fault:
            return ArmStatus(ArmMode.FAULT, connected=True, fault=self._fault, **info)
        return ArmStatus(ArmMode.MOVING if moving else ArmMode.IDLE, connected=True, **info)

    def version(self) -> str:
        """Controller software version (after connect), for `cell check`."""
        parts = [p for p in (self._polyscope, f"serial {self._serial}" if self._serial else "") if p]
        return ", ".join(parts) or self._controller_version

    # --- operator recovery -----------------------------------------------------------------
    def recover(self) -> str:
        """Unlock a protective stop and (re)start the control script. Operator command only; it
        connects and takes control (`activate()`) as needed.

        Returns:
            What the dashboard answered to the unlock.
        """
        self._open_receive()
        answer = ""
        if self._protective_stopped():
            with Dashboard(self.options.host, self.options.connect_timeout_s, self.name) as dash:
                dash.command("close safety popup")
                answer = dash.command("unlock protective stop")
            deadline = time.monotonic() + self.options.unlock_timeout_s
            while self._protective_stopped():
                if time.monotonic() > deadline:
                    raise ProtectiveStopError(
                        f"the protective stop did not clear (dashboard said: {answer!r}); "
                        "UR allows unlocking only 5 s after the stop",
                        device=self.name,
                    )
                time.sleep(0.05)
        if self._rtde_c is None:
            self.activate()
        elif not self._call("reuploadScript", self._rtde_c.reuploadScript):
            raise self._refused("reuploadScript")
        # reuploadScript returns once the script is sent, not once it runs.
        deadline = time.monotonic() + self.options.unlock_timeout_s
        while not self._rtde_c.isProgramRunning():
            if time.monotonic() > deadline:
                raise DeviceFaultError(
                    f"the control script did not start within {self.options.unlock_timeout_s} s",
                    device=self.name,
                )
            time.sleep(0.01)
        self._move_kind = ""
        self._fault = ""
        return answer
