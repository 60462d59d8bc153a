"""The sim HAL on one shared MuJoCo world: scripted pick, regulator lag, UR-style moves, stops."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import sim_backend  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from cell.base.errors import DeviceNotConnectedError, ProtectiveStopError, SafetyLimitError
from cell.base.geometry import pose_from_xyz_yaw, yaw_of_pose
from cell.base.hal import ArmMode, Pose
from cell.runtime.config_loading import load_config
from cell.runtime.factory import Cell, build_cell

CONFIG = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"


@pytest.fixture(scope="module")
def cell() -> Cell:
    c = build_cell(load_config(CONFIG), bin_count=10, seed=3)
    c.connect()
    return c


@pytest.fixture()
def fresh(cell: Cell) -> Cell:
    """The module's cell, restored to its start state after each test."""
    assert cell.sim is not None
    state = cell.sim.world.save_state()
    yield cell
    cell.sim.world.restore_state(state)


def _wait(cell: Cell, extra_s: float = 0.0, limit_s: float = 5.0) -> None:
    t0 = cell.clock.now_s()
    while cell.arm.is_moving():
        cell.clock.advance(0.01)
        assert cell.clock.now_s() - t0 < limit_s, "move did not finish"
    cell.clock.advance(extra_s)


def test_devices_refuse_before_connect() -> None:
    c = build_cell(load_config(CONFIG), bin_count=0)
    with pytest.raises(DeviceNotConnectedError):
        c.arm.move_linear(Pose.from_list(c.config.geometry.home_pose), 0.1, 1.0)
    with pytest.raises(DeviceNotConnectedError):
        c.regulator.pressure()
    with pytest.raises(DeviceNotConnectedError):
        c.cameras["tray_camera"].capture()
    assert c.arm.status().mode is ArmMode.DISCONNECTED


def test_scripted_pick_lifts_one_isolated_part(fresh: Cell) -> None:
    world, arm, gripper = fresh.sim.world, fresh.arm, fresh.gripper
    assert world is not None
    spec = fresh.library["m5_nut"]
    tray_z = fresh.config.geometry.manipulation_tray.floor_center_m[2]
    x, y, part_yaw = 0.46, -0.02, 0.4
    world.place_on_tray([("m5_nut", x, y, part_yaw)])
    assert world.count_in("tray") == 1
    yaw = part_yaw + math.pi / 2  # close across the nut's flats
    gripper.open_to(spec.flat_footprint_m[1] + 0.012)
    arm.move_linear(pose_from_xyz_yaw(x, y, tray_z + 0.04, yaw), 0.5, 2.0)
    _wait(fresh, 0.2)
    arm.move_linear(pose_from_xyz_yaw(x, y, tray_z - 0.0005, yaw), 0.1, 2.0)
    _wait(fresh)
    assert world.count_in("tray") == 1, "the descent must not knock the part away"
    gripper.close_on(spec.flat_footprint_m[1])
    fresh.clock.advance(0.4)
    arm.move_linear(pose_from_xyz_yaw(x, y, tray_z + 0.06, yaw), 0.25, 2.0)
    _wait(fresh, 0.2)
    held = [s for s in world.part_states() if s.container == "gripper"]
    assert len(held) == 1 and held[0].part == "m5_nut"
    assert held[0].position_m[2] > tray_z + 0.05
    assert world.count_in("tray") == 0


def test_regulator_lag_is_first_order_with_the_configured_tau(fresh: Cell) -> None:
    reg, clock, gripper = fresh.regulator, fresh.clock, fresh.gripper
    tau = fresh.config.sim.gripper.lag_tau_s
    gripper.vent()
    clock.advance(1.0)
    p0 = reg.pressure()
    target = gripper.close_fully()
    clock.advance(tau)
    assert reg.pressure() - p0 == pytest.approx((target - p0) * (1 - math.exp(-1)), rel=0.03)
    assert not gripper.settled()
    clock.advance(8 * tau)
    assert reg.pressure() == pytest.approx(target, abs=0.05)
    assert gripper.settled()


def test_fingers_follow_the_true_calibration_and_open_rapidly(fresh: Cell) -> None:
    world, reg, clock = fresh.sim.world, fresh.regulator, fresh.clock
    assert world is not None
    cal = fresh.config.sim.gripper.calibration or fresh.config.gripper.calibration
    reg.set_pressure(-60.0)
    clock.advance(1.0)
    expected = float(np.interp(-60.0, [p for p, _ in cal], [a for _, a in cal])) * 1e-3
    assert world.finger_aperture_m() == pytest.approx(expected, abs=3e-4)
    reg.set_pressure(30.0)
    clock.advance(1.0)
    closed = world.finger_aperture_m()
    reg.set_pressure(-60.0)
    clock.advance(0.15)
    # Outsweep needs a fast opening: most of the stroke within 1.5 lag constants.
    assert world.finger_aperture_m() - closed > 0.7 * (expected - closed)


