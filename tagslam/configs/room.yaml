# A hand-held camera in a room (datasets/room.yaml): 6-DoF motion and no wheel odometry, so the
# graph has tag observations only; many tags in view at once.
odometry:
  use: false
  planar: false
backend:
  name: isam2
  robust_kernel: huber
