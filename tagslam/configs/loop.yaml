# The rectangular loop driven twice (datasets/loop.yaml). As the corridor, and a coarser
# relinearisation threshold: closing the loop touches most of the graph, and 0.05 halves the
# worst per-frame update there (p99 38 -> 21 ms, seed 1) without losing accuracy.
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
  relinearize_threshold: 0.05
