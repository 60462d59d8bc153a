"""Pure functions and models on images: density, segmentation, grasps, singulation planning.

No device I/O and no backend imports here: arrays in, dataclasses out.
"""
