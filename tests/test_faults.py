"""Fault injection (sim_backend.faults) and the tree's recovery (trees.recovery), on one sim cell.

The devices raise the project's errors; short trees of the real leaves retry, re-sense or
safe-stop with a message naming the fault; the parts stay accounted for."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

from cell.app.runner import CellRun, RunOptions
from cell.base.config import FaultsConfig
from cell.base.errors import (
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ProtectiveStopError,
)
from cell.base.hal import Pose
from cell.runtime.config_loading import load_config
from sim_backend.faults import FaultInjector
from trees import behaviours as b
from trees import keys, recovery

CONTAINERS = ("bin", "tray", "placing_tray", "gripper", "floor")


@pytest.fixture(scope="module")
def run() -> Iterator[CellRun]:
    loaded = load_config("config/sim.yaml")
    data = loaded.config.model_dump(mode="json")
    data["sim"]["faults"] = {"seed": 0}
    loaded = dataclasses.replace(loaded, config=type(loaded.config).model_validate(data))
    runner = CellRun(loaded, RunOptions(cycles=1, seed=0, bin_count=40, rough="depth"))
    runner.cell.connect()
    runner.tree.setup(ctx=runner.ctx)
    yield runner
    runner.close()


def inject(run: CellRun, **faults: Any) -> FaultInjector:
    """Configure these faults (and nothing else), reconnect, fresh cycle keys, arm unlocked."""
    injector = run.cell.sim.faults
    assert isinstance(injector, FaultInjector)
    injector.reconfigure(FaultsConfig(seed=0, **faults))
    run.cell.connect()
    run.cell.arm.inner.unlock_protective_stop()
    run._reset_cycle()
    return injector


def tick(run: CellRun, root: py_trees.behaviour.Behaviour, max_sim_s: float = 20.0) -> Status:
    for node in root.iterate():
        node.setup(ctx=run.ctx)
    clock = run.cell.clock
    end = clock.now_s() + max_sim_s
    while root.status not in (Status.SUCCESS, Status.FAILURE) and clock.now_s() < end:
        root.tick_once()
        run._answer_operator()
        clock.advance(run.cell.config.sim.tick_s)
    return root.status


def counts(run: CellRun) -> dict[str, int]:
    world = run.cell.sim.world
    assert world is not None
    return {c: world.count_in(c) for c in CONTAINERS}


def test_schedule_and_probability_are_seeded(run: CellRun) -> None:
    injector = inject(run, camera_timeout={"at": [1, 3]}, slip={"probability": 0.3})
    fired_at = [k for k in range(6) if injector.fires("camera_timeout")]
    assert fired_at == [1, 3]
    draws = [injector.fires("slip") for _ in range(200)]
    injector.reconfigure(FaultsConfig(seed=0, slip={"probability": 0.3}))
    assert draws == [injector.fires("slip") for _ in range(200)]
    assert 30 < sum(draws) < 90
    assert not injector.fires("arm_disconnect")  # not configured: never


def test_camera_timeout_and_depth_holes(run: CellRun) -> None:
    inject(run, camera_timeout={"at": [0], "repeat": 2}, depth_corruption={"at": [0]})
    cam = run.cell.cameras["bin_camera"]
    for _ in range(2):
        with pytest.raises(DeviceTimeoutError, match="bin_camera"):
            cam.capture()
    holed = cam.capture()
    assert recovery.valid_depth_fraction(holed) < recovery.MIN_VALID_DEPTH
    assert recovery.valid_depth_fraction(cam.capture()) > 0.95


def test_regulator_faults_raise_the_drivers_errors(run: CellRun) -> None:
    inject(run, regulator_timeout={"at": [0], "repeat": 2})
    reg = run.cell.regulator
    with pytest.raises(DeviceTimeoutError, match="regulator"):
        reg.set_pressure(10.0)
    with pytest.raises(DeviceTimeoutError):
        reg.pressure()
    reg.set_pressure(10.0)
    inject(run, regulator_exception={"at": [0]})
    with pytest.raises(DeviceFaultError, match="exception response"):
        reg.set_pressure(10.0)
    inject(run, pressure_drift={"at": [0]})
    reg.set_pressure(20.0)
    run.cell.clock.advance(1.0)
    assert reg.pressure() == pytest.approx(32.0, abs=1.0)  # 12 kPa of drift by default
    reg.vent()


def test_arm_faults_fire_mid_move(run: CellRun) -> None:
    home = Pose.from_list(run.cell.config.geometry.home_pose)
    away = Pose(home.x + 0.1, home.y - 0.1, home.z, home.rx, home.ry, home.rz)
    for fault, error in (
        ("protective_stop", ProtectiveStopError),
        ("arm_disconnect", DeviceNotConnectedError),
    ):
        inject(run, **{fault: {"at": [0]}})
        arm = run.cell.arm
        start = arm.tcp_pose()
        target = away if abs(start.x - away.x) > 0.05 else home
        arm.move_linear(target, 0.5, 2.0)
        with pytest.raises(error):
            for _ in range(500):
                arm.is_moving()
                run.cell.clock.advance(0.02)
        if fault == "arm_disconnect":
            assert not arm.status().connected
            run.cell.connect()
        here = arm.tcp_pose()
        travelled = np.hypot(here.x - start.x, here.y - start.y)
        assert 0.03 < travelled < 0.13, f"{fault} stopped the move half-way, not at {travelled:.3f} m"


def test_sense_captures_again_then_safe_stops(run: CellRun) -> None:
    inject(run, camera_timeout={"at": [0], "repeat": 1})
    assert tick(run, b.SenseBin()) == Status.SUCCESS
    assert run.blackboard.get(keys.SAFE_STOP) == ""
    inject(run, camera_timeout={"at": [0], "repeat": 10})
    assert tick(run, b.SenseBin()) == Status.FAILURE
    assert "bin_camera timeout" in run.blackboard.get(keys.SAFE_STOP)
    inject(run, depth_corruption={"at": [0]})
    assert tick(run, b.SenseBin()) == Status.SUCCESS
    assert recovery.valid_depth_fraction(run.blackboard.get(keys.BIN_FRAME)) > 0.95


def test_regulator_timeout_is_retried_then_safe_stops(run: CellRun) -> None:
    injector = inject(run, regulator_timeout={"at": [0], "repeat": 1})
    assert tick(run, b.PlaceOnTray("PlaceOnTray")) == Status.SUCCESS
    assert injector.fired("regulator_timeout") and run.blackboard.get(keys.SAFE_STOP) == ""
    inject(run, regulator_exception={"at": [0], "repeat": 50})
    assert tick(run, b.PlaceOnTray("PlaceOnTray")) == Status.FAILURE
    message = run.blackboard.get(keys.SAFE_STOP)
    assert "regulator fault" in message and "exception response" in message and "air supply" in message


def test_protective_stop_safe_stops_the_cycle_at_once(run: CellRun) -> None:
    inject(run, protective_stop={"at": [0]})
    guarded = py_trees.composites.Sequence(
        name="S", memory=True, children=[b.PlaceOnTray("PlaceOnTray"), b.SenseTray("ShouldNotRun")]
    )
    root = recovery.SafeStopGuard(name="Guard", child=guarded)
    assert tick(run, root) == Status.FAILURE
    assert "protective stop" in run.blackboard.get(keys.SAFE_STOP)
    assert "pendant" in run.blackboard.get(keys.SAFE_STOP)
    assert guarded.children[1].status == Status.INVALID


def test_empty_bin_and_refill_conserve_parts(run: CellRun) -> None:
    injector = inject(run, empty_bin={"at": [0]})
    before = counts(run)
    run.cell.cameras["bin_camera"].capture()
    assert counts(run)["bin"] == 0 and len(injector.held_back) == before["bin"]
    assert injector.refill_bin() == before["bin"]
    run.cell.clock.advance(0.5)
    assert counts(run)["bin"] == before["bin"]


def test_tray_overflow_pours_bin_parts_and_the_tree_reflows(run: CellRun) -> None:
    inject(run, tray_overflow={"at": [0]})
    before = counts(run)
    run.cell.cameras["tray_camera"].capture()
    after = counts(run)
    assert after["tray"] > before["tray"] + recovery.MAX_TRAY_PARTS
    assert sum(after.values()) == sum(before.values())
    run._reset_cycle()
    look = py_trees.composites.Sequence(
        name="Look", memory=True, children=[b.SenseTray("LookAtTray"), b.DetectGrasps("DetectOnTray")]
    )
    assert tick(run, look) == Status.SUCCESS
    assert int(run.blackboard.get(keys.TRAY_COUNT)) > recovery.MAX_TRAY_PARTS
    assert tick(run, recovery.TrayFits("TrayFits?")) == Status.FAILURE


def test_unattended_empty_bin_safe_stops_the_cycle(run: CellRun) -> None:
    injector = inject(run, empty_bin={"at": [0]})
    run.cell.sim.world.clear_tray()  # leftovers of earlier tests would serve the cycle without the bin
    record = run.run_cycle(0)
    assert record.outcome == "safe-stopped" and "empty bin" in record.message
    assert injector.fired("empty_bin") and record.rough_grabs == 0
    injector.refill_bin()


def test_fault_matrix_command_json() -> None:
    import json

    from typer.testing import CliRunner

    from cell.app.cli import _register_commands, app

    _register_commands()
    result = CliRunner().invoke(
        app,
        [
            "experiment",
            "faults",
            "--fault",
            "protective_stop",
            "--no-baseline",
            "--bin-count",
            "20",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout.strip().splitlines()[-1])
    assert data["matrix"] == {
        "protective_stop": {"recovered": 0, "safe-stopped": 1, "crashed": 0, "not fired": 0}
    }
    (run,) = data["runs"]
    assert run["names_fault"] and run["unaccounted"] == 0 and run["parts_start"] == 20
    assert data["targets_met"] is True


def test_attended_empty_bin_asks_the_operator_then_senses_again(run: CellRun) -> None:
    injector = inject(run, empty_bin={"at": [0]})
    parts = counts(run)["bin"]
    asked: list[str] = []
    run.on_operator = lambda request: asked.append(request) is None
    rough = py_trees.decorators.Retry(
        name="RoughStage",
        num_failures=2,
        child=py_trees.composites.Sequence(
            name="Sense",
            memory=True,
            children=[
                b.SenseBin(),
                py_trees.composites.Selector(
                    name="EstimateOrRefill",
                    memory=True,
                    children=[b.EstimateRoughGrasp("EstimateRoughGrasp"), recovery.OperatorRefillsBin()],
                ),
            ],
        ),
    )
    try:
        assert tick(run, rough) == Status.SUCCESS
    finally:
        run.on_operator = None
    assert asked == [recovery.OperatorRefillsBin.REQUEST] and injector.fired("empty_bin")
    assert counts(run)["bin"] == parts and run.blackboard.get(keys.ROUGH_CANDIDATES)
    assert run.blackboard.get(keys.SAFE_STOP) == ""


def test_drop_at_pick_empties_the_gripper_on_the_lift(run: CellRun) -> None:
    injector = inject(run, drop_at_pick={"at": [0]})
    before = counts(run)
    grab = py_trees.composites.Sequence(
        name="Grab",
        memory=True,
        children=[b.SenseBin(), b.EstimateRoughGrasp("EstimateRoughGrasp"), b.RoughGrab("RoughGrab")],
    )
    assert tick(run, grab) == Status.SUCCESS
    run.cell.clock.advance(0.5)
    (event,) = injector.fired("drop_at_pick")
    after = counts(run)
    assert after["gripper"] == 0, "the parts held at the lift fell out"
    assert sum(after.values()) == sum(before.values())
