"""Reflow: sweep what is left on the manipulation tray off its open (−y) edge back into the bin,
so the next rough grab starts from an empty tray. The sweep lanes come from the last
segmentation of the tray (trees.geometry); a tray found empty gives an empty motion.
"""

from __future__ import annotations

import math

import numpy as np
from py_trees.common import Status

from cell.runtime.motions import Step, push_steps
from trees import keys
from trees.behaviours.base import MotionBehaviour
from trees.geometry import instance_centres, reflow_lanes


class Reflow(MotionBehaviour):
    """Sweep what is left on the manipulation tray off its open (−y) edge back into the bin.

    One straight stroke per lane of parts, fingers closed with the closing axis along the stroke
    (the fingers' width is the blade), from behind the parts to past the open edge."""

    stage_name = "reflow"
    touches_tray = True
    READS = (keys.TRAY_SEGMENTATION,)

    def plan(self) -> list[Step] | str:
        seg = self.get(keys.TRAY_SEGMENTATION)
        centres, _ = instance_centres(seg)
        self._lanes = 0
        if len(centres) == 0:
            return []
        cell = self.ctx.cell
        tray = cell.config.geometry.manipulation_tray
        g = cell.config.gripper
        margin = g.finger_width_m / 2 + 0.002
        lanes = reflow_lanes(centres, tray, g.finger_width_m, margin)
        cx, cy, floor_z = tray.floor_center_m
        y_back = cy + tray.inner_size_m[1] / 2 - g.finger_thickness_m * 2 - 0.002
        y_out = cy - tray.inner_size_m[1] / 2 - 0.01
        closed = cell.gripper.pressure_for_aperture(cell.gripper.min_aperture_m)
        steps: list[Step] = []
        for x in lanes:
            ys = centres[np.abs(centres[:, 0] - x) < g.finger_width_m][:, 1]
            start_y = min(y_back, float(ys.max()) + 0.012) if len(ys) else y_back
            steps += push_steps(
                cell,
                (x, start_y),
                (x, y_out),
                tip_z_m=floor_z + 0.0005,
                yaw=-math.pi / 2,
                speeds=self.ctx.speeds,
                pressure_kpa=closed,
                label="reflow",
            )
        self._lanes = len(lanes)
        return steps

    def on_done(self) -> Status:
        self.feedback_message = f"swept {self._lanes} lane(s)"
        return Status.SUCCESS
