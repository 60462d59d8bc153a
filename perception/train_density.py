"""Training of the density U-Net on scenes from `cell synth density` (`cell train density`).

The crops come from `perception.density_data`. Loss: eq. 2's per-pixel MSE on `DENSITY_SCALE` ×
density, plus `COUNT_WEIGHT` × the squared relative count error of each crop (counts are what the
rough stage uses). The saved weights are an exponential moving average of the trained ones, and
the checkpoint carries the count calibration fit on the last epoch's validation scenes
(`perception.density_calibration.fit_count_calibration`). A run can start from a checkpoint
(`init`): the same network, or a wider one or one that adds the depth input, grown from it.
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

import numpy as np
import torch

from cell.base.errors import PerceptionError
from perception.density import DENSITY_SCALE, SHAPE_FEATURES, TARGET_PART_PX, DensityModel, network_input
from perception.density_calibration import fit_count_calibration
from perception.density_checkpoint import load_checkpoint, save_checkpoint
from perception.density_data import MAX_ZOOM, SYNTH_COMMAND, Scene, load_scene, read_manifest, sample_crop
from perception.density_eval import evaluate_scenes, summarise
from perception.density_net import DensityUNet, grow_into

log = logging.getLogger(__name__)

COUNT_WEIGHT = 1.0


def density_loss(
    pred: torch.Tensor, gt: torch.Tensor, count_weight: float = COUNT_WEIGHT
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, eq. 2 MSE, count term) for N×1×H×W scaled densities."""
    mse = torch.mean((pred - gt) ** 2)
    c_pred = pred.sum(dim=(1, 2, 3)) / DENSITY_SCALE
    c_gt = gt.sum(dim=(1, 2, 3)) / DENSITY_SCALE
    count = torch.mean(((c_pred - c_gt) / (c_gt + 5.0)) ** 2)
    return mse + count_weight * count, mse, count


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
    """Block widths (`perception.density_net.BLOCKS` order); None: `default_widths(base)`."""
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

    def __post_init__(self) -> None:
        for name in ("epochs", "crops_per_scene", "batch", "crop_px", "threads"):
            if getattr(self, name) < 1:
                raise PerceptionError(f"training: {name} must be at least 1, got {getattr(self, name)}")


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
    data = _load_splits(dirs, settings)
    log.info(
        "loaded %d training and %d validation scenes in %.1f s",
        len(data.train),
        len(data.val),
        time.perf_counter() - t_start,
    )
    t_train = time.perf_counter()
    net, init_meta = _start_network(settings, init)
    run = _fit(net.to(device), data, settings, device, rng, t_start, t_train, on_step, on_epoch)
    calibration = fit_count_calibration(run.val_rows)  # the last epoch's validation: the saved weights
    log.info("count calibration on the %d validation scenes: × %.3f", len(data.val), calibration)
    meta = _checkpoint_meta(data, settings, run, calibration, device, init_meta, t_start, extra_meta)
    save_checkpoint(out_path, run.ema.cpu(), meta)
    return meta


@dataclass
class _Splits:
    """The scenes of every training folder, split, and what the checkpoint records of the folders."""

    train: list[Scene]
    val: list[Scene]
    manifests: dict[str, dict[str, Any]]
    digests: dict[str, str]
    first_dir: str

    @property
    def manifest(self) -> dict[str, Any]:
        """The first folder's manifest (its image size and random fraction go in the checkpoint)."""
        return self.manifests[self.first_dir]

    @property
    def digest(self) -> str:
        """One folder: its manifest's hash; several: a hash over theirs, in order."""
        if len(self.digests) == 1:
            return self.digests[self.first_dir]
        return hashlib.sha256(" ".join(self.digests.values()).encode()).hexdigest()[:16]


def _load_splits(dirs: list[Path], settings: TrainSettings) -> _Splits:
    """Every scene of `dirs`, the last `val_fraction` of each folder (at least one) for validation."""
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
    return _Splits(train_scenes, val_scenes, manifests, digests, str(dirs[0]))


def _start_network(settings: TrainSettings, init: Path | None) -> tuple[DensityUNet, dict[str, Any] | None]:
    """The network to train, grown from `init` where given, and what the checkpoint records of `init`."""
    net = DensityUNet(
        base=settings.base,
        shape_inputs=SHAPE_FEATURES if settings.shape_inputs else 0,
        widths=settings.widths,
        depth_input=settings.depth_input,
    )
    if settings.freeze_batchnorm and init is None:
        raise PerceptionError(
            "--freeze-batchnorm keeps a trained network's BatchNorm statistics: pass --init CHECKPOINT"
        )
    if init is None:
        return net, None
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
    return net, init_meta


@dataclass
class _Run:
    """What the training loop leaves: the averaged weights and the record of the run."""

    ema: torch.nn.Module
    history: list[dict[str, float]]
    losses: list[float]
    val_rows: list[dict[str, Any]]
    step: int
    stopped_early: bool


