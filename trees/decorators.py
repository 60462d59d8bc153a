"""Decorators that read the cell's clock (py_trees' own Timeout reads wall time)."""

from __future__ import annotations

from collections.abc import Callable

import py_trees
from py_trees.common import Status

from cell.base.clock import Clock


class SimTimeout(py_trees.decorators.Decorator):
    """FAILURE if the child is still RUNNING after `duration_s` on the cell's clock."""

    def __init__(self, name: str, child: py_trees.behaviour.Behaviour, duration_s: float) -> None:
        super().__init__(name=name, child=child)
        self.duration_s = duration_s
        self.clock: Clock | None = None
        self._start_s = 0.0

    def setup(self, **kwargs: object) -> None:
        ctx = kwargs["ctx"]
        self.clock = ctx.cell.clock  # type: ignore[attr-defined]

    def initialise(self) -> None:
        assert self.clock is not None, "setup() first"
        self._start_s = self.clock.now_s()

    def update(self) -> Status:
        assert self.clock is not None
        elapsed = self.clock.now_s() - self._start_s
        if self.decorated.status == Status.RUNNING and elapsed > self.duration_s:
            self.feedback_message = f"timed out after {elapsed:.1f} s (limit {self.duration_s} s)"
            return Status.FAILURE
        self.feedback_message = f"{elapsed:.1f}/{self.duration_s} s"
        return self.decorated.status


class RepeatUntil(py_trees.decorators.Decorator):
    """Re-run the child until `done()` holds after one of its successes.

    SUCCESS when the child succeeds and `done()` is true; FAILURE when the child fails, or after
    `max_iterations` successful iterations without `done()`; RUNNING otherwise.
    """

    def __init__(
        self, name: str, child: py_trees.behaviour.Behaviour, done: Callable[[], bool], max_iterations: int
    ) -> None:
        super().__init__(name=name, child=child)
        self.done = done
        self.max_iterations = max_iterations
        self.iterations = 0

    def initialise(self) -> None:
        self.iterations = 0

    def update(self) -> Status:
        status = self.decorated.status
        if status == Status.FAILURE:
            return Status.FAILURE
        if status == Status.SUCCESS:
            self.iterations += 1
            if self.done():
                self.feedback_message = f"done after {self.iterations} iteration(s)"
                return Status.SUCCESS
            if self.iterations >= self.max_iterations:
                self.feedback_message = f"gave up after {self.iterations} iteration(s)"
                return Status.FAILURE
            self.decorated.stop(Status.INVALID)
            self.feedback_message = f"iteration {self.iterations + 1}/{self.max_iterations}"
        return Status.RUNNING
