"""Perception beside the tick: a leaf starts a computation in `initialise()` and polls it in
`update()`, so no tick blocks for the length of an inference while the arm moves.

On a wall clock a call is ready when its thread has finished. On a simulated clock time passes
only between ticks, so a thread's wall time would make the number of ticks it takes depend on
the machine; there the call is ready once `modelled_s` of sim time has passed since it started
(the compute time the config models, `sim.compute_latency_s`), and the first poll after that
waits for the thread if it is still running. Results are then the same on every machine, and the
time a computation costs the cycle is the modelled one.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any, Generic, TypeVar

from cell.base.clock import Clock

T = TypeVar("T")

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor() -> ThreadPoolExecutor:
    """One worker thread for the process: the leaves' computations run one at a time, in order."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cell-perception")
        return _pool


class BackgroundCall(Generic[T]):
    """`fn(*args)` on the perception thread, started now on `clock`."""

    def __init__(self, clock: Clock, fn: Callable[..., T], *args: Any, modelled_s: float = 0.0) -> None:
        self.clock = clock
        self.modelled_s = modelled_s
        self.started_s = clock.now_s()
        self._future: Future[T] = _executor().submit(fn, *args)

    def ready(self) -> bool:
        """Whether `result()` returns without waiting (see the module docstring for sim clocks);
        never raises: the call's error comes from `result()`."""
        if getattr(self.clock, "simulated", False):
            if self.clock.now_s() - self.started_s < self.modelled_s - 1e-9:
                return False
            wait([self._future])  # the modelled time is up: wait for the thread, if it runs still
            return True
        return self._future.done()

    def result(self) -> T:
        """The call's value; its exception is raised here."""
        return self._future.result()

    def cancel(self) -> None:
        """Drop the call (a leaf interrupted by the tree): its result is never read."""
        self._future.cancel()
