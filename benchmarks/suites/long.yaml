# Long runs (issue 19): the loop's frames sweep to 50,000 frames, isam2 (keyframes) and batch
# against the chain; not part of the standard suite:
#   python benchmarks/run.py --suite long --blocks scaling
# Results: benchmarks/results/long.md (isam2 total time n^0.92, update p99 n^-0.37, 2.7 ms at
# 50,000 frames); see docs/design.md, "Keyframes".
name: long
seeds: [1]
jobs: 1
job_timeout_s: 7200
noise_levels: {low: 0.1, medium: 0.3, high: 1.0}
scaling:
  seed: 1
  noise: medium
  parallel: false
  frames:                         # the loop (72 tags), as many laps as needed, cut at n frames
    scenario: loop
    sizes: [1000, 2000, 5000, 10000, 20000, 50000]
    methods: [isam2, chain, batch]
