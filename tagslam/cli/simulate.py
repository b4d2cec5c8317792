"""``tagslam simulate``: a seeded synthetic sequence with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command, add_set, show_progress

FAULTS_HELP = (
    "inject faults, e.g. 'wrong_id=0.05,flip=0.1,moved_tag=1,duplicate_id=1,blur=0.05,dark=0.02,"
    "drop=0.05,dup_in_frame=0.02,odom_slip=3' (rates of detections/frames, counts); "
    "see tagslam.sim.faults"
)


def add_parser(command: Command) -> None:
    s = command("simulate", "generate a seeded synthetic sequence with ground truth")
    s.add_argument(
        "scenario", help="scenario name (corridor, loop, room) or path to a scenario YAML"
    )
    s.add_argument("--out", required=True, help="sequence folder to write")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument(
        "--world-seed",
        type=int,
        default=None,
        help="seed of the tags' placement alone (default: --seed): another run through the same "
        "building",
    )
    s.add_argument("--frames", type=int, default=None, help="stop after N frames")
    s.add_argument(
        "--detections-only", action="store_true", help="project corners with pixel noise, no images"
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing sequence folder")
    add_set(s, "override a scenario value")
    s.add_argument("--faults", metavar="SPEC", help=FAULTS_HELP)
    s.add_argument(
        "--with-laser",
        action="store_true",
        help="also a planar laser (laser/) and its occupancy map (map/)",
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.core.config import overrides_to_dict
    from tagslam.sim.simulate import simulate

    out = simulate(
        args.scenario,
        Path(args.out),
        seed=args.seed,
        frames=args.frames,
        detections_only=args.detections_only,
        overwrite=args.overwrite,
        overrides=overrides_to_dict(args.set) or None,
        progress=show_progress(args),
        faults=args.faults,
        with_laser=args.with_laser,
        world_seed=args.world_seed,
    )
    faults = out / "faults.json"
    print(f"wrote sequence {out}" + (f" (faults in {faults})" if faults.is_file() else ""))
    return 0
