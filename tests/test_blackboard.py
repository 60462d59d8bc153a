"""Blackboard access that tells the truth: each leaf holds exactly the keys it reads (READ) and
writes (WRITE), py_trees refuses it any other, a real sim cycle touches nothing a leaf did not
declare, and `cell tree --blackboard` shows the declarations."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import py_trees
import pytest
from typer.testing import CliRunner

import cell.app.commands.run  # noqa: F401 - registers `cell tree` on the app
from cell.app.cli import app
from cell.app.commands.run import render_tree
from cell.app.runner import CellRun, RunOptions
from cell.runtime.config_loading import load_config
from trees import behaviours as b
from trees import keys, recovery
from trees.access import node_access
from trees.builders import build_tree

CONFIG = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"
WRITES = {"WRITE", "INITIALISED", "UNSET"}  # activity types that change the blackboard
# Keys only a leaf's failure paths write: a cycle that went well leaves them untouched.
FAILURE_KEYS = {keys.FAULT, keys.SAFE_STOP, keys.GAVE_UP}
# Declared keys a leaf touches only on a path a short cycle need not take, and why.
CONDITIONAL = {
    ("ChooseSingulation", keys.TRAY_SINGULATIONS): "read from its second push on, to renew the history",
    ("GrabbedSomething", keys.ROUGH_CANDIDATES): "read when a grab came up empty, to remember where",
    ("GrabbedSomething", keys.ROUGH_ATTEMPT): "read when a grab came up empty, to remember where",
}


@pytest.fixture(autouse=True)
def _clear_blackboard():
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.disable_activity_stream()
    py_trees.blackboard.Blackboard.clear()


def test_a_leaf_cannot_write_a_key_it_did_not_declare() -> None:
    has_grasp = b.HasGrasp("HasGrasp?")
    assert has_grasp.bb.read == {keys.SELECTED_GRASP} and has_grasp.bb.write == set()
    with pytest.raises(AttributeError, match="write access"):
        has_grasp.set(keys.FAULT, "not its key")
    with pytest.raises(AttributeError, match="write access"):
        has_grasp.set(keys.SELECTED_GRASP, None)  # declared, but only to read
    with pytest.raises(AttributeError, match="read/write access"):
        has_grasp.get(keys.TRAY_COUNT)
    # A leaf built for the bin writes the bin's frame, not the tray's.
    sense_bin = b.SenseBin()
    sense_bin.set(keys.BIN_FRAME, "a frame")
    with pytest.raises(AttributeError, match="write access"):
        sense_bin.set(keys.TRAY_FRAME, "a frame")
    # The recovery leaves too: the overflow check only reads the tray's count.
    with pytest.raises(AttributeError, match="write access"):
        recovery.TrayFits().bb.set(keys.GAVE_UP, "not its key")


def _tree(
    strategy: str, keep_tray_leftovers: bool = True, pipelined: bool = False
) -> py_trees.behaviour.Behaviour:
    return build_tree(
        strategy,
        target_count=1,
        max_rough_grabs=3,
        singulation_budget=3,
        max_fine_attempts=3,
        keep_tray_leftovers=keep_tray_leftovers,
        pipelined=pipelined,
    )


@pytest.mark.parametrize("strategy", ["two-stage", "one-stage"])
@pytest.mark.parametrize("keep", [True, False])
@pytest.mark.parametrize("pipelined", [True, False])
def test_no_leaf_holds_every_key(strategy: str, keep: bool, pipelined: bool) -> None:
    for na in node_access(_tree(strategy, keep, pipelined)):
        assert set(na.reads).isdisjoint(na.writes), na.node.name
        assert set(na.reads) | set(na.writes) != set(keys.ALL), na.node.name


@pytest.mark.parametrize(
    ("strategy", "keep", "cycles"),
    [("two-stage", True, 2), ("two-stage", False, 1), ("one-stage", True, 1)],
    ids=["two-stage-leftovers", "two-stage-reflow", "one-stage"],
)
def test_a_sim_cycle_touches_only_declared_keys(strategy: str, keep: bool, cycles: int) -> None:
    loaded = load_config(CONFIG)
    task = loaded.config.task.model_copy(update={"keep_tray_leftovers": keep})
    loaded = dataclasses.replace(loaded, config=loaded.config.model_copy(update={"task": task}))
    run = CellRun(loaded, RunOptions(strategy=strategy, cycles=cycles, seed=3, bin_count=60, rough="depth"))
    owner = {c.unique_identifier: na for na in node_access(run.root) for c in na.node.blackboards}
    py_trees.blackboard.Blackboard.enable_activity_stream(maximum_size=100_000)
    touched: dict[object, set[tuple[str, str]]] = defaultdict(set)

    def harvest(stage: str, cycle: int) -> None:
        stream = py_trees.blackboard.Blackboard.activity_stream
        assert stream is not None
        for item in stream.data:
            touched[item.client_id].add((item.key, item.activity_type))
        stream.clear()

    records = run.run(on_tick=harvest).cycles
    assert len(records) >= 1
    clients = py_trees.blackboard.Blackboard.clients
    others = {clients[cid] for cid in touched if cid not in owner}
    assert others <= {"runner", f"{strategy} conditions"}, others
    leaves = 0
    for cid, activity in touched.items():
        na = owner.get(cid)
        if na is None:
            continue
        leaves += na.is_leaf
        name = na.node.name
        assert not {a for _, a in activity} & {"ACCESS_DENIED", "NO_KEY"}, (name, activity)
        written = {k for k, a in activity if a in WRITES}
        assert written <= set(na.writes), (name, written - set(na.writes))
        assert {k for k, _ in activity} <= set(na.reads) | set(na.writes), name
        # ... and nothing declared that only a failure, or a documented path, would touch.
        unused = (set(na.reads) | set(na.writes)) - {k for k, _ in activity}
        unused -= FAILURE_KEYS | {k for (cls, k) in CONDITIONAL if cls == type(na.node).__name__}
        assert not unused, (name, unused)
    assert leaves >= 4  # the cycle got well past its first look


def _printed_access(output: str) -> dict[str, tuple[set[str], set[str]]]:
    """`name    reads: a, b  writes: c` lines of `cell tree --blackboard`, by node name."""
    found = {}
    for line in output.splitlines():
        if "reads:" not in line:
            continue
        head, _, rest = line.partition("    reads: ")
        reads, _, writes = rest.partition("  writes: ")
        name = head.strip().split(" ", maxsplit=1)[1]  # after the node's symbol
        found[name] = tuple({k for k in part.split(", ") if k != "-"} for part in (reads, writes))
    return found


@pytest.mark.parametrize("strategy", ["two-stage", "one-stage"])
def test_cell_tree_shows_what_each_leaf_reads_and_writes(strategy: str) -> None:
    result = CliRunner().invoke(
        app, ["tree", "--config", str(CONFIG), "--strategy", strategy, "--format", "ascii", "--blackboard"]
    )
    assert result.exit_code == 0, result.output
    printed = _printed_access(result.stdout)
    task = load_config(CONFIG).config.task
    tree = _tree(strategy, task.keep_tray_leftovers, task.pipelined)
    for na in node_access(tree):
        if na.is_leaf or na.reads or na.writes:
            assert printed[na.node.name] == (set(na.reads), set(na.writes)), na.node.name
    assert printed["SenseBin"] == (set(), {keys.BIN_FRAME, keys.STAGE, keys.FAULT, keys.SAFE_STOP})
    assert printed["SafeStopGuard"] == ({keys.SAFE_STOP}, set())
    if strategy == "two-stage":
        assert printed["HasGrasp?"] == ({keys.SELECTED_GRASP}, set())
    else:
        assert printed["PickFromBin"][0] == {keys.SELECTED_GRASP, keys.TRAY_SEGMENTATION}


def test_the_dot_dump_can_show_the_keys() -> None:
    plain = render_tree("two-stage", "dot", CONFIG)
    assert "/cycle/" not in plain
    assert keys.SELECTED_GRASP in render_tree("two-stage", "dot", CONFIG, blackboard=True)
