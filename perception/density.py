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
resolution (a smoother target than the full-resolution maps `sim_backend.synth_density` saves
with σ = `SIGMA_PER_SIZE` × part size = 0.25 × size; the counts are identical).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from cell.base.errors import CheckpointError, PerceptionError
from cell.base.geometry import project_points
from perception.count_calibration import CountFeatures, PartCalibration, StaleCalibrationError, count_features
from perception.views import ContainerView

log = logging.getLogger(__name__)

RANDOM_SHAPE = "random_shape"
"""The part name of synthetic scenes of procedurally generated shapes (`sim_backend.synth_density`)."""
TARGET_PART_PX = 12.0
DENSITY_SCALE = 100.0
SIGMA_PER_SIZE = 0.25
NET_SIGMA_PER_SIZE = 0.4
CHECKPOINT_FORMAT = "twostage-density/2"
"""/2: BatchNorm, whole-image inference, shape inputs, count calibration (/1: GroupNorm, tiled)."""
ROI_MARGIN_PX = 16
HEAD_GAIN = 3.0
"""Fixed gain on the head: scaled densities reach ~3 per pixel in a pile, and Adam moves a weight
by ~lr per step, so without it the output needs thousands of steps just to reach the right scale."""
MAKE_ONE = "make one with `cell train density --data DIR --out models/density.pt` (see docs/density.md)"
_MEAN, _STD = 0.5, 0.25


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


BLOCKS = ("enc1", "enc2", "enc3", "bottom", "dec3", "dec2", "dec1")
"""The U-Net's blocks in order; `DensityUNet.widths` gives each one's output channels."""


def check_widths(widths: Sequence[int | str]) -> tuple[int, ...]:
    """`widths` as a tuple of ints, one positive channel count per block of `BLOCKS`.

    Raises:
        ValueError: the wrong number of widths, one below 1 or not a number (names the format).
    """
    try:
        w = tuple(int(c) for c in widths)
    except (TypeError, ValueError):
        w = ()
    if len(w) != len(BLOCKS) or min(w, default=0) < 1:
        raise ValueError(
            f"give {len(BLOCKS)} positive channel counts, one per block"
            f" ({','.join(BLOCKS)}), e.g. 8,16,48,64,24,8,8"
        )
    return w


def default_widths(base: int) -> tuple[int, ...]:
    """Block widths (`BLOCKS` order) of a U-Net of width `base`: base, 2, 4, 4, 2, 1, 1 × base."""
    return tuple(m * base for m in (1, 2, 4, 4, 2, 1, 1))


