"""Universal Robots arm: `options` (config, no SDK), `dashboard` (plain-socket probes), `arm` (ur_rtde)."""
