"""The gripper's pneumatic fingers: regulator pressure through a first-order lag to an aperture.

The real gripper's fingers open with the pressure the regulator delivers, which follows its
setpoint with a lag, and the pressure-to-aperture curve is the gripper's own calibration. The
sim drives its two finger position actuators from this model: `PneumaticFingers.update` advances
the lag by one physics step and returns the actuator target. Its state (`PneumaticState`) is a
plain dataclass so the world can snapshot it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class PneumaticState:
    setpoint_kpa: float = 0.0
    pressure_kpa: float = 0.0


class PneumaticFingers:
    """First-order pneumatic lag on the regulator's pressure, and the sim's *true* pressure →
    aperture calibration driving the two finger position actuators."""

    def __init__(
        self, calibration: list[tuple[float, float]], lag_tau_s: float, neutral_aperture_m: float
    ) -> None:
        table = np.array(calibration, dtype=float)
        self.cal_kpa = table[:, 0]
        self.cal_aperture_m = table[:, 1] * 1e-3
        self.lag_tau_s = lag_tau_s
        self.neutral_aperture_m = neutral_aperture_m
        self.state = PneumaticState()

    def aperture_for(self, pressure_kpa: float) -> float:
        return float(np.interp(pressure_kpa, self.cal_kpa, self.cal_aperture_m))

    def update(self, dt_s: float) -> float:
        """Advance the lag by `dt_s`; returns the finger actuator target (m, per finger)."""
        st = self.state
        st.pressure_kpa += (st.setpoint_kpa - st.pressure_kpa) * (1.0 - math.exp(-dt_s / self.lag_tau_s))
        return (self.aperture_for(st.pressure_kpa) - self.neutral_aperture_m) / 2.0
