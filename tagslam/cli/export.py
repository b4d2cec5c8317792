"""``tagslam export``: a result folder's bodies as a ROS bag (/tf and an Odometry topic per
body), or a body's tags as an apriltag_ros tag bundle."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command

FORMATS_TEXT = (
    "ros1 (a .bag), ros2 (a rosbag2 folder, sqlite3), mcap (a rosbag2 folder, MCAP), "
    "apriltag-bundle (apriltag_ros tags.yaml)"
)


def add_parser(command: Command) -> None:
    ex = command("export", "write a result as a ROS bag (/tf, Odometry per body) or a tag bundle")
    ex.add_argument("result", help="result folder written by tagslam optimize (or localize)")
    ex.add_argument("--format", required=True, metavar="FORMAT", help=f"one of: {FORMATS_TEXT}")
    ex.add_argument(
        "--out",
        help="file or folder to write (default: in the result folder, tagslam.bag, tagslam_ros2, "
        "tagslam_mcap or tag_bundle.yaml)",
    )
    ex.add_argument("--force", action="store_true", help="replace --out if it exists")
    ex.add_argument(
        "--body", help="apriltag-bundle: the static body (default: the one with the most tags)"
    )
    ex.add_argument(
        "--master", type=int, help="apriltag-bundle: the master tag id (default: the lowest)"
    )
    ex.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.core.errors import ResultError
    from tagslam.io.bodies import read_result_layout
    from tagslam.io.export import (
        DEFAULT_NAMES,
        FORMATS,
        bundle_body,
        format_tag_bundle,
        replacing,
        write_bag,
    )

    if args.format not in FORMATS:
        raise ResultError(f"--format: '{args.format}' is not one of {', '.join(FORMATS)}")
    if args.format != "apriltag-bundle" and (args.body is not None or args.master is not None):
        # a bag holds every body: an option that would choose one is a mistake, not ignored
        raise ResultError(
            f"--body and --master apply to --format apriltag-bundle, not {args.format}"
        )
    folder = Path(args.result)
    layout = read_result_layout(folder)
    out = Path(args.out) if args.out else folder / DEFAULT_NAMES[args.format]
    if args.format == "apriltag-bundle":
        try:
            body = bundle_body(layout, args.body)
            text = format_tag_bundle(body, args.master)
        except ResultError as exc:  # the library's message, with the result it is about
            raise ResultError(f"{folder}: {exc}") from None
        with replacing(out, args.force) as tmp:
            tmp.write_text(text, encoding="utf-8")
        print(f"wrote {out} (bundle '{body.name}': {len(body.tags)} tags)")
        return 0
    with replacing(out, args.force) as tmp:
        counts = write_bag(layout, args.format, tmp)
    topics = ", ".join(f"{t} ({n})" for t, n in sorted(counts.items()))
    print(f"wrote {out} ({args.format}: {topics})")
    return 0
