"""Ground truth of a rendered pile: where each part is in the image and how much of it counts.

A part *counts* by how much of it the camera sees: the fraction of its own silhouette (the part
drawn alone, `silhouette_px`) that is visible in the segmentation render of the pile
(`visible_px`), through the ramp of `counted_weight` (0 up to 25 %, 1 from 75 %). Parts buried
under the pile cannot be counted from an image, and the rough grab only cares about the top.
`measure_pile` gathers these per part, with each part's image dot (its centre projected) and
whether it lies in the bin; the density target built on them belongs to the perception side.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from sim_backend.rendering import OffscreenRenderer

COUNTED_FRACTION_RAMP = (0.25, 0.75)
"""A part counts 0 when at most 25 % of its own silhouette is visible, 1 from 75 %, linearly between."""
IN_BIN_MARGIN_M = 0.003


@dataclass(frozen=True)
class PileTruth:
    """Per part (N): image dot, visible and silhouette pixels, counted weight, in the bin or not."""

    dots_uv: np.ndarray  # N×2 px
    visible_px: np.ndarray
    silhouette_px: np.ndarray
    weight: np.ndarray  # 0–1, `counted_weight`
    visible: np.ndarray  # weight > 0
    in_bin: np.ndarray


def silhouette_px(
    renderer: OffscreenRenderer,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    body_ids: np.ndarray,
    uv: np.ndarray,
    radius_px: np.ndarray,
) -> np.ndarray:
    """Each part's unoccluded silhouette in pixels (inside the frame): what the camera would see of it alone.

    Parts are drawn alone in batches whose image discs (`radius_px` around `uv`) do not overlap,
    one segmentation render per batch, so a pile takes far fewer renders than it has parts.
    """
    n = len(body_ids)
    batches: list[list[int]] = []
    for i in range(n):
        for batch in batches:
            d = np.hypot(*(uv[batch] - uv[i]).T)
            if np.all(d > radius_px[batch] + radius_px[i]):
                batch.append(i)
                break
        else:
            batches.append([i])
    full_px = np.zeros(n, np.int64)
    for batch in batches:
        shown = np.isin(model.geom_bodyid, body_ids[batch])
        geom_id = renderer.segmentation_of_geoms(data, camera, shown)
        body = model.geom_bodyid[geom_id[geom_id >= 0]]
        full_px[batch] = np.bincount(body, minlength=model.nbody)[body_ids[batch]]
    return full_px


def part_px_at_floor(
    size_m: float, fx: float, t_base_cam: np.ndarray, floor_center_m: Sequence[float]
) -> float:
    """The part's size in pixels when lying at the container floor's centre."""
    p = np.asarray(floor_center_m, float) - t_base_cam[:3, 3]
    depth = float(p @ t_base_cam[:3, 2])
    return size_m * fx / depth


def counted_weight(visible_px: np.ndarray, silhouette_px: np.ndarray) -> np.ndarray:
    """How much each part counts (0–1): a ramp over the visible fraction of its own silhouette.

    The fraction is the same measure for every shape, so a part type the network never saw is
    counted by the same rule (a threshold on pixels relative to the part's size², by contrast,
    counts a flat washer and a thin pin at very different visible fractions). The ramp
    (`COUNTED_FRACTION_RAMP`) instead of a hard threshold keeps the label a smooth function of
    the image: a part half hidden counts ½.
    """
    lo, hi = COUNTED_FRACTION_RAMP
    fraction = np.asarray(visible_px, float) / np.maximum(np.asarray(silhouette_px, float), 1.0)
    return np.clip((fraction - lo) / (hi - lo), 0.0, 1.0)


def measure_pile(
    renderer: OffscreenRenderer,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    body_ids: np.ndarray,
    geom_id: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    t_base_cam: np.ndarray,
    size_m: float,
    bin_inner_size_m: Sequence[float],
) -> PileTruth:
    """The ground truth of the parts `body_ids`, from the pile's segmentation render `geom_id`.

    `intrinsics` is (fx, fy, cx, cy) of `camera`, `t_base_cam` its pose; the bin is centred on
    the world origin with its floor at z = 0."""
    fx, fy, cx, cy = intrinsics
    centres = data.xpos[body_ids]
    t_cam_base = np.linalg.inv(t_base_cam)
    cam = centres @ t_cam_base[:3, :3].T + t_cam_base[:3, 3]
    uv = np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], 1)

    body_of_pixel = np.where(geom_id >= 0, model.geom_bodyid[np.maximum(geom_id, 0)], -1)
    px_per_body = np.bincount(body_of_pixel[body_of_pixel >= 0].ravel(), minlength=model.nbody)
    visible_px = px_per_body[body_ids]
    size_px_at_depth = size_m * fx / np.maximum(cam[:, 2], 1e-3)
    silhouette = silhouette_px(renderer, model, data, camera, body_ids, uv, size_px_at_depth)
    weight = counted_weight(visible_px, silhouette)
    in_bin = (
        (np.abs(centres[:, 0]) < bin_inner_size_m[0] / 2 + IN_BIN_MARGIN_M)
        & (np.abs(centres[:, 1]) < bin_inner_size_m[1] / 2 + IN_BIN_MARGIN_M)
        & (centres[:, 2] > -0.01)
    )
    return PileTruth(uv, visible_px, silhouette, weight, weight > 0.0, in_bin)
