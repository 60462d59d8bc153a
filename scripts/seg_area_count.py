"""A part-pixel segmentation U-Net from RGB trained for the visible area, and its count
c × predicted area / the part's mean silhouette (as scripts/area_count_bound.py). A research
script behind docs/density.md, *Counting by visible area*; nothing in the cell uses it.

    python3 scripts/seg_area_count.py OUT.pt MINUTES LR T AREA_WEIGHT
    # e.g. the 20 px run of docs/density.md:
    python3 scripts/seg_area_count.py runs/segT20.pt 52 1e-3 20 1
    # continue a run from its saved weights: INIT=runs/segT20.pt python3 scripts/seg_area_count.py ...

Labels: the fraction of each network pixel covered by a part (height > 0.4 mm above the bin
floor, inside the floor, at full resolution, downscaled with INTER_AREA as the image is), from
the depth every training scene has. Loss: binary cross-entropy on them plus AREA_WEIGHT × each
crop's squared relative area error ((Σp − Σy) / (Σy + 2.5 T²))². T: the part's length in network
pixels. Starts from the committed density weights (models/density.pt); saves an EMA of the
weights, then evaluates on data/density_eval and the four data/density_eval_unseen* sets (c fit
on the seen scenes) and writes OUT.pt.rows.json (per scene: GT count, areas, silhouette).
Reuses perception.train_density's crops with its depth jitter and height scaling switched off.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from area_count_bound import count_errors  # scripts/, beside this one

import sim_backend  # noqa: F401  (MUJOCO_GL before mujoco is imported)
from perception import train_density as td
from perception.density import (
    ROI_MARGIN_PX,
    DensityUNet,
    container_roi,
    grow_into,
    load_checkpoint,
    network_input,
    part_px_at_floor,
    resize_to_scale,
    shape_features,
)

log = logging.getLogger("seg_area_count")
THRESH_M = 0.0004
EVAL_SETS = (
    "density_eval",
    "density_eval_unseen",
    "density_eval_unseen2",
    "density_eval_unseen3",
    "density_eval_unseen4",
)


def load_scenes(t_px: float) -> list[td.Scene]:
    """The training split of data/density_train, each with its coverage label as its height plane."""
    td._jitter_height = lambda h, rng, mm: h  # labels: clean
    td.height_feature = lambda h, size_m: np.asarray(h, np.float32)  # carry the coverage fraction
    data = Path("data/density_train")
    manifest, _ = td.read_manifest(data)
    scenes = []
    for r in manifest["records"][:-160][: int(os.environ.get("N", "100000"))]:
        s = td.load_scene(data, r, target_part_px=t_px, depth=True)
        view = td.scene_view(r)  # part pixels over the bin floor only, as the bound counts them
        u0, v0, u1, v1 = container_roi(view, int(math.ceil(td.TRAIN_MARGIN_PX / s.scale)))
        floor = view.region_mask(0.0)[v0:v1, u0:u1]
        label = ((s.source_height_m > THRESH_M) & floor).astype(np.float32)
        scenes.append(dataclasses.replace(s, source_height_m=label, height=None))
    return scenes


def train(scenes: list[td.Scene], minutes: float, lr: float, t_px: float, area_w: float) -> DensityUNet:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = DensityUNet(shape_inputs=2)
    grow_into(net, load_checkpoint("models/density.pt").net)
    if os.environ.get("INIT"):  # continue a run of this script from its saved (EMA) weights
        net.load_state_dict(torch.load(os.environ["INIT"]))
    ema = copy.deepcopy(net)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    bce = torch.nn.BCEWithLogitsLoss()
    k_px2 = 2.5 * t_px * t_px  # about five parts' area: near-empty crops do not dominate the area term
    t0 = time.perf_counter()
    step, losses = 0, []
    while (frac := (time.perf_counter() - t0) / 60 / minutes) < 1:
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, (step + 1) / 100) * 0.5 * (1 + math.cos(math.pi * frac))
        xs, ys, fs = [], [], []
        for i in rng.integers(0, len(scenes), 8):
            img, _, cover = td.sample_crop(scenes[i], 96, rng, t_px)
            xs.append(network_input(img))
            ys.append(np.clip(cover, 0.0, 1.0))
            fs.append(scenes[i].shape)
        x, y = torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))[:, None]
        net.train()
        logits = net(x, torch.from_numpy(np.stack(fs)))
        a_pred, a_gt = torch.sigmoid(logits).sum(dim=(1, 2, 3)), y.sum(dim=(1, 2, 3))
        area = torch.mean(((a_pred - a_gt) / (a_gt + k_px2)) ** 2)
        loss = bce(logits, y) + area_w * area
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for pe, pn in zip(ema.state_dict().values(), net.state_dict().values(), strict=True):
                if pe.dtype.is_floating_point:
                    pe.mul_(0.995).add_(pn, alpha=0.005)
                else:
                    pe.copy_(pn)
        losses.append((loss.item(), area.item()))
        step += 1
        if step % 500 == 0:
            mean_loss, mean_area = np.mean(losses[-500:], 0)
            log.info("step %d loss %.4f area %.4f (%.0f %%)", step, mean_loss, mean_area, 100 * frac)
    log.info("%d steps", step)
    return ema


def evaluate(net: DensityUNet, t_px: float) -> list[dict]:
    """Per evaluation scene: GT count, mean silhouette and predicted (hard, soft) area, all in
    part sizes squared."""
    net.eval()
    rows = []
    for sname in EVAL_SETS:
        d = Path("data") / sname
        for rec in json.loads((d / "manifest.json").read_text())["records"]:
            rgb = cv2.cvtColor(cv2.imread(str(d / f"{rec['stem']}_rgb.png")), cv2.COLOR_BGR2RGB)
            view = td.scene_view(rec)
            scale = t_px / part_px_at_floor(rec["size_m"], view)
            u0, v0, u1, v1 = container_roi(view, int(math.ceil(ROI_MARGIN_PX / scale)))
            img = resize_to_scale(np.ascontiguousarray(rgb[v0:v1, u0:u1]), scale)
            h, w = img.shape[:2]
            x = torch.nn.functional.pad(
                torch.from_numpy(network_input(img))[None], (0, (-w) % 8, 0, (-h) % 8), mode="replicate"
            )
            with torch.no_grad():
                shape = torch.from_numpy(shape_features(rec["extents_m"]))[None]
                p = torch.sigmoid(net(x, shape))[0, 0, :h, :w].numpy()
            floor = view.region_mask(0.0)[v0:v1, u0:u1].astype(np.uint8)
            floor = cv2.resize(floor, (w, h), interpolation=cv2.INTER_NEAREST) > 0
            with np.load(d / f"{rec['stem']}.npz") as z:
                gt, sil = float(z["weight"].sum()), z["silhouette_px"]
            rows.append(
                {
                    "set": sname,
                    "stem": rec["stem"],
                    "part": rec["part"],
                    "gt": gt,
                    "silhouette": float(sil[sil > 0].mean()) / rec["part_px_at_floor"] ** 2,
                    "hard": float(((p > 0.5) & floor).sum()) / t_px**2,
                    "soft": float((p * floor).sum()) / t_px**2,
                }
            )
    return rows


def report(rows: list[dict]) -> None:
    for key in ("hard", "soft"):
        e = count_errors(rows, key)
        un = np.abs(e["unseen"])
        boot = np.random.default_rng(0).choice(un, (2000, len(un))).mean(1)
        per = ", ".join(f"{p} {100 * np.abs(v).mean():.1f} %" for p, v in e["per_type"].items())
        sys.stdout.write(
            f"{key}: c {e['c']:.3f}  seen ({len(e['seen'])}) {100 * np.abs(e['seen']).mean():.1f} %"
            f"  unseen ({len(un)}) {100 * un.mean():.1f} %"
            f" ({100 * np.percentile(boot, 2.5):.1f}-{100 * np.percentile(boot, 97.5):.1f})"
            f"  bias {100 * e['unseen'].mean():+.1f} %  ({per})\n"
        )


def main(argv: list[str]) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    out, minutes, lr, t_px, area_w = argv[0], float(argv[1]), float(argv[2]), float(argv[3]), float(argv[4])
    scenes = load_scenes(t_px)
    log.info("loaded %d training scenes", len(scenes))
    net = train(scenes, minutes, lr, t_px, area_w)
    torch.save(net.state_dict(), out)
    rows = evaluate(net, t_px)
    Path(out + ".rows.json").write_text(json.dumps(rows))
    report(rows)


if __name__ == "__main__":
    main(sys.argv[1:])
