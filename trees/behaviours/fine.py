"""The fine stage: find collision-free two-finger grasps on a frame (paper §III-C), pick exactly
one part with the selected grasp, place it in the output tray and count what the placing tray
holds. The conditions the tree branches on between these steps (a grasp selected, parts left on
the tray, the target placed) are here too; each only reads the key it tests.

The one-stage baseline uses the same leaves on the bin: detection there selects a best guess
when no grasp is collision-free, and the pick pinches the part at its height on the pile.
"""

from __future__ import annotations

from typing import Any

from py_trees.common import Status

from cell.runtime.background import BackgroundCall
from cell.runtime.motions import Step, detected_grasp_steps, release_steps
from trees import keys
from trees.behaviours.base import (
    FAIL_WRITES,
    STAGE_WRITES,
    CellBehaviour,
    MotionBehaviour,
    PerceptionBehaviour,
)


class DetectGrasps(PerceptionBehaviour):
    """Segment a container and find collision-free two-finger grasps (paper §III-C).

    With `best_guess` (the one-stage baseline, which has no way to singulate) the best-scored
    grasp is selected even when none is collision-free, as a traditional pipeline would try it.
    """

    WRITES = (
        *STAGE_WRITES,
        *FAIL_WRITES,
        keys.TRAY_SEGMENTATION,
        keys.TRAY_COUNT,
        keys.GRASPS,
        keys.SELECTED_GRASP,
    )
    waiting = "segmenting, detecting grasps"

    def __init__(
        self,
        name: str = "DetectGrasps",
        view_name: str = "tray",
        frame_key: str = keys.TRAY_FRAME,
        best_guess: bool = False,
    ) -> None:
        super().__init__(name, reads=(frame_key,))
        self.view_name = view_name
        self.frame_key = frame_key
        self.best_guess = best_guess

    def start(self) -> BackgroundCall[Any]:
        self.stage(f"detect grasps ({self.view_name})")
        ctx = self.ctx
        return self.background(
            _segment_and_detect,
            self.get(self.frame_key),
            ctx.views[self.view_name],
            ctx.known_parts,
            ctx.cell.gripper,
            ctx.cell.config.gripper,
            modelled_s=ctx.cell.config.sim.compute_latency_s.fine_detection_s,
        )

    def done(self, value: tuple[Any, list[Any]]) -> Status:
        from perception.grasps import best_feasible

        seg, grasps = value
        view = self.ctx.views[self.view_name]
        best = best_feasible(grasps)
        if best is None and self.best_guess:
            best = self._best_guess(grasps, view)
        self.set(keys.TRAY_SEGMENTATION, seg)
        self.set(keys.TRAY_COUNT, len(seg.instances))
        self.set(keys.GRASPS, grasps)
        self.set(keys.SELECTED_GRASP, best)
        n_ok = sum(1 for g in grasps if g.feasible)
        self.feedback_message = f"{len(seg.instances)} parts, {n_ok} feasible grasps"
        return Status.SUCCESS

    def _best_guess(self, grasps: list[Any], view: Any) -> Any:
        """The best-scored grasp whose open fingers stay clear of the walls (clutter allowed)."""
        g = self.ctx.cell.config.gripper
        cx, cy, _ = view.floor_center_m
        hx, hy = view.inner_size_m[0] / 2, view.inner_size_m[1] / 2

        def clear_of_walls(grasp: Any) -> bool:
            reach = grasp.open_aperture_m / 2 + g.finger_thickness_m + g.finger_width_m / 2 + 0.003
            return abs(grasp.pose.x - cx) <= hx - reach and abs(grasp.pose.y - cy) <= hy - reach

        candidates = [gr for gr in grasps if clear_of_walls(gr)]
        return max(candidates, key=lambda gr: gr.score) if candidates else None


def _segment_and_detect(
    frame: Any, view: Any, known_parts: dict[str, Any], gripper: Any, gripper_config: Any
) -> tuple[Any, list[Any]]:
    """The fine stage's perception of one frame (runs on the perception thread)."""
    from perception.grasps import detect_grasps
    from perception.segmentation import segment

    seg = segment(frame, view, known_parts)
    return seg, detect_grasps(frame, view, seg, gripper, gripper_config, known_parts)


def _count_in(frame: Any, view: Any, known_parts: dict[str, Any]) -> int:
    from perception.segmentation import segment

    return len(segment(frame, view, known_parts).instances)


class TrayLookCurrent(CellBehaviour):
    """SUCCESS when the last look at the tray still holds: nothing touched the tray since (the
    pipelined cycle then starts from it instead of looking again)."""

    READS = (keys.TRAY_LOOK_CURRENT,)

    def update(self) -> Status:
        ok = bool(self.get(keys.TRAY_LOOK_CURRENT))
        self.feedback_message = (
            "the last look at the tray holds" if ok else "the tray changed since the last look"
        )
        return Status.SUCCESS if ok else Status.FAILURE


