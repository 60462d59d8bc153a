"""Training and evaluation of the density U-Net on scenes from `sim_backend.synth_density`.

Each scene's bin region is cropped once at full resolution. Every step cuts crops from it with a
random affine (any rotation, scale 0.8–1.25, flips), downscales them until the part is
`TARGET_PART_PX` long exactly as a run-time frame is downscaled, then adds colour jitter, gamma,
blur and Gaussian noise (paper §III-B); a depth model's height plane is warped with the same
affine and gets depth-camera noise (`_jitter_height`); the GT density is re-splatted from the transformed dots
with σ scaled alike, so the count is exact under every augmentation.

Loss: eq. 2's per-pixel MSE on `DENSITY_SCALE` × density, plus `COUNT_WEIGHT` × the squared
relative count error of each crop (counts are what the rough stage uses). The saved weights are
an exponential moving average of the trained ones.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from cell.base.errors import PerceptionError
from cell.base.hal import Intrinsics
from perception.count_calibration import CountFeatures, PartCalibration, count_features, fit_part_calibration
from perception.density import (
    DENSITY_SCALE,
    NET_SIGMA_PER_SIZE,
    RANDOM_SHAPE,
    SHAPE_FEATURES,
    TARGET_PART_PX,
    DensityModel,
    DensityUNet,
    container_mask,
    container_roi,
    grow_into,
    height_feature,
    load_checkpoint,
    network_input,
    part_px_at_floor,
    resize_to_scale,
    save_checkpoint,
    shape_features,
    splat_gaussians,
)
from perception.views import ContainerView

log = logging.getLogger(__name__)

COUNT_WEIGHT = 1.0
TRAIN_MARGIN_PX = 40
BACKGROUND_CROP_FRACTION = 0.3
MAX_ZOOM = 1.25
"""Training crops are zoomed by up to this factor either way by default (the committed model's first
two steps; its last used `--max-zoom 1.1`, docs/density.md *Zoom augmentation*)."""
SYNTH_COMMAND = "cell synth density --out DIR --scenes N --seed S"


@dataclass
class Scene:
    """One scene: its bin region at full resolution (for augmented crops) and at the network's scale.

    Crops are warped from `source` and then downscaled with `resize_to_scale`, exactly as a frame is
    at run time: warping the already downscaled image instead blurs it (bilinear resampling), and
    a network trained on those soft crops over-counted the sharp frames it sees at run time by 28 %.
    """

    stem: str
    part: str
    source: np.ndarray
    source_dots: np.ndarray
    source_bin_box: tuple[float, float, float, float]
    scale: float
    image: np.ndarray
    dots: np.ndarray
    weights: np.ndarray
    mask: np.ndarray
    shape: np.ndarray
    size_m: float
    source_height_m: np.ndarray | None = None
    """Height above the bin floor (metres) over `source`; None unless loaded with depth."""
    height: np.ndarray | None = None
    """`height_feature` at the network's scale, the plane `image` goes with."""

    @property
    def count(self) -> float:
        """How many parts count in the scene (the sum of their weights)."""
        return float(self.weights.sum())


def scene_view(record: dict[str, Any]) -> ContainerView:
    """The bin as the scene's camera saw it (from its manifest record)."""
    i = record["intrinsics"]
    return ContainerView(
        intrinsics=Intrinsics(i["width"], i["height"], i["fx"], i["fy"], i["cx"], i["cy"]),
        t_base_cam=np.array(record["t_base_cam"]),
        floor_center_m=tuple(record["floor_center_m"]),
        inner_size_m=tuple(record["bin_inner_size_m"]),
        wall_height_m=record["bin_wall_height_m"],
    )


def read_manifest(data_dir: Path) -> tuple[dict[str, Any], str]:
    path = data_dir / "manifest.json"
    if not path.is_file():
        raise PerceptionError(f"{path}: no manifest; render the scenes first with `{SYNTH_COMMAND}`")
    raw = path.read_bytes()
    return json.loads(raw), hashlib.sha256(raw).hexdigest()[:16]