class DensityUNet(nn.Module):
    """U-Net with three downsamplings and BatchNorm; block widths `widths` (`BLOCKS` order),
    by default base, 2·base, 4·base, 4·base on the way down and 2·base, base, base up.

    BatchNorm at inference is a fixed affine map, so a network trained on crops runs unchanged on
    the whole bin in one pass. (The first models used GroupNorm, whose per-image statistics differ
    between a crop and a whole bin with its walls and background: one full-image pass over-counted
    by 15 %, so they ran in overlapping tiles, which cost 3× the time and left seams.)
    """

    def __init__(
        self,
        base: int = 8,
        head_gain: float = HEAD_GAIN,
        shape_inputs: int = 0,
        widths: Sequence[int] | None = None,
        depth_input: bool = False,
    ) -> None:
        super().__init__()
        w = check_widths(default_widths(base) if widths is None else widths)
        self.base, self.head_gain, self.shape_inputs, self.widths = w[0], head_gain, shape_inputs, w
        self.depth_input = bool(depth_input)
        self.image_channels = 3 + int(self.depth_input)
        self.enc1 = _block(self.image_channels + shape_inputs, w[0])
        self.enc2 = _block(w[0], w[1])
        self.enc3 = _block(w[1], w[2])
        self.bottom = _block(w[2], w[3])
        self.dec3 = _block(w[3] + w[2], w[4])
        self.dec2 = _block(w[4] + w[1], w[5])
        self.dec1 = _block(w[5] + w[0], w[6])
        self.head = nn.Conv2d(w[6], 1, 1)
        self.pool = nn.MaxPool2d(2)

    def input_segments(self, block: str) -> tuple[int, ...]:
        """Widths of the tensors concatenated into `block`'s first convolution, in order."""
        w = dict(zip(BLOCKS, self.widths, strict=True))
        return {
            "enc1": (self.image_channels + self.shape_inputs,),
            "enc2": (w["enc1"],),
            "enc3": (w["enc2"],),
            "bottom": (w["enc3"],),
            "dec3": (w["bottom"], w["enc3"]),
            "dec2": (w["dec3"], w["enc2"]),
            "dec1": (w["dec2"], w["enc1"]),
            "head": (w["dec1"],),
        }[block]

    @staticmethod
    def _up(x: torch.Tensor) -> torch.Tensor:
        return nn.functional.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor, shape: torch.Tensor | None = None) -> torch.Tensor:
        """x: N×3×H×W normalised RGB (N×4×H×W with `depth_input`: RGB, then `height_feature`),
        H and W multiples of 8 → N×1×H×W scaled density.

        shape: N×`shape_inputs` part-shape features (`shape_features`), fed as constant planes.
        """
        if x.shape[1] != self.image_channels:
            raise ValueError(f"this network needs {self.image_channels} image channels, got {x.shape[1]}")
        if self.shape_inputs:
            if shape is None or shape.shape != (x.shape[0], self.shape_inputs):
                raise ValueError(f"this network needs N×{self.shape_inputs} shape features")
            planes = shape[:, :, None, None].to(x.dtype).expand(-1, -1, x.shape[2], x.shape[3])
            x = torch.cat([x, planes], 1)
        e1 = self.enc1(x)
        e2 = self.enc2(self.pool(e1))
        e3 = self.enc3(self.pool(e2))
        m = self.bottom(self.pool(e3))
        d3 = self.dec3(torch.cat([self._up(m), e3], 1))
        d2 = self.dec2(torch.cat([self._up(d3), e2], 1))
        d1 = self.dec1(torch.cat([self._up(d2), e1], 1))
        return self.head(d1) * self.head_gain


def _old_to_new(old_segments: Sequence[int], new_segments: Sequence[int]) -> list[int]:
    """Index in the new concatenated input of each old input channel (segments in order)."""
    index, start = [], 0
    for o, n in zip(old_segments, new_segments, strict=True):
        index += range(start, start + o)
        start += n
    return index


