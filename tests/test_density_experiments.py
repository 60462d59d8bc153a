"""The density model's experiments in the sim cell, on tiny piles: `cell eval density-piles` (the
model's count on the cell's own bin piles against the ground truth) and the rough grabs behind
`cell eval density-grabs`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "sim.yaml"
MODEL = REPO / "models" / "density.pt"


def test_density_piles_counts_a_small_pile_against_the_truth():
    import cell.app.commands.density  # noqa: F401
    from cell.app.cli import app

    count = 12
    args = ["eval", "density-piles", "--part", "m5_nut", "--count", str(count), "--piles", "1"]
    args += ["--seed", "0", "--model", str(MODEL), "--config", str(CONFIG), "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    (row,) = out["rows"]
    # Every part of a small pile lies in the bin, and nearly all of each is in view: the truth
    # counts them (visible fraction of each silhouette), so it is close to the parts dropped.
    assert row["in_bin"] == count
    assert 0.8 * count <= row["gt"] <= count + 1e-6
    # The model counts the pile from the bin camera's frame: a count near the truth, not zero.
    assert 0.5 * row["gt"] < row["network"] < 1.5 * row["gt"]
    assert row["factor"] is None or row["calibrated"] == pytest.approx(
        row["network"] * row["factor"], rel=1e-4
    )
    assert out["network_error"] == abs(row["network"] - row["gt"]) / row["gt"]
    assert out["calibrated_error"] == abs(row["calibrated"] - row["gt"]) / row["gt"]


def test_rough_grabs_hold_parts_counted_from_the_truth():
    from cell.app.experiments.density_grabs import run_rough_grabs

    seen: list[dict] = []
    result = run_rough_grabs(
        CONFIG, MODEL, part="m5_nut", count=20, piles=1, per_pile=2, seed=0, on_grab=seen.append
    )
    assert result["grabs"] == len(seen) == len(result["records"]) <= 2
    assert [r["rank"] for r in seen] == list(range(len(seen)))
    assert all(r["pile"] == 0 and 0 <= r["held"] <= 20 for r in seen)
    assert sum(result["histogram"].values()) == result["grabs"]
    assert result["mean_held"] == sum(r["held"] for r in seen) / len(seen)
    assert result["mean_held"] > 0  # a rough grab at the estimator's best candidates picks parts up