def load_scene(
    data_dir: Path,
    record: dict[str, Any],
    margin_px: int = TRAIN_MARGIN_PX,
    target_part_px: float = TARGET_PART_PX,
    depth: bool = False,
    depth_unit_m: float = 1e-4,
) -> Scene:
    """Crop a scene around its bin (plus `margin_px` network pixels), at full and at network scale;
    with `depth`, its heights above the bin floor too (from `_depth.png`, `depth_unit_m` a count)."""
    rgb = cv2.cvtColor(cv2.imread(str(data_dir / f"{record['stem']}_rgb.png")), cv2.COLOR_BGR2RGB)
    dots, weights = read_counted_dots(data_dir, record)
    view = scene_view(record)
    scale = target_part_px / part_px_at_floor(record["size_m"], view)
    u0, v0, u1, v1 = container_roi(view, int(math.ceil(margin_px / scale)))
    source = np.ascontiguousarray(rgb[v0:v1, u0:u1])
    source_dots = dots - np.array([u0, v0], float)
    image = resize_to_scale(source, scale)
    sx, sy = image.shape[1] / (u1 - u0), image.shape[0] / (v1 - v0)
    dots_net = np.stack([(source_dots[:, 0] + 0.5) * sx - 0.5, (source_dots[:, 1] + 0.5) * sy - 0.5], 1)
    bu0, bv0, bu1, bv1 = container_roi(view, 0)
    box = (float(bu0 - u0), float(bv0 - v0), float(bu1 - u0), float(bv1 - v0))
    mask = container_mask(view, (u0, v0, u1, v1), image.shape[:2])
    source_height = height = None
    if depth:
        heights_m = view.height_above_floor_m(read_depth_m(data_dir, record, depth_unit_m))
        source_height = np.ascontiguousarray(heights_m[v0:v1, u0:u1])
        height = height_feature(
            cv2.resize(source_height, image.shape[1::-1], interpolation=cv2.INTER_AREA), record["size_m"]
        )
    return Scene(
        record["stem"],
        record["part"],
        source,
        source_dots,
        box,
        scale,
        image,
        dots_net,
        weights,
        mask,
        shape_features(record["extents_m"]),
        float(record["size_m"]),
        source_height,
        height,
    )


def read_depth_m(data_dir: Path, record: dict[str, Any], depth_unit_m: float) -> np.ndarray:
    """A scene's depth frame in metres (0 = invalid) from its `_depth.png` (`depth_unit_m` a count)."""
    path = data_dir / f"{record['stem']}_depth.png"
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise PerceptionError(f"{path}: missing or unreadable; render the scenes with `{SYNTH_COMMAND}`")
    return raw.astype(np.float32) * np.float32(depth_unit_m)


