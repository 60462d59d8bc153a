"""Real devices behind the HAL: UR arm (ur_rtde), pressure regulator (pymodbus), RealSense."""
