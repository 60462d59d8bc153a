"""Durable records: `cell run --log-dir` killed with SIGKILL mid-run loses at most the cycle in
flight, and `cell run --resume LOGDIR` continues the totals to the planned number of cycles."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from cell.app.runner import read_cycle_log
from cell.base.yaml_files import deep_merge, read_yaml

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
CELL = [sys.executable, "-m", "cell"]  # cell/__main__.py, as the console script runs it
CYCLES = 3


def _small_config(tmp_path: Path) -> Path:
    """config/sim.yaml as one file: a small pile and a short task, so a cycle is quick."""
    top = read_yaml(CONFIG_DIR / "sim.yaml")
    top.pop("include")
    data = deep_merge(read_yaml(CONFIG_DIR / "cell.yaml"), top)
    data["parts_dir"] = str(CONFIG_DIR / "parts")
    data["task"] = {"singulation_budget": 1, "max_rough_grabs": 1, "max_fine_attempts": 1}
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _complete_lines(path: Path) -> int:
    if not path.exists():
        return 0
    return path.read_bytes().count(b"\n")


def test_sigkill_mid_run_then_resume_continues_the_totals(tmp_path: Path) -> None:
    log_dir = tmp_path / "run"
    cmd = [
        *CELL,
        "run",
        "-c",
        str(_small_config(tmp_path)),
        "--cycles",
        str(CYCLES),
        "--seed",
        "2",
        "--bin-count",
        "15",
        "--rough",
        "depth",
        "--unattended",
        "--log-dir",
        str(log_dir),
    ]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    cycles_log = log_dir / "cycles.jsonl"
    try:
        deadline = time.monotonic() + 400
        while _complete_lines(cycles_log) < 1 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
        assert _complete_lines(cycles_log) >= 1, "no cycle recorded in time"
        time.sleep(1.0)  # well into the next cycle
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    done = read_cycle_log(cycles_log)
    assert 1 <= len(done) < CYCLES and [r.cycle for r in done] == list(range(len(done)))
    # The worst a kill can do: a line cut short in the middle of its write.
    with cycles_log.open("a", encoding="utf-8") as fh:
        fh.write(f'{{"type":"cycle","cycle":{len(done)},"outc')

    resumed = subprocess.run(
        [*CELL, "run", "--resume", str(log_dir), "--json", "--unattended"],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads(resumed.stdout.strip().splitlines()[-1])
    records = read_cycle_log(cycles_log)
    assert [r.cycle for r in records] == list(range(CYCLES)), "every planned cycle once, in order"
    assert [c["cycle"] for c in summary["cycles"]] == list(range(CYCLES))
    assert summary["cycles"][: len(done)] == [
        {k: v for k, v in json.loads(line).items() if k != "type"}
        for line in cycles_log.read_text().splitlines()[: len(done)]
    ]
    successes = sum(r.outcome == "success" for r in records)
    assert summary["success_rate"] == pytest.approx(successes / CYCLES)
    assert all(json.loads(line) for line in cycles_log.read_text().splitlines()), "no glued or cut lines"
