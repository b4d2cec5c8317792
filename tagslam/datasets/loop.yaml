# A rectangular corridor loop driven twice, clockwise, so that the second lap revisits every tag
# of the first (loop closure). Tags on the outer walls, which the camera faces.
name: loop
description: >-
  Rectangular corridor loop, centreline 10 m x 6 m, 3 m wide; tags on the outer walls (which
  also close the corners, so there is no blind spot); the inner block hides what is behind
  it. Planar robot at 0.8 m/s, two laps clockwise, camera looking 70 deg left (outwards).
frame_rate: 10.0
max_frames: 800
start_stamp: 0.0
camera:
  name: kinect_rgb
  width: 640
  height: 480
  intrinsics: [525.0, 525.0, 319.5, 239.5]
  distortion: [0.05, -0.1, 0.001, -0.001, 0.0]
  mount:
    position: [0.1, 0.0, 0.4]
    rpy_deg: [0.0, 0.0, 70.0]
tags:
  family: tag36h11
  size: 0.16
  first_id: 0
  spacing: default
  spacings: {dense: 0.4, default: 0.6, sparse: 1.0}
  end_margin: 0.25
  placement_sigma_m: 0.003
  placement_sigma_deg: 0.5
world:
  walls:                          # clockwise, like the route; "right" of each is inwards
    - {name: north, start: [-1.5, 1.5], end: [11.5, 1.5], facing: right, heights: [0.4]}
    - {name: east, start: [11.5, 1.5], end: [11.5, -7.5], facing: right, heights: [0.4]}
    - {name: south, start: [11.5, -7.5], end: [-1.5, -7.5], facing: right, heights: [0.4]}
    - {name: west, start: [-1.5, -7.5], end: [-1.5, 1.5], facing: right, heights: [0.4]}
  occluders:
    - [[1.5, -1.5], [8.5, -1.5], [8.5, -4.5], [1.5, -4.5]]   # the inner block
  structure: []                  # the laser's map: the outer (tag) walls close the loop, and
                                  # the inner block's edges are walls too
trajectory:
  type: path
  path:
    waypoints: [[0.0, 0.0], [10.0, 0.0], [10.0, -6.0], [0.0, -6.0]]
    closed: true
    laps: 2
    corner_radius: 1.0
    speed: 0.8
    acceleration: 0.5
    stop_every: null
    start_pause: 1.0
    end_pause: 1.0
odometry:
  enabled: true
  alphas: [0.002, 0.003, 0.003, 0.002]
  trans_scale: 1.0
  yaw_bias_deg_per_m: 0.3
detections:
  pixel_sigma: 0.5
  min_side_px: 12.0
  max_view_angle_deg: 75.0
  border_px: 2.0
  min_depth_m: 0.1
render:
  supersample: 4
  quiet_zone_cells: 1
  blur_sigma: 0.7
  noise_sigma: 2.0
  jpeg_quality: null
laser:                            # simulate --with-laser
  beams: 181
  fov_deg: 180.0
  range_min: 0.05
  range_max: 8.0
  noise_sigma: 0.01
  dropout: 0.0
  mount: {position: [0.0, 0.0, 0.3], yaw_deg: 0.0}
  map_resolution: 0.05
