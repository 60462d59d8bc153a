"""Seeded runs repeat exactly: the same command in two fresh processes writes the same results.

Each command runs twice as `python3 -m cell …` in its own process (no state shared through an
imported module, a cached model or a warm simulator); the outputs are compared byte for byte
once the wall-clock and CPU-time fields, which measure the machine and not the cell, are
removed. Within one environment this must hold; between environments it need not (the sim's
piles depend on the MuJoCo version: docs/history.md, *Which dependency changed the piles*), so
each output also records its environment, and the two records must agree too.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TIMING_KEYS = {"wall_s", "cpu_s"}


def _cell(*args: str, cwd: Path) -> str:
    env = {**os.environ, "PYTHONHASHSEED": "random"}  # a fresh process, its own hash seed
    done = subprocess.run(
        [sys.executable, "-m", "cell", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, f"cell {' '.join(args)} failed:\n{done.stderr[-3000:]}"
    return done.stdout


def _without_timing(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_timing(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


def _jsonl_without_timing(path: Path) -> list[str]:
    """Each line with the timing fields removed, re-serialised in its own key order."""
    return [json.dumps(_without_timing(json.loads(line))) for line in path.read_text().splitlines()]


def test_cell_run_repeats_in_fresh_processes(tmp_path: Path) -> None:
    """Two cycles of `cell run` (150 M5 nuts, seed 0): the same --json summary and cycles.jsonl."""
    outputs, cycles = [], []
    for k in range(2):
        log_dir = tmp_path / f"run{k}"
        stdout = _cell(
            "run",
            "--config",
            str(REPO / "config" / "sim.yaml"),
            "--cycles",
            "2",
            "--seed",
            "0",
            "--json",
            "--log-dir",
            str(log_dir),
            cwd=tmp_path,
        )
        outputs.append(json.loads(stdout.strip().splitlines()[-1]))
        cycles.append(_jsonl_without_timing(log_dir / "cycles.jsonl"))
    first, second = (_without_timing(o) for o in outputs)
    assert len(first["cycles"]) == 2
    assert first == second
    assert cycles[0] == cycles[1]
    assert first["environment"]["packages"]["mujoco"], "the output records its environment"


def test_compare_repeats_in_fresh_processes(tmp_path: Path) -> None:
    """The smallest compare (1 part, 1 trial, both strategies): the same trials.jsonl, byte for
    byte once wall_s and cpu_s are removed, and the same protocol.json (environment included)."""
    folders = []
    for k in range(2):
        out = tmp_path / f"compare{k}"
        _cell(
            "experiment",
            "compare",
            "--config",
            str(REPO / "config" / "sim.yaml"),
            "--quick",
            "--parts",
            "m5_nut",
            "--trials",
            "1",
            "--jobs",
            "1",
            "--seed",
            "0",
            "--out",
            str(out),
            cwd=tmp_path,
        )
        folders.append(out)
    a, b = (_jsonl_without_timing(f / "trials.jsonl") for f in folders)
    assert [json.loads(line)["strategy"] for line in a] == ["two-stage", "one-stage"]
    assert a == b
    assert (folders[0] / "protocol.json").read_bytes() == (folders[1] / "protocol.json").read_bytes()
    protocol = json.loads((folders[0] / "protocol.json").read_text())
    assert protocol["environment"]["packages"]["mujoco"]
