"""`cell experiment faults --out DIR --resume`: a matrix killed part-way continues with its missing
runs only, and ends with the runs an uninterrupted matrix gives."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ARGS = ["--fault", "slip", "--fault", "camera_timeout", "--no-baseline", "--jobs", "1", "--bin-count", "20"]


def _faults(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "cell", "experiment", "faults", "--out", str(out), *ARGS, *extra]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def _runs(out: Path) -> list[dict]:
    return json.loads((out / "faults.json").read_text())["runs"]


def test_resume_runs_only_the_missing_fault_runs(tmp_path: Path) -> None:
    whole = tmp_path / "whole"
    assert _faults(whole).returncode == 0
    full = _runs(whole)
    assert [r["fault"] for r in full] == ["slip", "camera_timeout"]
    assert not (whole / "runs.partial.jsonl").exists()

    # A matrix killed after its first run: one complete line, and one cut short.
    killed = tmp_path / "killed"
    killed.mkdir()
    first = json.dumps(full[0])
    (killed / "runs.partial.jsonl").write_text(first + "\n" + first[: len(first) // 2])

    refused = _faults(killed)
    assert refused.returncode == 2 and "--resume" in refused.stderr  # nothing already done is lost

    resumed = _faults(killed, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    after = _runs(killed)
    assert after[0] == full[0]  # read back, not run again (its wall_s too)
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in after] == [
        {k: v for k, v in r.items() if k != "wall_s"} for r in full
    ]
