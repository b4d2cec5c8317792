# The standard benchmark suite (issue 3): python benchmarks/run.py --suite standard
# Target: under 15 minutes on 2 cores from an empty benchmarks/data/ (cold); the frames sweep
# to 50,000 frames (issue 19) puts it over (standard.md's targets say by how much).
name: standard
seeds: [1, 2, 3]            # --seeds overrides
jobs: 2                     # accuracy-block workers; --jobs overrides
job_timeout_s: 3000         # a job that takes longer is recorded as failed (the 1000-tag corridor
                            # took 276 s alone on a fast machine, over 1200 s with other work)

# Corner noise of the detections-only runs (px); observation.pixel_sigma is set to the same
# value. For scale: the default detector on the rendered images gives ~0.08 px corner RMS
# (edge refinement), OpenCV's subpix ~0.36 px.
noise_levels: {low: 0.1, medium: 0.3, high: 1.0}

# Detections-only: every scenario x noise x spacing x seed, every method on each sequence.
# odometry (dead reckoning) runs only where the scenario has odometry (not room).
accuracy:
  scenarios: [corridor, loop, room]
  noise: [low, medium, high]
  spacings: [sparse, dense]       # tags.spacing of the scenario (its spacings table)
  methods: [isam2, chain, batch, odometry]
  frames: null                    # null: the scenario's own length

# Rendered images, the real detector, default spacing and config; one job at a time.
rendered:
  scenarios: [corridor, loop, room]
  methods: [isam2, chain, batch, odometry]
  seeds: null                     # null: the first of the suite's seeds
  frames: null

# Detections-only, medium noise, one job at a time.
scaling:
  seed: 1
  noise: medium
  parallel: false
  tags:                           # a straight corridor holding n tags; frames grow with n
    scenario: corridor
    sizes: [10, 30, 100, 200, 300, 1000]
    methods: [isam2, chain]
    family: 6x6_1000              # tag36h11 has only 587 ids
  frames:                         # the loop (72 tags), as many laps as needed, cut at n frames
    scenario: loop
    sizes: [1000, 2000, 5000, 10000, 20000, 50000]
    methods: [isam2, chain, batch]
    # issue 19: isam2 (keyframes) and batch to 50,000 frames, ~140 s and ~260 s there; the
    # sweep adds ~15 minutes to the suite (37.8 min in all at c08a372)
