"""The HAL Arm on a Universal Robots controller, over `ur_rtde` (RTDE control + receive).

Traps of ur_rtde 1.6 this driver handles (each one was seen against the fake controller or
is documented upstream):
- Commands return False instead of raising when the arm is protective-stopped or the control
  script is not running: every return is checked and turned into the project's error.
- After a lost peer the getters keep returning the last values: every read checks
  `isConnected()` and that the RTDE timestamp still advances.
- A peer that accepts but never answers hangs the constructors (with the GIL held, so a Python
  watchdog thread cannot help): the RTDE handshake and the dashboard are probed first with
  plain sockets and timeouts (`drivers.ur_dashboard`).
- `RTDEControlInterface`'s constructor stops any program running on the controller: logged.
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

from pydantic import BaseModel, ConfigDict, Field

from cell.base.errors import (
    ConfigError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ProtectiveStopError,
)
from cell.base.hal import ArmMode, ArmStatus, Pose
from drivers.ur_dashboard import Dashboard, probe_rtde

if TYPE_CHECKING:
    from cell.base.devices import DeviceContext

log = logging.getLogger(__name__)

SAFETY_MODE_NORMAL = 1
SAFETY_MODE_REDUCED = 2
SAFETY_MODE_PROTECTIVE_STOP = 3
ROBOT_MODE_RUNNING = 7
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


class URArm:
    """A UR arm (CB3 or e-Series) behind the HAL Arm protocol. Moves are async moveL / moveJ."""

    class Options(BaseModel):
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

    def __init__(self, name: str, options: URArm.Options) -> None:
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
    def create(cls, name: str, options: URArm.Options, ctx: DeviceContext) -> URArm:
        return cls(name, options)

    # --- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        """Probe, then open RTDE receive and (unless protective-stopped) control.

        Raises:
            DeviceTimeoutError / DeviceNotConnectedError: the controller is mute or absent.
            ProtectiveStopError: connected, but an operator must clear a protective stop first.
        """
        rtde_control, _ = _import_sdk()
        self._open_receive()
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

    def close(self) -> None:
        """Stop the script and drop both RTDE connections; safe to call on a lost connection."""
        rtde_c, rtde_r = self._rtde_c, self._rtde_r
        self._rtde_c = self._rtde_r = None
        if rtde_c is not None:
            try:
                if rtde_c.isConnected():
                    rtde_c.stopScript()
            except SDK_ERRORS as exc:
                log.warning("%s: stopping the control script: %s", self.name, exc)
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

    def _disconnect(self, interface: Any, what: str) -> None:
        try:
            interface.disconnect()
        except SDK_ERRORS as exc:
            log.warning("%s: closing RTDE %s: %s", self.name, what, exc)

    def __enter__(self) -> URArm:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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
        if self._rtde_r is None or (control and self._rtde_c is None):
            raise DeviceNotConnectedError("not connected; call connect() first", device=self.name)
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

    def move_joint(self, q_rad: Sequence[float], speed_radps: float, accel_radps2: float) -> None:
        if len(q_rad) != 6:
            raise DeviceFaultError(f"moveJ needs 6 joint angles, got {len(q_rad)}", device=self.name)
        self._start("moveJ", [float(q) for q in q_rad], speed_radps, accel_radps2)

    def stop(self, decel_mps2: float = 2.0) -> None:
        self._check_alive()
        if self._protective_stopped():
            return  # already stopped by the controller
        if self._move_kind == "moveJ":
            self._call("stopJ", self._rtde_c.stopJ, decel_mps2, False)
        else:
            self._call("stopL", self._rtde_c.stopL, decel_mps2, False)
        self._move_kind = ""

    def is_moving(self) -> bool:
        self._check_alive()
        self._raise_if_stopped()
        if not self._move_kind:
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
        self._check_alive()
        return Pose.from_list(self._rtde_r.getActualTCPPose())

    def joint_positions(self) -> list[float]:
        self._check_alive()
        return [float(q) for q in self._rtde_r.getActualQ()]

    def status(self) -> ArmStatus:
        """Never raises: a lost connection or a stop is reported in the status."""
        detail: dict[str, object] = {
            "controller_version": self._controller_version,
            "polyscope": self._polyscope,
            "serial": self._serial,
        }
        try:
            self._check_alive(control=self._rtde_c is not None)
        except DeviceError as exc:
            return ArmStatus(ArmMode.DISCONNECTED, connected=False, fault=str(exc), detail=detail)
        detail.update(
            robot_mode=self._rtde_r.getRobotMode(),
            safety_mode=self._rtde_r.getSafetyMode(),
            runtime_state=self._rtde_r.getRuntimeState(),
        )
        if self._protective_stopped():
            return ArmStatus(
                ArmMode.PROTECTIVE_STOP,
                connected=True,
                protective_stop=True,
                fault="protective stop",
                detail=detail,
            )
        if self._rtde_c is None:
            return ArmStatus(ArmMode.FAULT, connected=True, fault="RTDE control not connected", detail=detail)
        try:
            moving = self.is_moving()
        except DeviceError as exc:
            return ArmStatus(ArmMode.FAULT, connected=True, fault=str(exc), detail=detail)
        if self._fault:
            return ArmStatus(ArmMode.FAULT, connected=True, fault=self._fault, detail=detail)
        return ArmStatus(ArmMode.MOVING if moving else ArmMode.IDLE, connected=True, detail=detail)

    def version(self) -> str:
        """Controller software version (after connect), for `cell check`."""
        parts = [p for p in (self._polyscope, f"serial {self._serial}" if self._serial else "") if p]
        return ", ".join(parts) or self._controller_version

    # --- operator recovery -----------------------------------------------------------------
    def recover(self) -> str:
        """Unlock a protective stop and (re)start the control script. Operator command only.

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
            self.connect()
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
