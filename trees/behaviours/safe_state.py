"""Safe state: vent the gripper and retreat the arm home. The trees run it when a cycle fails
(the root's fallback branch) and the run loop runs it on interrupt. It is best effort: the
gripper is vented even when the arm cannot be read or moved.
"""

from __future__ import annotations

import logging

from py_trees.common import Status

from cell.base.errors import CellError
from cell.runtime.motions import Step, retreat_steps
from trees.behaviours.base import MotionBehaviour

logger = logging.getLogger(__name__)


class SafeState(MotionBehaviour):
    """Vent the gripper and retreat home. Used on failure and on interrupt."""

    stage_name = "safe state"
    touches_tray = True  # it may retreat through the tray: look again after it

    def plan(self) -> list[Step] | str:
        cell = self.ctx.cell
        try:
            cell.gripper.vent()
        except CellError as exc:
            logger.error("SafeState: venting failed: %s", exc)
        try:
            return retreat_steps(cell, self.ctx.speeds)
        except CellError as exc:
            return f"cannot read the arm to retreat: {exc}"

    def update(self) -> Status:
        status = super().update()
        if status == Status.FAILURE:
            # Safe state is best effort: the gripper is vented even if the arm cannot move.
            self.feedback_message = f"vented; retreat failed: {self.feedback_message}"
        return status
