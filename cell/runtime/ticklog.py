"""JSONL logs of a run: the tick log (tree structure once, then one line per tick) and the cycle
log (one line per cycle). Every line is flushed as it is written, so a killed run keeps them.

Tick line: `{"type": "tick", "tick", "cycle", "time_s", "duration_ms", "visited": [names],
"status": {name: status changed this tick}, "feedback": {name: message changed},
"blackboard": {key: summary of the value written}}`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np
import py_trees
from py_trees.behaviour import Behaviour

from cell.base.errors import CellError

logger = logging.getLogger(__name__)
T = TypeVar("T")


def summarise(value: Any) -> Any:
    """A short JSON-able description of a blackboard value (frames and masks are not logged)."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float | np.floating):
        return round(float(value), 6)
    if isinstance(value, list | tuple):
        if len(value) <= 4 and all(isinstance(v, int | float | str) for v in value):
            return [summarise(v) for v in value]
        return f"{type(value).__name__}[{len(value)}]"
    summary = getattr(value, "summary", None)
    if callable(summary):
        return str(summary())
    if type(value).__name__ == "RGBDFrame":
        return f"RGBDFrame({value.camera} #{value.frame_number} @ {value.timestamp_s:.2f} s)"
    if dataclasses.is_dataclass(value):
        fields = {
            f.name: summarise(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not isinstance(getattr(value, f.name), np.ndarray)
        }
        text = ", ".join(f"{k}={v}" for k, v in list(fields.items())[:6])
        return f"{type(value).__name__}({text})"[:200]
    return type(value).__name__


def tree_structure(root: Behaviour) -> list[dict[str, Any]]:
    nodes = []
    for node in root.iterate():
        nodes.append(
            {
                "name": node.name,
                "type": type(node).__name__,
                "parent": node.parent.name if node.parent is not None else None,
                "children": [c.name for c in node.children],
            }
        )
    return nodes


class TickRecorder(py_trees.visitors.VisitorBase):
    """Collects what one tick visited, which statuses and feedback messages changed."""

    def __init__(self) -> None:
        super().__init__(full=False)
        self.visited: list[str] = []
        self.status: dict[str, str] = {}
        self.feedback: dict[str, str] = {}
        self._last_status: dict[str, str] = {}
        self._last_feedback: dict[str, str] = {}

    def initialise(self) -> None:
        self.visited, self.status, self.feedback = [], {}, {}

    def run(self, behaviour: Behaviour) -> None:
        name = behaviour.name
        self.visited.append(name)
        status = behaviour.status.value
        if self._last_status.get(name) != status:
            self.status[name] = status
            self._last_status[name] = status
        fb = behaviour.feedback_message or ""
        if self._last_feedback.get(name) != fb:
            self.feedback[name] = fb
            self._last_feedback[name] = fb


class JsonlWriter:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fh: IO[str] = path.open("a", encoding="utf-8")

    def write(self, record: dict[str, Any]) -> None:
        self._fh.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def read_jsonl_records(path: Path, parse: Callable[[dict[str, Any]], T]) -> list[T]:
    """`parse(line's object)` for every line of a results JSONL file ([] when there is none). A
    line a kill cut short, or one `parse` cannot read (TypeError), is dropped with a warning: it is
    the record that was in flight, and a resumed run makes it again."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(parse(json.loads(line)))
        except (json.JSONDecodeError, TypeError):
            logger.warning("%s: dropping a cut-short line", path)
    return out


class TickLog:
    """Writes the tick log of one run. Call `tick_done` after every tree tick."""

    def __init__(self, path: Path, root: Behaviour) -> None:
        # A resumed run appends; its ticks continue the numbering.
        start = (
            sum(1 for line in path.open(encoding="utf-8") if '"type":"tick"' in line) if path.exists() else 0
        )
        self.writer = JsonlWriter(path)
        self.recorder = TickRecorder()
        self.writer.write({"type": "tree", "root": root.name, "nodes": tree_structure(root)})
        py_trees.blackboard.Blackboard.enable_activity_stream(maximum_size=10000)
        self.tick = start

    def tick_done(self, *, cycle: int, time_s: float, duration_s: float) -> None:
        stream = py_trees.blackboard.Blackboard.activity_stream
        changed: dict[str, Any] = {}
        if stream is not None:
            for item in stream.data:
                if item.activity_type in ("WRITE", "INITIALISED"):
                    changed[item.key] = summarise(item.current_value)
            stream.clear()
        self.writer.write(
            {
                "type": "tick",
                "tick": self.tick,
                "cycle": cycle,
                "time_s": round(time_s, 4),
                "duration_ms": round(duration_s * 1e3, 3),
                "visited": self.recorder.visited,
                "status": self.recorder.status,
                "feedback": self.recorder.feedback,
                "blackboard": changed,
            }
        )
        self.tick += 1

    def note(self, **fields: Any) -> None:
        self.writer.write({"type": "note", "tick": self.tick, "wall_time": time.time(), **fields})

    def close(self) -> None:
        self.writer.close()


_SYMBOLS = {"SUCCESS": "✓", "FAILURE": "✕", "RUNNING": "*", "INVALID": "-"}
_COMPOSITE_MARK = {"Sequence": "[-]", "Selector": "[o]", "Parallel": "[‖]"}


def load_tick_log(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The tree structure and the tick records of a tick log."""
    nodes: list[dict[str, Any]] = []
    ticks: list[dict[str, Any]] = []
    with path.open(encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                # The last line of a killed run may be cut short; anything else is corruption.
                if fh.readline() == "":
                    break
                raise CellError(
                    f"{path}: line {line_no} is not JSON; is this a tick log (ticks.jsonl)?"
                ) from None
            if rec.get("type") == "tree":
                nodes = rec["nodes"]
            elif rec.get("type") == "tick":
                ticks.append(rec)
    if not nodes:
        raise CellError(f"{path}: no tree structure line; is this a tick log (ticks.jsonl)?")
    return nodes, ticks


def render_tick(nodes: list[dict[str, Any]], state: dict[str, tuple[str, str]], tick: dict[str, Any]) -> str:
    """A unicode tree with each node's status and feedback as of `tick` (state accumulated)."""
    by_name = {n["name"]: n for n in nodes}
    root = next(n for n in nodes if n["parent"] is None)
    visited = set(tick["visited"])
    lines = [
        f"tick {tick['tick']}  cycle {tick['cycle']}  t={tick['time_s']:.2f} s"
        f"  ({tick['duration_ms']:.1f} ms)"
    ]

    def walk(name: str, depth: int) -> None:
        node = by_name[name]
        status, fb = state.get(name, ("INVALID", ""))
        mark = _COMPOSITE_MARK.get(node["type"], "-->" if not node["children"] else "-^-")
        sym = _SYMBOLS.get(status, "?")
        here = "" if name in visited else " ·"
        text = f"{'    ' * depth}{mark} {name} [{sym}]{here}"
        if fb:
            text += f" -- {fb}"
        lines.append(text)
        for child in node["children"]:
            walk(child, depth + 1)

    walk(root["name"], 0)
    if tick.get("blackboard"):
        lines.append("blackboard: " + ", ".join(f"{k}={v}" for k, v in tick["blackboard"].items()))
    return "\n".join(lines)


def replay(path: Path, tick_index: int | None = None) -> list[str]:
    """Rendered ticks of a log: all of them, or only tick `tick_index` (state replayed up to it)."""
    nodes, ticks = load_tick_log(path)
    if tick_index is not None and not 0 <= tick_index < len(ticks):
        raise CellError(f"{path}: tick {tick_index} is out of range (the log has ticks 0…{len(ticks) - 1})")
    state: dict[str, tuple[str, str]] = {}
    out = []
    for t in ticks:
        for name, status in t["status"].items():
            state[name] = (status, state.get(name, ("", ""))[1])
        for name, fb in t["feedback"].items():
            state[name] = (state.get(name, ("INVALID", ""))[0], fb)
        if tick_index is None or t["tick"] == tick_index:
            out.append(render_tick(nodes, state, t))
        if tick_index is not None and t["tick"] == tick_index:
            break
    return out
