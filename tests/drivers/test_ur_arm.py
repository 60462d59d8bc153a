"""Contract tests: URArm on the real ur_rtde client against a protocol-level fake controller.

The fake runs in a subprocess on the fixed UR ports, so these tests are `serial`.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from cell.base.config import SafetyLimits
from cell.base.errors import (
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ProtectiveStopError,
    SafetyLimitError,
)
from cell.base.hal import ArmMode, PathPoint, Pose
from cell.runtime.safety import SafeArm
from drivers.ur.arm import URArm
from tests.drivers.conftest import UR_PORTS, FakeUR, port_listening, wait_until

pytestmark = pytest.mark.serial
HOME = Pose(0.45, -0.035, 0.25, np.pi, 0.0, 0.0)


@pytest.fixture
def arm(fake_ur: FakeUR) -> Iterator[URArm]:
    a = URArm("arm", URArm.Options(host="127.0.0.1", connect_timeout_s=5.0))
    a.connect()
    a.activate()
    try:
        yield a
    finally:
        a.close()


def wait_still(arm: URArm, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while arm.is_moving():
        assert time.monotonic() < deadline, "move did not finish"
        time.sleep(0.01)


def test_connect_only_reads_and_motion_needs_activate(fake_ur: FakeUR) -> None:
    arm = URArm("arm", URArm.Options(host="127.0.0.1", connect_timeout_s=5.0))
    with arm:
        assert arm.is_connected and not arm.is_active
        assert fake_ur.dashboard("programState") == "STOPPED <unnamed>", "connect started no script"
        status = arm.status()
        assert status.mode is ArmMode.IDLE and status.connected and not status.active
        assert (status.robot_mode, status.safety_mode, status.program_running) == (7, 1, False)
        assert "URSoftware 5.15" in status.software_version and status.serial == "20235500001"
        assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-6)
        with pytest.raises(DeviceNotConnectedError, match=r"activate\(\)"):
            arm.move_linear(HOME, 0.5, 1.0)
        with pytest.raises(DeviceNotConnectedError, match=r"activate\(\)"):
            arm.move_joint(HOME.as_list(), 0.5, 1.0)
        assert not arm.is_moving()
        arm.stop()  # nothing of the cell's to stop: sends nothing
        arm.activate()
        assert arm.is_active and arm.status().active
        # the runtime state arrives with the next RTDE package (a loaded machine may lag a few)
        wait_until(lambda: arm.status().program_running, 2.0, "the control script to be reported running")
        assert fake_ur.dashboard("programState") == "PLAYING rtde_control"
        arm.deactivate()
        assert not arm.is_active and arm.is_connected
        wait_until(
            lambda: fake_ur.dashboard("programState") != "PLAYING rtde_control", 5.0, "the script to stop"
        )
        with pytest.raises(DeviceNotConnectedError, match=r"activate\(\)"):
            arm.move_linear(HOME, 0.5, 1.0)
        assert arm.status().mode is ArmMode.IDLE, "receive stays open after deactivate"
    assert not arm.is_connected and arm.status().mode is ArmMode.DISCONNECTED


def test_move_linear_ends_at_target(arm: URArm) -> None:
    assert arm.status().mode is ArmMode.IDLE
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-6)
    target = Pose(0.55, 0.05, 0.20, np.pi, 0.0, 0.0)
    arm.move_linear(target, 0.5, 1.0)
    assert arm.is_moving()
    wait_still(arm)
    assert np.allclose(arm.tcp_pose().as_list(), target.as_list(), atol=1e-6)
    assert arm.status().mode is ArmMode.IDLE


def test_move_joint_ends_at_target(arm: URArm) -> None:
    q = [0.40, 0.10, 0.30, 3.0, 0.1, -0.1]
    arm.move_joint(q, 1.0, 2.0)
    wait_still(arm)
    assert np.allclose(arm.joint_positions(), q, atol=1e-6)


def path_log(fake_ur: FakeUR) -> list[list[float]]:
    """The fake's `moveL path to [...] at v a=.. r=..` lines: pose, speed, accel, blend."""
    line = re.compile(r"moveL path to \[([^\]]*)\] at (\S+) a=(\S+) r=(\S+)")
    return [
        [float(v) for v in m.group(1).split(",")] + [float(v) for v in m.groups()[1:]]
        for m in line.finditer(fake_ur.log_path.read_text())
    ]


