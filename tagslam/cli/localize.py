"""``tagslam localize``: robot poses of a sequence against a saved tag map."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command, default_out, input_options, open_input, show_progress


def add_parser(command: Command) -> None:
    lo = command(
        "localize", "robot poses of a sequence against a saved tag map (fixed-lag smoother)"
    )
    lo.add_argument("sequence", help="a sequence or recording, as for optimize")
    lo.add_argument(
        "--map",
        required=True,
        help="the map: a tags.yaml written by optimize or merge-maps (or its folder)",
    )
    lo.add_argument("--out", help="result folder (default: <sequence>-localize)")
    lo.add_argument(
        "--add-new-tags",
        action="store_true",
        help="place tags that are not in the map (written to tags.yaml)",
    )
    input_options(lo)
    lo.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.eval.summary import format_localize_summary
    from tagslam.pipeline.localize import localize

    if args.add_new_tags:
        args.set = [*args.set, "localize.add_new_tags=true"]
    seq, cfg = open_input(args)
    out = Path(args.out) if args.out else default_out(args.sequence, "localize")
    result = localize(
        seq,
        cfg,
        Path(args.map),
        out=out,
        progress=show_progress(args),
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        overwrite_cache=args.overwrite,
        plots=not args.no_plots,
    )
    print(format_localize_summary(result.report))
    print(
        f"wrote {out}/ (trajectory.tum, trajectory_online.tum, latency.csv, tags.yaml, report.json)"
    )
    return 0
