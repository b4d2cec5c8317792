"""``tagslam merge-maps``: tag maps of overlapping areas merged into the first map's frame."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from tagslam.cli.common import Command


def add_parser(command: Command) -> None:
    mm = command("merge-maps", "merge tag maps of overlapping areas, aligned on their shared tags")
    mm.add_argument(
        "maps", nargs="+", help="tags.yaml files (or result folders); all go into the first's frame"
    )
    mm.add_argument("--out", required=True, help="folder to write tags.yaml and merge.json into")
    mm.add_argument(
        "--max-residual",
        type=float,
        default=0.05,
        metavar="M",
        help="a shared tag whose corners disagree by more (RMS, m) after the fit is left out of it "
        "(default 0.05)",
    )
    mm.set_defaults(func=run)


def step_line(st: dict[str, Any]) -> str:
    """One line per merged map: what it was aligned on, what it added, where it disagreed."""
    rms = st["fit_rms_m"]
    conflicts = st["conflicting_tags"]
    return (
        f"{st['map']}: aligned on {len(st['shared_tags']) - len(conflicts)} shared tag(s)"
        + (f", corner RMS {100 * rms:.2f} cm" if rms is not None else "")
        + f"; {len(st['added_tags'])} tag(s) added"
        + (
            f"; tag(s) {', '.join(map(str, conflicts))} disagree, first map's kept"
            if conflicts
            else ""
        )
    )


def run(args: argparse.Namespace) -> int:
    from tagslam.localization.maps import merge_map_files

    tags, steps = merge_map_files([Path(m) for m in args.maps], Path(args.out), args.max_residual)
    for st in steps:
        print(step_line(st))
    print(f"wrote {args.out}/ (tags.yaml: {len(tags)} tags, merge.json)")
    return 0
