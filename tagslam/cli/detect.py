"""``tagslam detect``: detection alone, on an image, an image folder, a video or a bag."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command, add_set, target_option


def add_parser(command: Command) -> None:
    d = command("detect", "find the tags in an image, image folder, video or bag (no mapping)")
    d.add_argument("path", help="an image, a folder of images, a video, a bag or a sequence")
    d.add_argument("--config", default="default", help="preset or YAML (its detector: section)")
    add_set(d)
    d.add_argument("--family", help="tag family (default: the config's, else tag36h11)")
    d.add_argument("--camera", help="calibration file (not needed to detect; a bag has its own)")
    target_option(d)
    d.add_argument(
        "--out", help="write the detections here, in the sequence folder's detections.csv format"
    )
    d.add_argument("--draw", metavar="DIR", help="write each image with its tags drawn here")
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from tagslam.cli.common import show_progress, target_extra
    from tagslam.core.config import load_config
    from tagslam.detection.detect import detect_sequence, resolve_engine
    from tagslam.detection.report import detection_table, draw_all, off_target_dropped
    from tagslam.io.sequence import write_detections_csv
    from tagslam.io.sources import SourceOptions, open_source

    target = target_extra(args)
    cfg = load_config(args.config, overrides=args.set, extra=target or None)
    family = args.family or (cfg.detector.family if cfg.detector.family != "auto" else None)
    options = SourceOptions(
        camera=Path(args.camera) if args.camera else None, family=family, uncalibrated=True
    )
    seq, _ = open_source(Path(args.path), cfg, options)
    det_cfg = dataclasses.replace(cfg.detector, family=family or cfg.detector.family, cache=False)
    result = detect_sequence(seq, det_cfg, progress=show_progress(args))
    engine = resolve_engine(det_cfg, seq.tags.family) if result.engine is None else result.engine
    if target:
        result = off_target_dropped(result, set(cfg.tags.sizes), args.target)
    print(detection_table(seq, result, engine))
    if args.out:
        rows = [d for f in sorted(result.detections) for d in result.detections[f]]
        write_detections_csv(Path(args.out), rows)
    if args.draw:
        draw_all(seq, result, Path(args.draw))
    return 0