@torch.no_grad()
def grow_into(new: DensityUNet, old: DensityUNet) -> None:
    """Copy `old`'s weights into the wider `new` so that `new` computes exactly what `old` does.

    Each old channel keeps its weights; the added channels keep `new`'s random initialisation for
    what they read, and every weight that reads an added channel is set to zero, so they change
    nothing until training moves those weights (their gradients are not zero: the added channels'
    activations are not). Used by `cell train density --init` with wider `--widths`, and to add the
    depth input (`--depth`) to an RGB network: the height channel starts read by zero weights too.

    Raises:
        ValueError: `new` is narrower than `old` anywhere, drops `old`'s depth input, or their shape
            inputs differ.
    """
    if (
        new.shape_inputs != old.shape_inputs
        or (old.depth_input and not new.depth_input)
        or any(n < o for n, o in zip(new.widths, old.widths, strict=True))
    ):
        raise ValueError(
            f"cannot grow widths {old.widths} ({old.shape_inputs} shape inputs, depth"
            f" {old.depth_input}) into {new.widths} ({new.shape_inputs}, depth {new.depth_input}):"
            " every width must stay or grow, the shape inputs must match, a depth input must stay"
        )
    new.head_gain = old.head_gain
    for block in (*BLOCKS, "head"):
        nb, ob = getattr(new, block), getattr(old, block)
        convs_n = [m for m in nb.modules() if isinstance(m, nn.Conv2d)]
        convs_o = [m for m in ob.modules() if isinstance(m, nn.Conv2d)]
        bns_n = [m for m in nb.modules() if isinstance(m, nn.BatchNorm2d)]
        bns_o = [m for m in ob.modules() if isinstance(m, nn.BatchNorm2d)]
        if block == "enc1":  # RGB, [height], shape planes: the old channels in the new layout
            in_index = [
                *range(old.image_channels),
                *range(new.image_channels, new.image_channels + new.shape_inputs),
            ]
        else:
            in_index = _old_to_new(old.input_segments(block), new.input_segments(block))
        for cn, co in zip(convs_n, convs_o, strict=True):
            out_old = co.out_channels
            cn.weight[:out_old] = 0.0  # old outputs read nothing from added inputs
            cn.weight[:out_old, in_index] = co.weight
            if co.bias is not None:
                cn.bias[:out_old] = co.bias
            in_index = list(range(out_old))  # the block's second conv reads the first's output
        for bn_n, bn_o in zip(bns_n, bns_o, strict=True):
            c = bn_o.num_features
            for name in ("weight", "bias", "running_mean", "running_var"):
                getattr(bn_n, name)[:c] = getattr(bn_o, name)
            bn_n.num_batches_tracked.copy_(bn_o.num_batches_tracked)


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """A copy of `net` for inference with each BatchNorm folded into the convolution before it.

    At inference BatchNorm is a fixed affine map per channel, so it can live in the convolution's
    weights and bias: the same output (to float rounding) with one pass less over every feature
    map (`bench_density_ms`, alternating rounds in one process: 21.5 against 23.5 ms, ~9 %).
    """
    folded = copy.deepcopy(net).eval()
    for seq in [m for m in folded.modules() if isinstance(m, nn.Sequential)]:
        for i in range(len(seq) - 1):
            conv, bn = seq[i], seq[i + 1]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, padding=conv.padding)
            with torch.no_grad():
                fused.weight.copy_(conv.weight * scale[:, None, None, None])
                bias = conv.bias if conv.bias is not None else torch.zeros_like(scale)
                fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
            seq[i], seq[i + 1] = fused, nn.Identity()
    return folded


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
        """What inference computes in: bfloat16 on a CPU that has it (about 60 % of float32's time
        on this project's machine, counts +0.2 % on average: docs/density.md *Half-turn averaging
        and bfloat16 inference*), else float32."""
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
        """Average each prediction with that of the image turned by 180° (a second pass): the
        committed model's unseen-type count error 6.3 → 5.9 %, but its rough grabs came up empty
        more often (7.25 % against 4.25 % of 400), so off by default (docs/density.md, *Half-turn
        averaging*)."""

    @property
    def target_part_px(self) -> float:
        return float(self.meta.get("target_part_px", TARGET_PART_PX))

    @property
    def count_calibration(self) -> float:
        """Factor on the network's output, fit at the end of training on the validation scenes
        (`perception.train_density.fit_count_calibration`); 1 for checkpoints without one."""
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


