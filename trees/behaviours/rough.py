"""The rough stage: estimate where a grab into the bin's pile brings a few parts (the density
model or the depth heuristic), grab there, and spread what was grabbed on the manipulation tray.

A grab that brought nothing is retried by the tree at the next candidate: `/cycle/rough_attempt`
indexes the candidate list. An estimate that finds nothing says the bin looks empty
(`/cycle/gave_up`), which the operator recovery in trees.recovery answers.
"""

from __future__ import annotations

from py_trees.common import Status

from cell.base.errors import CellError
from cell.runtime.motions import Step, release_steps, rough_grab_steps
from trees import keys
from trees.behaviours.base import FAIL_WRITES, STAGE_WRITES, CellBehaviour, MotionBehaviour


class EstimateRoughGrasp(CellBehaviour):
    """Rough grasp candidates in the bin (density model or depth heuristic), best first."""

    READS = (keys.BIN_FRAME,)
    WRITES = (*STAGE_WRITES, *FAIL_WRITES, keys.GAVE_UP, keys.ROUGH_CANDIDATES)

    def update(self) -> Status:
        self.stage("estimate rough grasp")
        frame = self.get(keys.BIN_FRAME)
        ctx = self.ctx
        try:
            cands = ctx.rough.propose(
                frame,
                ctx.views["bin"],
                part_size_m=ctx.part.size_m,
                open_aperture_m=ctx.cell.gripper.max_aperture_m,
                part_extents_m=ctx.part.extents_m,
                part_name=ctx.part.name,
            )
        except CellError as exc:
            return self.fail(str(exc))
        if not cands:
            self.set(keys.GAVE_UP, "bin looks empty")
            return self.fail("no rough grasp: the bin looks empty (refill it)")
        self.set(keys.ROUGH_CANDIDATES, cands)
        best = cands[0]
        self.feedback_message = f"{len(cands)} candidates; best expects {best.expected_count:.1f} parts"
        return Status.SUCCESS


class RoughGrab(MotionBehaviour):
    """Open wide, descend into the pile at the current candidate, close, lift.

    Retries take the next candidate (`/cycle/rough_attempt` indexes the list)."""

    stage_name = "rough grab"
    READS = (keys.ROUGH_CANDIDATES,)
    WRITES = (*MotionBehaviour.WRITES, keys.ROUGH_ATTEMPT, keys.ROUGH_GRABS)

    def plan(self) -> list[Step] | str:
        cands = self.get(keys.ROUGH_CANDIDATES)
        attempt = int(self.get(keys.ROUGH_ATTEMPT))
        cand = cands[min(attempt, len(cands) - 1)]
        self.feedback_message = f"candidate {attempt + 1} at ({cand.x_m:.3f}, {cand.y_m:.3f})"
        return rough_grab_steps(
            self.ctx.cell,
            cand,
            part_size_m=self.ctx.part.size_m,
            speeds=self.ctx.speeds,
        )

    def on_start(self) -> None:
        self.set(keys.ROUGH_ATTEMPT, int(self.get(keys.ROUGH_ATTEMPT)) + 1)
        self.set(keys.ROUGH_GRABS, int(self.get(keys.ROUGH_GRABS)) + 1)


class PlaceOnTray(MotionBehaviour):
    """Lower over the manipulation tray's centre and open: the grabbed parts spread on it.

    A new tray load gets the whole singulation budget (`/cycle/tray_singulations` back to 0)."""

    stage_name = "place on tray"
    WRITES = (*MotionBehaviour.WRITES, keys.TRAY_SINGULATIONS)

    def plan(self) -> list[Step] | str:
        tray = self.ctx.cell.config.geometry.manipulation_tray
        # Released from a few centimetres the parts scatter as they land, so more tray loads offer
        # a collision-free grasp at once; from much lower they stay heaped, from much higher they
        # bounce out of the tray.
        return release_steps(self.ctx.cell, tray, speeds=self.ctx.speeds, drop_height_m=0.04, label="tray")

    def on_start(self) -> None:
        self.set(keys.TRAY_SINGULATIONS, 0)
