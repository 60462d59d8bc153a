"""Per-part count calibration from the depth frame (perception/count_calibration.py,
`cell calibrate density`)."""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import sim_backend  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from cell.base.errors import CheckpointError, PerceptionError
from cell.base.hal import RGBDFrame
from cell.base.parts import load_library
from perception.count_calibration import (
    MIN_SCENES,
    CountFeatures,
    PartCalibration,
    count_features,
    fit_part_calibration,
)
from perception.density_calibration import calibrate
from perception.density_checkpoint import load_checkpoint
from perception.density_data import read_depth_m, read_manifest, scene_view
from perception.density_eval import evaluate
from perception.rough_density import DensityRoughEstimator
from perception.views import ContainerView

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "density.pt"
NUT_EXTENTS_M = (0.009, 0.0078, 0.004)


def test_cover_is_the_covered_share_of_the_floor_and_ignores_a_floor_offset(top_view: ContainerView) -> None:
    view = top_view
    region = view.region_mask()
    depth = view.floor_depth_m()
    covered = region & (np.arange(640)[None, :] < 300)  # parts 5 mm high over the left of the floor
    depth[covered] -= 0.005
    truth = covered.sum() / region.sum()
    f = count_features(depth, view, 100.0, NUT_EXTENTS_M)
    assert f.cover == pytest.approx(truth, abs=0.02) and 0.2 < truth < 0.8
    assert f.fill == pytest.approx(100 * 0.009 * 0.0078 / (0.13 * 0.10))
    assert f.thickness == pytest.approx(5 / 4, abs=0.1)  # 5 mm high, the nut 4 mm thick
    # a floor 4 mm off its calibrated height reads the same (the frame's own floor reference)
    assert count_features(depth - 0.004, view, 100.0, NUT_EXTENTS_M).cover == pytest.approx(f.cover, abs=1e-3)
    assert count_features(view.floor_depth_m(), view, 100.0, NUT_EXTENTS_M).cover == 0.0

    with pytest.raises(PerceptionError, match="valid pixels of the bin floor"):
        count_features(np.zeros_like(depth), view, 100.0, NUT_EXTENTS_M)
    with pytest.raises(PerceptionError, match="aligned depth frame"):
        count_features(depth[:100], view, 100.0, NUT_EXTENTS_M)


def test_fit_recovers_a_known_correction_and_refuses_too_few_scenes() -> None:
    rng = np.random.default_rng(0)
    b = np.array([0.05, -0.12, 0.04, 0.03])
    covers, fills, thicknesses = rng.uniform(0, 1, 30), rng.uniform(0.5, 2, 30), rng.uniform(1, 3, 30)
    feats = [CountFeatures(*map(float, v)) for v in zip(covers, fills, thicknesses, strict=True)]
    pred = rng.uniform(50, 250, 30)
    gt = pred * (1 + np.array([f.vector() for f in feats]) @ b)
    cal = fit_part_calibration("m5_nut", NUT_EXTENTS_M, feats, pred, gt)
    np.testing.assert_allclose(cal.coefficients, b, atol=2e-3)
    assert cal.error_after_loo < 1e-3 < 0.01 < cal.error_before
    assert cal.factor(CountFeatures(0.5, 1.0, 2.0)) == pytest.approx(1 + b @ [1, 0.5, 1, 2], abs=2e-3)
    assert cal.factor(CountFeatures(50.0, 0.0, 0.0)) == 0.5  # far outside: clipped, not negative
    assert PartCalibration.from_meta(json.loads(json.dumps(cal.to_meta()))) == cal

    with pytest.raises(PerceptionError, match="cell calibrate density"):
        n = MIN_SCENES - 1
        fit_part_calibration("m5_nut", NUT_EXTENTS_M, feats[:n], pred[:n], gt[:n])


def test_a_part_edited_since_its_calibration_is_refused() -> None:
    cal = PartCalibration((0.0, 0.0, 0.0, 0.0), NUT_EXTENTS_M, 30, 0.06, 0.02)
    cal.check_part("m5_nut", (0.0078, 0.009, 0.004))  # the same box, other order: fine
    with pytest.raises(PerceptionError, match="cell calibrate density"):
        cal.check_part("m5_nut", (0.0095, 0.0078, 0.004))


@pytest.fixture(scope="module")
def nut_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """MIN_SCENES rendered scenes of 30–60 M5 nuts (one process)."""
    from cell.app.synth.run import generate
    from cell.app.synth.scenes import SynthSettings

    out = tmp_path_factory.mktemp("cal")
    settings = SynthSettings(parts=("m5_nut",), random_fraction=0.0, count_range=(30, 60), settle_s=0.3)
    generate(out, MIN_SCENES, 21, settings, load_library(REPO / "config" / "parts"), workers=1)
    return out


