"""Training data for the density U-Net: scenes read from `cell synth density` folders, and
the augmented crops cut from them.

A scene's bin region is cropped once at full resolution (`load_scene`). Every training step cuts
crops from it with a random affine (any rotation, a log-uniform zoom up to `MAX_ZOOM`, flips),
downscales them until the part is `TARGET_PART_PX` long exactly as a run-time frame is downscaled,
then adds colour jitter, gamma, blur and Gaussian noise (paper §III-B); a depth model's height
plane is warped with the same affine and gets depth-camera noise (`_jitter_height`). The GT
density is re-splatted from the transformed dots with σ scaled alike, so the count is exact under
every augmentation. The readers here are shared by training, evaluation and calibration.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.base.errors import PerceptionError
from cell.base.hal import Intrinsics
from perception.density import (
    DENSITY_SCALE,
    NET_SIGMA_PER_SIZE,
    TARGET_PART_PX,
    container_mask,
    container_roi,
    height_feature,
    part_px_at_floor,
    resize_to_scale,
    shape_features,
    splat_gaussians,
)
from perception.views import ContainerView

TRAIN_MARGIN_PX = 40
BACKGROUND_CROP_FRACTION = 0.3
MAX_ZOOM = 1.25
"""Training crops are zoomed by up to this factor either way by default."""
SYNTH_COMMAND = "cell synth density --out DIR --scenes N --seed S"


@dataclass
class Scene:
    """One scene: its bin region at full resolution (for augmented crops) and at the network's scale.

    Crops are warped from `source` and then downscaled with `resize_to_scale`, exactly as a frame is
    at run time: warping the already downscaled image instead blurs it (bilinear resampling), and
    a network trained on those soft crops over-counts the sharp frames it sees at run time.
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


def inside_mask(dots: np.ndarray, mask: np.ndarray) -> np.ndarray:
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
