"""The rough stage: estimate where a grab into the bin's pile brings a few parts (the density
model or the depth heuristic), grab there, and spread what was grabbed on the manipulation tray.

A grab that brought nothing is retried by the tree at the next candidate: `/cycle/rough_attempt`
indexes the candidate list. An estimate that finds nothing says the bin looks empty
(`/cycle/gave_up`), which the operator recovery in trees.recovery answers.
"""

from __future__ import annotations

import math
from typing import Any

from py_trees.common import Status

from cell.runtime.background import BackgroundCall
from cell.runtime.motions import Step, release_steps, rough_grab_steps, wall_drag_steps
from perception.rough import RoughGrasp
from perception.rough_lone import LonePartSearch, lone_part_grasps
from trees import keys
from trees.behaviours.base import (
    FAIL_WRITES,
    STAGE_WRITES,
    CellBehaviour,
    MotionBehaviour,
    PerceptionBehaviour,
)
from trees.context import CycleContext


class EstimateRoughGrasp(PerceptionBehaviour):
    """Rough grasp candidates in the bin (density model or depth heuristic), best first."""

    READS = (keys.BIN_FRAME,)
    WRITES = (*STAGE_WRITES, *FAIL_WRITES, keys.GAVE_UP, keys.ROUGH_CANDIDATES, keys.WALL_PARTS)
    waiting = "estimating"

    def __init__(self, name: str = "EstimateRoughGrasp") -> None:
        super().__init__(name)

    def start(self) -> BackgroundCall[Any]:
        self.stage("estimate rough grasp")
        return self.background(
            _estimate,
            self.ctx,
            self.get(keys.BIN_FRAME),
            modelled_s=self.ctx.cell.config.sim.compute_latency_s.rough_estimate_s,
        )

    def done(self, value: tuple[list[RoughGrasp], LonePartSearch | None]) -> Status:
        cands, lone = value
        self.set(keys.WALL_PARTS, lone.wall_parts if lone is not None else [])
        if not cands:
            self.set(keys.GAVE_UP, EMPTY_BIN)
            if lone is not None and lone.parts_seen:
                return self.fail(
                    f"no rough grasp: {lone.parts_seen} part(s) left in the bin, none reachable "
                    f"({lone.against_walls} against the walls, where the gripper body cannot reach; "
                    "the others without a collision-free grasp)"
                )
            return self.fail("no rough grasp: the bin looks empty (refill it)")
        self.set(keys.ROUGH_CANDIDATES, cands)
        best = cands[0]
        kind = "lone part" if best.open_aperture_m is not None else "pile"
        self.feedback_message = (
            f"{len(cands)} candidates ({kind}); best expects {best.expected_count:.1f} parts"
        )
        return Status.SUCCESS


EMPTY_BIN = "bin looks empty"


def _estimate(ctx: CycleContext, frame: Any) -> tuple[list[RoughGrasp], LonePartSearch | None]:
    """The rough estimator's candidates; when it finds none (a bin with a few scattered parts
    left), the fine stage's detector's lone, reachable parts (`perception.rough_lone`). Runs on
    the perception thread."""
    cands = ctx.rough.propose(
        frame,
        ctx.views["bin"],
        part_size_m=ctx.part.size_m,
        open_aperture_m=ctx.cell.gripper.max_aperture_m,
        part_extents_m=ctx.part.extents_m,
        part_name=ctx.part.name,
    )
    cands = [c for c in cands if not _near(c.x_m, c.y_m, ctx.failed_grabs_xy, FAILED_GRAB_RADIUS_M)]
    if cands:
        return cands, None
    lone = lone_part_grasps(
        frame, ctx.views["bin"], ctx.known_parts, ctx.cell.gripper, ctx.cell.config.gripper
    )
    grasps = [c for c in lone.grasps if not _near(c.x_m, c.y_m, ctx.failed_grabs_xy, FAILED_GRAB_RADIUS_M)]
    return grasps, lone


FAILED_GRAB_RADIUS_M = 0.012
"""A rough candidate this close to a grab that came up empty (since the pile last changed) is
skipped: the estimate would otherwise send the gripper to the same unreachable spot again."""


