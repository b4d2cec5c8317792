# A smoke run of every block, about a minute: python benchmarks/run.py --suite quick
name: quick
seeds: [1]
jobs: 2
job_timeout_s: 300
noise_levels: {low: 0.1, medium: 0.3, high: 1.0}
accuracy:
  scenarios: [corridor, loop, room]
  noise: [medium]
  spacings: [dense]
  methods: [isam2, chain, batch, odometry]
  frames: 300
rendered:
  scenarios: [corridor]
  methods: [isam2, chain]
  seeds: null
  frames: 150
scaling:
  seed: 1
  noise: medium
  parallel: false
  tags:
    scenario: corridor
    sizes: [10, 30, 100, 200]
    methods: [isam2, chain]
    family: 6x6_1000
  frames:
    scenario: loop
    sizes: [300, 1000, 2000]
    methods: [isam2, chain]
