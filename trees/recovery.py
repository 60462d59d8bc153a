"""Recovery: what the tree does about each device fault, and the words it stops with.

    camera timeout            Sense captures again (up to MAX_CAPTURE_TRIES), then safe-stops
    depth with holes          Sense captures again while too little of the depth is valid
    regulator timeout or      the motion re-sends the step it was on (up to MAX_DEVICE_RETRIES),
      exception response        then safe-stops
    pressure drift            the gripper never settles: the regulator timeout path above
    protective stop,          safe-stop at once: the fault, and what to check before a restart
      connection loss
    empty bin                 pause for the operator (the CLI prompts); unattended: safe-stop
    tray overflow             reflow the tray into the bin and grab again
    slip, drop at pick        the existing retries (a rough grab that brought nothing is
                              retried at the next candidate; a fine pick is looked at again)

A safe stop writes `/cycle/safe_stop`; `SafeStopGuard` above the cycle then fails it at once,
so the root's SafeState runs without the rest of the cycle trying the dead device again.
"""

from __future__ import annotations

import numpy as np
import py_trees
from py_trees.common import Access, Status

from cell.base.errors import (
    CellError,
    DeviceError,
    DeviceFaultError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ProtectiveStopError,
)
from cell.base.hal import RGBDFrame
from cell.runtime.motions import MotionRunner
from trees import keys

MAX_CAPTURE_TRIES = 3
MAX_DEVICE_RETRIES = 2
MIN_VALID_DEPTH = 0.8  # fraction of depth pixels that must be valid to use a frame
MAX_TRAY_PARTS = 12  # more than this on the manipulation tray is an overflow: reflow first

_CHECK = {
    "arm": "the arm's network cable and controller",
    "regulator": "the air supply, the regulator's power and its Modbus cable",
    "bin_camera": "the bin camera's USB cable and power",
    "tray_camera": "the tray camera's USB cable and power",
}


def retryable(exc: CellError) -> bool:
    """A transient device fault worth one more try: a timeout or an exception response."""
    return isinstance(exc, DeviceTimeoutError | DeviceFaultError)


def explain(exc: CellError) -> str:
    """The safe-stop message: which fault, on which device, and what to check."""
    device = exc.device if isinstance(exc, DeviceError) else ""
    if isinstance(exc, ProtectiveStopError):
        return (
            f"protective stop: {exc}. Check the cell for a collision or an obstruction, then clear "
            "the stop on the pendant (cell recover) before restarting"
        )
    if isinstance(exc, DeviceNotConnectedError):
        check = _CHECK.get(device, "its cable")
        return f"{device or 'device'} connection lost: {exc}. Check {check}, then restart"
    check = "" if "check" in str(exc).lower() else f". Check {_CHECK.get(device, 'the device')}"
    if isinstance(exc, DeviceTimeoutError):
        return f"{device or 'device'} timeout: {exc}{check}"
    if isinstance(exc, DeviceFaultError):
        return f"{device or 'device'} fault: {exc}{check}"
    return f"fault: {exc}"


def safe_stops(exc: CellError) -> bool:
    """Device faults the cycle cannot go on through (after any retries)."""
    return isinstance(exc, DeviceError)


def valid_depth_fraction(frame: RGBDFrame, region: np.ndarray | None = None) -> float:
    """The fraction of valid depth pixels, over the whole frame or over `region` (a bool mask)."""
    valid = frame.depth_m > 0
    if region is None:
        return float(np.count_nonzero(valid)) / valid.size
    return float(np.count_nonzero(valid & region)) / max(1, int(np.count_nonzero(region)))


def resumed(runner: MotionRunner) -> MotionRunner:
    """A runner for the step `runner` is on and the rest (to re-send a step a device dropped)."""
    index = max(runner._index, 0)  # noqa: SLF001 - the runner's cursor; MotionRunner has no accessor
    return MotionRunner(runner.cell, runner.steps[index:], name=runner.name, blend_m=runner.blend_m)