def _near(x_m: float, y_m: float, points: list[tuple[float, float]], radius_m: float) -> bool:
    return any(math.hypot(x_m - px, y_m - py) < radius_m for px, py in points)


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
    touches_tray = True
    WRITES = (*MotionBehaviour.WRITES, keys.TRAY_SINGULATIONS)

    def plan(self) -> list[Step] | str:
        tray = self.ctx.cell.config.geometry.manipulation_tray
        # Released from a few centimetres the parts scatter as they land, so more tray loads offer
        # a collision-free grasp at once; from much lower they stay heaped, from much higher they
        # bounce out of the tray.
        return release_steps(self.ctx.cell, tray, speeds=self.ctx.speeds, drop_height_m=0.04, label="tray")

    def on_start(self) -> None:
        self.set(keys.TRAY_SINGULATIONS, 0)


class GrabbedSomething(CellBehaviour):
    """SUCCESS when the look after the rough grab found parts on the tray. A grab that brought
    nothing is remembered where it was (`CycleContext.failed_grabs_xy`), so the next estimates
    skip that spot; one that brought parts forgets them all (the pile changed)."""

    READS = (keys.TRAY_COUNT, keys.ROUGH_CANDIDATES, keys.ROUGH_ATTEMPT)

    def update(self) -> Status:
        n = int(self.get(keys.TRAY_COUNT))
        if n > 0:
            self.ctx.failed_grabs_xy.clear()
            self.feedback_message = f"{n} parts on the tray"
            return Status.SUCCESS
        cands = self.get(keys.ROUGH_CANDIDATES) or []
        attempt = int(self.get(keys.ROUGH_ATTEMPT))
        if cands:
            cand = cands[min(max(attempt - 1, 0), len(cands) - 1)]
            self.ctx.failed_grabs_xy.append((cand.x_m, cand.y_m))
            self.feedback_message = f"the grab at ({cand.x_m:.3f}, {cand.y_m:.3f}) brought nothing"
        return Status.FAILURE


class DragFromWall(MotionBehaviour):
    """When no grasp reaches the parts left in the bin because they lie against its walls: drag
    one away from its wall (`perception.rough_lone.WallDrag`), so the next estimate reaches it.
    FAILURE at once when there is no part it can drag (none against the walls, or each one's
    drag was already tried): the bin is then as clear as the gripper gets it."""

    stage_name = "drag from wall"
    READS = (keys.WALL_PARTS,)
    WRITES = (*MotionBehaviour.WRITES, keys.GAVE_UP)
    NOTHING_TO_DRAG = "no part against the walls that a drag can reach"

    def __init__(self, name: str = "DragFromWall") -> None:
        super().__init__(name)
        self._drag_xy = (math.nan, math.nan)

    def update(self) -> Status:
        if self._error == self.NOTHING_TO_DRAG:
            # Not a fault: the estimate's words (what is left, and why) stay for the operator.
            self.feedback_message = self._error
            return Status.FAILURE
        return super().update()

    def plan(self) -> list[Step] | str:
        from perception.rough_lone import plan_wall_drag

        ctx = self.ctx
        for part in self.get(keys.WALL_PARTS) or []:
            tries = sum(
                1 for px, py in ctx.dragged_xy if math.hypot(part.x_m - px, part.y_m - py) < DRAGGED_RADIUS_M
            )
            if tries >= MAX_DRAGS_AT_A_SPOT:
                continue
            drag = plan_wall_drag(
                ctx.views["bin"], part, ctx.cell.config.gripper, ctx.cell.gripper.max_aperture_m
            )
            if drag is None:
                continue
            self.feedback_message = f"dragging the part at ({part.x_m:.3f}, {part.y_m:.3f}) off the wall"
            self._drag_xy = (part.x_m, part.y_m)
            return wall_drag_steps(ctx.cell, drag, speeds=ctx.speeds)
        return self.NOTHING_TO_DRAG

    def on_start(self) -> None:
        # The bin is not empty after all: the estimate runs again once the part is off the wall.
        self.set(keys.GAVE_UP, "")
        self.ctx.dragged_xy.append(self._drag_xy)
        self.ctx.failed_grabs_xy.clear()


DRAGGED_RADIUS_M = 0.004
MAX_DRAGS_AT_A_SPOT = 2
"""A wall part within `DRAGGED_RADIUS_M` of where drags were tried this many times is left: the
drag cannot move it (the finger only grazes it, or it is wedged)."""
