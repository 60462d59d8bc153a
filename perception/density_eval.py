"""Evaluation of a density model on rendered scenes: per-scene rows and their summaries (Table I).

`evaluate` runs every scene of a folder through `DensityModel.predict` exactly as the cell does at
run time and compares its density and count with the scene's ground truth; `evaluate_scenes` is
the quicker check training runs on its validation split at the network's scale. `summarise`
turns rows into the count and density figures, with a bootstrap interval on the relative count
error because a few dozen scenes leave it uncertain. `write_overlay` draws the Fig. 6-style
image | GT | prediction figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from perception.count_calibration import count_features
from perception.density import (
    DENSITY_SCALE,
    NET_SIGMA_PER_SIZE,
    DensityModel,
    container_mask,
    splat_gaussians,
)
from perception.density_data import (
    Scene,
    inside_mask,
    read_counted_dots,
    read_depth_m,
    read_manifest,
    scene_view,
)


def evaluate_scenes(model: DensityModel, scenes: list[Scene]) -> list[dict[str, Any]]:
    """Per scene: GT and predicted count, density MSE (× `DENSITY_SCALE`, network resolution)."""
    out = []
    for s in scenes:
        pred = model.predict_net(s.image, s.shape, s.height) * s.mask
        inside = inside_mask(s.dots, s.mask)
        gt = splat_gaussians(
            s.dots[inside], s.image.shape[:2], NET_SIGMA_PER_SIZE * model.target_part_px, s.weights[inside]
        )
        out.append(
            {
                "stem": s.stem,
                "part": s.part,
                "count_gt": float(s.weights[inside].sum()),
                "count_pred": float(pred.sum()),
                "mse": float(np.mean(((pred - gt) * DENSITY_SCALE)[s.mask] ** 2)),
            }
        )
    return out


BOOTSTRAP_RESAMPLES = 2000


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Count and density figures over scenes, with a 95 % bootstrap interval on the relative count
    error (the scenes resampled, a fixed seed): on a few dozen scenes it is wide.
    `relative_count_error_network`: the same error of the network's counts before any per-part
    count calibration (equal to the other where no part is calibrated)."""
    gt = np.array([r["count_gt"] for r in rows], float)
    pred = np.array([r["count_pred"] for r in rows], float)
    err = pred - gt
    rel = np.abs(err) / np.maximum(gt, 1.0)
    resampled = np.random.default_rng(0).choice(rel, (BOOTSTRAP_RESAMPLES, len(rel))).mean(axis=1)
    network = np.array([r.get("count_network", r["count_pred"]) for r in rows], float)
    return {
        "scenes": len(rows),
        "relative_count_error_network": float(np.mean(np.abs(network - gt) / np.maximum(gt, 1.0))),
        "density_mse": float(np.mean([r["mse"] for r in rows])),
        "count_mae": float(np.mean(np.abs(err))),
        "count_bias": float(np.mean(err)),
        "relative_count_error": float(np.mean(rel)),
        "relative_count_error_ci95": [float(v) for v in np.percentile(resampled, [2.5, 97.5])],
        "mean_count_gt": float(np.mean(gt)),
    }


def evaluate(
    model: DensityModel,
    data_dir: Path,
    *,
    held_out: tuple[str, ...] = (),
    figure_path: Path | None = None,
    depth_noise_m: float = 0.0,
    calibrated: bool = True,
) -> dict[str, Any]:
    """Table I on held-out scenes: per part type density MSE, count MAE and relative count error,
    and the per-scene rows they summarise (`scenes`).

    Each scene goes through `DensityModel.predict` exactly as at run time (full frame, bin ROI,
    size-normalised by the scene's part size, the part's count calibration where the model holds
    one, unless not `calibrated`). Each row also holds the network's count before the calibration
    (`count_network`) and the calibration's inputs for the frame (`cover`, `fill`, `thickness`).
    `depth_noise_m`: Gaussian noise (σ, metres, seeded) added to each valid depth pixel, to see how
    the calibration stands a real camera's depth.
    """
    manifest, digest = read_manifest(data_dir)
    depth_unit_m = float(manifest.get("depth_unit_m", 1e-4))
    seen = set(model.meta.get("parts", []))
    rng = np.random.default_rng(0)
    rows = []
    examples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for rec in manifest["records"]:
        row, example = _evaluate_scene(
            model, data_dir, rec, depth_unit_m, rng, depth_noise_m, calibrated, rec["part"] not in examples
        )
        rows.append(row)
        if example is not None:
            examples[rec["part"]] = example
    calibrated_parts = set(model.part_calibrations) if calibrated else set()
    per_part: dict[str, Any] = {}
    for part in sorted({r["part"] for r in rows}):
        s = summarise([r for r in rows if r["part"] == part])
        s["seen_in_training"] = part in seen
        s["held_out"] = part in held_out
        s["calibrated"] = part in calibrated_parts
        per_part[part] = s
    unseen = [r for r in rows if r["part"] not in seen]
    seen_rows = [r for r in rows if r["part"] in seen]
    result: dict[str, Any] = {
        "data": str(data_dir),
        "data_manifest_sha256_16": digest,
        "density_scale": DENSITY_SCALE,
        "depth_noise_m": depth_noise_m,
        "calibrated_parts": sorted(calibrated_parts),
        "per_part": per_part,
        "seen": summarise(seen_rows) if seen_rows else None,
        "unseen": summarise(unseen) if unseen else None,
        "unseen_parts": sorted({r["part"] for r in unseen}),
        "scenes": rows,  # per scene: GT, predicted and network counts, calibration inputs, MSE
    }
    if figure_path is not None:
        write_overlay(examples, figure_path)
        result["figure"] = str(figure_path)
    return result


