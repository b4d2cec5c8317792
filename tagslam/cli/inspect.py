"""``tagslam inspect``: what a recording holds, and what tagslam would use of it."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command, add_set, allow_unsupported_option, source_options


def add_parser(command: Command) -> None:
    i = command("inspect", "what a recording holds, and what tagslam would use of it")
    i.add_argument(
        "path",
        help="a bag, an .mcap, a ROS2 bag folder, a TagSLAM setup, a tagslam sequence folder, an "
        "image folder, an image or a video",
    )
    i.add_argument("--camera", help="calibration file, as for optimize")
    i.add_argument(
        "--config", default="default", help="preset or YAML whose input: section chooses topics"
    )
    add_set(i)
    allow_unsupported_option(i)
    i.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.io.sources import inspect_source

    overrides = [*args.set, *(["input.allow_unsupported=true"] if args.allow_unsupported else [])]
    print(inspect_source(Path(args.path), source_options(args), args.config, overrides))
    return 0
