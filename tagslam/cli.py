"""The ``tagslam`` command: parses arguments, calls library functions, and is the one error gate.

Known errors (:class:`~tagslam.errors.TagslamError`) print one line and exit 2; anything else
is a bug and keeps its traceback. Heavy modules are imported inside the commands so that
``tagslam --help`` answers at once.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("tagslam")


def cmd_simulate(args: argparse.Namespace) -> int:
    from .config import overrides_to_dict
    from .simulate import simulate

    out = simulate(
        args.scenario,
        Path(args.out),
        seed=args.seed,
        frames=args.frames,
        detections_only=args.detections_only,
        overwrite=args.overwrite,
        overrides=overrides_to_dict(args.set) or None,
        progress=not args.no_progress,
    )
    print(f"wrote sequence {out}")
    return 0


def cmd_optimize(args: argparse.Namespace) -> int:
    from .config import load_config
    from .pipeline import optimize
    from .sequence import read_sequence
    from .summary import format_summary

    extra = {"backend": {"name": args.backend}} if args.backend else None
    cfg = load_config(args.config, overrides=args.set, extra=extra)
    seq = read_sequence(Path(args.sequence))
    out = Path(args.out) if args.out else Path(f"{Path(args.sequence).resolve()}-{cfg.backend.name}")
    result = optimize(
        seq,
        cfg,
        out=out,
        progress=not args.no_progress,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        overwrite_cache=args.overwrite,
    )
    print(format_summary(result.report))
    print(f"wrote {out}/ (tags.yaml, trajectory.tum, report.json, config.resolved.yaml)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tagslam",
        description="Fiducial-marker SLAM: a jointly optimised tag map and trajectory (GTSAM iSAM2), "
        "with the paper's tag chaining for comparison.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="generate a seeded synthetic sequence with ground truth")
    s.add_argument("scenario", help="scenario name (corridor, loop, room) or path to a scenario YAML")
    s.add_argument("--out", required=True, help="sequence folder to write")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--frames", type=int, default=None, help="stop after N frames")
    s.add_argument("--detections-only", action="store_true", help="project corners with pixel noise, no images")
    s.add_argument("--overwrite", action="store_true", help="replace an existing sequence folder")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_simulate)

    o = sub.add_parser("optimize", help="build the tag map and trajectory of a sequence")
    o.add_argument("sequence", help="sequence folder (tagslam format, see README)")
    o.add_argument("--out", help="result folder (default: <sequence>-<backend>)")
    o.add_argument("--backend", choices=["isam2", "chain", "batch"], help="overrides backend.name")
    o.add_argument("--config", default="default", help="preset name in configs/ or a YAML file")
    o.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    o.add_argument("--cache-dir", help="where detections are cached (default <sequence>/.tagslam_cache)")
    o.add_argument("--overwrite", action="store_true", help="redo detection even if cached")
    o.add_argument("--no-progress", action="store_true")
    o.set_defaults(func=cmd_optimize)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.INFO if args.verbose == 0 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.verbose == 0:
        # The library's per-stage info is useful with -v; the default shows warnings and the summary.
        logging.getLogger("tagslam").setLevel(logging.WARNING)
    from .errors import TagslamError

    try:
        return int(args.func(args) or 0)
    except TagslamError as exc:
        print(f"tagslam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tagslam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