def read_counted_dots(data_dir: Path, record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(N×2 pixel centres, N weights) of the parts that count in a scene (weight > 0).

    Scenes rendered before the weights existed (no `weight` array) count each visible part as 1.
    """
    with np.load(data_dir / f"{record['stem']}.npz") as z:
        visible = z["visible"]
        dots = z["dots_uv"][visible].astype(np.float64).reshape(-1, 2)
        weights = z["weight"][visible].astype(np.float64) if "weight" in z.files else np.ones(len(dots))
    return dots, weights


def _inside(dots: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """bool per dot (N×2, pixel coordinates): does it fall on a true pixel of `mask`."""
    h, w = mask.shape
    u = np.round(dots[:, 0]).astype(int)
    v = np.round(dots[:, 1]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    keep = np.zeros(len(dots), bool)
    keep[ok] = mask[v[ok], u[ok]]
    return keep


def _jitter_colour(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = img.astype(np.float32) / 255.0
    if rng.random() < 0.3:
        x = x[..., rng.permutation(3)]
    x = x * rng.uniform(0.75, 1.25, 3) + rng.uniform(-0.08, 0.08)
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.7, 1.3) + mean
    x = np.clip(x, 0.0, 1.0) ** rng.uniform(0.7, 1.4)
    if rng.random() < 0.2:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.0))
    x = x + rng.normal(0.0, rng.uniform(0.0, 0.03), x.shape)
    return np.clip(x * 255.0, 0, 255).astype(np.uint8)


def _jitter_height(height_m: np.ndarray, rng: np.random.Generator, mm_per_px: float) -> np.ndarray:
    """Depth-camera faults on a height map (metres) at the network's scale, `mm_per_px` mm a pixel:
    a smoothed surface (a stereo camera's depth is coarser than its colour), per-pixel noise up to
    1.5 mm, and dropouts (invalid depth reads as the floor, 0) in blobs on up to 15 % of the pixels,
    as on shiny edges."""
    h = height_m
    if rng.random() < 0.7:
        h = cv2.GaussianBlur(h, (0, 0), rng.uniform(0.3, 1.5) / max(mm_per_px, 1e-3))
    h = h + rng.normal(0.0, rng.uniform(0.0, 1.5e-3), h.shape).astype(np.float32)
    if rng.random() < 0.5:
        blobs = cv2.resize(
            rng.random((h.shape[0] // 4 + 1, h.shape[1] // 4 + 1)).astype(np.float32), h.shape[1::-1]
        )
        h = np.where(blobs < rng.uniform(0.0, 0.15), 0.0, h)
    return h.astype(np.float32)


def sample_crop(
    scene: Scene,
    crop_px: int,
    rng: np.random.Generator,
    target_part_px: float = TARGET_PART_PX,
    max_zoom: float = MAX_ZOOM,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """One augmented crop: (uint8 crop×crop×3, float32 crop×crop scaled density, and for a scene
    loaded with depth float32 crop×crop `height_feature`, else None).

    The rotation, zoom (log-uniform in 1 / `max_zoom` … `max_zoom`) and mirror are applied at full
    resolution; the result is then downscaled to the network's scale as at run time
    (`resize_to_scale`).
    """
    zoom = math.exp(rng.uniform(-math.log(max_zoom), math.log(max_zoom)))
    angle = rng.uniform(0.0, 360.0)
    full_px = max(crop_px, int(round(crop_px / scene.scale)))
    bu0, bv0, bu1, bv1 = scene.source_bin_box
    if rng.random() < BACKGROUND_CROP_FRACTION:  # walls, rim and background: learn to say zero there
        bu0, bv0, bu1, bv1 = 0.0, 0.0, float(scene.source.shape[1]), float(scene.source.shape[0])
    centre = (rng.uniform(bu0, bu1), rng.uniform(bv0, bv1))
    m = cv2.getRotationMatrix2D(centre, angle, zoom)
    m[:, 2] += np.array([full_px / 2 - centre[0], full_px / 2 - centre[1]])
    if rng.random() < 0.5:  # mirror
        m[0] = -m[0]
        m[0, 2] += full_px - 1
    fill = tuple(int(c) for c in rng.integers(0, 255, 3))
    full = cv2.warpAffine(
        scene.source,
        m,
        (full_px, full_px),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=fill,
    )
    img = cv2.resize(
        full, (crop_px, crop_px), interpolation=cv2.INTER_AREA if full_px > crop_px else cv2.INTER_LINEAR
    )
    k = crop_px / full_px
    dots = scene.source_dots @ m[:, :2].T + m[:, 2] if len(scene.source_dots) else scene.source_dots
    dots = (dots + 0.5) * k - 0.5
    sigma_px = NET_SIGMA_PER_SIZE * target_part_px * zoom * k / scene.scale
    density = splat_gaussians(dots, (crop_px, crop_px), sigma_px, scene.weights)
    height = None
    if scene.source_height_m is not None:
        full_h = cv2.warpAffine(
            scene.source_height_m, m, (full_px, full_px), flags=cv2.INTER_LINEAR, borderValue=0.0
        )
        h_net = cv2.resize(full_h, (crop_px, crop_px), interpolation=cv2.INTER_AREA)
        mm_per_px = 1000.0 * scene.size_m / (target_part_px * zoom)
        height = height_feature(_jitter_height(h_net, rng, mm_per_px), scene.size_m)
    return _jitter_colour(img, rng), density * DENSITY_SCALE, height


def density_loss(
    pred: torch.Tensor, gt: torch.Tensor, count_weight: float = COUNT_WEIGHT
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, eq. 2 MSE, count term) for N×1×H×W scaled densities."""
    mse = torch.mean((pred - gt) ** 2)
    c_pred = pred.sum(dim=(1, 2, 3)) / DENSITY_SCALE
    c_gt = gt.sum(dim=(1, 2, 3)) / DENSITY_SCALE
    count = torch.mean(((c_pred - c_gt) / (c_gt + 5.0)) ** 2)
    return mse + count_weight * count, mse, count


def evaluate_scenes(model: DensityModel, scenes: list[Scene]) -> list[dict[str, Any]]:
    """Per scene: GT and predicted count, density MSE (× `DENSITY_SCALE`, network resolution)."""
    out = []
    for s in scenes:
        pred = model.predict_net(s.image, s.shape, s.height) * s.mask
        inside = _inside(s.dots, s.mask)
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


def fit_count_calibration(rows: list[dict[str, Any]]) -> float:
    """The factor that makes the predicted counts of these scenes sum to their true counts.

    Fit on the validation split (training part types and random shapes, scenes no gradient step
    saw): the trained network's counts come out low even on data like its training data (3–5 % on
    whole validation scenes), a global scale error that one factor removes. Clipped to 0.5–2 so
    a broken run cannot hide behind it.
    """
    gt = sum(r["count_gt"] for r in rows)
    pred = sum(r["count_pred"] for r in rows)
    if pred <= 0:
        return 1.0
    return float(np.clip(gt / pred, 0.5, 2.0))


BOOTSTRAP_RESAMPLES = 2000


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Count and density figures over scenes, with a 95 % bootstrap interval on the relative count
    error (the scenes resampled, a fixed seed): on 30–60 scenes it spans several points.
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


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 200
    crops_per_scene: int = 2
    batch: int = 8
    crop_px: int = 96
    lr: float = 2e-3
    weight_decay: float = 1e-4
    ema_decay: float = 0.995
    base: int = 8
    widths: tuple[int, ...] | None = None
    """Block widths (`perception.density.BLOCKS` order); None: `default_widths(base)`."""
    val_fraction: float = 0.1
    seed: int = 0
    max_minutes: float = 25.0
    threads: int = 1
    target_part_px: float = TARGET_PART_PX
    count_weight: float = COUNT_WEIGHT
    shape_inputs: bool = True
    depth_input: bool = False
    """Read the depth frame too (`height_feature`, a fourth image channel)."""
    max_zoom: float = MAX_ZOOM
    """Crops are zoomed by a log-uniform factor in 1 / max_zoom … max_zoom."""
    freeze_batchnorm: bool = False
    """Fine-tunes only: keep the start's BatchNorm statistics and normalise with them in training
    too, so each step trains the function inference computes (`BatchNorm` otherwise normalises a
    training batch by its own statistics, eight crops, and a whole frame at run time by the running
    ones). The BatchNorm scales and shifts still learn."""


def training_mode(net: torch.nn.Module, freeze_batchnorm: bool) -> None:
    """`net.train()`, with its BatchNorm layers left in inference mode if `freeze_batchnorm`."""
    net.train()
    if freeze_batchnorm:
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()


def train(
    data_dirs: Path | Sequence[Path],
    out_path: Path,
    settings: TrainSettings,
    *,
    device: str = "cpu",
    init: Path | None = None,
    extra_meta: dict[str, Any] | None = None,
    on_step: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train on every scene of `data_dirs` (the last `val_fraction` of each folder validate) and
    save a checkpoint.

    Args:
        init: start from this checkpoint's weights (fine-tuning); its width and target part size
            must match `settings`.
        on_step: called with (step, total steps, loss) after every step.
        on_epoch: called with (epoch, validation summary) after every epoch.

    Returns:
        the checkpoint's metadata (includes the loss history and validation figures).
    """
    t_start = time.perf_counter()
    torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    dirs = [Path(data_dirs)] if isinstance(data_dirs, str | Path) else [Path(d) for d in data_dirs]
    if not dirs:
        raise PerceptionError(f"no training data; render scenes with `{SYNTH_COMMAND}`")
    manifests: dict[str, dict[str, Any]] = {}
    digests: dict[str, str] = {}
    train_scenes: list[Scene] = []
    val_scenes: list[Scene] = []
    for data_dir in dirs:
        manifest, digest = read_manifest(data_dir)
        records = manifest["records"]
        if len(records) < 2:
            raise PerceptionError(f"{data_dir}: {len(records)} scene(s); training needs at least 2")
        n_val = max(1, int(round(len(records) * settings.val_fraction)))
        unit = float(manifest.get("depth_unit_m", 1e-4))
        scenes = [
            load_scene(
                data_dir,
                r,
                target_part_px=settings.target_part_px,
                depth=settings.depth_input,
                depth_unit_m=unit,
            )
            for r in records
        ]
        train_scenes += scenes[:-n_val]
        val_scenes += scenes[-n_val:]
        manifests[str(data_dir)], digests[str(data_dir)] = manifest, digest
    n_val = len(val_scenes)
    manifest = manifests[str(dirs[0])]
    # one folder: its manifest's hash, as before; several: a hash over theirs, in order
    digest = (
        digests[str(dirs[0])]
        if len(dirs) == 1
        else hashlib.sha256(" ".join(digests.values()).encode()).hexdigest()[:16]
    )
    log.info(
        "loaded %d training and %d validation scenes in %.1f s",
        len(train_scenes),
        len(val_scenes),
        time.perf_counter() - t_start,
    )

    t_train = time.perf_counter()
    load_min = (t_train - t_start) / 60
    net = DensityUNet(
        base=settings.base,
        shape_inputs=SHAPE_FEATURES if settings.shape_inputs else 0,
        widths=settings.widths,
        depth_input=settings.depth_input,
    )
    init_meta: dict[str, Any] | None = None
    if settings.freeze_batchnorm and init is None:
        raise PerceptionError(
            "--freeze-batchnorm keeps a trained network's BatchNorm statistics: pass --init CHECKPOINT"
        )
    if init is not None:
        start = load_checkpoint(init)
        if start.target_part_px != settings.target_part_px:
            raise PerceptionError(
                f"--init {init}: trained at {start.target_part_px} px per part, this training uses"
                f" {settings.target_part_px} (pass the same --target-px)"
            )
        try:  # the same widths: a copy; wider: the added channels start silent
            grow_into(net, start.net)
        except ValueError as exc:
            raise PerceptionError(
                f"--init {init}: {exc} (pass the same --shape-inputs, --depth if the checkpoint reads"
                " depth, and --base/--widths no narrower than the checkpoint's)"
            ) from None
        if start.net.widths != net.widths:
            log.info("grew the network from widths %s to %s", start.net.widths, net.widths)
        if start.net.depth_input != net.depth_input:
            log.info("added the depth input to %s (its weights start at zero)", init)
        init_meta = {  # what a fine-tuned checkpoint started from: the reproduce command is two steps
            "path": str(init),
            "command": start.meta.get("command"),
            "steps": start.meta.get("steps"),
            "data_manifest_sha256_16": start.meta.get("data_manifest_sha256_16"),
            "widths": list(start.net.widths),
            "depth_input": start.net.depth_input,
            "init": start.meta.get("init"),  # and what that one started from, down the chain
        }
    net = net.to(device)
    ema = copy.deepcopy(net).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, len(train_scenes) * settings.crops_per_scene // settings.batch)
    total = steps_per_epoch * settings.epochs
    warmup = min(100, total // 10)

    def lr_at(step: int) -> float:
        """Warm-up, then cosine over whichever runs out first: the steps or the wall-time budget."""
        if step < warmup:
            return settings.lr * (step + 1) / warmup
        elapsed = (time.perf_counter() - t_train) / 60 / max(1e-6, settings.max_minutes - load_min)
        t = min(1.0, max((step - warmup) / max(1, total - warmup), elapsed))
        floor = min(1e-4, settings.lr)
        return floor + (settings.lr - floor) * 0.5 * (1 + math.cos(math.pi * t))

    history: list[dict[str, float]] = []
    losses: list[float] = []
    step = 0
    stopped_early = False
    for epoch in range(settings.epochs):
        training_mode(net, settings.freeze_batchnorm)
        order = rng.permutation(np.repeat(np.arange(len(train_scenes)), settings.crops_per_scene))
        for b in range(steps_per_epoch):
            idx = order[b * settings.batch : (b + 1) * settings.batch]
            crops = [
                sample_crop(
                    train_scenes[i], settings.crop_px, rng, settings.target_part_px, settings.max_zoom
                )
                for i in idx
            ]
            x = torch.from_numpy(np.stack([network_input(c[0], c[2]) for c in crops])).to(device)
            y = torch.from_numpy(np.stack([c[1] for c in crops])[:, None]).to(device)
            f = torch.from_numpy(np.stack([train_scenes[i].shape for i in idx])).to(device)
            for g in opt.param_groups:
                g["lr"] = lr_at(step)
            loss, _, _ = density_loss(net(x, f if net.shape_inputs else None), y, settings.count_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            decay = min(settings.ema_decay, (1 + step) / (10 + step))
            with torch.no_grad():  # weights and BatchNorm statistics alike
                for ve, vn in zip(ema.state_dict().values(), net.state_dict().values(), strict=True):
                    if ve.is_floating_point():
                        ve.mul_(decay).add_(vn.detach(), alpha=1 - decay)
                    else:
                        ve.copy_(vn)
            losses.append(loss.item())
            step += 1
            if on_step is not None:
                on_step(step, total, losses[-1])
            if (time.perf_counter() - t_start) / 60 > settings.max_minutes:
                stopped_early = True
                break
        val_rows = evaluate_scenes(
            DensityModel(copy.deepcopy(ema), {"target_part_px": settings.target_part_px}, device), val_scenes
        )
        summary = summarise(val_rows)
        summary.update(
            {"epoch": epoch + 1, "step": step, "train_loss": float(np.mean(losses[-steps_per_epoch:]))}
        )
        history.append(summary)
        log.info("epoch %d: %s", epoch + 1, json.dumps(summary))
        if on_epoch is not None:
            on_epoch(epoch + 1, summary)
        if stopped_early:
            log.warning(
                "stopped after %.1f min (max_minutes); %d of %d steps", settings.max_minutes, step, total
            )
            break

    calibration = fit_count_calibration(val_rows)  # the last epoch's validation: the saved weights
    log.info("count calibration on the %d validation scenes: × %.3f", n_val, calibration)
    meta: dict[str, Any] = {
        "count_calibration": calibration,
        "target_part_px": settings.target_part_px,
        "parts": sorted({p for m in manifests.values() for p in m.get("parts", [])}),
        "random_fraction": manifest.get("random_fraction"),
        "data_manifest_sha256_16": digest,
        "data_manifests": digests,
        "data_scenes": len(train_scenes) + n_val,
        "validation_scenes": n_val,
        "image": {
            "target_part_px": settings.target_part_px,
            "crop_px": settings.crop_px,
            "source_wh": [manifest["nominal"]["width"], manifest["nominal"]["height"]],
        },
        "settings": settings.__dict__,
        "steps": step,
        "stopped_early": stopped_early,
        "train_wall_s": time.perf_counter() - t_start,
        "loss_first_quarter": float(np.mean(losses[: max(1, len(losses) // 4)])),
        "loss_last_quarter": float(np.mean(losses[-max(1, len(losses) // 4) :])),
        "validation": history,
        "device": device,
        "init": init_meta,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **(extra_meta or {}),
    }
    save_checkpoint(out_path, ema.cpu(), meta)
    return meta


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
        inside = _inside(dn, mask)
        dots, weights = dots[inside], weights[inside]
        gt = splat_gaussians(dn[inside], (h, w), NET_SIGMA_PER_SIZE * model.target_part_px, weights) * mask
        rows.append(
            {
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
        )
        if rec["part"] not in examples:
            full_gt = splat_gaussians(
                dots, rgb.shape[:2], NET_SIGMA_PER_SIZE * rec["part_px_at_floor"], weights
            )
            examples[rec["part"]] = (rgb, full_gt, res.frame_density(rgb.shape[:2]))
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
