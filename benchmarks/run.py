#!/usr/bin/env python
"""Accuracy and speed of every backend on the same simulated runs: a script, not a timed test.

    python benchmarks/run.py                  # the standard suite: corridor and loop, rendered
    python benchmarks/run.py --seeds 1 2 3    # more seeds
    python benchmarks/run.py --quick          # fewer frames, for a smoke check

Each (scenario, seed) is simulated once (rendered 640x480 images); each backend then runs in a
fresh process so that its peak memory is its own. Detection is measured without the cache
(first run of each sequence) and reused by the other backends. A separate detections-only
corridor with 200 tags measures isam2's per-frame update cost at that map size.

Writes ``benchmarks/results/standard.json`` and ``standard.md``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BACKENDS = ("isam2", "chain", "batch")  # isam2 first: it detects afresh, the others reuse the cache
TARGETS = {
    "rendered pipeline frames/s (isam2, detection included)": ">= 60",
    "isam2 update p99 with 200 tags (ms)": "< 10",
    "isam2 tag map error / chain's, corridor": "<= 1/3",
    "isam2 tag map error / chain's, loop": "<= 1/10",
}


def _job(args: tuple[str, str, str, bool]) -> dict:
    """One backend on one sequence, in its own process."""
    seq_dir, backend, preset, fresh_detection = args
    logging.basicConfig(level=logging.ERROR)
    from tagslam.config import load_config
    from tagslam.pipeline import optimize
    from tagslam.sequence import read_sequence

    seq = read_sequence(Path(seq_dir))
    cfg = load_config(preset, extra={"backend": {"name": backend}})
    t0 = time.perf_counter()
    res = optimize(seq, cfg, overwrite_cache=fresh_detection)
    wall = time.perf_counter() - t0
    rep = res.report
    gt = rep.get("groundtruth", {})
    return {
        "backend": backend,
        "frames": rep["counts"]["frames"],
        "tags": rep["counts"]["tags"],
        "tag_map_rmse_m": gt.get("tag_map", {}).get("position_rmse_m"),
        "tag_map_max_m": gt.get("tag_map", {}).get("position_max_m"),
        "ate_rmse_m": gt.get("ate", {}).get("rmse_m"),
        "drift_cm_per_m": gt.get("drift", {}).get("cm_per_m"),
        "detection_ms_per_frame": rep["timings"]["detection_ms_per_frame"],
        "detection_source": rep["timings"]["detection_source"],
        "update_ms_median": rep["timings"]["update_ms_median"],
        "update_ms_p99": rep["timings"]["update_ms_p99"],
        "finish_s": rep["timings"]["finish_s"],
        "wall_s": wall,
        "frames_per_s": rep["counts"]["frames"] / wall if wall > 0 else None,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def run_in_fresh_process(args: tuple[str, str, str, bool]) -> dict:
    """Run :func:`_job` in a new interpreter, so that its peak memory is its own."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--job", json.dumps(list(args))]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark job {args} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def simulate_once(scenario: str, seed: int, data_dir: Path, frames: int | None, detections_only: bool, overrides=None) -> Path:
    from tagslam.simulate import simulate

    name = f"{scenario}-s{seed}" + ("-det" if detections_only else "") + (f"-f{frames}" if frames else "")
    out = data_dir / name
    if (out / "sequence.yaml").is_file():
        return out
    return simulate(scenario, out, seed=seed, frames=frames, detections_only=detections_only, overwrite=True, overrides=overrides)


