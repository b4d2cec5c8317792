"""The image pipeline against bare OpenCV detection, on the same images, in one run.

For each input, each repeat times, in one process and one after the other (the order swapped
every repeat, so that a drift of the machine's load falls on both):

- ``bare``: a plain Python loop that reads each image (the PNG file, or the bag message),
  decodes it to greyscale (``cv2.imdecode``; a raw ``sensor_msgs/Image`` is deserialised and
  viewed as an array) and runs ``cv2.aruco.ArucoDetector.detectMarkers`` with the family's
  dictionary and OpenCV's default ``DetectorParameters`` (no corner refinement, OpenCV's own
  thread pool at its default size); nothing else: no records, no refinement, no cache.
- ``optimize``: ``tagslam optimize`` as the standard suite's rendered block measures it,
  ``tagslam.pipeline.optimize.optimize(seq, cfg, overwrite_cache=True)`` with the preset's
  default detector (OpenCV, tuned thresholds, sub-pixel then edge refinement, 2 detection
  threads), observations, isam2's updates, the final solve and the report; minus the
  evaluation against ground truth (``timings.evaluation_s``: a real run has none). No result
  folder is written (``--write`` adds a third timing that writes one, plots included).

Inputs (made in ``--data`` on the first run, reused after; default
``benchmarks/data/pipeline_speed``, which git ignores): the rendered corridor
(``tagslam simulate corridor --seed 1``, 640x480, 571 frames), the same at 1280x720, and a ROS1
bag of the 640x480 images as ``sensor_msgs/Image`` mono8 (rosbags' writer; no image bag of a
real camera is in ../shared/data) read with a camera file and the tag size.

    python benchmarks/pipeline_speed.py                           # a clean commit's results
    python benchmarks/pipeline_speed.py --scratch /tmp/ps --cases 640x480 --frames 100  # a check

writes ``pipeline_speed.json`` and ``pipeline_speed.md`` through ``provenance`` (into
``benchmarks/results/`` from a clean tree, else into ``--scratch``; ``--frames`` only with
``--scratch``: a cut sequence is a check, not the measurement). The ratio is optimize's wall
time over bare's, per repeat; medians and the spread (min-max) are reported, with frames/s of
both.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import provenance

log = logging.getLogger("pipeline_speed")

T0_NS = 1_700_000_000 * 10**9
TAG_SIZE = 0.16  # the corridor's (tagslam/datasets/corridor.yaml)
HD = {"camera": {"width": 1280, "height": 720, "intrinsics": [787.5, 787.5, 639.5, 359.5]}}
CASES = ("640x480", "1280x720", "bag")


# --- inputs ----------------------------------------------------------------------------------


def rendered(
    data_dir: Path, name: str, overrides: dict[str, Any] | None, frames: int | None
) -> Path:
    from tagslam.sim.simulate import simulate

    # named by what made it, the simulator's source included: a changed simulator renders anew
    out = data_dir / f"{name}-{provenance.cache_key(name, overrides, frames)}"
    if not (out / "sequence.yaml").is_file():
        log.info("rendering %s", out)
        simulate("corridor", out, seed=1, frames=frames, overrides=overrides, progress=False)
    return out


def camera_yaml(seq_dir: Path, path: Path) -> Path:
    """A ROS camera_info YAML of the sequence's camera (radtan)."""
    from tagslam.io.calibration import camera_info_text
    from tagslam.io.sequence import read_sequence

    path.write_text(camera_info_text(read_sequence(seq_dir).camera))
    return path


