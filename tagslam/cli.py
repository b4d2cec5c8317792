"""The ``tagslam`` command: parses arguments, calls library functions, and is the one error gate.

Known errors (:class:`~tagslam.errors.TagslamError`) print one line and exit 2; anything else
is a bug and keeps its traceback. Heavy modules are imported inside the commands so that
``tagslam --help`` answers at once.
"""

from __future__ import annotations

import argparse
import logging
import os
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
        faults=args.faults,
    )
    print(f"wrote sequence {out}" + (f" (faults in {out / 'faults.json'})" if (out / "faults.json").is_file() else ""))
    return 0


def _source_options(args: argparse.Namespace):  # noqa: ANN202 - SourceOptions, imported lazily
    from .sources import SourceOptions

    return SourceOptions(
        camera=Path(args.camera) if getattr(args, "camera", None) else None,
        family=getattr(args, "family", None),
        tag_size=getattr(args, "tag_size", None),
    )


def _open(args: argparse.Namespace):  # noqa: ANN202 - (Sequence, Config)
    """The sequence and the config: defaults, preset, a TagSLAM setup's own, CLI flags, --set."""
    from .config import load_config, merge_dicts
    from .sources import open_source

    extra: dict = {}
    if getattr(args, "backend", None):
        extra["backend"] = {"name": args.backend}
    if getattr(args, "tag_size", None):
        extra["tags"] = {"size": args.tag_size}
    cfg = load_config(args.config, overrides=args.set, extra=extra or None)
    seq, setup_cfg = open_source(Path(args.sequence), cfg, _source_options(args))
    if setup_cfg:
        cfg = load_config(args.config, overrides=args.set, extra=merge_dicts(setup_cfg, extra))
    return seq, cfg


def cmd_optimize(args: argparse.Namespace) -> int:
    from .pipeline import optimize
    from .summary import format_summary

    seq, cfg = _open(args)
    src = Path(args.sequence).resolve()
    out = Path(args.out) if args.out else src.parent / f"{src.stem if src.is_file() else src.name}-{cfg.backend.name}"
    result = optimize(
        seq,
        cfg,
        out=out,
        progress=not args.no_progress,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        overwrite_cache=args.overwrite,
        plots=not args.no_plots,
    )
    print(format_summary(result.report))
    extra_files = ", evaluation.json and plots" if result.evaluation is not None else ""
    print(f"wrote {out}/ (tags.yaml, trajectory.tum, report.json, config.resolved.yaml{extra_files})")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from .sources import inspect_source

    print(inspect_source(Path(args.path), _source_options(args), args.config, args.set))
    return 0