def _evaluate_scene(
    model: DensityModel,
    data_dir: Path,
    rec: dict[str, Any],
    depth_unit_m: float,
    rng: np.random.Generator,
    depth_noise_m: float,
    calibrated: bool,
    want_example: bool,
) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """One scene's row of `evaluate`, and (if `want_example`) its (image, GT, predicted) frame
    densities for the overlay figure."""
    rgb = cv2.cvtColor(cv2.imread(str(data_dir / f"{rec['stem']}_rgb.png")), cv2.COLOR_BGR2RGB)
    dots, weights = read_counted_dots(data_dir, rec)
    view = scene_view(rec)
    depth_m = read_depth_m(data_dir, rec, depth_unit_m)
    if depth_noise_m > 0:
        noise = rng.normal(0.0, depth_noise_m, depth_m.shape).astype(np.float32)
        depth_m = np.where(depth_m > 0, depth_m + noise, 0.0).astype(np.float32)
    res = model.predict(
        rgb, view, rec["size_m"], rec["extents_m"], depth_m, part_name=rec["part"] if calibrated else None
    )
    features = res.count_features
    if features is None:  # not calibrated: what a calibration would read, for `cell calibrate`
        features = count_features(depth_m, view, res.network_count, rec["extents_m"])
    u0, v0, u1, v1 = res.roi
    h, w = res.density.shape
    sx, sy = w / (u1 - u0), h / (v1 - v0)
    dn = np.stack([(dots[:, 0] - u0 + 0.5) * sx - 0.5, (dots[:, 1] - v0 + 0.5) * sy - 0.5], 1)
    mask = container_mask(view, res.roi, (h, w))
    inside = inside_mask(dn, mask)
    dots, weights = dots[inside], weights[inside]
    gt = splat_gaussians(dn[inside], (h, w), NET_SIGMA_PER_SIZE * model.target_part_px, weights) * mask
    row = {
        "stem": rec["stem"],
        "part": rec["part"],
        "count_gt": float(weights.sum()),
        "count_pred": res.count,
        "count_network": res.network_count,
        "cover": features.cover,
        "fill": features.fill,
        "thickness": features.thickness,
        "mse": float(np.mean(((res.density - gt) * DENSITY_SCALE)[mask] ** 2)),
    }
    if not want_example:
        return row, None
    full_gt = splat_gaussians(dots, rgb.shape[:2], NET_SIGMA_PER_SIZE * rec["part_px_at_floor"], weights)
    return row, (rgb, full_gt, res.frame_density(rgb.shape[:2]))


def write_overlay(examples: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], path: Path) -> None:
    """Fig. 6-style PNG: one row per part type, image | GT density | predicted density."""
    rows = []
    for part, (rgb, gt, pred) in sorted(examples.items()):
        vmax = max(float(gt.max()), 1e-6)

        def heat(d: np.ndarray, vmax: float = vmax) -> np.ndarray:
            u8 = np.clip(d / vmax * 255.0, 0, 255).astype(np.uint8)
            return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)

        row = np.hstack([rgb, heat(gt), heat(pred)])
        row = cv2.resize(row, (row.shape[1] // 2, row.shape[0] // 2), interpolation=cv2.INTER_AREA)
        label = f"{part}: GT {gt.sum():.0f}  pred {pred.sum():.1f}"
        # White on a black box: an outline drawn at a second thickness advances glyphs differently
        # (OpenCV adds the thickness to each glyph's advance), which made the label look doubled.
        (w, h), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.rectangle(row, (2, 2), (10 + w, 10 + h + base), (0, 0, 0), -1)
        cv2.putText(row, label, (6, 6 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
