"""Tick snapshots of the tree and their fan-out to the stream's subscribers.

The run loop calls `Snapshots.tick()` after every tree tick. At most `max_hz` times per second
of wall time (and always when forced, at the end of a cycle) it takes a full snapshot: every
node's status, every non-empty feedback message and the running branch. Each subscriber (one
per `/api/stream` client) holds at most one pending tick, the latest (an older one is dropped,
counted in `dropped`), and a bounded queue of the other events (cycles, statuses). Publishing
never waits on a subscriber: a slow browser loses frames, the run loop never slows down for it.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import deque
from typing import Any

from py_trees.behaviour import Behaviour
from py_trees.common import Status

from cell.runtime.ticklog import tree_structure
from trees.access import node_access


def tree_description(root: Behaviour) -> dict[str, Any]:
    """`/api/tree`: the structure of `cell.runtime.ticklog.tree_structure` with each node's declared
    blackboard reads and writes (`trees.access`)."""
    access = {na.node.name: na for na in node_access(root)}
    nodes = []
    for node in tree_structure(root):
        na = access.get(node["name"])
        nodes.append({**node, "reads": list(na.reads) if na else [], "writes": list(na.writes) if na else []})
    return {"root": root.name, "nodes": nodes}


def snapshot(root: Behaviour, *, tick: int, cycle: int | None, stage: str) -> dict[str, Any]:
    """The full state of the tree now: status of every node, non-empty feedback, running branch."""
    status: dict[str, str] = {}
    feedback: dict[str, str] = {}
    running: list[str] = []
    for node in root.iterate():
        value = node.status.value
        status[node.name] = value
        if node.feedback_message:
            feedback[node.name] = node.feedback_message
        if node.status is Status.RUNNING:
            running.append(node.name)
    return {
        "tick": tick,
        "cycle": cycle,
        "stage": stage,
        "status": status,
        "feedback": feedback,
        "running": running,
    }


class Subscriber:
    """One stream client: the latest tick snapshot and a bounded queue of other events.

    `offer` is called from the run loop's thread and never blocks; `next_events` is awaited on
    the server's event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, max_events: int = 64) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._events: deque[tuple[str, str]] = deque(maxlen=max_events)
        self._tick: str | None = None
        self._wake = asyncio.Event()
        self.dropped = 0
        self.closed = False

    def offer(self, event: str, data: str) -> None:
        with self._lock:
            if event == "tick":
                if self._tick is not None:
                    self.dropped += 1
                self._tick = data
            else:
                if len(self._events) == self._events.maxlen:
                    self.dropped += 1
                self._events.append((event, data))
        try:
            self._loop.call_soon_threadsafe(self._wake.set)
        except RuntimeError:  # the event loop is closed: the client is gone
            self.closed = True

    def drain(self) -> list[tuple[str, str]]:
        with self._lock:
            out = list(self._events)
            self._events.clear()
            if self._tick is not None:
                out.append(("tick", self._tick))
                self._tick = None
        return out

    async def next_events(self, timeout_s: float) -> list[tuple[str, str]]:
        """What arrived since the last call; waits up to `timeout_s` for something ([] if nothing)."""
        try:
            await asyncio.wait_for(self._wake.wait(), timeout_s)
        except TimeoutError:
            pass
        self._wake.clear()
        return self.drain()


class Snapshots:
    """Throttled tick snapshots from the run loop, fanned out to the subscribers."""

    def __init__(self, max_hz: float = 20.0) -> None:
        self.min_interval_s = 1.0 / max_hz
        self._lock = threading.Lock()
        self._subscribers: list[Subscriber] = []
        self._last_publish = 0.0
        self.latest: dict[str, Any] | None = None
        self.ticks = 0  # tree ticks seen
        self.published = 0  # tick snapshots taken
        self._rate_window: deque[float] = deque(maxlen=200)

    def subscribe(self, loop: asyncio.AbstractEventLoop) -> Subscriber:
        sub = Subscriber(loop)
        with self._lock:
            self._subscribers.append(sub)
        return sub

    def unsubscribe(self, sub: Subscriber) -> None:
        with self._lock:
            if sub in self._subscribers:
                self._subscribers.remove(sub)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def tick_hz(self) -> float:
        """The tree's tick rate over the last ticks of wall time (0 when it stopped ticking)."""
        window = list(self._rate_window)
        if len(window) < 2 or time.perf_counter() - window[-1] > 1.0:
            return 0.0
        return (len(window) - 1) / max(window[-1] - window[0], 1e-9)

    def tick(self, root: Behaviour, *, cycle: int | None, stage: str, force: bool = False) -> None:
        """After a tree tick (run loop's thread): take and publish a snapshot if one is due."""
        now = time.perf_counter()
        self.ticks += 1
        self._rate_window.append(now)
        if not force and now - self._last_publish < self.min_interval_s:
            return
        self.publish_snapshot(root, cycle=cycle, stage=stage, now=now)

    def publish_snapshot(
        self, root: Behaviour, *, cycle: int | None, stage: str, now: float | None = None
    ) -> None:
        self._last_publish = time.perf_counter() if now is None else now
        snap = snapshot(root, tick=self.ticks, cycle=cycle, stage=stage)
        self.latest = snap
        self.published += 1
        self.publish("tick", snap)

    def publish(self, event: str, data: Any) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        if not subscribers:
            return
        text = json.dumps(data, separators=(",", ":"))
        for sub in subscribers:
            sub.offer(event, text)
            if sub.closed:
                self.unsubscribe(sub)
