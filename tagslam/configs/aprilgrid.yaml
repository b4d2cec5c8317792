# Kalibr AprilGrid calibration targets: tag36h11 with a 2-bit black border (Kalibr draws the
# grid's tags with a wider border than the usual 1 bit), seen by a hand-held camera.
# Sizes: Kalibr's tagSize is the black square's edge; give it with --tag-size.
detector:
  family: tag36h11
  marker_border_bits: 2
  # eth: tags searched on an image decimated by its size (at least 2 MP kept: up to 1920x1080 not
  # at all, 3072x4080 by 2), corners edge-fitted on the full image (docs/configuration.md)
  quad_decimate: 0
  # eth: tags searched on an image decimated by its size (at least 2 MP kept: up to 1920x1080 not
  # at all, 3072x4080 by 2), corners edge-fitted on the full image (docs/configuration.md)
  quad_decimate: 0
odometry:
  use: false
  planar: false
