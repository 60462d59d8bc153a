"""The common base of the leaves: the run's context, a blackboard client that holds exactly the
keys the leaf declares, and the motion leaf that starts a motion in `initialise()`, polls it in
`update()` and cancels it in `terminate(INVALID)`.

A leaf declares the keys it only reads in `READS` and those it writes (and may also read) in
`WRITES`; keys that depend on how the leaf is built are passed to `__init__`. The helpers below
write keys of their own (`stage`, `fail`, `fault`), so a leaf that calls them lists them too,
through `STAGE_WRITES`, `FAIL_WRITES` and `FAULT_WRITES`. A device or planning fault is written
to `/cycle/fault` and turns the leaf FAILURE, so the tree's SafeState branch runs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import py_trees
from py_trees.common import Access, Status

from cell.base.errors import CellError
from cell.runtime.background import BackgroundCall
from cell.runtime.motions import MotionRunner, RunState, Step
from trees import keys, recovery
from trees.context import CycleContext

logger = logging.getLogger(__name__)

STAGE_WRITES = (keys.STAGE,)  # stage()
FAIL_WRITES = (keys.FAULT,)  # fail()
FAULT_WRITES = (keys.FAULT, keys.SAFE_STOP)  # fault(): fail() and, for a device fault, the safe stop


def cancel_motion(name: str, runner: MotionRunner | None) -> None:
    """Cancel the motion a leaf still runs when the tree interrupts it (`terminate(INVALID)`)."""
    if runner is None:
        return
    try:
        runner.cancel()
    except CellError as exc:
        logger.warning("%s: cancel failed: %s", name, exc)


class CellBehaviour(py_trees.behaviour.Behaviour):
    """A leaf with the run's context and a blackboard client on the keys it declares."""

    READS: ClassVar[tuple[str, ...]] = ()
    WRITES: ClassVar[tuple[str, ...]] = ()

    def __init__(self, name: str, *, reads: Iterable[str] = (), writes: Iterable[str] = ()) -> None:
        super().__init__(name=name)
        self.bb = self.attach_blackboard_client(name=name)
        written = {*self.WRITES, *writes}
        for key in sorted(written):
            self.bb.register_key(key=key, access=Access.WRITE)
        for key in sorted({*self.READS, *reads} - written):
            self.bb.register_key(key=key, access=Access.READ)
        self._ctx: CycleContext | None = None

    @property
    def ctx(self) -> CycleContext:
        if self._ctx is None:
            raise CellError(f"{self.name}: setup(ctx=...) was not called")
        return self._ctx

    def setup(self, **kwargs: Any) -> None:
        self._ctx = kwargs["ctx"]

    def get(self, key: str) -> Any:
        return self.bb.get(key)

    def set(self, key: str, value: Any) -> None:
        self.bb.set(key, value, overwrite=True)

    def fail(self, message: str) -> Status:
        self.feedback_message = message
        self.set(keys.FAULT, f"{self.name}: {message}")
        logger.info("%s failed: %s", self.name, message)
        return Status.FAILURE

    def stage(self, text: str) -> None:
        self.set(keys.STAGE, text)

    def fault(self, exc: CellError) -> Status:
        """Fail on `exc`; a device fault also asks for a safe stop that names it (trees.recovery)."""
        if recovery.safe_stops(exc) and not self.get(keys.SAFE_STOP):
            self.set(keys.SAFE_STOP, recovery.explain(exc))
        return self.fail(str(exc))


