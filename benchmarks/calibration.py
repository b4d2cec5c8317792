"""Camera extrinsic calibration on TagSLAM's shared setups, against TagSLAM's ``reference.bag``.

For each setup with cameras TagSLAM calibrates (missing from ``camera_poses.yaml``): tagslam's
``T_rig_cam`` of each calibrated camera (``report.json`` ``cameras``) against TagSLAM's /tf
``rig -> camN`` (translation cm, rotation deg), with the marginal sigmas; the tag positions
against TagSLAM's (median / max cm, the tags without a prior); frames with a pose; wall time.

    PYTHONPATH=. python benchmarks/calibration.py [--backend isam2] [--out DIR] [CASE ...]
    PYTHONPATH=. python benchmarks/calibration.py --sim SEEDS [--backend isam2]

``--sim``: the simulated two-camera rig (tagslam/sim/rig.py, 120 frames, 0.5 px corner noise),
cam1's extrinsic unknown, over SEEDS seeds: its errors (mm, deg) and NEES (mean 6 if consistent);
benchmarks/bodies.py measures it per seed with the other simulated bodies and calibration runs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
CASES = {
    "test_2": "tagslam_test",
    "test_7": "tagslam_test",
    "test_8": "tagslam_more",
    "test_21": "tagslam_more",
}


def measure(src: Path, out: Path, backend: str) -> dict:
    from tagslam.core.config import load_config
    from tagslam.core.geometry import rotation_angle
    from tagslam.io.formats import read_tags_yaml
    from tagslam.io.results import calibrated_extrinsics
    from tagslam.io.sources import SourceOptions, open_source
    from tagslam.io.tagslam_reference import (
        reference_bag,
        reference_camera_poses,
        reference_tag_poses,
    )

    t0 = time.perf_counter()
    p = subprocess.run(
        [
            *(sys.executable, "-m", "tagslam", "-q", "optimize", str(src), "--out", str(out)),
            *("--no-progress", "--no-plots", "--allow-unsupported"),
            *("--set", f"backend.name={backend}"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    if p.returncode:
        return {"case": src.name, "error": p.stderr.strip().splitlines()[-1]}
    rep = json.loads((out / "report.json").read_text())
    ref_bag = reference_bag(src)
    assert ref_bag is not None
    cams = rep.get("cameras") or {}
    ref_cams = reference_camera_poses(ref_bag, list(cams))
    rows = {}
    extrinsics = calibrated_extrinsics(rep)
    for name, c in cams.items():
        if name not in extrinsics or name not in ref_cams:
            rows[name] = {"calibrated": c["calibrated"]}
            continue
        T = extrinsics[name]
        R = ref_cams[name]
        rows[name] = {
            "trans_cm": 100 * float(np.linalg.norm(T[:3, 3] - R[:3, 3])),
            "rot_deg": float(np.degrees(rotation_angle(R[:3, :3].T @ T[:3, :3]))),
            "sigma_trans_mm": 1000 * max(c.get("sigma_trans_m") or [float("nan")]),
            "sigma_rot_deg": max(c.get("sigma_rot_deg") or [float("nan")]),
            "observations": c["observations"],
        }
    ref = reference_tag_poses(ref_bag)
    est = read_tags_yaml(out / "tags.yaml")
    allow = load_config("default", overrides=["input.allow_unsupported=true"])
    _, setup_cfg = open_source(src, allow, SourceOptions())
    prior = {k.id for k in load_config("default", extra=setup_cfg).tags.known}
    d = [
        float(np.linalg.norm(est[t].T_world_tag[:3, 3] - T[:3, 3]))
        for t, T in ref.items()
        if t in est and t not in prior
    ]
    return {
        "case": src.name,
        "backend": backend,
        "cameras": rows,
        "tags_median_cm": 100 * float(np.median(d)) if d else None,
        "tags_max_cm": 100 * max(d) if d else None,
        "missing_tags": sorted(set(ref) - set(est)),
        "frames_with_pose": rep["counts"]["frames_with_pose"],
        "frames_with_tags": rep["counts"]["frames"] - rep["counts"]["frames_without_tags"],
        "wall_s": wall,
    }


def simulated(seeds: int, backend: str) -> dict:
    from tagslam.sim.rig import run_rig

    rows = [run_rig(seed, backend) for seed in range(seeds)]
    return {
        "simulated_seeds": seeds,
        "backend": backend,
        "trans_mm_max": max(r["trans_mm"] for r in rows),
        "trans_mm_median": float(np.median([r["trans_mm"] for r in rows])),
        "rot_deg_max": max(r["rot_deg"] for r in rows),
        "nees_mean": float(np.mean([r["nees"] for r in rows])),
        "seconds_median": float(np.median([r["seconds"] for r in rows])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", default=list(CASES))
    ap.add_argument("--backend", default="isam2")
    ap.add_argument("--out", type=Path, default=Path("/tmp/tagslam_calibration"))
    ap.add_argument("--sim", type=int, default=0, metavar="SEEDS")
    args = ap.parse_args(argv)
    if args.sim:
        print(json.dumps(simulated(args.sim, args.backend)))
        return 0
    for case in args.cases:
        src = SHARED / CASES[case] / case
        if not src.is_dir():
            print(json.dumps({"case": case, "skipped": "no shared data"}))
            continue
        print(json.dumps(measure(src, args.out / f"{case}_{args.backend}", args.backend)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