def save_checkpoint(path: Path, net: DensityUNet, meta: dict[str, Any]) -> None:
    """Write the weights (fp16, to keep the committed file small) and metadata."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().cpu().half() if v.is_floating_point() else v.cpu() for k, v in net.state_dict().items()
    }
    payload = {
        "format": CHECKPOINT_FORMAT,
        "arch": {
            "base": net.base,
            "widths": list(net.widths),
            "head_gain": net.head_gain,
            "shape_inputs": net.shape_inputs,
            "depth_input": net.depth_input,
        },
        "state_dict": state,
        "meta": {
            "target_part_px": TARGET_PART_PX,
            "density_scale": DENSITY_SCALE,
            "sigma_per_size": SIGMA_PER_SIZE,
            "net_sigma_per_size": NET_SIGMA_PER_SIZE,
            **meta,
        },
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


def write_part_calibrations(src: Path, dst: Path, calibrations: dict[str, PartCalibration]) -> None:
    """Copy checkpoint `src` to `dst` (may be the same file) with these parts' count calibrations
    added or replaced; the weights and other metadata are copied as they are."""
    load_checkpoint(src)  # the same checks and errors as for any use of it
    payload = torch.load(src, map_location="cpu", weights_only=True)
    meta = payload["meta"]
    stored = dict(meta.get("part_count_calibration", {}))
    stored.update({part: c.to_meta() for part, c in calibrations.items()})
    meta["part_count_calibration"] = dict(sorted(stored.items()))
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(dst)


def load_checkpoint(path: Path | str, device: str = "cpu", half_turn_average: bool = False) -> DensityModel:
    """Load a checkpoint written by `save_checkpoint` (`half_turn_average`: see `DensityModel`).

    Raises:
        CheckpointError: the file is missing, unreadable, not a density checkpoint, or its weights
            do not fit the architecture it names. The message names the command that makes one.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no density checkpoint there; {MAKE_ONE}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: unreadable ({type(exc).__name__}); {MAKE_ONE}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint (found {found!r}); {MAKE_ONE}")
    meta = payload.get("meta", {})
    if float(meta.get("density_scale", -1)) != DENSITY_SCALE:
        raise CheckpointError(
            f"{path}: density scale {meta.get('density_scale')} differs from this code's"
            f" {DENSITY_SCALE}; {MAKE_ONE}"
        )
    try:
        arch = payload["arch"]
        gain = float(arch.get("head_gain", HEAD_GAIN))
        widths = arch.get("widths")  # checkpoints before widths were configurable: from base
        net = DensityUNet(
            base=int(arch["base"]),
            head_gain=gain,
            shape_inputs=int(arch["shape_inputs"]),
            widths=None if widths is None else [int(c) for c in widths],
            depth_input=bool(arch.get("depth_input", False)),
        )
        net.load_state_dict(
            {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: weights do not match the network ({exc}); {MAKE_ONE}") from None
    try:
        return DensityModel(net, meta, device, half_turn_average)
    except (PerceptionError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: its part count calibrations are unreadable ({exc}); run `cell calibrate density` again"
        ) from None


def nominal_bin_view() -> ContainerView:
    """The bin as seen by the bin camera of `config/cell.yaml` (for benchmarks and defaults)."""
    from cell.runtime.config_loading import load_config

    repo = Path(__file__).resolve().parents[1]
    cfg = load_config(repo / "config" / "sim.yaml").config
    cam = cfg.cameras["bin_camera"]
    b = cfg.geometry.bin
    return ContainerView(
        intrinsics=cam.intrinsics.to_intrinsics(),
        t_base_cam=cam.t_base_cam,
        floor_center_m=tuple(b.floor_center_m),
        inner_size_m=tuple(b.inner_size_m),
        wall_height_m=b.wall_height_m,
    )


def bench_density_ms(
    model: DensityModel | None = None,
    *,
    part_extents_m: Sequence[float] | None = None,
    repeats: int = 20,
    threads: int = 1,
    view: ContainerView | None = None,
) -> dict[str, float | bool]:
    """Wall time of `DensityModel.predict` on a 640×480 frame: crop, rescale, network, read-back
    (and, for a depth model, the depth frame's heights; where the model holds a count calibration
    for the default part, the calibration's reading of the depth frame).

    The default part is the library's smallest (`config/parts`: the M3 nut, 6.35 mm), whose rescale
    makes the network's input largest: the worst case. One thread by default: on a busy 2-core machine
    two OpenMP threads thrash (measured 810 ms against 109 ms with one, load average 10).

    Returns:
        {"density_ms": median, "density_p90_ms": 90th percentile, "density_half_turn_average": the
        model's setting (twice the network time when on), "input_px": W×H of the network input,
        "count_calibrated": whether the calibration ran}.
    """
    torch.set_num_threads(threads)
    if model is None:
        repo = Path(__file__).resolve().parents[1]
        model = load_checkpoint(repo / "models" / "density.pt")
    view = view or nominal_bin_view()
    part_name = None
    if part_extents_m is None:
        from cell.base.parts import load_library

        library = load_library(Path(__file__).resolve().parents[1] / "config" / "parts")
        smallest = min(library.values(), key=lambda p: p.size_m)
        part_extents_m, part_name = smallest.extents_m, smallest.name
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (view.intrinsics.height, view.intrinsics.width, 3), dtype=np.uint8)
    depth_m = view.floor_depth_m() - rng.uniform(0.0, 0.02, frame.shape[:2]).astype(np.float32)
    size_m = max(part_extents_m)
    for _ in range(3):
        res = model.predict(frame, view, size_m, part_extents_m, depth_m, part_name)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = model.predict(frame, view, size_m, part_extents_m, depth_m, part_name)
        times.append((time.perf_counter() - t0) * 1000.0)
    return {
        "density_ms": float(np.median(times)),
        "density_p90_ms": float(np.percentile(times, 90)),
        "density_half_turn_average": model.half_turn_average,
        "input_px": float(res.density.shape[0] * res.density.shape[1]),
        "threads": float(threads),
        "count_calibrated": res.count_features is not None,
    }
