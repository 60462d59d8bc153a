"""Singulation: when no part on the manipulation tray has a collision-free grasp, push the parts
apart (paper Algorithm 1) within a budget of pushes per tray load. The budget check gives the
load up (`/cycle/gave_up`) once it is spent; the push planner keeps Algorithm 1's push history
for the current load, so a push that changed nothing is not repeated; the push leaf runs the
planned stroke and counts it.
"""

from __future__ import annotations

from typing import Any

from py_trees.common import Status

from cell.base.errors import CellError
from cell.runtime.motions import Step, singulation_steps
from trees import keys
from trees.behaviours.base import FAIL_WRITES, STAGE_WRITES, CellBehaviour, MotionBehaviour
from trees.geometry import instance_centres


class SingulationBudgetLeft(CellBehaviour):
    """SUCCESS while this tray load has pushes left; FAILURE (and gives the load up) after."""

    READS = (keys.TRAY_SINGULATIONS,)
    WRITES = (keys.GAVE_UP,)

    def update(self) -> Status:
        used = int(self.get(keys.TRAY_SINGULATIONS))
        budget = self.ctx.cell.config.task.singulation_budget
        self.feedback_message = f"{used}/{budget} singulations used on this tray load"
        if used >= budget:
            self.set(keys.GAVE_UP, f"singulation budget of {budget} spent")
            return Status.FAILURE
        return Status.SUCCESS


class ChooseSingulation(CellBehaviour):
    """Algorithm 1: k-means over instance centres, sample a cluster, outsweep if ≤ 3, else break-off.

    Keeps Algorithm 1's push history (`perception.singulation.PushHistory`) for the current tray
    load — a new one when the tray's singulation count is back at 0 — so a push that changed
    nothing is not repeated; when every cluster left has had its useless pushes, the tree gives
    up on the load (reflow) instead of pushing again.

    A lone part the detector finds no grasp for gets one push (`lone_tries=1`): in the cell it is
    usually against a wall or in an odd pose, where one push frees it, and giving it up at once
    would send the whole load back to the bin.
    """

    READS = (keys.TRAY_SEGMENTATION, keys.TRAY_SINGULATIONS)
    WRITES = (*STAGE_WRITES, *FAIL_WRITES, keys.GAVE_UP, keys.PUSH_PLAN)

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._history: Any = None

    def update(self) -> Status:
        from perception.push_geometry import GripperGeom
        from perception.singulation import PushHistory, plan

        self.stage("choose singulation")
        seg = self.get(keys.TRAY_SEGMENTATION)
        centres, radii = instance_centres(seg)
        if len(centres) == 0:
            return self.fail("nothing on the tray to singulate")
        ctx = self.ctx
        geom = GripperGeom.from_config(ctx.cell.config.gripper)
        tray = ctx.cell.config.geometry.manipulation_tray
        if self._history is None or int(self.get(keys.TRAY_SINGULATIONS)) == 0:
            self._history = PushHistory(lone_tries=1)
        try:
            push = plan(ctx.singulation_method, centres, radii, tray, geom, ctx.rng, history=self._history)
        except CellError as exc:
            return self.fail(str(exc))
        if push is None:
            self.set(keys.GAVE_UP, "no push fits the tray")
            return self.fail("no collision-free push fits the tray")
        self.set(keys.PUSH_PLAN, push)
        self.feedback_message = f"{push.method} on a cluster of {len(push.cluster)}"
        return Status.SUCCESS


class Push(MotionBehaviour):
    """Run the planned push and count it, for the cycle and for this tray load."""

    stage_name = "singulate"
    touches_tray = True
    READS = (keys.PUSH_PLAN,)
    WRITES = (*MotionBehaviour.WRITES, keys.SINGULATIONS, keys.TRAY_SINGULATIONS)

    def plan(self) -> list[Step] | str:
        return singulation_steps(self.ctx.cell, self.get(keys.PUSH_PLAN), speeds=self.ctx.speeds)

    def on_start(self) -> None:
        self.set(keys.SINGULATIONS, int(self.get(keys.SINGULATIONS)) + 1)
        self.set(keys.TRAY_SINGULATIONS, int(self.get(keys.TRAY_SINGULATIONS)) + 1)