def test_move_linear_follows_a_trapezoid_on_a_straight_line(fresh: Cell) -> None:
    arm, clock = fresh.arm, fresh.clock
    _wait(fresh)
    start = arm.tcp_pose()
    goal = pose_from_xyz_yaw(start.x + 0.12, start.y - 0.16, start.z - 0.05, yaw_of_pose(start) + 0.5)
    speed, accel = 0.4, 2.0
    dist = float(np.linalg.norm(goal.position_m - start.position_m))
    expected_s = dist / speed + speed / accel
    t0 = clock.now_s()
    arm.move_linear(goal, speed, accel)
    assert arm.is_moving()
    samples = []
    while arm.is_moving():
        clock.advance(0.01)
        samples.append((clock.now_s() - t0, arm.tcp_pose().position_m))
    duration = clock.now_s() - t0
    assert expected_s <= duration <= expected_s + 0.15
    line = (goal.position_m - start.position_m) / dist
    for _, p in samples:
        off_line = (p - start.position_m) - np.dot(p - start.position_m, line) * line
        assert np.linalg.norm(off_line) < 1e-3
    # Cruise speed in the middle of the move.
    mid = [p for t, p in samples if abs(t - expected_s / 2) < 0.03]
    v_mid = np.linalg.norm(mid[-1] - mid[0]) / (0.01 * (len(mid) - 1))
    assert v_mid == pytest.approx(speed, rel=0.05)
    end = arm.tcp_pose()
    assert np.linalg.norm(end.position_m - goal.position_m) < 5e-4
    assert yaw_of_pose(end) == pytest.approx(yaw_of_pose(goal), abs=5e-3)


def test_stop_decelerates_along_the_path(fresh: Cell) -> None:
    arm, clock = fresh.arm, fresh.clock
    _wait(fresh)
    start = arm.tcp_pose()
    goal = pose_from_xyz_yaw(start.x + 0.2, start.y - 0.2, start.z, yaw_of_pose(start))
    arm.move_linear(goal, 0.5, 3.0)
    clock.advance(0.4)  # cruising at 0.5 m/s
    at_stop = arm.tcp_pose().position_m
    arm.stop(2.0)
    _wait(fresh)
    travelled = float(np.linalg.norm(arm.tcp_pose().position_m - at_stop))
    assert travelled == pytest.approx(0.5**2 / (2 * 2.0), abs=0.012)
    assert np.linalg.norm(arm.tcp_pose().position_m - goal.position_m) > 0.05


def test_move_joint_moves_the_carriage_axes(fresh: Cell) -> None:
    arm = fresh.arm
    _wait(fresh)
    q = [0.40, -0.05, 0.15, 0.7, 0.0, 0.0]
    arm.move_joint(q, 0.5, 2.0)
    _wait(fresh)
    assert np.allclose(arm.joint_positions()[:3], q[:3], atol=5e-4)
    assert arm.joint_positions()[3] == pytest.approx(0.7, abs=5e-3)
    with pytest.raises(SafetyLimitError):
        arm.move_joint([0.4, 0.0, 0.2, 0.0, 0.1, 0.0], 0.5, 2.0)


def test_driving_into_the_bin_floor_protective_stops(fresh: Cell) -> None:
    sim_arm = fresh.arm.inner  # past the safety wrapper's workspace box, as a bad driver would
    bin_c = fresh.config.geometry.bin.floor_center_m
    sim_arm.move_linear(pose_from_xyz_yaw(bin_c[0] + 0.04, bin_c[1], 0.05, 0.0), 0.5, 2.0)
    _wait(fresh)
    sim_arm.move_linear(pose_from_xyz_yaw(bin_c[0] + 0.04, bin_c[1], bin_c[2] - 0.03, 0.0), 0.1, 2.0)
    with pytest.raises(ProtectiveStopError):
        _wait(fresh)
    assert sim_arm.status().mode is ArmMode.PROTECTIVE_STOP
    with pytest.raises(ProtectiveStopError):
        sim_arm.move_linear(pose_from_xyz_yaw(bin_c[0], bin_c[1], 0.1, 0.0), 0.1, 1.0)
    sim_arm.unlock_protective_stop()
    sim_arm.move_linear(pose_from_xyz_yaw(bin_c[0], bin_c[1], 0.1, 0.0), 0.1, 1.0)
    _wait(fresh)
    assert sim_arm.status().mode is ArmMode.IDLE
