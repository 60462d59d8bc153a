"""The soft two-finger gripper, modelled on top of the pressure regulator.

Positive pressure closes the fingers, negative opens them. The calibration table maps
pressure (kPa) to the aperture between the fingertips (mm); between entries it interpolates
linearly, as the paper maps actuation pressure linearly from the contact distance.
"""

from __future__ import annotations

import numpy as np

from cell.base.config import GripperConfig
from cell.base.errors import SafetyLimitError
from cell.base.hal import PressureRegulator


class SoftGripper:
    def __init__(self, regulator: PressureRegulator, config: GripperConfig) -> None:
        self.regulator = regulator
        self.config = config
        table = np.array(config.calibration, dtype=float)
        self._pressure_kpa = table[:, 0]
        self._aperture_m = table[:, 1] * 1e-3
        self._setpoint_kpa = 0.0

    @property
    def max_aperture_m(self) -> float:
        return float(self._aperture_m[0])

    @property
    def min_aperture_m(self) -> float:
        return float(self._aperture_m[-1])

    def pressure_for_aperture(self, aperture_m: float) -> float:
        """Pressure (kPa) that gives `aperture_m`. Raises SafetyLimitError outside the table."""
        lo, hi = self.min_aperture_m, self.max_aperture_m
        if not lo - 1e-9 <= aperture_m <= hi + 1e-9:
            raise SafetyLimitError(
                f"gripper aperture {aperture_m * 1e3:.1f} mm is outside the calibrated range "
                f"{lo * 1e3:.1f}…{hi * 1e3:.1f} mm (gripper.calibration in cell.yaml)"
            )
        # np.interp needs increasing x: apertures decrease with pressure, so flip both.
        return float(np.interp(aperture_m, self._aperture_m[::-1], self._pressure_kpa[::-1]))

    def aperture_for_pressure(self, pressure_kpa: float) -> float:
        return float(np.interp(pressure_kpa, self._pressure_kpa, self._aperture_m))

    def open_to(self, aperture_m: float) -> float:
        """Open (or close) to `aperture_m`; returns the pressure setpoint sent."""
        return self.set_pressure(self.pressure_for_aperture(aperture_m))

    def open_wide(self) -> float:
        return self.set_pressure(float(self._pressure_kpa[0]))

    def close_on(self, width_m: float) -> float:
        """Close on a part `width_m` wide, squeezing `squeeze_m` past its surface."""
        target = max(width_m - self.config.squeeze_m, self.min_aperture_m)
        return self.set_pressure(self.pressure_for_aperture(target))

    def close_fully(self) -> float:
        return self.set_pressure(float(self._pressure_kpa[-1]))

    def vent(self) -> None:
        self._setpoint_kpa = 0.0
        self.regulator.vent()

    def settled(self) -> bool:
        """The measured pressure is within tolerance of the last setpoint."""
        return abs(self.regulator.pressure() - self._setpoint_kpa) <= self.config.settle_tolerance_kpa

    def aperture_m(self) -> float:
        """The aperture the calibration predicts for the measured pressure."""
        return self.aperture_for_pressure(self.regulator.pressure())

    @property
    def setpoint_kpa(self) -> float:
        return self._setpoint_kpa

    def set_pressure(self, pressure_kpa: float) -> float:
        """Send a raw setpoint (kPa) and remember it for `settled()`."""
        self.regulator.set_pressure(pressure_kpa)
        self._setpoint_kpa = pressure_kpa
        return pressure_kpa