class SafeStopGuard(py_trees.decorators.Decorator):
    """FAILURE as soon as a leaf asked for a safe stop; otherwise the child's status."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour) -> None:
        super().__init__(name=name, child=child)
        self.bb = self.attach_blackboard_client(name=name)
        self.bb.register_key(key=keys.SAFE_STOP, access=Access.READ)

    def update(self) -> Status:
        reason = str(self.bb.get(keys.SAFE_STOP))
        if reason:
            self.feedback_message = f"safe stop: {reason}"
            return Status.FAILURE
        return self.decorated.status


class OperatorRefillsBin(py_trees.behaviour.Behaviour):
    """After the rough stage found the bin empty: ask the operator to refill it and wait.

    The run loop answers `/cycle/operator_request` (the CLI prompts). "done": FAILURE so the
    rough stage senses the bin again; "unattended": safe stop. Any other cause of a failed
    estimate: FAILURE at once."""

    REQUEST = "the bin is empty: refill it"

    def __init__(self, name: str = "OperatorRefillsBin") -> None:
        super().__init__(name=name)
        self.bb = self.attach_blackboard_client(name=name)
        # All read and written: it clears the empty-bin reason and the reply once answered.
        for key in (keys.GAVE_UP, keys.OPERATOR_REQUEST, keys.OPERATOR_REPLY, keys.SAFE_STOP, keys.STAGE):
            self.bb.register_key(key=key, access=Access.WRITE)
        self.bb.register_key(key=keys.FAULT, access=Access.READ)

    def _left_unreachable(self) -> str:
        """The estimate's words when it saw parts it cannot reach ('' when the bin looked empty)."""
        fault = str(self.bb.get(keys.FAULT))
        return fault.split("no rough grasp: ", 1)[1] if "left in the bin, none reachable" in fault else ""

    def update(self) -> Status:
        if self.bb.get(keys.GAVE_UP) != "bin looks empty":  # trees.behaviours.rough.EMPTY_BIN
            return Status.FAILURE
        reply = str(self.bb.get(keys.OPERATOR_REPLY))
        left = self._left_unreachable()
        if not reply:
            request = f"{left}: move them to the middle of the bin or refill it" if left else self.REQUEST
            self.bb.set(keys.OPERATOR_REQUEST, request, overwrite=True)
            self.bb.set(keys.STAGE, "waiting for the operator", overwrite=True)
            self.feedback_message = f"paused: {request}"
            return Status.RUNNING
        self.bb.set(keys.OPERATOR_REQUEST, "", overwrite=True)
        self.bb.set(keys.OPERATOR_REPLY, "", overwrite=True)
        if reply == "done":
            self.bb.set(keys.GAVE_UP, "", overwrite=True)
            self.feedback_message = "bin refilled: sensing again"
            return Status.FAILURE
        if left:
            stop = (
                f"bin cleared as far as the gripper reaches: {left} (unattended run, nobody to move "
                "them). Move them to the middle of the bin or refill it, then resume the run"
            )
        else:
            stop = (
                "empty bin: no part left to pick (unattended run, nobody to refill it). Refill the bin, "
                "then resume the run"
            )
        self.bb.set(keys.SAFE_STOP, stop, overwrite=True)
        self.feedback_message = "unattended: safe stop"
        return Status.FAILURE


class TrayFits(py_trees.behaviour.Behaviour):
    """FAILURE when the manipulation tray holds more parts than the fine stage can handle."""

    def __init__(self, name: str = "TrayFits?", max_parts: int = MAX_TRAY_PARTS) -> None:
        super().__init__(name=name)
        self.max_parts = max_parts
        self.bb = self.attach_blackboard_client(name=name)
        self.bb.register_key(key=keys.TRAY_COUNT, access=Access.READ)

    def update(self) -> Status:
        n = int(self.bb.get(keys.TRAY_COUNT))
        if n > self.max_parts:
            self.feedback_message = f"tray overflow: {n} parts (at most {self.max_parts}); reflowing"
            return Status.FAILURE
        self.feedback_message = f"{n} parts fit"
        return Status.SUCCESS


class Overflowed(py_trees.behaviour.Behaviour):
    """FAILURE after an overflow was reflowed, so the rough stage grabs again."""

    def update(self) -> Status:
        self.feedback_message = "tray overflowed and was reflowed: grabbing again"
        return Status.FAILURE
