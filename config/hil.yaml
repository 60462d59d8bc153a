# Hardware in the loop: every device real. Same cell geometry, safety limits and gripper
# calibration as the simulation (cell.yaml); only the backends differ.
#
# Bring-up, one device at a time (docs/hardware.md):  cell check --config config/hil.yaml
# After a protective stop, once the cause is cleared:  cell recover --config config/hil.yaml
include: cell.yaml
devices:
  arm:
    backend: ur_rtde
    host: 192.168.1.10          # the controller's IP; the robot must be in remote control
    rtde_frequency_hz: 125.0    # e-Series allows up to 500
    connect_timeout_s: 3.0      # a mute controller fails here instead of hanging ur_rtde
    stale_after_s: 0.5          # RTDE timestamp frozen this long = connection lost
  regulator:
    backend: modbus_tcp         # or modbus_rtu with serial_port: /dev/ttyUSB0, baudrate, parity
    host: 192.168.1.20
    port: 502
    device_id: 1
    register_map: festo_pgva    # or an inline map: {setpoint: {address: …}, actual: {…}, device_min_kpa: …}
    min_pressure_kpa: -45.0     # the PGVA-1 range is −450…+450 mbar
    max_pressure_kpa: 45.0
    timeout_s: 0.5
    retries: 2
  bin_camera:
    backend: realsense
    serial: "000000000001"      # `rs-enumerate-devices -s` lists the serials
    width: 640
    height: 480
    fps: 30
    warmup_frames: 15
  tray_camera:
    backend: realsense
    serial: "000000000002"
    width: 640
    height: 480
    fps: 30
    warmup_frames: 15