def image_bag(seq_dir: Path, bag: Path) -> Path:
    """The sequence's images as ``/cam0/image_raw`` (``sensor_msgs/Image`` mono8), ROS1."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from tagslam.io.images import read_gray
    from tagslam.io.sequence import read_sequence

    if bag.is_file():
        return bag
    seq = read_sequence(seq_dir)
    ts = get_typestore(Stores.ROS1_NOETIC)
    part = bag.with_suffix(".part")
    part.unlink(missing_ok=True)
    with Writer(part) as w:
        conn = w.add_connection("/cam0/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for f in seq.frames:
            ns = T0_NS + round(f.stamp * 1e9)
            img, _ = read_gray(f.image)  # type: ignore[arg-type]
            assert img is not None
            stamp = ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            hdr = ts.types["std_msgs/msg/Header"](seq=f.index, stamp=stamp, frame_id="cam0")
            msg = ts.types["sensor_msgs/msg/Image"](
                header=hdr,
                height=img.shape[0],
                width=img.shape[1],
                encoding="mono8",
                is_bigendian=0,
                step=img.shape[1],
                data=img.reshape(-1),
            )
            w.write(conn, ns, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    os.replace(part, bag)
    return bag


# --- the two loops ---------------------------------------------------------------------------


def _bare_detector() -> cv2.aruco.ArucoDetector:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())


def _png_images(seq_dir: Path) -> Callable[[], Iterator[Any]]:
    files = sorted((seq_dir / "images").glob("*.png"))

    def images() -> Iterator[Any]:
        for f in files:
            yield cv2.imdecode(np.fromfile(f, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)

    return images


def _bag_images(bag: Path) -> Callable[[], Iterator[Any]]:
    from rosbags.highlevel import AnyReader

    def images() -> Iterator[Any]:
        with AnyReader([bag]) as reader:
            conns = [c for c in reader.connections if c.topic == "/cam0/image_raw"]
            for conn, _, raw in reader.messages(connections=conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                yield np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)

    return images


def time_bare(images: Callable[[], Iterator[Any]]) -> dict[str, float]:
    detector = _bare_detector()
    t0, c0 = time.perf_counter(), time.process_time()
    frames = markers = 0
    for img in images():
        _, ids, _ = detector.detectMarkers(img)
        frames += 1
        markers += 0 if ids is None else len(ids)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": frames, "markers": markers, "wall_s": wall, "cpu_s": cpu}


def time_optimize(
    open_seq: Callable[[], tuple[Any, Any]], cache_dir: Path, out: Path | None
) -> dict[str, Any]:
    import tagslam.pipeline.optimize as pipeline

    seq, cfg = open_seq()
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)
    t0, c0 = time.perf_counter(), time.process_time()
    res = pipeline.optimize(seq, cfg, overwrite_cache=True, cache_dir=cache_dir, out=out)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    tim = res.report["timings"]
    ev, ev_cpu = tim.get("evaluation_s") or 0.0, tim.get("evaluation_cpu_s") or 0.0
    return {
        "frames": res.report["counts"]["frames"],
        "detections": res.report["counts"]["detections"],
        "tags": res.report["counts"]["tags"],
        "wall_s": wall - ev,
        "cpu_s": cpu - ev_cpu,
        "detection_ms_per_frame": tim.get("detection_ms_per_frame"),
        "finish_s": tim.get("finish_s"),
    }


# --- the run ---------------------------------------------------------------------------------


def case_inputs(case: str, data_dir: Path, frames: int | None) -> tuple[Any, Any]:
    """(bare images, optimize's sequence and config opener) of a case."""
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.io.sources import SourceOptions, open_source

    if case == "bag":
        seq_dir = rendered(data_dir, "corridor-640x480", None, frames)
        bag = image_bag(seq_dir, seq_dir.parent / f"{seq_dir.name}.bag")
        cam = camera_yaml(seq_dir, seq_dir.parent / f"{seq_dir.name}-camera.yaml")

        def open_bag() -> tuple[Any, Any]:
            cfg = load_config("default", extra={"tags": {"size": TAG_SIZE}})
            seq, _ = open_source(bag, cfg, SourceOptions(camera=cam, tag_size=TAG_SIZE))
            return seq, cfg

        return _bag_images(bag), open_bag
    seq_dir = rendered(data_dir, f"corridor-{case}", HD if case == "1280x720" else None, frames)
    return _png_images(seq_dir), lambda: (read_sequence(seq_dir), load_config("corridor"))


def run_case(case: str, data_dir: Path, repeats: int, frames: int | None, write: bool) -> dict:
    images, open_seq = case_inputs(case, data_dir, frames)
    cache = data_dir / "cache" / case
    time_bare(images)  # warm-up: the page cache, OpenCV's pools, imports
    reps = []
    for k in range(repeats):
        order = ("bare", "optimize") if k % 2 == 0 else ("optimize", "bare")
        rep: dict[str, Any] = {"load_average_1m": os.getloadavg()[0]}
        for what in order:
            rep[what] = (
                time_bare(images) if what == "bare" else time_optimize(open_seq, cache, None)
            )
        if write:
            rep["optimize_write"] = time_optimize(open_seq, cache, data_dir / "out" / case)
        rep["ratio"] = rep["optimize"]["wall_s"] / rep["bare"]["wall_s"]
        log.info(
            "%s repeat %d: bare %.1f frames/s, optimize %.1f frames/s, ratio %.2f",
            case,
            k + 1,
            rep["bare"]["frames"] / rep["bare"]["wall_s"],
            rep["optimize"]["frames"] / rep["optimize"]["wall_s"],
            rep["ratio"],
        )
        reps.append(rep)
    return {"case": case, "repeats": reps, "summary": summarise(reps)}


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def summarise(reps: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "ratio": _spread([r["ratio"] for r in reps]),
        # CPU time (all threads) per frame, optimize's over bare's: what the ratio tends to when
        # the machine is saturated (other jobs take the cores the threads would use)
        "cpu_ratio": _spread([r["optimize"]["cpu_s"] / r["bare"]["cpu_s"] for r in reps]),
        # the fastest optimize over the fastest bare: the least disturbed of each
        "ratio_of_fastest": min(r["optimize"]["wall_s"] for r in reps)
        / min(r["bare"]["wall_s"] for r in reps),
    }
    for what in ("bare", "optimize", "optimize_write"):
        if what not in reps[0]:
            continue
        rows = [r[what] for r in reps]
        out[what] = {
            "frames": rows[0]["frames"],
            "frames_per_s": _spread([x["frames"] / x["wall_s"] for x in rows]),
            "cpu_per_frame_ms": _spread([1e3 * x["cpu_s"] / x["frames"] for x in rows]),
        }
    return out


def _fmt(s: dict[str, float], nd: int = 1) -> str:
    return f"{s['median']:.{nd}f} ({s['min']:.{nd}f}-{s['max']:.{nd}f})"


def markdown(data: dict[str, Any]) -> str:
    """The tables of a run's results (``pipeline_speed.json``)."""
    results, meta = data["results"], data["meta"]
    lines = [
        "# The image pipeline against bare OpenCV detection",
        "",
        f"`benchmarks/pipeline_speed.py`, {meta['repeats']} repeats, {meta['date']}, "
        f"tagslam {meta['tagslam']}, OpenCV {meta['opencv']}, {meta['cpus']} CPUs, 1-min load "
        f"average {meta['load_start']:.1f} at the start. Median (min-max) over the repeats; "
        "ratio = optimize's wall time / bare's, per repeat. bare: read, decode, "
        "`ArucoDetector.detectMarkers` (OpenCV's default parameters, no corner refinement); "
        "optimize: `optimize()` with the preset's detector (sub-pixel and edge refinement, 2 "
        "threads), observations, isam2, final solve, report; no evaluation, no result files.",
        "",
        "| input | frames | bare frames/s | optimize frames/s | ratio | ratio of the fastest "
        "| bare CPU ms/frame | optimize CPU ms/frame | CPU ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r["summary"]
        lines.append(
            f"| {r['case']} | {s['bare']['frames']} | {_fmt(s['bare']['frames_per_s'])} "
            f"| {_fmt(s['optimize']['frames_per_s'])} | {_fmt(s['ratio'], 2)} "
            f"| {s['ratio_of_fastest']:.2f} | {_fmt(s['bare']['cpu_per_frame_ms'], 2)} "
            f"| {_fmt(s['optimize']['cpu_per_frame_ms'], 2)} | {_fmt(s['cpu_ratio'], 2)} |"
        )
    if any("optimize_write" in r["summary"] for r in results):
        lines += ["", "With the result folder written (plots included): frames/s", ""]
        for r in results:
            if "optimize_write" in r["summary"]:
                lines.append(
                    f"- {r['case']}: {_fmt(r['summary']['optimize_write']['frames_per_s'])}"
                )
    return "\n".join(lines) + "\n\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data",
        type=Path,
        default=provenance.ROOT / "benchmarks" / "data" / "pipeline_speed",
        help="the rendered inputs and detection caches (made on the first run, reused after)",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {', '.join(CASES)}")
    ap.add_argument("--frames", type=int, help="render only this many frames (with --scratch)")
    ap.add_argument("--write", action="store_true", help="also time a run writing its result")
    provenance.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "pipeline_speed", markdown)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {', '.join(bad)}; cases: {', '.join(CASES)}")
    if args.frames is not None and args.scratch is None:
        ap.error("--frames cuts the sequences: a check, not the measurement; pass --scratch DIR")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("tagslam").setLevel(logging.WARNING)
    run = provenance.start(__file__, argv, args.scratch)
    data_dir = args.data / f"frames-{args.frames}" if args.frames else args.data
    data_dir.mkdir(parents=True, exist_ok=True)
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "tagslam": _tagslam_version(),
        "opencv": cv2.__version__,
        "cpus": os.cpu_count(),
        "repeats": args.repeats,
        "load_start": os.getloadavg()[0],
    }
    results = [run_case(c, data_dir, args.repeats, args.frames, args.write) for c in cases]
    meta["load_end"] = os.getloadavg()[0]
    _, md = provenance.write(run, "pipeline_speed", {"meta": meta, "results": results}, markdown)
    print(md, end="")
    return 0


def _tagslam_version() -> str:
    import tagslam

    return str(tagslam.__version__)


if __name__ == "__main__":
    sys.exit(main())
