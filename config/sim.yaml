# Every device on its MuJoCo backend. To bring up real hardware, change one line per device
# (see hil.yaml): e.g. `arm: {backend: ur_rtde, host: 192.168.1.10}`.
include: cell.yaml
devices:
  arm: {backend: sim}
  regulator: {backend: sim}
  bin_camera: {backend: sim}
  tray_camera: {backend: sim}
sim:
  seed: 0
  bin_part: m5_nut
  bin_count: 150
