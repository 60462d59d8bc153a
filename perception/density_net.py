"""The density U-Net: its blocks and widths, and two exact transformations of a trained one.

`DensityUNet` is a three-level U-Net with BatchNorm whose block widths are configurable
(`BLOCKS`, `check_widths`). `grow_into` copies a trained network into a wider one (or one that
adds the depth input) so that the wider one starts out computing the same output, which lets a
fine-tune widen a model without losing what it learnt; `fold_batchnorm` folds each BatchNorm into
the convolution before it, the form inference runs in. Only the architecture lives here: what the
network is fed is `perception.density`, how it is stored `perception.density_checkpoint`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn

HEAD_GAIN = 3.0
"""Fixed gain on the head: scaled densities reach a few counts per pixel in a pile, and Adam moves a
weight by about lr per step, so without it the output needs thousands of steps just to reach the
right scale."""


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
    the whole bin in one pass. A per-image normalisation (GroupNorm) would not: its statistics
    differ between a crop and a whole bin with its walls and background, so a full-image pass
    would miscount and the image would have to run in overlapping tiles.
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
    map.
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
