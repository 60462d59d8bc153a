"""What perception needs to know about a camera looking at a container: no devices, just numbers.

A `ContainerView` is built by the composition root from the cell config (camera intrinsics and
extrinsics, the container's floor and walls), so perception stays pure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.base.geometry import project_points
from cell.base.hal import Intrinsics


@dataclass(frozen=True)
class ContainerView:
    """A camera's view of one container (bin, manipulation tray or placing tray).

    Attributes:
        intrinsics: colour/depth intrinsics.
        t_base_cam: 4×4 pose of the optical frame (OpenCV) in the robot base frame.
        floor_center_m: centre of the container floor's top surface, base frame.
        inner_size_m: inner length along base x and y.
        wall_height_m: height of the walls above the floor.
    """

    intrinsics: Intrinsics
    t_base_cam: np.ndarray
    floor_center_m: tuple[float, float, float]
    inner_size_m: tuple[float, float]
    wall_height_m: float

    @property
    def floor_z_m(self) -> float:
        return self.floor_center_m[2]

    def floor_corners_base(self, margin_m: float = 0.0) -> np.ndarray:
        cx, cy, cz = self.floor_center_m
        hx, hy = self.inner_size_m[0] / 2 - margin_m, self.inner_size_m[1] / 2 - margin_m
        return np.array(
            [[cx - hx, cy - hy, cz], [cx + hx, cy - hy, cz], [cx + hx, cy + hy, cz], [cx - hx, cy + hy, cz]]
        )

    def region_mask(self, margin_m: float = 0.0) -> np.ndarray:
        """bool H×W: pixels that see the container's floor inside the walls (less a margin).

        Seen in perspective, the top of a wall closer to the image centre covers part of the
        floor, so the floor outline at floor height is intersected with the walls' inner outline
        at wall-top height."""
        import cv2

        shape = (self.intrinsics.height, self.intrinsics.width)
        mask = np.ones(shape, bool)
        for dz in (0.0, self.wall_height_m):
            corners = self.floor_corners_base(margin_m) + np.array([0.0, 0.0, dz])
            uv = project_points(corners, self.intrinsics, self.t_base_cam)[:, :2]
            poly = np.zeros(shape, np.uint8)
            cv2.fillPoly(poly, [np.round(uv).astype(np.int32)], 1)
            mask &= poly.astype(bool)
        return mask

    def floor_depth_m(self) -> np.ndarray:
        """float32 H×W: the depth each pixel would read on the (infinite) floor plane."""
        intr = self.intrinsics
        u, v = np.meshgrid(np.arange(intr.width, dtype=float), np.arange(intr.height, dtype=float))
        rays_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
        rot, origin = self.t_base_cam[:3, :3], self.t_base_cam[:3, 3]
        ray_z = rays_cam @ rot[2, :]
        with np.errstate(divide="ignore"):
            depth = (self.floor_z_m - origin[2]) / ray_z
        return np.where(ray_z < 0, depth, 0.0).astype(np.float32)

    def height_above_floor_m(self, depth_m: np.ndarray, origin_px: tuple[int, int] = (0, 0)) -> np.ndarray:
        """float32 H×W height of each observed point above the floor (0 where depth is invalid).

        `depth_m` is the depth frame, or a crop of it whose top left pixel is `origin_px` (u, v)."""
        intr = self.intrinsics
        h, w = depth_m.shape
        u, v = np.meshgrid(np.arange(w, dtype=float) + origin_px[0], np.arange(h, dtype=float) + origin_px[1])
        x = (u - intr.cx) / intr.fx * depth_m
        y = (v - intr.cy) / intr.fy * depth_m
        rot, origin = self.t_base_cam[:3, :3], self.t_base_cam[:3, 3]
        z_base = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * depth_m + origin[2]
        return np.where(depth_m > 0, z_base - self.floor_z_m, 0.0).astype(np.float32)

    def metres_per_pixel(self) -> float:
        """Approximate pixel footprint on the floor at the image centre."""
        depth = abs(self.t_base_cam[2, 3] - self.floor_z_m)
        return depth / self.intrinsics.fx


def view_of(intrinsics: Intrinsics, t_base_cam: np.ndarray, container: object) -> ContainerView:
    """A view from a `cell.base.config.Container`-like object (floor centre, inner size, wall height)."""
    return ContainerView(
        intrinsics=intrinsics,
        t_base_cam=np.asarray(t_base_cam, dtype=float),
        floor_center_m=tuple(container.floor_center_m),  # type: ignore[attr-defined]
        inner_size_m=tuple(container.inner_size_m),  # type: ignore[attr-defined]
        wall_height_m=float(container.wall_height_m),  # type: ignore[attr-defined]
    )
