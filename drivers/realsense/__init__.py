"""Intel RealSense RGB-D camera: `options` (config, no SDK), `camera` (pyrealsense2)."""
