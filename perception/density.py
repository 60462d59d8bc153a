"""Object-density estimation for the rough stage (paper §III-B): a small U-Net on a size-normalised image.

The bin holds one known part type, and the part library knows its size, so before the network
the bin's region of the image is rescaled until that part is `TARGET_PART_PX` pixels long
(`size_scale`), and the network is told the part's proportions (`shape_features`, two constant
input planes). It then always sees parts of one apparent size and knows how wide and flat they
are, which is what lets it count part types it never saw in training.

The network regresses `DENSITY_SCALE` × density (counts per pixel of its input), times the
checkpoint's count calibration. Its ground truth is a Gaussian per counted part, each summing to
its weight, so the integral is the (visible) part count: σ = `NET_SIGMA_PER_SIZE` ×
`TARGET_PART_PX` = 0.4 × 12 = 4.8 px at the network's
resolution (a smoother target than the full-resolution maps `cell synth density` saves
with σ = `SIGMA_PER_SIZE` × part size = 0.25 × size; the counts are identical).

This module is the inference side: the network's inputs (`shape_features`, `height_feature`,
`size_scale`, `container_roi`, `container_mask`), the ground-truth splat, and `DensityModel`,
which turns a frame into a `DensityResult`. The network itself is `perception.density_net`, its
files `perception.density_checkpoint`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from cell.base.errors import PerceptionError
from cell.base.geometry import project_points
from perception.count_calibration import CountFeatures, PartCalibration, StaleCalibrationError, count_features
from perception.density_net import DensityUNet, fold_batchnorm
from perception.views import ContainerView

log = logging.getLogger(__name__)

RANDOM_SHAPE = "random_shape"
"""The part name of synthetic scenes of procedurally generated shapes (`sim_backend.random_shapes`)."""
TARGET_PART_PX = 12.0
DENSITY_SCALE = 100.0
SIGMA_PER_SIZE = 0.25
NET_SIGMA_PER_SIZE = 0.4
ROI_MARGIN_PX = 16
MAKE_ONE = "make one with `cell train density --data DIR --out models/density.pt` (see docs/density.md)"
_MEAN, _STD = 0.5, 0.25

SHAPE_FEATURES = 2


def shape_features(extents_m: Sequence[float]) -> np.ndarray:
    """What the network is told about the part's shape: its bounding box's two aspect ratios.

    (second / largest, smallest / largest extent), centred: a flat washer is (1, 0.13), a nut
    about (0.87, 0.43), a pin (0.25, 0.25). Size-normalisation fixes how long a part looks; these
    tell how wide and how flat it is, which sets how much of the image one part covers.
    """
    e = np.sort(np.asarray(extents_m, np.float64))[::-1]
    if len(e) != 3 or e[0] <= 0:
        raise PerceptionError(f"part extents {list(extents_m)}: need three positive lengths")
    return ((np.array([e[1] / e[0], e[2] / e[0]]) - 0.5) / 0.25).astype(np.float32)


HEIGHT_CLIP_SIZES = (-1.0, 4.0)


def height_feature(height_m: np.ndarray, part_size_m: float) -> np.ndarray:
    """The depth input: height above the container floor in part sizes, clipped to -1…4.

    In the part's own unit, as the image is: a part lying alone reads about its smallest / largest
    extent (a washer 0.13, a nut 0.43), a pile its thickness in parts. Invalid depth reads 0 (the
    floor: `ContainerView.height_above_floor_m`).
    """
    return np.clip(np.asarray(height_m, np.float32) / part_size_m, *HEIGHT_CLIP_SIZES).astype(np.float32)


def network_input(rgb_u8: np.ndarray, height: np.ndarray | None = None) -> np.ndarray:
    """float32 C×H×W: normalised RGB, then the `height_feature` plane where there is one."""
    x = normalise_rgb(rgb_u8)
    return x if height is None else np.concatenate([x, np.asarray(height, np.float32)[None]], 0)


def normalise_rgb(rgb_u8: np.ndarray) -> np.ndarray:
    """uint8 H×W×3 → float32 3×H×W, roughly zero-mean unit-variance."""
    return ((rgb_u8.astype(np.float32) / 255.0 - _MEAN) / _STD).transpose(2, 0, 1)


def part_px_at_floor(part_size_m: float, view: ContainerView) -> float:
    """The part's size in pixels when lying at the centre of the container's floor."""
    rel = np.asarray(view.floor_center_m, float) - view.t_base_cam[:3, 3]
    depth_m = float(rel @ view.t_base_cam[:3, 2])
    if depth_m <= 0:
        raise PerceptionError("the container's floor is behind the camera")
    return part_size_m * view.intrinsics.fx / depth_m


def size_scale(part_size_m: float, view: ContainerView) -> float:
    """Image scale factor that makes the part `TARGET_PART_PX` pixels long."""
    return TARGET_PART_PX / part_px_at_floor(part_size_m, view)


def container_roi(view: ContainerView, margin_px: int = 0) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) pixel box around the container's inside, floor to rim, plus a margin."""
    floor = view.floor_corners_base()
    rim = floor + np.array([0.0, 0.0, view.wall_height_m])
    uv = project_points(np.vstack([floor, rim]), view.intrinsics, view.t_base_cam)[:, :2]
    w, h = view.intrinsics.width, view.intrinsics.height
    u0 = int(max(0, math.floor(uv[:, 0].min()) - margin_px))
    v0 = int(max(0, math.floor(uv[:, 1].min()) - margin_px))
    u1 = int(min(w, math.ceil(uv[:, 0].max()) + margin_px))
    v1 = int(min(h, math.ceil(uv[:, 1].max()) + margin_px))
    if u1 - u0 < 8 or v1 - v0 < 8:
        raise PerceptionError(f"the container is not in the camera's view (ROI {u0},{v0}–{u1},{v1})")
    return u0, v0, u1, v1


