"""Recorded runs under the station's runs folder: the folders `cell run --log-dir` (or `cell serve
--log-dir`) wrote, their tree, their ticks as full snapshots and their cycles.

A tick log records per tick only what changed; a full snapshot of a tick is every change from
the first tick up to it. A parsed log is cached with a checkpoint of the accumulated state every
`CHECKPOINT_EVERY` ticks, so a page of ticks costs at most that many replayed ticks; the cache is
dropped when the file changes (a run still writing it).
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cell.base.errors import CellError
from cell.runtime.ticklog import load_tick_log

CHECKPOINT_EVERY = 256
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class RunNotFound(CellError):
    """No such run folder under the runs folder."""


@dataclass
class _Parsed:
    stamp: tuple[int, int]
    nodes: list[dict[str, Any]]
    ticks: list[dict[str, Any]]
    checkpoints: list[tuple[dict[str, str], dict[str, str]]]  # state before tick k * CHECKPOINT_EVERY


def _stamp(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_mtime_ns, st.st_size


def _apply(status: dict[str, str], feedback: dict[str, str], tick: dict[str, Any]) -> None:
    status.update(tick.get("status", {}))
    for name, message in tick.get("feedback", {}).items():
        if message:
            feedback[name] = message
        else:
            feedback.pop(name, None)


class Runs:
    """The run folders directly under `root`."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._lock = threading.Lock()
        self._parsed: dict[Path, _Parsed] = {}

    def folder(self, name: str) -> Path:
        """The run folder `name` (a plain folder name, no path); RunNotFound otherwise."""
        if not _NAME.match(name):
            raise RunNotFound(f"no run '{name}'")
        path = self.root / name
        if not path.is_dir() or path.resolve().parent != self.root.resolve():
            raise RunNotFound(f"no run '{name}' under {self.root}")
        return path

    def list(self) -> list[dict[str, Any]]:
        if not self.root.is_dir():
            return []
        out = []
        for path in sorted(self.root.iterdir()):
            if not path.is_dir() or not _NAME.match(path.name):
                continue
            ticks_path, cycles_path = path / "ticks.jsonl", path / "cycles.jsonl"
            if not ticks_path.exists() and not cycles_path.exists():
                continue
            out.append(
                {
                    "name": path.name,
                    "cycles": _count_lines(cycles_path, '"type":"cycle"'),
                    "ticks": _count_lines(ticks_path, '"type":"tick"'),
                }
            )
        return out

    def _load(self, name: str) -> _Parsed:
        path = self.folder(name) / "ticks.jsonl"
        if not path.exists():
            raise RunNotFound(f"run '{name}' has no ticks.jsonl")
        stamp = _stamp(path)
        with self._lock:
            parsed = self._parsed.get(path)
        if parsed is not None and parsed.stamp == stamp:
            return parsed
        nodes, ticks = load_tick_log(path)
        checkpoints = []
        status: dict[str, str] = {n["name"]: "INVALID" for n in nodes}
        feedback: dict[str, str] = {}
        for i, tick in enumerate(ticks):
            if i % CHECKPOINT_EVERY == 0:
                checkpoints.append((dict(status), dict(feedback)))
            _apply(status, feedback, tick)
        parsed = _Parsed(stamp, nodes, ticks, checkpoints)
        with self._lock:
            self._parsed[path] = parsed
        return parsed

    def tree(self, name: str) -> dict[str, Any]:
        parsed = self._load(name)
        root = next((n["name"] for n in parsed.nodes if n["parent"] is None), "")
        return {"root": root, "nodes": parsed.nodes}

    def ticks(self, name: str, start: int, count: int) -> list[dict[str, Any]]:
        """Ticks `start` … `start + count − 1` (by position in the log), each a full snapshot."""
        parsed = self._load(name)
        if start >= len(parsed.ticks):
            return []
        k = start // CHECKPOINT_EVERY
        status, feedback = (dict(d) for d in parsed.checkpoints[k])
        for tick in parsed.ticks[k * CHECKPOINT_EVERY : start]:
            _apply(status, feedback, tick)
        out = []
        for tick in parsed.ticks[start : start + count]:
            _apply(status, feedback, tick)
            out.append(
                {
                    "tick": tick["tick"],
                    "cycle": tick["cycle"],
                    "time_s": tick["time_s"],
                    "status": dict(status),
                    "feedback": dict(feedback),
                    "visited": tick.get("visited", []),
                    # additions: what the log holds beside the statuses
                    "duration_ms": tick.get("duration_ms"),
                    "blackboard": tick.get("blackboard", {}),
                }
            )
        return out

    def cycles(self, name: str) -> list[dict[str, Any]]:
        path = self.folder(name) / "cycles.jsonl"
        if not path.exists():
            return []
        out = []
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # the cycle in flight when the run died
            if isinstance(rec, dict):
                rec.pop("type", None)
                out.append(rec)
        return out


def _count_lines(path: Path, marker: str) -> int:
    if not path.exists():
        return 0
    with path.open(encoding="utf-8", errors="replace") as fh:
        return sum(1 for line in fh if marker in line)