def test_calibrate_command_stores_the_correction_and_eval_applies_it(
    nut_scenes: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    before = hashlib.sha256(MODEL.read_bytes()).hexdigest()
    out = tmp_path / "calibrated.pt"
    cmd = [sys.executable, "-m", "cell", "calibrate", "density", "--model", str(MODEL)]
    cmd += ["--data", str(nut_scenes), "--out", str(out), "--json"]
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr
    printed = json.loads(run.stdout)
    assert list(printed) == ["m5_nut"] and printed["m5_nut"]["scenes"] == MIN_SCENES
    assert hashlib.sha256(MODEL.read_bytes()).hexdigest() == before  # --out: the model is not touched

    base, cal = load_checkpoint(MODEL), load_checkpoint(out)
    for k, v in base.net.state_dict().items():  # the weights are copied as they are
        assert torch.equal(v, cal.net.state_dict()[k])
    correction = cal.part_calibrations["m5_nut"]
    assert correction.data == (f"{nut_scenes}@{read_manifest(nut_scenes)[1]}",)

    raw = evaluate(cal, nut_scenes, calibrated=False)
    result = evaluate(cal, nut_scenes)
    assert result["per_part"]["m5_nut"]["calibrated"] and not raw["per_part"]["m5_nut"]["calibrated"]
    for r0, r in zip(raw["scenes"], result["scenes"], strict=True):
        assert r["count_network"] == pytest.approx(r0["count_pred"], rel=1e-5)
        factor = correction.factor(CountFeatures(r["cover"], r["fill"], r["thickness"]))
        assert r["count_pred"] == pytest.approx(factor * r["count_network"], rel=1e-5)

    def squared_relative_error(rows: list[dict]) -> float:
        return float(np.mean([((r["count_pred"] - r["count_gt"]) / r["count_gt"]) ** 2 for r in rows]))

    noisy = evaluate(cal, nut_scenes, depth_noise_m=0.003)["scenes"]  # the noise reaches the depth only
    clean_network = [r["count_network"] for r in result["scenes"]]
    assert [r["count_network"] for r in noisy] == pytest.approx(clean_network)
    assert any(abs(a["cover"] - b["cover"]) > 1e-3 for a, b in zip(noisy, result["scenes"], strict=True))

    # the fit's own scenes: least squares can only do better than no correction
    assert squared_relative_error(result["scenes"]) < squared_relative_error(raw["scenes"])

    rec = read_manifest(nut_scenes)[0]["records"][0]
    view = scene_view(rec)
    rgb = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(PerceptionError, match="depth frame"):
        cal.predict(rgb, view, rec["size_m"], rec["extents_m"], None, part_name="m5_nut")
    with pytest.raises(PerceptionError, match="cell calibrate density"):
        cal.predict(rgb, view, 0.012, (0.012, 0.0078, 0.004), view.floor_depth_m(), part_name="m5_nut")
    with pytest.raises(PerceptionError, match="cell synth density --parts m6_washer"):
        calibrate(cal, [nut_scenes], parts=["m6_washer"])
    # over several depth noises: each scene read at each, still counted (and left out) as one scene
    mixed = calibrate(cal, [nut_scenes], depth_noise_m=(0.0, 0.003))["m5_nut"]
    assert mixed.scenes == MIN_SCENES and mixed.depth_noise_m == (0.0, 0.003)
    assert mixed.coefficients != correction.coefficients
    bad = subprocess.run([*cmd[:-1], "--depth-noise-m", "0.5"], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and "0–0.01 m" in bad.stderr

    # in the cell: applied to the rough stage's estimate, and a depth frame it cannot read costs
    # the calibration only, not the grasp
    est = DensityRoughEstimator(cal)
    rgb = cv2.cvtColor(cv2.imread(str(nut_scenes / f"{rec['stem']}_rgb.png")), cv2.COLOR_BGR2RGB)
    depth = read_depth_m(nut_scenes, rec, 1e-4)
    kw = {"part_size_m": rec["size_m"], "open_aperture_m": 0.036, "part_extents_m": rec["extents_m"]}
    for depth_m, calibrated in ((depth, True), (np.zeros_like(depth), False)):
        frame = RGBDFrame(color=rgb, depth_m=depth_m, intrinsics=view.intrinsics, timestamp_s=0.0)
        with caplog.at_level(logging.WARNING):
            assert est.propose(frame, view, part_name="m5_nut", **kw)
        assert (est.last_result.calibration_factor != 1.0) == calibrated
    assert "count calibration for m5_nut skipped" in caplog.text


def test_unreadable_calibrations_are_a_checkpoint_error_and_stale_ones_are_skipped(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    payload = torch.load(MODEL, map_location="cpu", weights_only=True)
    payload["meta"]["part_count_calibration"] = {"m5_nut": {"coefficients": [1.0]}}
    bad = tmp_path / "bad.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match="cell calibrate density"):
        load_checkpoint(bad)
    # made by code that read other features: left out with a warning, so it can be made again
    stored = dict(load_checkpoint(MODEL).meta["part_count_calibration"])
    stored["m5_nut"] = {**stored["m5_nut"], "features": ["one", "cover", "fill"], "coefficients": [0.1, 0, 0]}
    payload["meta"]["part_count_calibration"] = stored
    torch.save(payload, bad)
    with caplog.at_level(logging.WARNING):
        model = load_checkpoint(bad)
    assert "m5_nut" not in model.part_calibrations and "m6_nut" in model.part_calibrations
    assert "not applied; make it again with `cell calibrate density`" in caplog.text