def container_mask(
    view: ContainerView, roi: tuple[int, int, int, int], shape_hw: tuple[int, int]
) -> np.ndarray:
    """bool mask over an ROI resampled to `shape_hw`: where the container's inside (floor to rim) is seen.

    Parts can only lie there, so density elsewhere (walls' outer faces, background) is not counted:
    a small bias spread over a large background would otherwise add tens of phantom parts.
    """
    floor = view.floor_corners_base()
    rim = floor + np.array([0.0, 0.0, view.wall_height_m])
    uv = project_points(np.vstack([floor, rim]), view.intrinsics, view.t_base_cam)[:, :2]
    h, w = shape_hw
    u0, v0, u1, v1 = roi
    net = np.stack(
        [(uv[:, 0] - u0 + 0.5) * w / (u1 - u0) - 0.5, (uv[:, 1] - v0 + 0.5) * h / (v1 - v0) - 0.5], 1
    )
    hull = cv2.convexHull(np.round(net * 16).astype(np.int32))
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [hull], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def resize_to_scale(image: np.ndarray, scale: float) -> np.ndarray:
    h, w = image.shape[:2]
    size = (max(8, round(w * scale)), max(8, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def splat_gaussians(
    dots_uv: np.ndarray, shape_hw: tuple[int, int], sigma_px: float, weights: np.ndarray | None = None
) -> np.ndarray:
    """Density map: a normalised Gaussian (σ px) per dot; sums to the number of dots inside the image."""
    h, w = shape_hw
    img = np.zeros((h, w), np.float32)
    if len(dots_uv):
        uv = np.asarray(dots_uv, np.float64).reshape(-1, 2)
        wts = np.ones(len(uv)) if weights is None else np.asarray(weights, np.float64)
        # Bilinear splat so sub-pixel centres keep their mass and position.
        u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
        for du, dv, wgt in (
            (0, 0, (1 - fu) * (1 - fv)),
            (1, 0, fu * (1 - fv)),
            (0, 1, (1 - fu) * fv),
            (1, 1, fu * fv),
        ):
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            np.add.at(img, (vv[ok], uu[ok]), (wgt * wts)[ok].astype(np.float32))
    k = int(math.ceil(3.5 * sigma_px)) * 2 + 1
    return cv2.GaussianBlur(img, (k, k), sigma_px, borderType=cv2.BORDER_CONSTANT)


@dataclass(frozen=True)
class DensityResult:
    """A density estimate of the container's region.

    Attributes:
        density: float32 counts per pixel at the network's resolution over the ROI, zero outside the
            container's inside (`container_mask`); sums to `count`.
        count: estimated number of (visible) parts.
        roi: (u0, v0, u1, v1) of the full frame that `density` covers.
        scale: network pixels per frame pixel.
        calibration_factor: the part's count calibration applied to `density` and `count`
            (`perception.count_calibration`); 1 where the model holds none for the part.
    """

    density: np.ndarray
    count: float
    roi: tuple[int, int, int, int]
    scale: float
    calibration_factor: float = 1.0
    count_features: CountFeatures | None = None
    """What the calibration read (None where none was applied)."""

    @property
    def network_count(self) -> float:
        """The count before the part's calibration."""
        return self.count / self.calibration_factor

    def net_to_frame(self, u_net: np.ndarray, v_net: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame pixel coordinates of network pixel centres."""
        sx = (self.roi[2] - self.roi[0]) / self.density.shape[1]
        sy = (self.roi[3] - self.roi[1]) / self.density.shape[0]
        return self.roi[0] + (np.asarray(u_net) + 0.5) * sx - 0.5, self.roi[1] + (
            np.asarray(v_net) + 0.5
        ) * sy - 0.5

    def frame_density(self, shape_hw: tuple[int, int]) -> np.ndarray:
        """Counts per frame pixel over the whole frame (zero outside the ROI); sums to `count`."""
        u0, v0, u1, v1 = self.roi
        out = np.zeros(shape_hw, np.float32)
        patch = cv2.resize(self.density, (u1 - u0, v1 - v0), interpolation=cv2.INTER_LINEAR)
        total = float(patch.sum())
        if abs(total) > 1e-9:
            patch *= self.count / total
        out[v0:v1, u0:u1] = patch
        return out


def cpu_runs_bfloat16() -> bool:
    """Does this CPU run bfloat16 convolutions natively (oneDNN on AVX512-BF16 or AMX)?"""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a private torch function: absent is "no"
        return False


class DensityModel:
    """A trained density network and its metadata, ready for inference on one device."""

    def __init__(
        self,
        net: DensityUNet,
        meta: dict[str, Any],
        device: str = "cpu",
        half_turn_average: bool = False,
        dtype: torch.dtype | None = None,
    ) -> None:
        self.net = net.to(device).eval()  # as trained: what a fine-tune starts from
        if dtype is None:
            dtype = torch.bfloat16 if device == "cpu" and cpu_runs_bfloat16() else torch.float32
        self.dtype = dtype
        """What inference computes in: bfloat16 on a CPU that has it (clearly faster than float32
        there, at a count change well below the model's error), else float32."""
        self._infer = fold_batchnorm(self.net).to(dtype=dtype, memory_format=torch.channels_last)  # what runs
        self.meta = meta
        self.part_calibrations: dict[str, PartCalibration] = {}
        """Per-part count corrections (`cell calibrate density`), by part name."""
        for part, d in meta.get("part_count_calibration", {}).items():
            try:
                self.part_calibrations[part] = PartCalibration.from_meta(d)
            except StaleCalibrationError as exc:
                log.warning("the count calibration for %s: %s", part, exc)
        self.device = device
        self.half_turn_average = half_turn_average
        """Average each prediction with that of the image turned by 180° (a second pass). It lowers
        the count error on unseen part types a little but made rough grabs come up empty more
        often, so it is off by default."""

    @property
    def target_part_px(self) -> float:
        return float(self.meta.get("target_part_px", TARGET_PART_PX))

    @property
    def count_calibration(self) -> float:
        """Factor on the network's output, fit at the end of training on the validation scenes
        (`perception.density_calibration.fit_count_calibration`); 1 for checkpoints without one."""
        return float(self.meta.get("count_calibration", 1.0))

    @property
    def depth_input(self) -> bool:
        """Does the network read depth (`height_feature`) beside the RGB image."""
        return self.net.depth_input

    def predict_net(
        self, rgb_net_u8: np.ndarray, shape: np.ndarray | None = None, height: np.ndarray | None = None
    ) -> np.ndarray:
        """Counts per pixel for an image already at the network's (size-normalised) scale.

        `height`: the `height_feature` plane at the same scale (needed by a depth model, ignored by
        an RGB one).
        """
        return self._forward(rgb_net_u8[None], shape, None if height is None else height[None])[0]

    def _forward(
        self, batch_u8: np.ndarray, shape: np.ndarray | None = None, heights: np.ndarray | None = None
    ) -> np.ndarray:
        """N×H×W×3 uint8 (and N×H×W height features) → N×H×W counts per pixel (H, W padded to
        multiples of 8 internally)."""
        n, h, w = batch_u8.shape[:3]
        ph, pw = (-h) % 8, (-w) % 8
        if self.depth_input and heights is None:
            raise PerceptionError("this density model reads depth: pass the frame's depth (depth_m)")
        hs = heights if self.depth_input else [None] * n
        x = torch.from_numpy(np.stack([network_input(b, hb) for b, hb in zip(batch_u8, hs, strict=True)])).to(
            self.device, self.dtype
        )
        f = None
        if self.net.shape_inputs:
            if shape is None:
                raise PerceptionError("this density model needs the part's extents (shape features)")
            f = torch.from_numpy(np.repeat(np.asarray(shape, np.float32)[None], n, 0))
            f = f.to(self.device, self.dtype)
        # the turned image is padded at its own bottom right; two passes, since one batch of two
        # took more than twice one pass's time here (the feature maps outgrow the cache)
        turns = (False, True) if self.half_turn_average else (False,)
        out = torch.zeros((n, h, w), dtype=torch.float32, device=self.device)
        with torch.inference_mode():
            for turned in turns:
                xi = x.flip(2, 3) if turned else x
                if ph or pw:
                    xi = nn.functional.pad(xi, (0, pw, 0, ph), mode="replicate")
                o = self._infer(xi.contiguous(memory_format=torch.channels_last), f)[:, 0, :h, :w].float()
                out += o.flip(1, 2) if turned else o
        return out.cpu().numpy() * (self.count_calibration / (DENSITY_SCALE * len(turns)))

    def predict(
        self,
        rgb: np.ndarray,
        view: ContainerView,
        part_size_m: float,
        part_extents_m: Sequence[float] | None = None,
        depth_m: np.ndarray | None = None,
        part_name: str | None = None,
    ) -> DensityResult:
        """Density over the container's region of a full frame, for parts `part_size_m` long.

        `part_extents_m` (the part's three bounding-box lengths) is needed by a model trained with
        shape inputs (`DensityUNet.shape_inputs`), `depth_m` (the aligned depth frame, metres, 0 =
        invalid) by one trained with depth (`depth_input`). Where the model holds a count
        calibration for `part_name` (`part_calibrations`), it is applied; it reads `depth_m`.
        """
        calibration = self.part_calibrations.get(part_name) if part_name else None
        if calibration is not None:
            calibration.check_part(part_name, part_extents_m)  # type: ignore[arg-type]
            if depth_m is None or part_extents_m is None:
                raise PerceptionError(
                    f"the count calibration for '{part_name}' needs the depth frame and the part's extents"
                )
        if (
            rgb.ndim != 3
            or rgb.shape[2] != 3
            or rgb.shape[:2] != (view.intrinsics.height, view.intrinsics.width)
        ):
            raise PerceptionError(
                f"expected an RGB frame of {view.intrinsics.height}×{view.intrinsics.width}×3,"
                f" got {rgb.shape}"
            )
        scale = self.target_part_px / part_px_at_floor(part_size_m, view)
        margin = int(math.ceil(ROI_MARGIN_PX / scale))
        u0, v0, u1, v1 = container_roi(view, margin)
        net_img = resize_to_scale(np.ascontiguousarray(rgb[v0:v1, u0:u1]), scale)
        shape = None if part_extents_m is None else shape_features(part_extents_m)
        height = None
        if self.depth_input:
            if depth_m is None or depth_m.shape != rgb.shape[:2]:
                raise PerceptionError(
                    f"this density model reads depth: pass the aligned depth frame ({rgb.shape[:2]}),"
                    f" got {None if depth_m is None else depth_m.shape}"
                )
            heights_m = view.height_above_floor_m(np.asarray(depth_m, np.float32))[v0:v1, u0:u1]
            height = height_feature(
                cv2.resize(heights_m, net_img.shape[1::-1], interpolation=cv2.INTER_AREA), part_size_m
            )
        density = self.predict_net(net_img, shape, height)
        density *= container_mask(view, (u0, v0, u1, v1), density.shape)
        factor, features = 1.0, None
        if calibration is not None:
            features = count_features(depth_m, view, float(density.sum()), part_extents_m)  # type: ignore[arg-type]
            factor = calibration.factor(features)
            density *= factor
        return DensityResult(
            density=density,
            count=float(density.sum()),
            roi=(u0, v0, u1, v1),
            scale=scale,
            calibration_factor=factor,
            count_features=features,
        )
