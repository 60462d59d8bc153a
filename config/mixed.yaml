# The first bring-up step: the real pressure regulator on the bench, everything else simulated.
# As written it talks to the regulator emulator started by hand (docs/hardware.md):
#   python -m tests.drivers.regulator_emulator --tcp 127.0.0.1:5020
# For the real device, put its IP address (and port 502) below.
include: cell.yaml
devices:
  arm: {backend: sim}
  regulator:
    backend: modbus_tcp
    host: 127.0.0.1
    port: 5020
    register_map: festo_pgva
    min_pressure_kpa: -45.0
    max_pressure_kpa: 45.0
  bin_camera: {backend: sim}
  tray_camera: {backend: sim}
sim:
  seed: 0
  bin_part: m5_nut
  bin_count: 150
