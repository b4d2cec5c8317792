"""``tagslam baseline mcl``: the AMCL-style laser particle filter, to compare tag localization
with."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command, add_set, show_progress, verbosity_options


def add_parser(command: Command) -> None:
    bl = command("baseline", "baseline localizers to compare tag localization with")
    baselines = bl.add_subparsers(dest="baseline", required=True)
    m = baselines.add_parser(
        "mcl",
        help="AMCL-style laser particle filter on the sequence's laser, odometry and map",
        parents=[verbosity_options()],
    )
    m.add_argument(
        "sequence",
        help="a sequence folder with laser/ and map/ (tagslam simulate ... --with-laser)",
    )
    m.add_argument("--out", help="result folder (default: <sequence>-mcl)")
    m.add_argument("--map", help="a ROS map_server map.yaml (default: <sequence>/map/map.yaml)")
    m.add_argument(
        "--initial-pose",
        metavar="X,Y,YAW",
        help="start pose (m, m, rad; write --initial-pose=-1,0,0 for a negative x); default: the "
        "ground truth's",
    )
    m.add_argument("--seed", type=int, default=1)
    add_set(m, "override an MclConfig value (tagslam.localization.mcl)")
    m.add_argument("--no-progress", action="store_true")
    m.add_argument(
        "--no-plots",
        action="store_true",
        help="with ground truth: write evaluation.json but no PNGs",
    )
    m.set_defaults(func=run_mcl)


def run_mcl(args: argparse.Namespace) -> int:
    from tagslam.core.config import overrides_to_dict
    from tagslam.eval.summary import format_mcl_summary
    from tagslam.localization.mcl import mcl_config
    from tagslam.pipeline.mcl import run_mcl

    cfg = mcl_config(overrides_to_dict(args.set), initial_pose=args.initial_pose)
    src = Path(args.sequence).resolve()
    out = Path(args.out) if args.out else src.parent / f"{src.name}-mcl"
    result = run_mcl(
        Path(args.sequence),
        out,
        cfg,
        map_yaml=Path(args.map) if args.map else None,
        seed=args.seed,
        progress=show_progress(args),
        plots=not args.no_plots,
    )
    print(format_mcl_summary(result.report))
    extra = ""
    if result.evaluation is not None:
        extra = ", evaluation.json" + ("" if args.no_plots else " and plots")
    print(
        f"wrote {out}/ (trajectory.tum, tags.yaml, report.json, config.resolved.yaml, "
        f"mcl_updates.csv{extra})"
    )
    return 0
