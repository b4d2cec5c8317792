# The paper's experiment (Visual localization with fiducial markers): a robot drives down one
# straight corridor with AR tags on the left wall, placed so that the camera always sees at
# least two, and stops at marked positions every metre.
name: corridor
description: >-
  Straight 20 m corridor along world x, tags on the left wall (y = +1.5 m, facing -y) at camera
  height, a planar robot at 0.5 m/s stopping for 1 s every metre, a Kinect-like camera looking
  70 deg to the left, wheel odometry that drifts.
frame_rate: 10.0
max_frames: 600
start_stamp: 0.0
camera:
  name: kinect_rgb
  width: 640
  height: 480
  intrinsics: [525.0, 525.0, 319.5, 239.5]
  distortion: [0.05, -0.1, 0.001, -0.001, 0.0]
  mount:
    position: [0.1, 0.0, 0.4]     # m, robot frame
    rpy_deg: [0.0, 0.0, 70.0]     # looking left, and a little ahead
tags:
  family: tag36h11
  size: 0.16                      # m, black square
  first_id: 0
  spacing: default                # dense | default | sparse, or metres
  spacings: {dense: 0.4, default: 0.6, sparse: 1.0}
  end_margin: 0.3
  placement_sigma_m: 0.003        # tags stuck on by hand
  placement_sigma_deg: 0.5
world:
  walls:
    - name: left
      start: [2.0, 1.5]            # the stretch of the left wall that carries tags
      end: [20.0, 1.5]
      facing: right               # of the start->end direction: -y, into the corridor
      heights: [0.4]
  structure:                      # the rest of the building, untagged (the laser's map):
    - {name: left_west, start: [0.0, 1.5], end: [2.0, 1.5]}     # the tag wall's extensions,
    - {name: left_east, start: [20.0, 1.5], end: [22.0, 1.5]}   # so the corridor runs 0..22 m
    - {name: right, start: [0.0, -1.5], end: [22.0, -1.5]}
    - {name: west_end, start: [0.0, -1.5], end: [0.0, 1.5]}
    - {name: east_end, start: [22.0, -1.5], end: [22.0, 1.5]}
trajectory:
  type: path
  path:
    waypoints: [[2.0, 0.0], [18.0, 0.0]]
    speed: 0.5                    # m/s
    acceleration: 1.0             # m/s^2
    stop_every: 1.0               # m, the marked positions
    stop_duration: 1.0            # s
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
  shot_noise: 0.015
  jpeg_quality: null              # e.g. 90 to save JPEG
laser:                            # simulate --with-laser: a 2D scanner like the paper's robot's
  beams: 181
  fov_deg: 180.0                  # centred forward
  range_min: 0.05                 # m
  range_max: 8.0                  # m: the end walls are out of reach in mid-corridor
  noise_sigma: 0.01               # m
  dropout: 0.0
  mount: {position: [0.0, 0.0, 0.3], yaw_deg: 0.0}
  map_resolution: 0.05            # m per cell of map/map.pgm