def test_move_path_runs_the_via_points_in_order(arm: URArm, fake_ur: FakeUR) -> None:
    points = [
        PathPoint(Pose(0.50, -0.035, 0.25, np.pi, 0.0, 0.0), 0.5, 1.2, 0.02),
        PathPoint(Pose(0.50, 0.05, 0.25, np.pi, 0.0, 0.0), 0.5, 1.2, 0.02),
        PathPoint(Pose(0.55, 0.05, 0.20, np.pi, 0.0, 0.0), 0.4, 1.0, 0.02),  # the last radius is sent as 0
    ]
    fake_time_s = (0.05 + 0.085) / 0.5 + math.dist((0.50, 0.05, 0.25), (0.55, 0.05, 0.20)) / 0.4
    t0 = time.monotonic()
    arm.move_path(points)
    assert arm.is_moving()
    assert arm.status().mode is ArmMode.MOVING
    wait_still(arm, timeout_s=10.0)
    assert time.monotonic() - t0 > 0.9 * fake_time_s, "is_moving() turned False before the path ended"
    final = arm.tcp_pose().as_list()
    assert np.allclose(final[:3], [0.55, 0.05, 0.20], atol=1e-6)
    # ur_rtde writes the path into URScript with 6 significant digits: pi arrives as 3.14159.
    assert np.allclose(final[3:], [np.pi, 0.0, 0.0], atol=5e-6)
    sent = path_log(fake_ur)
    assert len(sent) == 3, sent
    for row, p in zip(sent, points, strict=True):
        assert np.allclose(row[:6], p.pose.as_list(), atol=5e-6)
    assert [row[6:] for row in sent] == [[0.5, 1.2, 0.02], [0.5, 1.2, 0.02], [0.4, 1.0, 0.0]]
    assert arm.status().mode is ArmMode.IDLE
    # The path re-uploaded the control script; single moves go on working after it.
    arm.move_linear(HOME, 0.5, 1.0)
    assert arm.is_moving()
    wait_still(arm)
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-6)


def test_move_path_refuses_bad_values_and_sends_nothing(arm: URArm, fake_ur: FakeUR) -> None:
    via = PathPoint(Pose(0.50, -0.035, 0.25, np.pi, 0.0, 0.0), 0.5, 1.2, 0.02)
    end = Pose(0.55, 0.05, 0.20, np.pi, 0.0, 0.0)
    with pytest.raises(DeviceFaultError, match=r"point 1 y = nan is not finite"):
        arm.move_path([via, PathPoint(Pose(0.55, math.nan, 0.20, np.pi, 0.0, 0.0), 0.5, 1.2)])
    with pytest.raises(DeviceFaultError, match=r"point 1 speed_mps = inf is not finite"):
        arm.move_path([via, PathPoint(end, math.inf, 1.2)])
    with pytest.raises(DeviceFaultError, match=r"point 0 blend_m = -0.01 is outside \[0.0, 2.0\]"):
        arm.move_path([PathPoint(via.pose, 0.5, 1.2, -0.01), PathPoint(end, 0.5, 1.2)])
    with pytest.raises(DeviceFaultError, match=r"point 0 accel_mps2 = 0.0 must be > 0"):
        arm.move_path([PathPoint(end, 0.5, 0.0)])
    with pytest.raises(DeviceFaultError, match="no points"):
        arm.move_path([])
    assert not arm.is_moving()
    log = fake_ur.log_path.read_text()
    assert log.count("script received") == 1, "only activate() uploaded the control script"
    assert "moveL path" not in log
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-9)


def test_move_path_whose_script_does_not_start_drops_control(arm: URArm, fake_ur: FakeUR) -> None:
    """ur_rtde waits forever for the re-uploaded script, then runs the path once a script runs."""
    arm.path_start_timeout_s = 1.0
    assert fake_ur.dashboard("fake refuse next script").startswith("fake")
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match="cell recover"):
        arm.move_path([PathPoint(Pose(0.55, 0.05, 0.20, np.pi, 0.0, 0.0), 0.5, 1.2)])
    assert time.monotonic() - t0 < 5.0
    status = arm.status()
    assert status.mode is ArmMode.FAULT and not status.active and "did not start" in status.fault
    assert not arm.is_moving()
    arm.recover()  # a fresh control interface: the stuck call's path must never run
    assert arm.status().mode is ArmMode.IDLE
    time.sleep(0.5)
    assert "moveL path" not in fake_ur.log_path.read_text()
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-9)
    arm.move_linear(Pose(0.50, -0.035, 0.25, np.pi, 0.0, 0.0), 0.5, 1.0)
    wait_still(arm)
    assert arm.tcp_pose().x == pytest.approx(0.50, abs=1e-6)


def test_stop_abandons_the_move_midway(arm: URArm) -> None:
    arm.move_linear(Pose(0.65, -0.035, 0.25, np.pi, 0.0, 0.0), 0.05, 1.0)
    time.sleep(0.3)
    arm.stop(2.0)
    assert not arm.is_moving()
    time.sleep(0.1)  # the receive connection lags the control one by up to a period
    x = arm.tcp_pose().x
    assert 0.45 < x < 0.64
    time.sleep(0.2)
    assert arm.tcp_pose().x == pytest.approx(x, abs=1e-9)


