"""Fixtures shared by the perception tests."""

from __future__ import annotations

import numpy as np
import pytest

from cell.base.hal import Intrinsics
from perception.views import ContainerView


@pytest.fixture
def top_view() -> ContainerView:
    """The cell's bin camera 0.36 m straight above a 0.13 × 0.10 m bin centred at the origin
    (depth = 0.36 m − height)."""
    t = np.eye(4)
    t[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t[:3, 3] = [0.0, 0.0, 0.36]
    return ContainerView(
        intrinsics=Intrinsics(640, 480, 615.0, 615.0, 320.0, 240.0),
        t_base_cam=t,
        floor_center_m=(0.0, 0.0, 0.0),
        inner_size_m=(0.13, 0.10),
        wall_height_m=0.06,
    )
