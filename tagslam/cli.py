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
        with_laser=args.with_laser,
        world_seed=args.world_seed,
    )
    print(f"wrote sequence {out}" + (f" (faults in {out / 'faults.json'})" if (out / "faults.json").is_file() else ""))
    return 0


def cmd_baseline_mcl(args: argparse.Namespace) -> int:
    from .config import overrides_to_dict
    from .mcl import format_mcl_summary, mcl_config, run_mcl

    cfg = mcl_config(overrides_to_dict(args.set), initial_pose=args.initial_pose)
    src = Path(args.sequence).resolve()
    out = Path(args.out) if args.out else src.parent / f"{src.name}-mcl"
    result = run_mcl(
        Path(args.sequence),
        out,
        cfg,
        map_yaml=Path(args.map) if args.map else None,
        seed=args.seed,
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    print(format_mcl_summary(result.report))
    extra = ", evaluation.json and plots" if result.evaluation is not None and not args.no_plots else (
        ", evaluation.json" if result.evaluation is not None else "")
    print(f"wrote {out}/ (trajectory.tum, tags.yaml, report.json, config.resolved.yaml, mcl_updates.csv{extra})")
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
    import dataclasses

    from .pipeline import optimize
    from .summary import format_summary

    seq, cfg = _open(args)
    src = Path(args.sequence).resolve()
    out = Path(args.out) if args.out else src.parent / f"{src.stem if src.is_file() else src.name}-{cfg.backend.name}"
    target, rec, final = None, None, None
    if args.rerun:  # checked before any work: a bad save path or a strict unreachable viewer stops here
        from .viewer import open_recording, parse_rerun_option

        logging.getLogger("numexpr").setLevel(logging.WARNING)  # rerun's pandas announces its threads at INFO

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
            progress=not args.no_progress,
            cache_dir=Path(args.cache_dir) if args.cache_dir else None,
            overwrite_cache=args.overwrite,
            plots=not args.no_plots,
            rerun=rec,
            rerun_into_result=target.into_result if target is not None and rec is not None else None,
        )
    finally:
        if rec is not None and target is not None and not target.into_result:
            from .viewer import close_recording

            close_recording(rec)
            if final is not None and sys.exc_info()[0] is not None:  # the run failed: no partial file
                target.path.unlink(missing_ok=True)  # type: ignore[union-attr]
    if rec is not None and target is not None and target.mode == "save" and not target.into_result:
        os.replace(target.path, final)  # type: ignore[arg-type]
        target = dataclasses.replace(target, path=final)
    print(format_summary(result.report))
    extra_files = ", evaluation.json and plots" if result.evaluation is not None else ""
    extra_files += f", {target.into_result}" if target is not None and rec is not None and target.into_result else ""
    print(f"wrote {out}/ (tags.yaml, trajectory.tum, report.json, config.resolved.yaml{extra_files})")
    if rec is not None and target is not None and target.mode == "save" and not target.into_result:
        print(f"wrote {target.path} (tagslam view {target.path} opens it)")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from .viewer import view_results

    logging.getLogger("numexpr").setLevel(logging.WARNING)  # rerun's pandas announces its threads at INFO
    saved = view_results([Path(r) for r in args.results], save=Path(args.save) if args.save else None,
                         connect=args.connect, relog=args.relog)
    if saved is not None:
        print(f"wrote {saved}")
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    from .localize import localize
    from .summary import format_localize_summary

    if args.add_new_tags:
        args.set = [*args.set, "localize.add_new_tags=true"]
    seq, cfg = _open(args)
    src = Path(args.sequence).resolve()
    out = Path(args.out) if args.out else src.parent / f"{src.stem if src.is_file() else src.name}-localize"
    result = localize(
        seq,
        cfg,
        Path(args.map),
        out=out,
        progress=not args.no_progress,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        overwrite_cache=args.overwrite,
        plots=not args.no_plots,
    )
    print(format_localize_summary(result.report))
    print(f"wrote {out}/ (trajectory.tum, trajectory_online.tum, latency.csv, tags.yaml, report.json)")
    return 0


def cmd_merge_maps(args: argparse.Namespace) -> int:
    from .maps import merge_map_files

    tags, steps = merge_map_files([Path(m) for m in args.maps], Path(args.out), args.max_residual)
    for st in steps:
        rms = st["fit_rms_m"]
        print(
            f"{st['map']}: aligned on {len(st['shared_tags']) - len(st['conflicting_tags'])} shared tag(s)"
            + (f", corner RMS {100 * rms:.2f} cm" if rms is not None else "")
            + f"; {len(st['added_tags'])} tag(s) added"
            + (f"; tag(s) {', '.join(map(str, st['conflicting_tags']))} disagree, first map's kept" if st["conflicting_tags"] else "")
        )
    print(f"wrote {args.out}/ (tags.yaml: {len(tags)} tags, merge.json)")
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


