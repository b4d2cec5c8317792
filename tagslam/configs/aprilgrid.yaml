# Kalibr AprilGrid calibration targets: tag36h11 with a 2-bit black border (Kalibr draws the
# grid's tags with a wider border than the usual 1 bit), seen by a hand-held camera.
# Sizes: Kalibr's tagSize is the black square's edge; give it with --tag-size.
detector:
  family: tag36h11
  marker_border_bits: 2
odometry:
  use: false
  planar: false