def cmd_convert_config(args: argparse.Namespace) -> int:
    from .formats import atomic_write_text
    from .tagslam_setup import read_tagslam_setup, setup_config_yaml

    setup = read_tagslam_setup(Path(args.setup))
    text = setup_config_yaml(setup)
    if args.out:
        atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate_result, format_markdown

    gt = Path(args.groundtruth) if args.groundtruth else None
    ev = evaluate_result(Path(args.result), gt, align=args.align, plots=not args.no_plots)
    print(format_markdown([ev]), end="")
    what = "evaluation.json and plots" if not args.no_plots else "evaluation.json"
    print(f"wrote {what} to {args.result}/")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .evaluate import compare_results

    gt = Path(args.groundtruth) if args.groundtruth else None
    _, md, out = compare_results([Path(r) for r in args.results], gt, Path(args.out) if args.out else None, args.align)
    print(md, end="")
    print(f"wrote {out}/ (compare.md, compare.json, plots)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .config import BACKENDS

    p = argparse.ArgumentParser(
        prog="tagslam",
        description="Fiducial-marker SLAM: a jointly optimised tag map and trajectory (GTSAM iSAM2), "
        "with the paper's tag chaining for comparison.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    # The same two flags after the command (tagslam optimize seq -q); SUPPRESS keeps the global ones.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    commands = p.add_subparsers(dest="command", required=True)

    def command(name: str, help: str) -> argparse.ArgumentParser:  # noqa: A002 - argparse's word
        return commands.add_parser(name, help=help, parents=[common])

    s = command("simulate", "generate a seeded synthetic sequence with ground truth")
    s.add_argument("scenario", help="scenario name (corridor, loop, room) or path to a scenario YAML")
    s.add_argument("--out", required=True, help="sequence folder to write")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--frames", type=int, default=None, help="stop after N frames")
    s.add_argument("--detections-only", action="store_true", help="project corners with pixel noise, no images")
    s.add_argument("--overwrite", action="store_true", help="replace an existing sequence folder")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario value")
    s.add_argument(
        "--faults",
        metavar="SPEC",
        help="inject faults, e.g. 'wrong_id=0.05,flip=0.1,moved_tag=1,duplicate_id=1,blur=0.05,dark=0.02,"
        "drop=0.05,dup_in_frame=0.02,odom_slip=3' (rates of detections/frames, counts); see tagslam.faults",
    )
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_simulate)

    o = command("optimize", "build the tag map and trajectory of a sequence")
    o.add_argument(
        "sequence",
        help="a tagslam sequence folder, a TagSLAM setup folder, a ROS1 .bag, a ROS2 bag folder or an .mcap",
    )
    o.add_argument("--out", help="result folder (default: <sequence>-<backend>)")
    o.add_argument("--backend", choices=list(BACKENDS), help="overrides backend.name")
    o.add_argument("--config", default="default", help="preset name in configs/ or a YAML file")
    o.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    o.add_argument("--camera", help="calibration file (Kalibr camchain, TagSLAM cameras.yaml, ROS camera_info, OpenCV)")
    o.add_argument("--family", help="tag family of a recording (default tag36h11)")
    o.add_argument("--tag-size", type=float, help="tag size in m (edge of the black square); sets tags.size")
    o.add_argument("--cache-dir", help="where detections are cached (default <sequence>/.tagslam_cache for a tagslam sequence, else ~/.cache/tagslam)")
    o.add_argument("--overwrite", action="store_true", help="redo detection even if cached")
    o.add_argument("--no-progress", action="store_true")
    o.add_argument("--no-plots", action="store_true", help="with ground truth: write evaluation.json but no PNGs")
    o.set_defaults(func=cmd_optimize)

    i = command("inspect", "what a recording holds, and what tagslam would use of it")
    i.add_argument("path", help="a bag, an .mcap, a ROS2 bag folder, a TagSLAM setup or a tagslam sequence folder")
    i.add_argument("--camera", help="calibration file, as for optimize")
    i.add_argument("--config", default="default", help="preset or YAML whose input: section chooses topics")
    i.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    i.set_defaults(func=cmd_inspect)

    cc = command("convert-config", "write the tagslam config equivalent to a TagSLAM setup")
    cc.add_argument("setup", help="TagSLAM setup folder (tagslam.yaml, cameras.yaml, camera_poses.yaml)")
    cc.add_argument("--out", help="YAML file to write (default: print it)")
    cc.set_defaults(func=cmd_convert_config)

    gt_help = "sequence folder (or its groundtruth/) with the truth (default: the result's own sequence)"
    align_help = "auto: none when the map was anchored with a given pose, else se3 (default auto)"
    e = command("evaluate", "metrics and plots of one result against ground truth")
    e.add_argument("result", help="result folder written by tagslam optimize")
    e.add_argument("--groundtruth", help=gt_help)
    e.add_argument("--align", choices=["auto", "se3", "none"], default="auto", help=align_help)
    e.add_argument("--no-plots", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    c = command("compare", "several results of one sequence: one table, overlaid plots")
    c.add_argument("results", nargs="+", help="result folders of the same sequence")
    c.add_argument("--groundtruth", help=gt_help)
    c.add_argument("--out", help="folder for compare.md/json and plots (default <sequence>-compare next to the first)")
    c.add_argument("--align", choices=["auto", "se3", "none"], default="auto", help=align_help)
    c.set_defaults(func=cmd_compare)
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
    except BrokenPipeError:  # stdout closed early (| head): not an error of ours
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - Python flushes stdout at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
