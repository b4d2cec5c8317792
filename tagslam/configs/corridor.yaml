# The paper's corridor (datasets/corridor.yaml): a planar robot with wheel odometry, one camera
# looking at the tags on the left wall. Odometry sigmas are twice the random part of the motion
# model the simulator drives (its alpha1..alpha4 x4), for its systematic heading drift.
# Keys not given here keep their defaults (configs/default.yaml).
odometry:
  use: true
  alpha1: 0.008
  alpha2: 0.012
  alpha3: 0.012
  alpha4: 0.008
  planar: true
backend:
  name: isam2
  robust_kernel: huber