class HasGrasp(CellBehaviour):
    """SUCCESS when the last detection selected a grasp."""

    READS = (keys.SELECTED_GRASP,)

    def update(self) -> Status:
        ok = self.get(keys.SELECTED_GRASP) is not None
        self.feedback_message = "a feasible grasp" if ok else "no feasible grasp"
        return Status.SUCCESS if ok else Status.FAILURE


class TrayHasParts(CellBehaviour):
    """SUCCESS when the last look at the manipulation tray found parts on it."""

    READS = (keys.TRAY_COUNT,)

    def update(self) -> Status:
        n = int(self.get(keys.TRAY_COUNT))
        self.feedback_message = f"{n} parts on the tray"
        return Status.SUCCESS if n > 0 else Status.FAILURE


class TargetPlaced(CellBehaviour):
    """SUCCESS once VerifyPlaced counted the cycle's target in the placing tray."""

    READS = (keys.PLACED_COUNT,)

    def update(self) -> Status:
        n = int(self.get(keys.PLACED_COUNT))
        self.feedback_message = f"{n}/{self.ctx.target_count} placed"
        return Status.SUCCESS if n >= self.ctx.target_count else Status.FAILURE


class FinePick(MotionBehaviour):
    """Pick exactly one part with the selected grasp: open to the planned width, descend, close.

    `on_pile` (the one-stage baseline, picking in the bin) also reads the segmentation, for the
    part's height on the pile."""

    stage_name = "fine pick"
    READS = (keys.SELECTED_GRASP,)
    WRITES = (*MotionBehaviour.WRITES, keys.FINE_PICKS)

    def __init__(self, name: str, on_pile: bool = False) -> None:
        super().__init__(name, reads=(keys.TRAY_SEGMENTATION,) if on_pile else (), touches_tray=not on_pile)
        self.on_pile = on_pile

    def plan(self) -> list[Step] | str:
        grasp = self.get(keys.SELECTED_GRASP)
        if grasp is None:
            return "no grasp selected"
        grasp_z = grasp.pose.z
        approach = None
        if self.on_pile:
            # The detector's grasp height is for a part on a flat floor; in the bin the part lies on
            # the pile, so pinch it at its own height (from the height map) and start the slow
            # descent above the heap around it.
            inst = self.get(keys.TRAY_SEGMENTATION).instances[grasp.instance]
            floor_z = self.ctx.views["bin"].floor_z_m
            grasp_z = max(grasp_z, floor_z + inst.height_m - 0.75 * self.ctx.part.rest_height_m)
            approach = self.ctx.cell.config.motion.approach_height_m + self.ctx.part.size_m * 3
        return detected_grasp_steps(
            self.ctx.cell,
            grasp,
            speeds=self.ctx.speeds,
            grasp_z_m=grasp_z,
            label="fine",
            approach_height_m=approach,
        )

    def on_start(self) -> None:
        self.set(keys.FINE_PICKS, int(self.get(keys.FINE_PICKS)) + 1)


class PlaceInOutput(MotionBehaviour):
    """Lower over the placing (output) tray and open: the picked part drops in."""

    stage_name = "place in output"

    def plan(self) -> list[Step] | str:
        tray = self.ctx.cell.config.geometry.placing_tray
        return release_steps(self.ctx.cell, tray, speeds=self.ctx.speeds, drop_height_m=0.015, label="output")


class VerifyPlaced(PerceptionBehaviour):
    """Count the parts in the placing tray on a tray-camera frame (by default the latest one of
    the tray camera, which sees both trays; the pipelined cycle takes a frame of its own)."""

    WRITES = (*STAGE_WRITES, *FAIL_WRITES, keys.PLACED_COUNT)
    waiting = "counting the placing tray"

    def __init__(self, name: str = "VerifyPlaced", frame_key: str = keys.TRAY_FRAME) -> None:
        super().__init__(name, reads=(frame_key,))
        self.frame_key = frame_key

    def start(self) -> BackgroundCall[Any]:
        self.stage("verify placed")
        ctx = self.ctx
        return self.background(
            _count_in,
            self.get(self.frame_key),
            ctx.views["placing"],
            ctx.known_parts,
            modelled_s=ctx.cell.config.sim.compute_latency_s.fine_detection_s / 2,
        )

    def done(self, value: int) -> Status:
        self.set(keys.PLACED_COUNT, value)
        self.feedback_message = f"{value} part(s) in the placing tray (target {self.ctx.target_count})"
        return Status.SUCCESS