class PerceptionBehaviour(CellBehaviour):
    """A leaf whose work is one computation on the perception thread (`cell.runtime.background`):
    `initialise()` starts what `start()` returns, `update()` polls it and hands its value to
    `done()`; a `CellError` it raised fails the leaf, and an interrupted leaf drops its call."""

    waiting = "computing"  # the feedback while the call runs

    def __init__(self, name: str, *, reads: Iterable[str] = (), writes: Iterable[str] = ()) -> None:
        super().__init__(name, reads=reads, writes=writes)
        self._call: BackgroundCall[Any] | None = None

    def start(self) -> BackgroundCall[Any]:
        raise NotImplementedError

    def done(self, value: Any) -> Status:
        raise NotImplementedError

    def background(self, fn: Callable[..., Any], *args: Any, modelled_s: float) -> BackgroundCall[Any]:
        """`fn(*args)` on the perception thread, costing `modelled_s` on a simulated clock."""
        return BackgroundCall(self.ctx.cell.clock, fn, *args, modelled_s=modelled_s)

    def initialise(self) -> None:
        self._call = self.start()

    def update(self) -> Status:
        if self._call is None or not self._call.ready():
            self.feedback_message = self.waiting
            return Status.RUNNING
        try:
            value = self._call.result()
        except CellError as exc:
            return self.fail(str(exc))
        finally:
            self._call = None
        return self.done(value)

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID and self._call is not None:
            self._call.cancel()
            self._call = None


class MotionBehaviour(CellBehaviour):
    """Runs the steps `plan()` returns. `plan()` returns a reason (a string) to fail at once.

    A step a device dropped (a timeout, an exception response) is re-sent a bounded number of
    times (trees.recovery); any other fault fails the leaf."""

    stage_name = "moving"
    touches_tray = False  # True: the motion may move parts on the manipulation tray
    WRITES = (*STAGE_WRITES, *FAULT_WRITES)

    def __init__(
        self,
        name: str,
        *,
        reads: Iterable[str] = (),
        writes: Iterable[str] = (),
        touches_tray: bool | None = None,
    ) -> None:
        if touches_tray is not None:
            self.touches_tray = touches_tray
        # A motion that may move parts on the tray makes the last look at it stale.
        writes = (*writes, keys.TRAY_LOOK_CURRENT) if self.touches_tray else tuple(writes)
        super().__init__(name, reads=reads, writes=writes)
        self.runner: MotionRunner | None = None
        self._error = ""
        self._exc: CellError | None = None
        self._retries = 0

    def plan(self) -> list[Step] | str:
        raise NotImplementedError

    def on_start(self) -> None:
        """Bookkeeping when the motion starts (counters)."""

    def on_done(self) -> Status:
        return Status.SUCCESS

    def initialise(self) -> None:
        self.runner, self._error, self._exc, self._retries = None, "", None, 0
        self.stage(self.stage_name)
        if self.touches_tray:
            self.set(keys.TRAY_LOOK_CURRENT, False)
        try:
            steps = self.plan()
            if isinstance(steps, str):
                self._error = steps
                return
            self.runner = MotionRunner(self.ctx.cell, steps, name=self.name, blend_m=self.ctx.speeds.blend_m)
            self.runner.start()
            self.on_start()
        except CellError as exc:
            self._error, self._exc = str(exc), exc

    def update(self) -> Status:
        if self._exc is not None and self.runner is not None:
            exc, self._exc, self._error = self._exc, None, ""
            return self._device_error(exc)
        if self._exc is not None:
            return self.fault(self._exc)
        if self._error or self.runner is None:
            return self.fail(self._error or "nothing to do")
        try:
            state = self.runner.poll()
        except CellError as exc:
            return self._device_error(exc)
        self.feedback_message = self.runner.feedback
        return self.on_done() if state is RunState.DONE else Status.RUNNING

    def _device_error(self, exc: CellError) -> Status:
        """Re-send the step a device dropped (a timeout, an exception response), a bounded number
        of times; otherwise fail (a device fault safe-stops)."""
        if self.runner is None or not recovery.retryable(exc) or self._retries >= recovery.MAX_DEVICE_RETRIES:
            return self.fault(exc)
        self._retries += 1
        logger.warning("%s: retry %d after: %s", self.name, self._retries, exc)
        self.runner = recovery.resumed(self.runner)
        try:
            self.runner.start()
        except CellError as again:
            return self._device_error(again)
        self.feedback_message = f"retry {self._retries} after: {exc}"
        return Status.RUNNING

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID:
            cancel_motion(self.name, self.runner)
