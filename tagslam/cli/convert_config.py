"""``tagslam convert-config``: the tagslam config equivalent to a TagSLAM setup."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command


def add_parser(command: Command) -> None:
    cc = command("convert-config", "write the tagslam config equivalent to a TagSLAM setup")
    cc.add_argument(
        "setup", help="TagSLAM setup folder (tagslam.yaml, cameras.yaml, camera_poses.yaml)"
    )
    cc.add_argument("--out", help="YAML file to write (default: print it)")
    cc.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.io.formats import atomic_write_text
    from tagslam.io.tagslam_setup import read_tagslam_setup, setup_config_yaml

    text = setup_config_yaml(read_tagslam_setup(Path(args.setup)))
    if args.out:
        atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0
