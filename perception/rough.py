"""Rough-stage grasp estimation: where in the bin to grab *some* parts.

`RoughGraspEstimator` is the interface; the density U-Net (perception/density.py) and the depth
heuristic below both implement it. Each returns candidates best first, so a rough grab that
brought nothing can retry at the next one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from cell.base.hal import RGBDFrame
from perception.views import ContainerView


@dataclass(frozen=True)
class RoughGrasp:
    """A rough grab: fingertips descend to `tip_z_m` at (x_m, y_m) with the closing axis at `yaw_rad`."""

    x_m: float
    y_m: float
    tip_z_m: float
    yaw_rad: float
    expected_count: float
    score: float
    pixel: tuple[float, float]
    open_aperture_m: float | None = None  # None: open fully (a grab into the pile); else a lone part's
    close_aperture_m: float | None = None  # None: close fully; else a lone part's width less the squeeze


class RoughGraspEstimator(Protocol):
    name: str

    def propose(
        self,
        frame: RGBDFrame,
        view: ContainerView,
        *,
        part_size_m: float,
        open_aperture_m: float,
        max_candidates: int = 5,
        part_extents_m: Sequence[float] | None = None,
        part_name: str | None = None,
    ) -> list[RoughGrasp]:
        """Candidates best first; an empty list means the bin looks empty.

        `part_extents_m`: the part's bounding box (largest first), for estimators that use its shape;
        `part_name`: the library name, for estimators that hold per-part calibrations.
        """
        ...
