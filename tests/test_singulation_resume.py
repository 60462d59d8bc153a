"""`cell experiment singulation --resume`: a run killed part-way continues with its missing trials
only, and ends with the trials an uninterrupted run gives."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ARGS = ["--sizes", "2", "--trials", "1", "--methods", "baseline,outsweep", "--jobs", "1", "--seed", "0"]


def _singulation(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "cell", "experiment", "singulation", "--out", str(out), *ARGS, *extra]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_resume_runs_only_the_missing_trials(tmp_path: Path) -> None:
    whole = tmp_path / "whole"
    assert _singulation(whole).returncode == 0
    full = _rows(whole / "trials.csv")
    assert len(full) == 2

    # A run killed after its first trial: one complete row, and one cut short mid-line.
    killed = tmp_path / "killed"
    killed.mkdir()
    lines = (whole / "trials.csv").read_text().splitlines(keepends=True)
    (killed / "trials.partial.csv").write_text(lines[0] + lines[1] + lines[2][: len(lines[2]) // 2])

    refused = _singulation(killed)
    assert refused.returncode == 2 and "--resume" in refused.stderr  # nothing already done is lost

    resumed = _singulation(killed, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    after = _rows(killed / "trials.csv")
    assert after[0] == full[0]  # the recorded trial is read back, not run again (its wall_s too)
    strip = [{k: v for k, v in row.items() if k != "wall_s"} for row in after]
    assert strip == [{k: v for k, v in row.items() if k != "wall_s"} for row in full]
    assert not (killed / "trials.partial.csv").exists()