def _fit(
    net: DensityUNet,
    data: _Splits,
    settings: TrainSettings,
    device: str,
    rng: np.random.Generator,
    t_start: float,
    t_train: float,
    on_step: Callable[[int, int, float], None] | None,
    on_epoch: Callable[[int, dict[str, float]], None] | None,
) -> _Run:
    """The epochs: AdamW on augmented crops, an EMA of the weights, a validation pass per epoch;
    stops early when the wall-time budget (`max_minutes`, counted from `t_start`) runs out."""
    load_min = (t_train - t_start) / 60
    ema = copy.deepcopy(net).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, len(data.train) * settings.crops_per_scene // settings.batch)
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

    run = _Run(ema, [], [], [], 0, False)
    for epoch in range(settings.epochs):
        training_mode(net, settings.freeze_batchnorm)
        order = rng.permutation(np.repeat(np.arange(len(data.train)), settings.crops_per_scene))
        for b in range(steps_per_epoch):
            idx = order[b * settings.batch : (b + 1) * settings.batch]
            loss = _train_step(
                net, opt, lambda: lr_at(run.step), [data.train[i] for i in idx], settings, device, rng
            )
            _update_ema(ema, net, min(settings.ema_decay, (1 + run.step) / (10 + run.step)))
            run.losses.append(loss)
            run.step += 1
            if on_step is not None:
                on_step(run.step, total, run.losses[-1])
            if (time.perf_counter() - t_start) / 60 > settings.max_minutes:
                run.stopped_early = True
                break
        run.val_rows = evaluate_scenes(
            DensityModel(copy.deepcopy(ema), {"target_part_px": settings.target_part_px}, device), data.val
        )
        summary = summarise(run.val_rows)
        summary.update(
            {
                "epoch": epoch + 1,
                "step": run.step,
                "train_loss": float(np.mean(run.losses[-steps_per_epoch:])),
            }
        )
        run.history.append(summary)
        log.info("epoch %d: %s", epoch + 1, json.dumps(summary))
        if on_epoch is not None:
            on_epoch(epoch + 1, summary)
        if run.stopped_early:
            log.warning(
                "stopped after %.1f min (max_minutes); %d of %d steps", settings.max_minutes, run.step, total
            )
            break
    return run


def _train_step(
    net: DensityUNet,
    opt: torch.optim.Optimizer,
    lr: Callable[[], float],
    scenes: list[Scene],
    settings: TrainSettings,
    device: str,
    rng: np.random.Generator,
) -> float:
    """One optimiser step, at the learning rate `lr()`, on a batch of one augmented crop per scene in
    `scenes`; the loss."""
    crops = [
        sample_crop(s, settings.crop_px, rng, settings.target_part_px, settings.max_zoom) for s in scenes
    ]
    x = torch.from_numpy(np.stack([network_input(c[0], c[2]) for c in crops])).to(device)
    y = torch.from_numpy(np.stack([c[1] for c in crops])[:, None]).to(device)
    f = torch.from_numpy(np.stack([s.shape for s in scenes])).to(device)
    for g in opt.param_groups:
        g["lr"] = lr()
    loss, _, _ = density_loss(net(x, f if net.shape_inputs else None), y, settings.count_weight)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
    opt.step()
    return loss.item()


def _update_ema(ema: torch.nn.Module, net: torch.nn.Module, decay: float) -> None:
    """`ema` ← decay · `ema` + (1 − decay) · `net`, weights and BatchNorm statistics alike."""
    with torch.no_grad():
        for ve, vn in zip(ema.state_dict().values(), net.state_dict().values(), strict=True):
            if ve.is_floating_point():
                ve.mul_(decay).add_(vn.detach(), alpha=1 - decay)
            else:
                ve.copy_(vn)


def _checkpoint_meta(
    data: _Splits,
    settings: TrainSettings,
    run: _Run,
    calibration: float,
    device: str,
    init_meta: dict[str, Any] | None,
    t_start: float,
    extra_meta: dict[str, Any] | None,
) -> dict[str, Any]:
    """The checkpoint's metadata: the data, the settings, the run's record and its calibration."""
    manifest, n_val, losses = data.manifest, len(data.val), run.losses
    return {
        "count_calibration": calibration,
        "target_part_px": settings.target_part_px,
        "parts": sorted({p for m in data.manifests.values() for p in m.get("parts", [])}),
        "random_fraction": manifest.get("random_fraction"),
        "data_manifest_sha256_16": data.digest,
        "data_manifests": data.digests,
        "data_scenes": len(data.train) + n_val,
        "validation_scenes": n_val,
        "image": {
            "target_part_px": settings.target_part_px,
            "crop_px": settings.crop_px,
            "source_wh": [manifest["nominal"]["width"], manifest["nominal"]["height"]],
        },
        "settings": settings.__dict__,
        "steps": run.step,
        "stopped_early": run.stopped_early,
        "train_wall_s": time.perf_counter() - t_start,
        "loss_first_quarter": float(np.mean(losses[: max(1, len(losses) // 4)])),
        "loss_last_quarter": float(np.mean(losses[-max(1, len(losses) // 4) :])),
        "validation": run.history,
        "device": device,
        "init": init_meta,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **(extra_meta or {}),
    }
