"""What several commands share: the input options, opening a recording with its config, and
whether to draw progress bars."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the CLI imports the library lazily so that `tagslam --help` answers at once
    from tagslam.core.config import Config
    from tagslam.core.records import Sequence
    from tagslam.io.sources import SourceOptions

# makes a subcommand parser: (name, help) -> parser with the common -v/-q options
Command = Callable[[str, str], argparse.ArgumentParser]

OVERRIDE_HELP = "override a config value (e.g. backend.robust_kernel=cauchy)"


def verbosity_options() -> argparse.ArgumentParser:
    """-v/-q after the command too (``tagslam optimize seq -q``); SUPPRESS keeps the global ones."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help=argparse.SUPPRESS
    )
    common.add_argument(
        "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS
    )
    return common


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars only on a terminal: in a log file their carriage returns are noise."""
    return not getattr(args, "no_progress", False) and sys.stderr.isatty()


def add_set(p: argparse.ArgumentParser, help: str = OVERRIDE_HELP) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)


def allow_unsupported_option(p: argparse.ArgumentParser) -> None:
    """``--allow-unsupported``: sets ``input.allow_unsupported``."""
    p.add_argument(
        "--allow-unsupported",
        action="store_true",
        help="a TagSLAM setup using settings tagslam does not implement: run without them, after "
        "one warning naming them (default: stop with an error naming them)",
    )


def target_option(p: argparse.ArgumentParser) -> None:
    """``--target FILE``: a Kalibr AprilGrid target file (:mod:`tagslam.io.kalibr_target`)."""
    p.add_argument(
        "--target",
        metavar="FILE",
        help="Kalibr target YAML (target_type: aprilgrid): its grid is one rigid board of known "
        "layout (tags.boards), its tags tag36h11 of tagSize with a 2-bit border",
    )


def target_extra(args: argparse.Namespace) -> dict[str, Any]:
    """The config fragment of ``--target`` ({} without one)."""
    if not getattr(args, "target", None):
        return {}
    from tagslam.io.kalibr_target import read_kalibr_target, target_config

    return target_config(read_kalibr_target(Path(args.target)))


def input_options(p: argparse.ArgumentParser) -> None:
    """The options of the commands that read a sequence or recording (optimize, localize)."""
    p.add_argument("--config", default="default", help="preset name in configs/ or a YAML file")
    add_set(p)
    p.add_argument(
        "--camera",
        help="calibration file (Kalibr camchain, TagSLAM cameras.yaml, ROS camera_info, OpenCV)",
    )
    p.add_argument("--family", help="tag family of a recording (default tag36h11)")
    p.add_argument(
        "--tag-size", type=float, help="tag size in m (edge of the black square); sets tags.size"
    )
    target_option(p)
    p.add_argument(
        "--cache-dir",
        help="where detections are cached (default <sequence>/.tagslam_cache for a tagslam "
        "sequence, else ~/.cache/tagslam)",
    )
    p.add_argument("--overwrite", action="store_true", help="redo detection even if cached")
    allow_unsupported_option(p)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="with ground truth: write evaluation.json but no PNGs",
    )


def source_options(args: argparse.Namespace) -> SourceOptions:
    from tagslam.io.sources import SourceOptions

    return SourceOptions(
        camera=Path(args.camera) if getattr(args, "camera", None) else None,
        family=getattr(args, "family", None),
        tag_size=getattr(args, "tag_size", None),
    )


def open_input(args: argparse.Namespace) -> tuple[Sequence, Config]:
    """The sequence and the config: defaults, preset, a TagSLAM setup's own, CLI flags, --set."""
    from tagslam.core.config import load_config, merge_dicts
    from tagslam.core.errors import ConfigError
    from tagslam.io.sources import open_source

    extra: dict[str, Any] = {}
    if getattr(args, "backend", None):
        extra["backend"] = {"name": args.backend}
    if getattr(args, "tag_size", None):
        extra["tags"] = {"size": args.tag_size}
    if getattr(args, "allow_unsupported", False):
        extra["input"] = {"allow_unsupported": True}
    extra = merge_dicts(extra, target_extra(args))
    cfg = load_config(args.config, overrides=args.set, extra=extra or None)
    seq, setup_cfg = open_source(Path(args.sequence), cfg, source_options(args))
    if setup_cfg:
        merged = merge_dicts(setup_cfg, extra)
        if "boards" in extra.get("tags", {}):  # the target's board beside the setup's boards
            theirs = setup_cfg.get("tags", {}).get("boards", [])
            merged["tags"]["boards"] = [*theirs, *extra["tags"]["boards"]]
        try:
            cfg = load_config(args.config, overrides=args.set, extra=merged)
        except ConfigError as exc:  # a key of the setup's own config: say which setup it is
            ts = Path(args.sequence) / "tagslam.yaml"
            raise ConfigError(f"{ts}, as tagslam config (with the options): {exc}") from None
    return seq, cfg


def default_out(sequence: str, suffix: str) -> Path:
    """``<sequence>-<suffix>`` beside the input (a file's stem, a folder's name)."""
    src = Path(sequence).resolve()
    return src.parent / f"{src.stem if src.is_file() else src.name}-{suffix}"
