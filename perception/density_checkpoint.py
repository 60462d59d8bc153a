"""Density checkpoints on disk: writing, reading with its checks, and adding count calibrations.

A checkpoint holds the network's architecture (`perception.density_net.DensityUNet` arguments),
its weights in fp16 (to keep the committed file small) and the metadata inference needs (the
target part size, density scale, count calibrations). Reading checks the format tag and the
density scale before building the network, so a stale or foreign file fails with a
`CheckpointError` naming the command that makes a new one rather than with wrong counts;
checkpoints written before the widths or the depth input were configurable are read with their
defaults.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from cell.base.errors import CheckpointError, PerceptionError
from perception.count_calibration import PartCalibration
from perception.density import (
    DENSITY_SCALE,
    MAKE_ONE,
    NET_SIGMA_PER_SIZE,
    SIGMA_PER_SIZE,
    TARGET_PART_PX,
    DensityModel,
)
from perception.density_net import HEAD_GAIN, DensityUNet

CHECKPOINT_FORMAT = "twostage-density/2"
"""/2: BatchNorm, whole-image inference, shape inputs, count calibration (/1: GroupNorm, tiled)."""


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
