"""``tagslam optimize``: the tag map and trajectory of a sequence, optionally streamed to rerun."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from pathlib import Path

from tagslam.cli.common import Command, default_out, input_options, open_input, show_progress

RERUN_HELP = (
    "stream the run to the rerun viewer: spawn | save [PATH] (default <out>/recording.rrd) | "
    "connect [URL] (default rerun+http://127.0.0.1:9876/proxy)"
)


def add_parser(command: Command) -> None:
    from tagslam.core.config import BACKENDS

    o = command("optimize", "build the tag map and trajectory of a sequence")
    o.add_argument(
        "sequence",
        help="a tagslam sequence folder, a TagSLAM setup folder, a ROS1 .bag, a ROS2 bag folder "
        "or an .mcap",
    )
    o.add_argument("--out", help="result folder (default: <sequence>-<backend>)")
    o.add_argument("--backend", choices=list(BACKENDS), help="overrides backend.name")
    input_options(o)
    o.add_argument("--rerun", nargs="+", metavar=("MODE", "TARGET"), help=RERUN_HELP)
    o.add_argument(
        "--rerun-strict",
        action="store_true",
        help="stop if the viewer cannot be reached (default: warn, run without it)",
    )
    o.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.eval.summary import format_summary
    from tagslam.pipeline.optimize import optimize

    seq, cfg = open_input(args)
    out = Path(args.out) if args.out else default_out(args.sequence, cfg.backend.name)
    target, rec, final = None, None, None
    if args.rerun:  # checked before any work: a bad save path or a strict unreachable viewer stops
        from tagslam.viz.recording import open_recording, parse_rerun_option

        logging.getLogger("numexpr").setLevel(logging.WARNING)  # rerun's pandas, at INFO
        target = parse_rerun_option(args.rerun, out=out, strict=args.rerun_strict)
        final = target.path if target.mode == "save" and not target.into_result else None
        if final is not None:  # written beside, moved into place once the run is done
            target = dataclasses.replace(target, path=final.parent / f".{final.stem}.part.rrd")
        rec = open_recording(target)
    try:
        result = optimize(
            seq,
            cfg,
            out=out,
            progress=show_progress(args),
            cache_dir=Path(args.cache_dir) if args.cache_dir else None,
            overwrite_cache=args.overwrite,
            plots=not args.no_plots,
            rerun=rec,
            rerun_into_result=target.into_result
            if target is not None and rec is not None
            else None,
        )
    finally:
        if rec is not None and target is not None and not target.into_result:
            from tagslam.viz.recording import close_recording

            close_recording(rec)
            if final is not None and sys.exc_info()[0] is not None:  # failed: no partial file
                target.path.unlink(missing_ok=True)  # type: ignore[union-attr]
    saved = rec is not None and target is not None and target.mode == "save"
    if saved and target is not None and not target.into_result and final is not None:
        os.replace(target.path, final)  # type: ignore[arg-type]
        target = dataclasses.replace(target, path=final)
    print(format_summary(result.report))
    extra_files = ", evaluation.json and plots" if result.evaluation is not None else ""
    if target is not None and rec is not None and target.into_result:
        extra_files += f", {target.into_result}"
    print(
        f"wrote {out}/ (tags.yaml, trajectory.tum, report.json, config.resolved.yaml{extra_files}; "
        "TagSLAM's camera_poses.yaml, poses.yaml, bodies/, error_map.txt)"
    )
    if saved and target is not None and not target.into_result:
        print(f"wrote {target.path} (tagslam view {target.path} opens it)")
    return 0
