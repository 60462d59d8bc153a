"""Count calibration of a density model: the global factor fit at the end of training, and the
per-part calibrations fit on a part's rendered scenes (`cell calibrate density`).

The network's counts carry a global scale error even on data like its training data, which one
factor fit on the validation split removes (`fit_count_calibration`). What is left differs by
part type and by how the parts lie (cover, fill, pile thickness), so `calibrate` evaluates each
part's scenes without any calibration and fits a `PartCalibration` on the network's counts
against the true ones (`perception.count_calibration.fit_part_calibration`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cell.base.errors import PerceptionError
from perception.count_calibration import CountFeatures, PartCalibration, fit_part_calibration
from perception.density import RANDOM_SHAPE, DensityModel
from perception.density_data import read_manifest
from perception.density_eval import evaluate


def fit_count_calibration(rows: list[dict[str, Any]]) -> float:
    """The factor that makes the predicted counts of these scenes sum to their true counts.

    Fit on the validation split (training part types and random shapes, scenes no gradient step
    saw): the trained network's counts come out low even on data like its training data, a global
    scale error that one factor removes. Clipped to 0.5–2 so a broken run cannot hide behind it.
    """
    gt = sum(r["count_gt"] for r in rows)
    pred = sum(r["count_pred"] for r in rows)
    if pred <= 0:
        return 1.0
    return float(np.clip(gt / pred, 0.5, 2.0))


def calibrate(
    model: DensityModel,
    data_dirs: Sequence[Path],
    *,
    parts: Sequence[str] = (),
    depth_noise_m: Sequence[float] = (0.0,),
) -> dict[str, PartCalibration]:
    """Fit the count calibration of each library part in `data_dirs` (or of `parts` only) on its
    scenes there: the network's counts without any calibration against the scenes' GT counts.
    Each scene is read once per `depth_noise_m` level (Gaussian σ added to its depth, metres).

    Raises:
        PerceptionError: no scenes of a requested part, or too few (`MIN_SCENES`) of one.
    """
    rows: list[dict[str, Any]] = []
    sources: dict[str, list[str]] = {}
    extents: dict[str, list[float]] = {}
    for d in data_dirs:
        manifest, digest = read_manifest(d)
        for rec in manifest["records"]:
            extents.setdefault(rec["part"], rec["extents_m"])
        for noise_m in depth_noise_m:
            for r in evaluate(model, d, depth_noise_m=noise_m, calibrated=False)["scenes"]:
                rows.append({**r, "scene_id": f"{d}/{r['stem']}"})
                if f"{d}@{digest}" not in sources.setdefault(r["part"], []):
                    sources[r["part"]].append(f"{d}@{digest}")
    found = sorted({r["part"] for r in rows} - {RANDOM_SHAPE})
    wanted = list(parts) or found
    missing = [p for p in wanted if p not in found]
    if missing:
        raise PerceptionError(
            f"no scenes of {', '.join(missing)} in {', '.join(map(str, data_dirs))};"
            f" render them with `cell synth density --parts {','.join(missing)} --random-shapes 0 ...`"
        )
    out = {}
    for part in wanted:
        mine = [r for r in rows if r["part"] == part]
        out[part] = fit_part_calibration(
            part,
            extents[part],
            [CountFeatures(r["cover"], r["fill"], r["thickness"]) for r in mine],
            [r["count_network"] for r in mine],
            [r["count_gt"] for r in mine],
            data=sources[part],
            depth_noise_m=depth_noise_m,
            scene_ids=[r["scene_id"] for r in mine],
        )
    return out