def test_protective_stop_mid_move_is_the_project_error(arm: URArm, fake_ur: FakeUR) -> None:
    arm.move_linear(Pose(0.65, -0.035, 0.25, np.pi, 0.0, 0.0), 0.05, 1.0)
    deadline = time.monotonic() + 10.0
    while arm.tcp_pose().x < 0.46:
        assert arm.is_moving() and time.monotonic() < deadline
        time.sleep(0.01)
    assert fake_ur.dashboard("fake protective stop").startswith("fake")
    with pytest.raises(ProtectiveStopError, match="cell recover"):
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            arm.is_moving()
            time.sleep(0.01)
    status = arm.status()
    assert status.mode is ArmMode.PROTECTIVE_STOP and status.protective_stop
    assert status.safety_mode == 3 and status.program_running is False
    stopped_at = arm.tcp_pose().x
    assert 0.46 <= stopped_at < 0.64
    with pytest.raises(ProtectiveStopError):
        arm.move_linear(HOME, 0.5, 1.0)
    late = URArm("arm", URArm.Options(host="127.0.0.1", connect_timeout_s=5.0))
    try:
        with pytest.raises(ProtectiveStopError):
            late.connect()  # e.g. the cell restarted while the arm was stopped
        assert late.status().mode is ArmMode.PROTECTIVE_STOP
    finally:
        late.close()
    # The operator's `cell recover`: unlock and restart the control script, then move again.
    arm.recover()
    assert arm.status().mode is ArmMode.IDLE
    arm.move_linear(HOME, 0.5, 1.0)
    wait_still(arm)
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-6)


def test_killed_controller_is_detected_within_a_second(arm: URArm, fake_ur: FakeUR) -> None:
    arm.move_linear(Pose(0.65, -0.035, 0.25, np.pi, 0.0, 0.0), 0.05, 1.0)
    fake_ur.kill()
    killed = time.monotonic()
    detected = None
    while time.monotonic() - killed < 5.0:
        try:
            arm.is_moving()
            arm.tcp_pose()
        except DeviceNotConnectedError:
            detected = time.monotonic() - killed
            break
        time.sleep(0.005)
    assert detected is not None, "a dead controller went unnoticed for 5 s"
    assert detected < 1.0
    assert arm.status().connected is False
    assert arm.status().mode is ArmMode.DISCONNECTED


def test_safety_limits_refuse_before_the_device(arm: URArm) -> None:
    limits = SafetyLimits(
        workspace_min_m=(0.25, -0.35, -0.005),
        workspace_max_m=(0.70, 0.35, 0.50),
        max_speed_mps=1.0,
        max_accel_mps2=3.0,
        pressure_min_kpa=-80.0,
        pressure_max_kpa=60.0,
    )
    safe = SafeArm(arm, limits)
    with pytest.raises(SafetyLimitError):
        safe.move_linear(Pose(0.45, -0.035, 0.9, np.pi, 0.0, 0.0), 0.5, 1.0)
    with pytest.raises(SafetyLimitError):
        safe.move_linear(HOME, 2.0, 1.0)
    time.sleep(0.1)
    assert not arm.is_moving()
    assert np.allclose(arm.tcp_pose().as_list(), HOME.as_list(), atol=1e-9)


@pytest.fixture
def silent_peer() -> Iterator[socket.socket]:
    """Accepts on the RTDE port and never says a word (what hangs ur_rtde's constructor)."""
    wait_until(lambda: not any(port_listening(p) for p in UR_PORTS), 15.0, "the UR ports to be free")
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 30004))
    srv.listen(4)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(srv.accept()[0])
            except (TimeoutError, OSError):
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        yield srv
    finally:
        stop.set()
        t.join(5)
        for c in held:
            c.close()
        srv.close()


def test_silent_peer_does_not_hang_connect(silent_peer: socket.socket) -> None:
    arm = URArm("arm", URArm.Options(host="127.0.0.1", connect_timeout_s=0.5))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match="did not answer"):
        arm.connect()
    assert time.monotonic() - t0 < 10.0


def test_nothing_listening_is_not_connected() -> None:
    wait_until(lambda: not any(port_listening(p) for p in UR_PORTS), 15.0, "the UR ports to be free")
    arm = URArm("arm", URArm.Options(host="127.0.0.1", connect_timeout_s=0.5))
    with pytest.raises(DeviceNotConnectedError, match="cannot connect"):
        arm.connect()
    assert arm.status().mode is ArmMode.DISCONNECTED
