"""The density model's count on the sim cell's own bin piles, against the ground truth.

A research check, not part of the cell (docs/density.md, *Count calibration per part*): the sim
cell's `reset_bin` piles are placed on a grid and settled with the bin's heavy part damping, unlike
the synthetic scenes the network and its calibrations were fit on. Each pile is captured by the
cell's bin camera and counted by the model with and without the part's count calibration; the
ground truth counts each part in the bin by the synthetic scenes' rule (`counted_weight`: the
visible fraction of its own silhouette).

    python3 scripts/cell_pile_counts.py PART COUNT PILES SEED [MODEL]

prints one JSON line per pile and a summary line.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

import sim_backend  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from cell.base.geometry import project_points, yaw_of_pose
from cell.base.hal import Pose
from cell.runtime.config_loading import load_config
from cell.runtime.factory import build_cell
from cell.runtime.motions import MotionRunner, RunState, Speeds, transfer_to
from perception.density import container_mask, load_checkpoint
from perception.views import view_of
from sim_backend.synth_density import OffscreenRenderer, counted_weight, silhouette_px


def main(part: str, count: int, piles: int, seed: int, model_path: str = "models/density.pt") -> None:
    loaded = load_config(Path("config/sim.yaml"))
    cfg = loaded.config
    cell = build_cell(loaded, seed=seed, bin_part=part, bin_count=count)
    world = cell.sim.world
    model = load_checkpoint(model_path)
    spec = cell.library[part]
    cam = cfg.cameras["bin_camera"]
    view = view_of(cam.intrinsics.to_intrinsics(), cam.t_base_cam, cfg.geometry.bin)
    b = cfg.geometry.bin
    cell.connect()
    clear = Pose.from_list(cam.clear_pose_in_base or cfg.geometry.home_pose)
    speeds = Speeds.from_cell(cell, 1.0)
    run = MotionRunner(cell, transfer_to(cell, clear.x, clear.y, yaw_of_pose(clear), speeds))
    run.start()
    while run.poll() is RunState.RUNNING:
        cell.clock.advance(cfg.sim.tick_s)
    cell.cameras["bin_camera"].capture()  # the camera's own GL context first
    w, h = view.intrinsics.width, view.intrinsics.height
    renderer = OffscreenRenderer(w, h)
    renderer.bind(world.model)
    m, d = world.model, world.data
    mask = container_mask(view, (0, 0, w, h), (h, w))
    rows = []
    for pile in range(piles):
        world.reset_bin(part, count, seed + pile)
        frame = cell.cameras["bin_camera"].capture()
        res = model.predict(frame.color, view, spec.size_m, spec.extents_m, frame.depth_m, part_name=part)
        bodies = np.asarray(world._ids.part_bodies)  # noqa: SLF001  (a research script)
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
        size_px = spec.size_m * view.intrinsics.fx / uvz[:, 2]
        silhouette = silhouette_px(renderer, m, d, "bin_camera", bodies, uvz[:, :2], size_px)
        weight = counted_weight(visible, silhouette)
        u = np.clip(np.round(uvz[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(uvz[:, 1]).astype(int), 0, h - 1)
        row = {
            "pile": pile,
            "gt": float(weight[mask[v, u]].sum()),
            "calibrated": res.count,
            "network": res.network_count,
            "factor": res.calibration_factor,
            "in_bin": int(inside.sum()),
        }
        rows.append(row)
        sys.stdout.write(json.dumps(row) + "\n")

    def error(key: str) -> float:
        return 100 * float(np.mean([abs(r[key] - r["gt"]) / r["gt"] for r in rows]))

    sys.stdout.write(
        f"{part} ×{count}, {piles} piles: network alone {error('network'):.1f} %,"
        f" calibrated {error('calibrated'):.1f} %\n"
    )


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), *sys.argv[5:6])
