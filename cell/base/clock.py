"""Clocks that drive the run loop.

On hardware the clock is the wall clock and the tree ticks at a fixed rate. In simulation the
clock *is* the physics: `advance(dt)` steps the world by `dt` of sim time, so runs are
deterministic for a seed. Timeouts in the tree read `now_s()` of the cell's clock.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    simulated: bool  # True: time passes only in advance() (work done between ticks takes none)

    def now_s(self) -> float: ...

    def advance(self, dt_s: float) -> None:
        """Let `dt_s` of time pass (sleep on hardware, step physics in simulation)."""
        ...


class WallClock:
    simulated = False

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._next = self._t0

    def now_s(self) -> float:
        return time.monotonic() - self._t0

    def advance(self, dt_s: float) -> None:
        # Fixed-rate ticking: sleep to the next slot, never accumulate lag.
        self._next = max(self._next + dt_s, time.monotonic())
        time.sleep(max(0.0, self._next - time.monotonic()))


class Steppable(Protocol):
    @property
    def time_s(self) -> float: ...

    def step_for(self, dt_s: float) -> None: ...


class SimClock:
    """Sim time is physics time. With `realtime=True` (sim mixed with real devices) it also
    keeps pace with the wall clock."""

    simulated = True

    def __init__(self, world: Steppable, *, realtime: bool = False) -> None:
        self.world = world
        self.realtime = realtime
        self._wall0 = time.monotonic()
        self._sim0 = world.time_s

    def now_s(self) -> float:
        return self.world.time_s

    def advance(self, dt_s: float) -> None:
        self.world.step_for(dt_s)
        if self.realtime:
            lead = (self.world.time_s - self._sim0) - (time.monotonic() - self._wall0)
            if lead > 0:
                time.sleep(lead)
