"""``tagslam view``: results in the rerun viewer (their recording, or re-logged from their
files)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from tagslam.cli.common import Command

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"


def add_parser(command: Command) -> None:
    v = command(
        "view", "open a result in the rerun viewer (its recording.rrd, or re-logged from its files)"
    )
    v.add_argument(
        "results",
        nargs="+",
        help="result folders or .rrd files; several go into one recording, each under its "
        "backend's name",
    )
    v.add_argument(
        "--save",
        metavar="PATH",
        help="write the recording to PATH (.rrd) instead of opening the viewer",
    )
    v.add_argument(
        "--connect", metavar="URL", nargs="?", const=DEFAULT_URL, help="send it to a running viewer"
    )
    v.add_argument(
        "--relog",
        action="store_true",
        help="re-log from the result files even where there is a recording",
    )
    v.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.viz.view import view_results

    logging.getLogger("numexpr").setLevel(logging.WARNING)  # rerun's pandas, at INFO
    saved = view_results(
        [Path(r) for r in args.results],
        save=Path(args.save) if args.save else None,
        connect=args.connect,
        relog=args.relog,
    )
    if saved is not None:
        print(f"wrote {saved}")
    return 0
