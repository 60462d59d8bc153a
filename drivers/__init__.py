"""Real devices behind the HAL, one package per device: `ur` (ur_rtde), `modbus_regulator`
(pymodbus), `realsense` (pyrealsense2). Each package's `options` module is the device's config
and imports no vendor SDK, so a config is validated without the hardware extras installed."""
