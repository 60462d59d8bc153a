"""How well would counting by visible part area do? A measured bound, no network involved.

    python3 scripts/area_count_bound.py data/density_eval data/density_eval_unseen ...

count = c × (pixels of visible parts inside the bin floor) / (the part's mean silhouette area),
both areas in units of (the part's size in pixels at the floor)²:

- part pixels: the rendered depth, height above the bin floor over a threshold, after optional
  depth-camera noise (Gaussian blur over 1 px and per-pixel noise), and, for reference, the true
  visible pixels of the scene's parts (`visible_px`: a perfect segmentation);
- the mean silhouette: each part drawn alone in its pose (`silhouette_px`), averaged per type over
  the *other* sets' scenes (no scene uses its own), a property of the geometry and its resting
  poses that a teach-in could get by dropping the part alone in the sim; the seen types, which
  are only in the first set, average over their own scenes there;
- c: one factor, fit so the seen scenes' counts sum to their ground truth.

Prints the relative count error on the seen scenes and on the unseen (held-out) types.
"""

from __future__ import annotations

import collections
import json
import sys
from pathlib import Path

import cv2
import numpy as np

import sim_backend  # noqa: F401  (MUJOCO_GL before mujoco is imported)
from perception.train_density import read_depth_m, scene_view

HELD_OUT = ("m4x12_bolt", "m6_washer")
# (name, depth noise sd m, blur px, height threshold m)
DEPTH_MODES = (
    ("depth, perfect", 0.0, 0.0, 0.0004),
    ("depth, 0.5 mm noise", 0.0005, 0.0, 0.0008),
    ("depth, 1 mm noise, blur", 0.001, 1.0, 0.0012),
)


def scene_rows(data_dirs: list[Path]) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for d in data_dirs:
        manifest = json.loads((d / "manifest.json").read_text())
        unit = float(manifest.get("depth_unit_m", 1e-4))
        for rec in manifest["records"]:
            with np.load(d / f"{rec['stem']}.npz") as z:
                weight, visible_px, sil = z["weight"], z["visible_px"], z["silhouette_px"]
            view = scene_view(rec)
            depth = read_depth_m(d, rec, unit)
            floor = view.region_mask(0.0)
            px2 = rec["part_px_at_floor"] ** 2
            row = {
                "set": d.name,
                "part": rec["part"],
                "gt": float(weight.sum()),
                "silhouette": float(sil[sil > 0].mean()) / px2,
                "true visible pixels": float(visible_px.sum()) / px2,
            }
            for name, sd_m, blur_px, threshold_m in DEPTH_MODES:
                noisy = cv2.GaussianBlur(depth, (0, 0), blur_px) if blur_px else depth.copy()
                if sd_m:
                    noisy += rng.normal(0.0, sd_m, noisy.shape).astype(np.float32)
                row[name] = float(((view.height_above_floor_m(noisy) > threshold_m) & floor).sum()) / px2
            rows.append(row)
    return rows


def count_errors(rows: list[dict], key: str) -> dict:
    """Relative count errors of c × rows[key] / silhouette: c (fit on the seen rows), the seen and
    unseen relative errors per row (signed), and the unseen ones per held-out type. A row holds
    `set`, `part`, `gt`, `silhouette` and the area `key`, both areas in part sizes squared."""
    by_type = collections.defaultdict(list)
    for r in rows:
        by_type[r["part"]].append(r)

    def silhouette(r: dict) -> float:  # from the type's scenes in the other sets
        others = [x["silhouette"] for x in by_type[r["part"]] if x["set"] != r["set"]]
        return float(np.mean(others or [x["silhouette"] for x in by_type[r["part"]]]))

    seen = [r for r in rows if r["part"] not in HELD_OUT]
    unseen = [r for r in rows if r["part"] in HELD_OUT]
    c = sum(r["gt"] for r in seen) / sum(r[key] / silhouette(r) for r in seen)

    def rel(rs: list[dict]) -> np.ndarray:
        return np.array([(c * r[key] / silhouette(r) - r["gt"]) / r["gt"] for r in rs])

    return {
        "c": c,
        "seen": rel(seen),
        "unseen": rel(unseen),
        "per_type": {p: rel(by_type[p]) for p in HELD_OUT},
    }


def main(data_dirs: list[Path]) -> None:
    rows = scene_rows(data_dirs)
    for key in ("true visible pixels", *(m[0] for m in DEPTH_MODES)):
        e = count_errors(rows, key)
        sys.stdout.write(
            f"{key:24s} c {e['c']:.3f}  seen ({len(e['seen'])}) {100 * np.abs(e['seen']).mean():.1f} %"
            f"  unseen ({len(e['unseen'])}) {100 * np.abs(e['unseen']).mean():.1f} %"
            f" (bias {100 * e['unseen'].mean():+.1f} %; "
            + ", ".join(f"{p} {100 * np.abs(v).mean():.1f} %" for p, v in e["per_type"].items())
            + ")\n"
        )


if __name__ == "__main__":
    main([Path(a) for a in sys.argv[1:]])
