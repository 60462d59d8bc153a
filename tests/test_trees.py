"""The trees against the sim HAL: a full two-stage cycle, the one-stage baseline, SafeState on
interrupt, the tree dumps and the replay of a run's log."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import py_trees
import pydot
import pytest

from cell.app.commands.run import render_tree
from cell.app.runner import OUTCOMES, CellRun, RunInterrupted, RunOptions
from cell.runtime.config_loading import load_config
from cell.runtime.ticklog import load_tick_log, replay

CONFIG = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"


@pytest.fixture(autouse=True)
def _clear_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


def _run(tmp_path: Path, **kw) -> CellRun:
    opts = RunOptions(log_dir=tmp_path / "logs", bin_count=kw.pop("bin_count", 60), rough="depth", **kw)
    return CellRun(load_config(CONFIG), opts)


def test_two_stage_cycle_succeeds(tmp_path: Path) -> None:
    run = _run(tmp_path, strategy="two-stage", cycles=1, seed=3)
    summary = run.run()
    (record,) = summary.cycles
    assert record.outcome == "success", record
    assert record.placed_truth == 1 and record.placed_camera == 1
    assert record.rough_grabs >= 1
    assert 0 < record.sim_s < 120
    lines = (tmp_path / "logs" / "cycles.jsonl").read_text().splitlines()
    assert json.loads(lines[0])["outcome"] == "success"


@pytest.mark.parametrize("keep", [True, False])
def test_leftovers_on_the_tray_start_the_next_cycle(tmp_path: Path, keep: bool) -> None:
    loaded = load_config(CONFIG)
    task = loaded.config.task.model_copy(update={"keep_tray_leftovers": keep})
    loaded = dataclasses.replace(loaded, config=loaded.config.model_copy(update={"task": task}))
    opts = RunOptions(
        log_dir=tmp_path / "logs", bin_count=60, rough="depth", strategy="two-stage", cycles=3, seed=0
    )
    cycles = CellRun(loaded, opts).run().cycles
    assert [c.outcome for c in cycles] == ["success"] * 3
    grabs = [c.rough_grabs for c in cycles]
    if keep:  # a rough grab lands several parts: the next cycles pick them without grabbing again
        assert grabs[0] >= 1 and 0 in grabs[1:], grabs
    else:  # the paper's cycle: leftovers go back to the bin, every cycle grabs
        assert all(g >= 1 for g in grabs), grabs


def test_one_stage_cycle_runs(tmp_path: Path) -> None:
    run = _run(tmp_path, strategy="one-stage", cycles=1, seed=3)
    (record,) = run.run().cycles
    assert record.outcome in OUTCOMES
    assert record.rough_grabs == 0  # the one-stage tree never rough-grabs
    assert record.fine_picks >= 1


def test_interrupt_runs_safe_state_and_vents(tmp_path: Path) -> None:
    run = _run(tmp_path, strategy="two-stage", cycles=3, seed=1)
    ticks = {"n": 0}

    def on_tick(stage: str, cycle: int) -> None:
        ticks["n"] += 1
        if stage == "rough grab" and ticks["n"] > 40:
            raise KeyboardInterrupt

    with pytest.raises(RunInterrupted):
        run.run(on_tick=on_tick)
    cell = run.cell
    cell.connect()  # run() closed the devices; reopen them to read the state it left
    assert cell.gripper.setpoint_kpa == 0.0
    assert abs(cell.regulator.inner.pressure()) < 3.0  # vented through the lag before retreat ended
    home = cell.config.geometry.home_pose
    pose = cell.arm.inner.tcp_pose()
    assert abs(pose.x - home[0]) < 0.005 and abs(pose.z - home[2]) < 0.005
    notes = [json.loads(line) for line in (tmp_path / "logs" / "ticks.jsonl").read_text().splitlines()]
    assert any(n.get("event") == "safe_state" and n["status"] == "SUCCESS" for n in notes)


def test_replay_reads_a_run_log(tmp_path: Path) -> None:
    run = _run(tmp_path, strategy="two-stage", cycles=1, seed=3, bin_count=40)
    run.run()
    log = tmp_path / "logs" / "ticks.jsonl"
    nodes, ticks = load_tick_log(log)
    assert {n["name"] for n in nodes} >= {"RoughGrab", "FinePick", "SafeState"}
    assert len(ticks) > 10
    frame = replay(log, 5)
    assert len(frame) == 1 and "tick 5" in frame[0] and "RoughStage" in frame[0]
    assert len(replay(log)) == len(ticks)


@pytest.mark.parametrize("strategy", ["two-stage", "one-stage"])
def test_dot_dump_parses(strategy: str) -> None:
    dot = render_tree(strategy, "dot", CONFIG)
    (graph,) = pydot.graph_from_dot_data(dot)
    names = {n.get_name().strip('"') for n in graph.get_nodes()}
    assert ("FinePick" in names) if strategy == "two-stage" else ("PickFromBin" in names)
    assert "SafeState" in names
