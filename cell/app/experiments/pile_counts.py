"""The density model's count on the sim cell's own bin piles, against the ground truth.

The network and its per-part count calibrations are fit on synthetic scenes; the sim cell's
`reset_bin` piles are laid out differently (placed on a grid and settled with the bin's heavy part
damping), so this checks the count where the cell uses it. Each pile is captured by the cell's bin
camera and counted by the model with and without the part's count calibration; the ground truth
counts each part in the bin by the synthetic scenes' rule (`counted_weight`: the visible fraction
of its own silhouette), read from an offscreen render of the same camera.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from cell.base.errors import CellError
from cell.base.geometry import project_points, yaw_of_pose
from cell.base.hal import Pose
from cell.runtime.config_loading import load_config
from cell.runtime.factory import Cell, build_cell
from cell.runtime.motions import MotionRunner, RunState, Speeds, transfer_to
from perception.density import container_mask
from perception.density_checkpoint import load_checkpoint
from perception.views import view_of
from sim_backend.pile_truth import counted_weight, silhouette_px
from sim_backend.rendering import OffscreenRenderer


def count_piles(
    config_path: Path,
    model_path: Path,
    *,
    part: str,
    count: int,
    piles: int,
    seed: int,
    on_pile: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """`piles` fresh piles of `count` × `part` (pile i seeded `seed + i`), each counted by the model
    and by the ground truth. Returns one row per pile (`gt`, `calibrated`, `network`, `factor`,
    `in_bin`) and the mean relative error of the network alone and of the calibrated count."""
    loaded = load_config(config_path)
    cfg = loaded.config
    cell = build_cell(loaded, seed=seed, bin_part=part, bin_count=count)
    if cell.sim is None:
        raise CellError(f"{config_path}: pile counts need the sim backend for every device")
    model = load_checkpoint(model_path)
    cam = cfg.cameras["bin_camera"]
    view = view_of(cam.intrinsics.to_intrinsics(), cam.t_base_cam, cfg.geometry.bin)
    cell.connect()
    try:
        _clear_view(cell)
        cell.cameras["bin_camera"].capture()  # the camera's own GL context first
        w, h = view.intrinsics.width, view.intrinsics.height
        renderer = OffscreenRenderer(w, h)
        renderer.bind(cell.sim.world.model)
        mask = container_mask(view, (0, 0, w, h), (h, w))
        rows = []
        for pile in range(piles):
            row = _count_pile(cell, model, view, renderer, mask, part=part, count=count, seed=seed + pile)
            rows.append({"pile": pile, **row})
            if on_pile is not None:
                on_pile(rows[-1])
    finally:
        cell.close()
    return {
        "part": part,
        "bin_count": count,
        "piles": piles,
        "seed": seed,
        "model": str(model_path),
        "network_error": relative_error(rows, "network"),
        "calibrated_error": relative_error(rows, "calibrated"),
        "rows": rows,
    }


def relative_error(rows: list[dict[str, Any]], key: str) -> float:
    """Mean |count − truth| / truth over the piles, for the count under `key`."""
    return float(np.mean([abs(r[key] - r["gt"]) / r["gt"] for r in rows]))


def _clear_view(cell: Cell) -> None:
    """The arm out of the bin camera's view (its clear pose), as the tree's SenseBin moves it."""
    cfg = cell.config
    cam = cfg.cameras["bin_camera"]
    clear = Pose.from_list(cam.clear_pose_in_base or cfg.geometry.home_pose)
    speeds = Speeds.from_cell(cell, 1.0)
    run = MotionRunner(cell, transfer_to(cell, clear.x, clear.y, yaw_of_pose(clear), speeds))
    run.start()
    while run.poll() is RunState.RUNNING:
        cell.clock.advance(cfg.sim.tick_s)


def _count_pile(
    cell: Cell,
    model: Any,
    view: Any,
    renderer: OffscreenRenderer,
    mask: np.ndarray,
    *,
    part: str,
    count: int,
    seed: int,
) -> dict[str, Any]:
    """One fresh pile: the model's counts from the bin camera's frame, and the ground truth."""
    assert cell.sim is not None
    world = cell.sim.world
    spec = cell.library[part]
    world.reset_bin(part, count, seed)
    frame = cell.cameras["bin_camera"].capture()
    res = model.predict(frame.color, view, spec.size_m, spec.extents_m, frame.depth_m, part_name=part)
    gt, in_bin = _truth_count(world, cell.config.geometry.bin, view, renderer, mask, spec.size_m)
    return {
        "gt": gt,
        "calibrated": res.count,
        "network": res.network_count,
        "factor": res.calibration_factor,
        "in_bin": in_bin,
    }


def _truth_count(
    world: Any, b: Any, view: Any, renderer: OffscreenRenderer, mask: np.ndarray, size_m: float
) -> tuple[float, int]:
    """The ground-truth count of the pile as the synthetic scenes count it (each pool body inside
    the bin weighted by the visible fraction of its silhouette, where its centre falls in the bin's
    image mask), and how many pool bodies are inside the bin."""
    m, d = world.model, world.data
    bodies = np.array([m.body(e.body_name).id for e in world.layout.pool], dtype=int)
    pos = d.xpos[bodies]
    inside = (
        (np.abs(pos[:, 0] - b.floor_center_m[0]) < b.inner_size_m[0] / 2)
        & (np.abs(pos[:, 1] - b.floor_center_m[1]) < b.inner_size_m[1] / 2)
        & (pos[:, 2] < b.floor_center_m[2] + b.wall_height_m)
    )
    bodies = bodies[inside]
    uvz = project_points(d.xpos[bodies], view.intrinsics, view.t_base_cam)
    _, _, geom_id = renderer.render(d, "bin_camera")
    visible = np.bincount(m.geom_bodyid[geom_id[geom_id >= 0]], minlength=m.nbody)[bodies]
    size_px = size_m * view.intrinsics.fx / uvz[:, 2]
    silhouette = silhouette_px(renderer, m, d, "bin_camera", bodies, uvz[:, :2], size_px)
    weight = counted_weight(visible, silhouette)
    w, h = view.intrinsics.width, view.intrinsics.height
    u = np.clip(np.round(uvz[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(uvz[:, 1]).astype(int), 0, h - 1)
    return float(weight[mask[v, u]].sum()), int(inside.sum())