def fmt(v, scale=1.0, digits=2) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def markdown(rows: list[dict], big: dict | None, meta: dict) -> str:
    lines = [
        f"Simulated runs, seeds {meta['seeds']}, {meta['machine']}. Tag map error after SE(3) alignment; "
        "drift is the paper's cm per metre travelled between stops (every 1 m on loop).",
        "",
        "| scenario | seed | backend | frames | tags | tag map RMSE (cm) | tag map max (cm) | ATE RMSE (cm) | drift (cm/m) "
        "| detection (ms/frame) | update median (ms) | update p99 (ms) | wall (s) | frames/s | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['seed']} | {r['backend']} | {r['frames']} | {r['tags']} | {fmt(r['tag_map_rmse_m'], 100)} "
            f"| {fmt(r['tag_map_max_m'], 100)} | {fmt(r['ate_rmse_m'], 100)} | {fmt(r['drift_cm_per_m'])} "
            f"| {fmt(r['detection_ms_per_frame'])} | {fmt(r['update_ms_median'], 1, 3)} | {fmt(r['update_ms_p99'], 1, 3)} "
            f"| {fmt(r['wall_s'], 1, 1)} | {fmt(r['frames_per_s'], 1, 1)} | {fmt(r['peak_rss_mb'], 1, 0)} |"
        )
    if big:
        lines += [
            "",
            f"isam2 on a detections-only corridor with {big['tags']} tags, {big['frames']} frames: update median "
            f"{fmt(big['update_ms_median'], 1, 3)} ms, p99 {fmt(big['update_ms_p99'], 1, 3)} ms, "
            f"final marginals {fmt(big['finish_s'], 1, 2)} s.",
        ]
    lines += ["", "Targets (issue 2):", ""]
    for k, v in meta["targets"].items():
        lines.append(f"- {k}: target {TARGETS[k]}, measured {v}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="standard", choices=["standard"])
    p.add_argument("--seeds", type=int, nargs="+", default=[1])
    p.add_argument("--scenarios", nargs="+", default=["corridor", "loop"])
    p.add_argument("--quick", action="store_true", help="150 frames per run")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--data", default=str(ROOT / "benchmarks" / "data"), help="where simulated runs are kept")
    p.add_argument("--job", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.job:
        seq_dir, backend, preset, fresh = json.loads(args.job)
        print(json.dumps(_job((seq_dir, backend, preset, fresh))))
        return 0
    logging.basicConfig(level=logging.WARNING)
    out, data = Path(args.out), Path(args.data)
    frames = 150 if args.quick else None

    rows: list[dict] = []
    for scenario in args.scenarios:
        for seed in args.seeds:
            seq = simulate_once(scenario, seed, data, frames, detections_only=False)
            for i, backend in enumerate(BACKENDS):
                r = run_in_fresh_process((str(seq), backend, "default", i == 0))
                r.update(scenario=scenario, seed=seed)
                rows.append(r)
                print(f"{scenario} s{seed} {backend}: tag map {fmt(r['tag_map_rmse_m'], 100)} cm, "
                      f"ATE {fmt(r['ate_rmse_m'], 100)} cm, {fmt(r['frames_per_s'], 1, 1)} frames/s", flush=True)

    big = None
    big_seq = simulate_once("corridor", 1, data, None, True, overrides=big_corridor_overrides(200))
    big = run_in_fresh_process((str(big_seq), "isam2", "default", True))
    print(f"200-tag corridor isam2: {big['tags']} tags, update p99 {fmt(big['update_ms_p99'], 1, 3)} ms", flush=True)

    def ratio(scn: str) -> str:
        vals = [
            (r["tag_map_rmse_m"], c["tag_map_rmse_m"])
            for r in rows if r["scenario"] == scn and r["backend"] == "isam2"
            for c in rows if c["scenario"] == scn and c["backend"] == "chain" and c["seed"] == r["seed"]
        ]
        vals = [(a, b) for a, b in vals if a is not None and b]
        if not vals:
            return "-"
        per_seed = ", ".join(f"{a / b:.3f}" for a, b in vals)
        mean = sum(a for a, _ in vals) / sum(b for _, b in vals)
        return f"{per_seed} per seed; {mean:.3f} of the means"

    fps = [r["frames_per_s"] for r in rows if r["backend"] == "isam2" and r["detection_source"] == "images"]
    meta = {
        "seeds": args.seeds,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "targets": {
            "rendered pipeline frames/s (isam2, detection included)": ", ".join(f"{v:.1f}" for v in fps) or "-",
            "isam2 update p99 with 200 tags (ms)": fmt(big["update_ms_p99"], 1, 3),
            "isam2 tag map error / chain's, corridor": ratio("corridor"),
            "isam2 tag map error / chain's, loop": ratio("loop"),
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "standard.json").write_text(json.dumps({"meta": meta, "runs": rows, "isam2_200_tags": big}, indent=2) + "\n")
    md = markdown(rows, big, meta)
    (out / "standard.md").write_text(md)
    print(md)
    return 0


def big_corridor_overrides(n_tags: int) -> dict:
    """Scenario overrides for a corridor long enough to hold ``n_tags`` tags."""
    from tagslam.simulate import long_corridor_overrides

    return long_corridor_overrides(n_tags)


if __name__ == "__main__":
    sys.exit(main())
