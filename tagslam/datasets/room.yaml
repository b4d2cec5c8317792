# A small room with tags on its four walls, filmed by a hand-held camera: smooth random 6-DoF
# motion looking round at the walls. No wheel odometry.
name: room
description: >-
  Room 5 m x 4 m x 2.5 m, two rows of tags on every wall (larger ones on the south wall), a
  hand-held camera wandering near the middle and turning round twice in 40 s.
frame_rate: 10.0
max_frames: 500
start_stamp: 0.0
camera:
  name: handheld
  width: 640
  height: 480
  intrinsics: [525.0, 525.0, 319.5, 239.5]
  distortion: [0.05, -0.1, 0.001, -0.001, 0.0]
  mount:                          # the "robot" is the hand-held body; camera at its origin
    position: [0.0, 0.0, 0.0]
    rpy_deg: [0.0, 0.0, 0.0]
tags:
  family: tag36h11
  size: 0.2
  first_id: 100
  spacing: default
  spacings: {dense: 0.5, default: 0.7, sparse: 1.2}
  end_margin: 0.3
  placement_sigma_m: 0.003
  placement_sigma_deg: 0.5
world:
  walls:                          # counter-clockwise; "left" of each is into the room
    - {name: south, start: [0.0, 0.0], end: [5.0, 0.0], facing: left, heights: [1.1, 1.7], size: 0.24}
    - {name: east, start: [5.0, 0.0], end: [5.0, 4.0], facing: left, heights: [1.1, 1.7]}
    - {name: north, start: [5.0, 4.0], end: [0.0, 4.0], facing: left, heights: [1.1, 1.7]}
    - {name: west, start: [0.0, 4.0], end: [0.0, 0.0], facing: left, heights: [1.1, 1.7]}
trajectory:
  type: handheld
  handheld:
    duration: 40.0
    center: [2.5, 2.0, 1.4]
    extent: [1.0, 0.8, 0.2]
    yaw_start_deg: -90.0          # facing the south wall
    yaw_rate_deg: 18.0
    yaw_wander_deg: 30.0
    pitch_deg: 8.0
    roll_deg: 4.0
    period_range_s: [6.0, 25.0]
    components: 3
odometry:
  enabled: false
# No laser: a hand-held camera is no planar robot, so simulate --with-laser refuses this scenario.
detections:
  pixel_sigma: 0.5
  min_side_px: 12.0
  max_view_angle_deg: 75.0
  border_px: 2.0
  min_depth_m: 0.1
render:
  supersample: 4
  quiet_zone_cells: 1
  blur_sigma: 0.8
  noise_sigma: 2.0
  jpeg_quality: 92
