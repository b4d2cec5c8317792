#!/usr/bin/env python
"""Real recordings: wall time per case and the throughput of reading bags, a script, not a test.

    python benchmarks/real.py    # every case found under ../shared/data, plus a bag of images

Cases (each skipped, with the reason, when its data is absent):

* TagSLAM's regression setups (``../shared/data/tagslam_test/test_*``): bag decoding, then the
  isam2 run; tag poses against TagSLAM's own ``reference.bag`` (max position difference).
* pytagmapper's 15 table photos (1920x1080 PNG, ArUco): detection and mapping, reprojection.
* A bag of images: the rendered corridor (571 PNG frames) written as ``CompressedImage`` into a
  ROS1 bag, optimised from the bag: frames/s of decoding plus detection plus isam2.

Each case runs in its own process (``tagslam`` CLI), one at a time. Writes
``benchmarks/results/real.json`` and ``real.md`` through ``provenance`` (only from a clean tree,
unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"


def run(args: list[str]) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "tagslam", "-q", *args], capture_output=True, text=True, check=False
    )
    return (
        time.perf_counter() - t0,
        p.returncode,
        p.stderr.strip().splitlines()[-1] if p.returncode else "",
    )


SETS: list[str] = []  # --set overrides passed to every TagSLAM case


def tagslam_case(case: Path, out: Path) -> dict:
    import numpy as np

    from tagslam.io.bags import inspect_bag, read_tag_detections
    from tagslam.io.formats import read_tags_yaml
    from tagslam.io.tagslam_reference import reference_tag_poses

    bag = case / "tag_detections.bag"
    t0 = time.perf_counter()
    n = 0
    for t in inspect_bag(bag).by_role("tag_detections"):
        n += sum(1 for _ in read_tag_detections(bag, t.topic))
    decode_s = time.perf_counter() - t0
    wall, rc, err = run(
        # --allow-unsupported: cameras without an extrinsic (test_2, test_7) are left out, as
        # before tagslam named them; benchmarks/tagslam_suite.py records what each setup needs
        [
            "optimize",
            str(case),
            "--out",
            str(out),
            "--no-progress",
            "--no-plots",
            "--allow-unsupported",
            *SETS,
        ]
    )
    row = {
        "case": case.name,
        "messages": n,
        "decode_msgs_per_s": n / decode_s if decode_s else None,
        "wall_s": wall,
    }
    if rc:
        return {**row, "error": err}
    rep = json.loads((out / "report.json").read_text())
    ref = reference_tag_poses(case / "reference.bag")
    est = read_tags_yaml(out / "tags.yaml")
    d = [
        float(np.linalg.norm(est[i].T_world_tag[:3, 3] - T[:3, 3]))
        for i, T in ref.items()
        if i in est
    ]
    return {
        **row,
        "frames": rep["counts"]["frames"],
        "frames_with_pose": rep["counts"]["frames_with_pose"],
        "tags": rep["counts"]["tags"],
        "reference_tags": len(ref),
        "tag_vs_reference_max_cm": 100 * max(d) if d else None,
        "tag_vs_reference_median_cm": 100 * float(np.median(d)) if d else None,
        "rejected": rep["counts"]["rejected"],
        "switched": (rep.get("ambiguity") or {}).get("switched", 0),
        "reprojection_rms_px": rep["reprojection"]["rms_px"],
        "update_ms_p99": rep["timings"]["update_ms_p99"],
        "frames_per_s": rep["counts"]["frames"] / wall,
    }


def photos_case(src: Path, out: Path) -> dict:
    size = (src / "tag_side_length.txt").read_text().split()[0]
    args = [
        "optimize",
        str(src),
        "--camera",
        str(src / "camera_matrix.txt"),
        "--family",
        "aruco_original",
        "--tag-size",
        size,
        "--out",
        str(out),
        "--no-progress",
        "--no-plots",
        "--overwrite",
    ]
    wall, rc, err = run(args)
    if rc:
        return {"case": src.name, "wall_s": wall, "error": err}
    rep = json.loads((out / "report.json").read_text())
    return {
        "case": src.name,
        "frames": rep["counts"]["frames"],
        "frames_with_pose": rep["counts"]["frames_with_pose"],
        "tags": rep["counts"]["tags"],
        "detection_ms_per_frame": rep["timings"]["detection_ms_per_frame"],
        "reprojection_rms_px": rep["reprojection"]["rms_px"],
        "reprojection_median_px": rep["reprojection"]["median_px"],
        "wall_s": wall,
        "frames_per_s": rep["counts"]["frames"] / wall,
    }


def image_bag_case(work: Path) -> dict:
    import numpy as np
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from tagslam.io.sequence import read_sequence
    from tagslam.sim.simulate import simulate

    # the rendered corridor, cached under a name that hashes what made it
    seq_dir = work / f"corridor-{provenance.cache_key(provenance.scenario_text('corridor'), 1)}"
    if not (seq_dir / "sequence.yaml").is_file():
        simulate("corridor", seq_dir, seed=1, overwrite=True)
    seq = read_sequence(seq_dir)
    bag = work / "corridor_images.bag"
    ts = get_typestore(Stores.ROS1_NOETIC)
    if bag.exists():
        bag.unlink()
    with Writer(bag) as w:
        conn = w.add_connection(
            "/cam0/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts
        )
        for f in seq.frames:
            assert f.image is not None  # a rendered sequence: every frame has its image
            ns = round((1_700_000_000 + f.stamp) * 1e9)
            hdr = ts.types["std_msgs/msg/Header"](
                seq=f.index,
                stamp=ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                frame_id="cam0",
            )
            msg = ts.types["sensor_msgs/msg/CompressedImage"](
                header=hdr, format="png", data=np.fromfile(f.image, np.uint8)
            )
            w.write(conn, ns, ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))
    cam = seq.camera
    cam_file = work / "camera.yaml"
    cam_file.write_text(
        f"image_width: {cam.width}\nimage_height: {cam.height}\ncamera_name: cam0\n"
        "camera_matrix: {rows: 3, cols: 3, "
        f"data: {[cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1]}}}\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients: {{rows: 1, cols: 5, data: {list(cam.distortion)}}}\n"
    )
    out = work / "corridor_images-isam2"
    wall, rc, err = run(
        [
            "optimize",
            str(bag),
            "--camera",
            str(cam_file),
            "--tag-size",
            str(seq.tags.default_size),
            "--out",
            str(out),
            "--no-progress",
            "--no-plots",
            "--overwrite",
        ]
    )
    if rc:
        return {"case": "corridor as a bag of PNGs", "wall_s": wall, "error": err}
    rep = json.loads((out / "report.json").read_text())
    return {
        "case": "corridor as a bag of PNGs",
        "frames": rep["counts"]["frames"],
        "tags": rep["counts"]["tags"],
        "bag_mb": bag.stat().st_size / 1e6,
        "detection_ms_per_frame": rep["timings"]["detection_ms_per_frame"],
        "wall_s": wall,
        "frames_per_s": rep["counts"]["frames"] / wall,
    }


def fmt(v: object, digits: int = 2) -> str:
    return "-" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))


def markdown(data: dict[str, Any]) -> str:
    """real.md from real.json."""
    lines = [
        "# Real recordings",
        "",
        f"{provenance.machine_line(data, data.get('machine'))}. Each case is one "
        "`tagslam optimize` process (isam2, default config), wall time including start-up. "
        "TagSLAM cases: tag positions against TagSLAM's own `reference.bag` (its result, not "
        "ground truth); decode = reading the detection bag with rosbags.",
        "",
        "| case | frames (with pose) | tags | vs TagSLAM median / max (cm) "
        "| reprojection RMS (px) | rejected | other IPPE solution taken | decode (msgs/s) "
        "| detection (ms/frame) | wall (s) | frames/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        if "error" in r:
            lines.append(f"| {r['case']} | failed: {r['error']} |  |  |  |  |  |  |  |  |  |")
            continue
        fw = (
            f"{r.get('frames', '-')} ({r.get('frames_with_pose', '-')})"
            if "frames_with_pose" in r
            else fmt(r.get("frames"))
        )
        rejected = (
            ", ".join(f"{k} {v}" for k, v in sorted((r.get("rejected") or {}).items())) or "-"
        )
        lines.append(
            f"| {r['case']} | {fw} | {fmt(r.get('tags'))} "
            f"| {fmt(r.get('tag_vs_reference_median_cm'))} / "
            f"{fmt(r.get('tag_vs_reference_max_cm'))} | {fmt(r.get('reprojection_rms_px'), 3)} "
            f"| {rejected} "
            f"| {fmt(r.get('switched'))} | {fmt(r.get('decode_msgs_per_s'), 0)} "
            f"| {fmt(r.get('detection_ms_per_frame'))} | {fmt(r['wall_s'])} "
            f"| {fmt(r.get('frames_per_s'), 1)} |"
        )
    if data["skipped"]:
        lines += ["", "Skipped: " + "; ".join(data["skipped"])]
    return "\n".join(lines) + "\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "data" / "real"))
    p.add_argument(
        "--set", action="append", default=[], help="a config override for every tagslam case"
    )
    provenance.add_arguments(p)
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "real", markdown)
    bench_run = provenance.start(__file__, argv, args.scratch)
    SETS.extend(x for kv in args.set for x in ("--set", kv))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows, skipped = [], []
    cases = sorted((DATA / "tagslam_test").glob("test_*"), key=lambda c: int(c.name.split("_")[1]))
    if not cases:
        skipped.append(f"tagslam_test: {DATA / 'tagslam_test'} is absent")
    for case in cases:
        rows.append(tagslam_case(case, work / case.name))
        print(json.dumps(rows[-1]), flush=True)
    if (DATA / "pytagmapper_table").is_dir():
        rows.append(photos_case(DATA / "pytagmapper_table", work / "pytagmapper_table"))
        print(json.dumps(rows[-1]), flush=True)
    else:
        skipped.append(f"pytagmapper_table: {DATA / 'pytagmapper_table'} is absent")
    rows.append(image_bag_case(work))
    print(json.dumps(rows[-1]), flush=True)
    _, md = provenance.write(bench_run, "real", {"rows": rows, "skipped": skipped}, markdown)
    print(md, end="")
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
