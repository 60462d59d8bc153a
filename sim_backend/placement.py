"""Where the world puts parts before physics settles them: a pile's drop poses, a part laid flat.

A bin pile is poured, not placed: `pile_drop_poses` spreads the parts over a grid of cells in
the bin, each cell wide enough for the part in any orientation, stacked in layers, in a random
cell order with a random jitter and a random orientation, so nothing overlaps at the start and
the settled pile is a heap with no trace of the grid. A tray scene is placed: `flat_pose` lays a
part in its most probable resting pose at a given (x, y, yaw). Both are pure geometry from a
seeded generator; `SimWorld` sets the poses and settles them.
"""

from __future__ import annotations

import math

import numpy as np

from cell.base.config import Container
from cell.base.parts import PartSpec
from sim_backend.scene import flat_rotation, part_frame_extents_m, quat_from_matrix


def pile_drop_poses(
    spec: PartSpec, count: int, container: Container, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(position, unit quaternion wxyz) of each of `count` parts dropped into `container`."""
    cx, cy, cz = container.floor_center_m
    size = float(np.linalg.norm(part_frame_extents_m(spec)))  # any orientation fits a cell
    cell_m = size * 1.05
    nx = max(1, int(container.inner_size_m[0] // cell_m))
    ny = max(1, int(container.inner_size_m[1] // cell_m))
    layers = math.ceil(count / (nx * ny))
    cells = rng.permutation(nx * ny * layers)[:count]
    jitter = (cell_m - size) / 2
    poses = []
    for c in cells:
        layer, rem = divmod(int(c), nx * ny)
        ix, iy = divmod(rem, ny)
        pos = np.array(
            [
                cx + (ix - (nx - 1) / 2) * cell_m + rng.uniform(-jitter, jitter),
                cy + (iy - (ny - 1) / 2) * cell_m + rng.uniform(-jitter, jitter),
                cz + (layer + 0.5) * cell_m + 0.002,
            ]
        )
        quat = rng.normal(size=4)
        poses.append((pos, quat / np.linalg.norm(quat)))
    return poses


def flat_pose(
    spec: PartSpec, x: float, y: float, yaw: float, floor_z: float
) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion wxyz) of the part in its most probable resting pose just above
    `floor_z`, its origin at (x, y), its footprint's length turned `yaw` from +x."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ flat_rotation(spec)
    origin_height_m = spec.resting_poses[0].origin_height_m
    return np.array([x, y, floor_z + origin_height_m + 3e-4]), np.array(quat_from_matrix(rot))
