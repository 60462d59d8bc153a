"""MuJoCo implementation of the cell's HAL, and synthetic data rendering.

MuJoCo renders headless on the CPU through EGL (Mesa); the default is set here, before any
module imports `mujoco`, so neither CI nor a user has to export it.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
