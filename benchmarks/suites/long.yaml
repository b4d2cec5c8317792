# Long runs (issue 19): the loop's frames sweep to 50,000 frames, isam2 (keyframes) against the
# chain, and batch to 10,000. Hours on 2 cores, not part of the standard suite's 15 minutes:
#   python benchmarks/run.py --suite long --blocks scaling
# Measured (isam2 with keyframes, 2 shared cores, the 10,000-frame loop of issue 19): CPU 283 ->
# 52 s, tag map 0.484 -> 0.483 cm; see docs/design.md, "Keyframes".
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
    max_size: {batch: 10000}      # batch re-solves the whole graph as it grows: ~n^2