def input_options(p: argparse.ArgumentParser) -> None:
    """The options of the commands that read a sequence or recording (optimize, localize)."""
    p.add_argument("--config", default="default", help="preset name in configs/ or a YAML file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value (e.g. backend.robust_kernel=cauchy)")
    p.add_argument("--camera", help="calibration file (Kalibr camchain, TagSLAM cameras.yaml, ROS camera_info, OpenCV)")
    p.add_argument("--family", help="tag family of a recording (default tag36h11)")
    p.add_argument("--tag-size", type=float, help="tag size in m (edge of the black square); sets tags.size")
    p.add_argument("--cache-dir", help="where detections are cached (default <sequence>/.tagslam_cache for a tagslam sequence, else ~/.cache/tagslam)")
    p.add_argument("--overwrite", action="store_true", help="redo detection even if cached")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plots", action="store_true", help="with ground truth: write evaluation.json but no PNGs")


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
    s.add_argument("--world-seed", type=int, default=None,
                   help="seed of the tags' placement alone (default: --seed): another run through the same building")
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
    s.add_argument("--with-laser", action="store_true", help="also a planar laser (laser/) and its occupancy map (map/)")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_simulate)

    bl = command("baseline", "baseline localizers to compare tag localization with")
    baselines = bl.add_subparsers(dest="baseline", required=True)
    m = baselines.add_parser(
        "mcl", help="AMCL-style laser particle filter on the sequence's laser, odometry and map", parents=[common]
    )
    m.add_argument("sequence", help="a sequence folder with laser/ and map/ (tagslam simulate ... --with-laser)")
    m.add_argument("--out", help="result folder (default: <sequence>-mcl)")
    m.add_argument("--map", help="a ROS map_server map.yaml (default: <sequence>/map/map.yaml)")
    m.add_argument(
        "--initial-pose",
        metavar="X,Y,YAW",
        help="start pose (m, m, rad; write --initial-pose=-1,0,0 for a negative x); default: the ground truth's",
    )
    m.add_argument("--seed", type=int, default=1)
    m.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override an MclConfig value (tagslam.mcl)")
    m.add_argument("--no-progress", action="store_true")
    m.add_argument("--no-plots", action="store_true", help="with ground truth: write evaluation.json but no PNGs")
    m.set_defaults(func=cmd_baseline_mcl)

    o = command("optimize", "build the tag map and trajectory of a sequence")
    o.add_argument(
        "sequence",
        help="a tagslam sequence folder, a TagSLAM setup folder, a ROS1 .bag, a ROS2 bag folder or an .mcap",
    )
    o.add_argument("--out", help="result folder (default: <sequence>-<backend>)")
    o.add_argument("--backend", choices=list(BACKENDS), help="overrides backend.name")
    input_options(o)
    o.add_argument(
        "--rerun",
        nargs="+",
        metavar=("MODE", "TARGET"),
        help="stream the run to the rerun viewer: spawn | save [PATH] (default <out>/recording.rrd) | "
        "connect [URL] (default rerun+http://127.0.0.1:9876/proxy)",
    )
    o.add_argument("--rerun-strict", action="store_true", help="stop if the viewer cannot be reached (default: warn, run without it)")
    o.set_defaults(func=cmd_optimize)

    lo = command("localize", "robot poses of a sequence against a saved tag map (fixed-lag smoother)")
    lo.add_argument("sequence", help="a sequence or recording, as for optimize")
    lo.add_argument("--map", required=True, help="the map: a tags.yaml written by optimize or merge-maps (or its folder)")
    lo.add_argument("--out", help="result folder (default: <sequence>-localize)")
    lo.add_argument("--add-new-tags", action="store_true", help="place tags that are not in the map (written to tags.yaml)")
    input_options(lo)
    lo.set_defaults(func=cmd_localize)

    mm = command("merge-maps", "merge tag maps of overlapping areas, aligned on their shared tags")
    mm.add_argument("maps", nargs="+", help="tags.yaml files (or result folders); all go into the first's frame")
    mm.add_argument("--out", required=True, help="folder to write tags.yaml and merge.json into")
    mm.add_argument("--max-residual", type=float, default=0.05, metavar="M",
                    help="a shared tag whose corners disagree by more (RMS, m) after the fit is left out of it (default 0.05)")
    mm.set_defaults(func=cmd_merge_maps)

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

    v = command("view", "open a result in the rerun viewer (its recording.rrd, or re-logged from its files)")
    v.add_argument("results", nargs="+", help="result folders or .rrd files; several go into one recording, each under its backend's name")
    v.add_argument("--save", metavar="PATH", help="write the recording to PATH (.rrd) instead of opening the viewer")
    v.add_argument("--connect", metavar="URL", nargs="?", const="rerun+http://127.0.0.1:9876/proxy", help="send it to a running viewer")
    v.add_argument("--relog", action="store_true", help="re-log from the result files even where there is a recording")
    v.set_defaults(func=cmd_view)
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
