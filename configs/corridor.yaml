# The paper's corridor (datasets/corridor.yaml): a planar robot with wheel odometry, one camera
# looking at the tags on the left wall. Odometry sigmas follow the motion model the simulator
# drives (alpha1..alpha4); keys not given here keep their defaults (configs/default.yaml).
odometry:
  use: true
  alpha1: 0.002
  alpha2: 0.003
  alpha3: 0.003
  alpha4: 0.002
  planar: true
backend:
  name: isam2
  robust_kernel: huber
