# The cell: geometry in the robot base frame (metres), cameras, motion, safety, gripper.
# A device file (sim.yaml, hil.yaml) includes this one and names each device's backend.
#
# Layout (top view, +x away from the robot, +y to its left):
#   bin (y -0.20 … -0.10)  |  manipulation tray (y -0.099 … 0.029, open towards the bin)
#   placing tray beside the manipulation tray in +x (x 0.54 … 0.61), both seen by tray_camera
geometry:
  bin:
    floor_center_m: [0.45, -0.15, 0.0]
    inner_size_m: [0.13, 0.10]
    wall_height_m: 0.06
    wall_thickness_m: 0.005
  manipulation_tray:
    # Its floor sits above the bin's rim and its -y edge (open, no wall) ends over the bin's
    # wall, so reflow sweeps parts off that edge into the bin. (An edge reaching into the bin's
    # opening catches the open fingers of rough grabs near that wall.)
    floor_center_m: [0.45, -0.035, 0.07]
    inner_size_m: [0.13, 0.128]
    wall_height_m: 0.015
    wall_thickness_m: 0.005
  placing_tray:
    floor_center_m: [0.575, -0.035, 0.05]
    inner_size_m: [0.07, 0.10]
    wall_height_m: 0.02
    wall_thickness_m: 0.005
  # Out of both cameras' views: the arm waits here while a camera looks.
  home_pose: [0.33, 0.08, 0.20, 3.14159265, 0.0, 0.0]

# The rough stage's density U-Net (docs/density.md; paths relative to the top config file).
# `cell run --rough density` runs it; `--rough auto` (the default) runs task.rough_estimator.
models:
  density: ../models/density.pt

cameras:
  # Overhead D415-like cameras looking straight down (optical z = base -z, image u = base +x,
  # image v = base -y).
  bin_camera:
    intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, cx: 320.0, cy: 240.0}
    pose_in_base: [0.45, -0.15, 0.36, 3.14159265, 0.0, 0.0]
    depth_range_m: [0.15, 1.0]
    # Over the manipulation tray at transfer height: out of this camera's view, one short move
    # from the bin.
    clear_pose_in_base: [0.45, -0.035, 0.14, 3.14159265, 0.0, 0.0]
  tray_camera:
    intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, cx: 320.0, cy: 240.0}
    pose_in_base: [0.48, -0.035, 0.34, 3.14159265, 0.0, 0.0]
    depth_range_m: [0.15, 1.0]
    # Over the bin at transfer height: out of this camera's view, where the next rough grab starts.
    clear_pose_in_base: [0.45, -0.15, 0.14, 3.14159265, 0.0, 0.0]

motion:
  # Speeds at 100 %; `cell run --speed 0.3` scales speed, acceleration and approach speed.
  speed_mps: 1.0
  accel_mps2: 3.0
  approach_speed_mps: 0.25
  push_speed_mps: 0.3
  approach_height_m: 0.03
  transfer_height_m: 0.14
  settle_s: 0.05
  # The pipelined cycle (task.pipelined) rounds the via points of its moveL paths within this.
  blend_radius_m: 0.02

safety:
  workspace_min_m: [0.25, -0.35, -0.005]
  workspace_max_m: [0.70, 0.35, 0.50]
  max_speed_mps: 1.5
  max_accel_mps2: 6.0
  max_tilt_deg: 5.0
  pressure_min_kpa: -80.0
  pressure_max_kpa: 60.0

gripper:
  # Aperture between the fingertips as a function of regulator pressure (measured on the bench
  # for a real gripper). Negative pressure opens, positive closes; past 0 mm the fingers press.
  calibration:
    - [-80.0, 36.0]
    - [-60.0, 30.0]
    - [0.0, 12.0]
    - [40.0, 0.0]
    - [60.0, -6.0]
  finger_thickness_m: 0.002
  finger_width_m: 0.010
  finger_length_m: 0.025
  # The body above the fingers from above, [along the closing axis, across]: it must clear the
  # bin's walls when the open fingers reach into the pile (the sim's housing has this size).
  body_footprint_m: [0.048, 0.024]
  squeeze_m: 0.004
  settle_tolerance_kpa: 3.0
  tcp_to_tip_m: 0.0

task:
  target_count: 1
  max_rough_grabs: 3
  singulation_budget: 8
  max_fine_attempts: 4
  # density (the U-Net of models.density, the default) or depth (the heuristic). How many parts
  # its grabs hold: `cell eval density-grabs` (docs/density.md, Rough grabs in the sim cell).
  rough_estimator: density
  # true: the U-Net averages its prediction with that of the frame turned 180°: it counts unseen
  # part types a little better, but its rough grabs came up empty more often in the sim and it
  # takes twice the network's time (docs/density.md, Half-turn averaging)
  density_half_turn: false
  # true: after a pick the other parts stay on the manipulation tray and the next cycle starts
  # there (no rough grab while the tray has parts; reflow only when the fine stage gives a load
  # up). false: the paper's cycle, leftovers reflowed after every pick (`cell experiment compare`
  # always runs it so). Keeping them roughly halves the sim's cycle time (README, Results).
  keep_tray_leftovers: true
  # true: look while the arm moves (frames taken on the way, perception beside the motion,
  # blended moves; docs/throughput.md). false: the strictly sequential cycle.
  pipelined: true

# Camera calibration (docs/calibration.md): `cell calibrate cameras` moves a ChArUco board held
# by the tool through `views` poses under each camera and writes the cameras' poses to a file;
# a device file names that file (`calibration: {file: ...}`) and its poses replace
# `cameras.*.pose_in_base` when the config is loaded.
calibration:
  board_squares: [7, 5]
  board_square_m: 0.02
  board_marker_m: 0.015
  board_dictionary: DICT_5X5_100
  # The board's frame in the TCP frame (tool z down): printed face up at the fingertips' height,
  # beside the gripper (board x 3-17 cm along the tool's x), so nothing above it hides it from a
  # camera and it stays clear of the containers below.
  board_in_tool: [0.03, -0.05, 0.0, 0.0, 0.0, 0.0]
  board_in_tool_tolerance_m: 0.003
  views: 20
  min_views: 8
  min_corners: 12
  max_tilt_deg: 5.0
  board_distance_m: [0.17, 0.23]
  speed_mps: 0.25
  max_residual_mm: 0.5
  max_residual_px: 0.6
  check_max_error_mm: 1.0
  container_moved_mm: 2.0

parts_dir: parts
