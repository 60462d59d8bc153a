"""The report's inputs: compare, singulation and density result folders, found and read.

A compare folder is summarised afresh from its trials.jsonl rather than trusted from its
summary.json, so a run that was stopped (or is still going) reports what it has; singulation and
density folders are recognised by what their JSON holds, so they can be found beside the compare
results without being named.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cell.app.experiments.clearing import KIND as CLEAR_KIND
from cell.app.experiments.compare import (
    DEFAULT_PARTS,
    KIND,
    RESULTS_FILE,
    SUMMARY_FILE,
    Protocol,
    TrialRecord,
    read_records,
    summarise,
    trial_specs,
)
from cell.app.report.formats import speed_label
from cell.base.errors import CellError


@dataclass
class CompareResult:
    path: Path
    summary: dict[str, Any]
    records: list[TrialRecord]

    @property
    def speed(self) -> float:
        return float(self.summary["protocol"]["speed"])

    @property
    def strategies(self) -> list[str]:
        return list(self.summary["protocol"]["strategies"])

    @property
    def sensing(self) -> str:
        """How the run's cameras saw, in words ('' for runs made before the protocol said: the
        exact render at the configured extrinsics)."""
        return str(self.summary["protocol"].get("sensing") or "")

    @property
    def label(self) -> str:
        """The run's name in the report's tables and figures: its speed, and its sensing when
        the run recorded it (runs under two camera profiles stand side by side)."""
        return f"{speed_label(self.speed)}, {self.sensing}" if self.sensing else speed_label(self.speed)

    @property
    def provenance(self) -> str:
        p = self.summary["protocol"]
        cmd = (
            self.summary.get("command") or f"cell experiment compare --speed {p['speed']} --seed {p['seed']}"
        )
        return f"`{cmd}` (seed {p['seed']})"


@dataclass
class Inputs:
    compare: list[CompareResult]
    singulation: Path | None = None
    density: Path | None = None
    clearing: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _is_compare(folder: Path) -> bool:
    s = read_json(folder / "protocol.json")
    return s is not None and s.get("kind") == KIND


def load_compare(folder: Path) -> CompareResult:
    """A compare folder, summarised afresh from its trials.jsonl (so an unfinished run reports what
    it has). Wall time and command come from summary.json when the run finished; otherwise the
    wall time is the elapsed time from protocol.json's creation to the last record."""
    stored = read_json(folder / "protocol.json") or {}
    protocol = Protocol.from_json(stored, check_environment=False)
    records = read_records(folder / RESULTS_FILE)
    saved = read_json(folder / SUMMARY_FILE) or {}
    expected = len(trial_specs(protocol)) * len(protocol.strategies)
    finished = bool(saved) and saved.get("cycles") == len(records)
    if finished:
        wall_s = float(saved["wall_s"])
    else:
        last = (
            (folder / RESULTS_FILE).stat().st_mtime if records else (folder / "protocol.json").stat().st_mtime
        )
        wall_s = last - (folder / "protocol.json").stat().st_mtime
    command = saved.get("command") or _command_of(protocol, folder)
    summary = summarise(records, protocol, wall_s, command=command)
    summary["complete"] = len(records) >= expected
    summary["expected_cycles"] = expected
    summary["wall_from"] = "summary.json" if finished else "protocol.json to the last record"
    summary["code_at_start"] = saved.get("code_at_start", "")
    # The environment the run was made in, not the report's (summarise stores this process's).
    summary["protocol"]["environment"] = stored.get("environment")
    summary["environment"] = stored.get("environment")
    finished_in = (saved.get("protocol") or {}).get("environment")
    summary["environment_at_end"] = finished_in if finished_in != stored.get("environment") else None
    return CompareResult(folder, summary, records)


def _command_of(protocol: Protocol, folder: Path) -> str:
    """The `cell experiment compare` command line of a protocol (for an unfinished run)."""
    args = ["cell experiment compare", f"--trials {protocol.trials}", f"--speed {protocol.speed}"]
    args += [f"--seed {protocol.seed}", f"--rough {protocol.rough}", f"--out {folder}"]
    if tuple(protocol.parts) != DEFAULT_PARTS and not protocol.quick:
        args.append(f"--parts {','.join(protocol.parts)}")
    if protocol.quick:
        args.append("--quick")
    return " ".join(args)


def stored_environment(path: Path) -> dict[str, Any] | None:
    """The `environment` record a result JSON holds (None when it was made before they were kept)."""
    env = (read_json(path) or {}).get("environment")
    return env if isinstance(env, dict) else None


def is_clearing(folder: Path) -> bool:
    """A `cell experiment clear` folder (its protocol.json says so)."""
    s = read_json(folder / "protocol.json")
    return s is not None and s.get("kind") == CLEAR_KIND


def _is_singulation(folder: Path) -> bool:
    s = read_json(folder / "summary.json")
    return s is not None and ("mean_actions" in s or "modes" in s)


def density_json(folder: Path) -> Path | None:
    """The `cell eval density --json` output in `folder` (a JSON whose per_part rows hold density_mse)."""
    if folder.is_file():
        folder_files = [folder]
    else:
        folder_files = sorted(folder.glob("*.json"))
    for f in folder_files:
        data = read_json(f)
        rows = (data or {}).get("per_part")
        if isinstance(rows, dict) and rows and all("density_mse" in r for r in rows.values()):
            return f
    return None


def find_inputs(
    root: Path,
    *,
    singulation: Path | None = None,
    density: Path | None = None,
    clearing: list[Path] | None = None,
) -> Inputs:
    """Compare folders at `root` or just below it; singulation / density / clearing folders
    given, or found beside them (`root/*`, `root/../*`)."""
    if not root.is_dir():
        raise CellError(f"{root}: no such folder (write one with `cell experiment compare --out DIR`)")
    folders = (
        [root] if _is_compare(root) else sorted(p for p in root.iterdir() if p.is_dir() and _is_compare(p))
    )
    if not folders:
        raise CellError(
            f"{root}: no compare results (summary.json of `cell experiment compare`) here or below"
        )
    compare = [load_compare(f) for f in folders]
    compare.sort(key=lambda c: c.speed)
    neighbours = [p for base in (root, root.parent) for p in sorted(base.iterdir()) if p.is_dir()]
    inputs = Inputs(compare)
    if singulation is not None:
        if not _is_singulation(singulation):
            raise CellError(f"--singulation {singulation}: no summary.json of `cell experiment singulation`")
        inputs.singulation = singulation
    else:
        inputs.singulation = next((p for p in neighbours if _is_singulation(p)), None)
    if density is not None:
        if density_json(density) is None:
            raise CellError(f"--density {density}: no JSON of `cell eval density --json` there")
        inputs.density = density
    else:
        inputs.density = next((p for p in neighbours if density_json(p) is not None), None)
    if clearing:
        bad = [str(p) for p in clearing if not is_clearing(p)]
        if bad:
            raise CellError(f"--clearing {', '.join(bad)}: no protocol.json of `cell experiment clear` there")
        inputs.clearing = list(clearing)
    else:
        inputs.clearing = [p for p in neighbours if is_clearing(p)]
    return inputs
