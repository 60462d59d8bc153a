"""`cell experiment singulation --resume`: a run killed part-way continues with its missing trials
only, and ends with the trials an uninterrupted run gives; it continues only in the sensing mode
(`--perception` or not) it was started in, and a folder keeps each mode's finished trials."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_an_interrupted_run_resumes_only_in_its_own_sensing_mode(tmp_path: Path) -> None:
    """A folder with an interrupted ground-truth run refuses to continue it as a --perception run
    (and the other way round), naming the mode it was started in; nothing recorded is touched."""
    from cell.app.experiments.singulation import GROUND_TRUTH, PERCEPTION, TrialResult, trial_specs, write_csv

    for was, flags, hint in (
        (GROUND_TRUTH, ["--perception"], "without --perception"),
        (PERCEPTION, [], "with --perception"),
    ):
        out = tmp_path / was
        out.mkdir()
        spec = trial_specs([2], 1, ["baseline"], 0, mode=was)[0]
        partial = out / "trials.partial.csv"
        write_csv([TrialResult(spec.method, spec.size, spec.trial, spec.seed, was, actions=1)], partial)
        recorded = partial.read_text()

        refused = _singulation(out, *flags, "--resume")
        assert refused.returncode == 2
        message = " ".join(refused.stderr.split())
        assert f"interrupted {was} run" in message and hint in message
        not_resumed = _singulation(out, *flags)
        assert not_resumed.returncode == 2
        assert f"--resume {hint}" in " ".join(not_resumed.stderr.split())
        assert partial.read_text() == recorded and not (out / "trials.csv").exists()


@pytest.mark.slow
def test_a_perception_run_adds_its_trials_beside_the_ground_truths(tmp_path: Path) -> None:
    """`--perception` into a folder of ground-truth results: its trials are added, the ground
    truth's are kept as they were, and the summary and the printed table have both modes."""
    import json

    out = tmp_path / "both"
    assert _singulation(out).returncode == 0
    truth = _rows(out / "trials.csv")
    seen = _singulation(out, "--perception")
    assert seen.returncode == 0, seen.stderr
    rows = _rows(out / "trials.csv")
    assert rows[: len(truth)] == truth
    assert [r["mode"] for r in rows] == ["ground_truth"] * 2 + ["perception"] * 2
    assert all(int(r["looks"]) >= 1 for r in rows[2:])
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["modes"]) == ["ground_truth", "perception"]
    assert "ground truth" in seen.stderr and "perception (tray" in seen.stderr  # the printed table
