"""Modbus pressure regulator: `options` and `register_maps` (config, no SDK), `regulator` (pymodbus)."""
