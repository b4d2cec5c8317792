#!/usr/bin/env python
"""The paper's comparison rerun: error per metre travelled of odometry, MCL, chain, isam2, localize.

    python benchmarks/paper.py                               # corridor + loop, seeds 1 2 3
    python benchmarks/paper.py --scenarios corridor --seeds 1
    python benchmarks/paper.py --tables-only                 # paper.md from paper.json

The paper (Visual localization with fiducial markers) drove a robot down a corridor with AR tags
and compared the greedy tag chain against the robot's AMCL particle filter by the error per metre
travelled at marked stops (20.3 cm/m visual, 26.5 cm/m AMCL). Here, per scenario and seed:

* a **mapping run**: the scenario simulated (detections only) with the seed; ``tagslam optimize``
  (isam2, the scenario's preset) builds the map from it;
* an **evaluation run**: the same building (``world_seed`` = the seed: the tags where they were)
  driven again with other noise (seed + 100), with the simulated 2D laser and occupancy map;
* on the evaluation run: ``odometry`` (wheel odometry alone), ``mcl`` (``tagslam baseline mcl``,
  AMCL's defaults, from the known start, laser + odometry + the occupancy map), ``chain`` (the
  paper's method), ``isam2`` (mapping and localizing at once, from scratch) and ``localize``
  (against the mapping run's map, fixed-lag smoother).

The error per metre is the evaluation's ``drift.cm_per_m`` (the paper's measure: at each stop,
the position error's growth over the distance driven); ATE RMSE beside it. Trajectories are
aligned as ``tagslam evaluate`` does by default (tag corners for results with a map, none for
MCL, which works in the occupancy map's frame = the world's; odometry by its trajectory).

``localize``'s per-frame latency is measured on a separate long run (``--long-frames``, the loop
driven lap after lap, detections only) with nothing else running: median and p99 per third of
the run, to show it flat in sequence length (target: p99 under 5 ms).

The simulated sequences are cached in ``benchmarks/data/paper/`` under names that hash what made
them (``provenance.cache_key``: the scenario file, the seeds and the simulator's source).

Writes ``benchmarks/results/paper.json`` and ``paper.md`` through ``provenance`` (only from a
clean tree, unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

log = logging.getLogger("benchmarks.paper")

DATA_DIR = ROOT / "benchmarks" / "data" / "paper"
METHODS = ("odometry", "mcl", "chain", "isam2", "localize")
PAPER = {"chain": 20.3, "mcl": 26.5}  # cm/m, the paper's visual chain and AMCL
PAPER_LABELS = {"chain": "tag chain", "mcl": "AMCL"}
EVAL_SEED_OFFSET = 100
LOCALIZE_P99_MAX_MS = 5.0


def preset_for(scenario: str) -> str:
    return scenario if (ROOT / "configs" / f"{scenario}.yaml").is_file() else "default"


def _quiet() -> None:
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("tagslam").setLevel(logging.ERROR)


def _metrics(result: Path, gt: Path) -> dict[str, Any]:
    from tagslam.eval.evaluate import evaluate_result

    m = evaluate_result(result, gt, plots=False).metrics
    return {
        "drift_cm_per_m": (m.get("drift") or {}).get("cm_per_m"),
        "ate_rmse_m": (m.get("ate") or {}).get("rmse_m"),
        "final_percent": (m.get("final_position") or {}).get("percent_of_distance"),
        "poses": m.get("poses") or (m.get("ate") or {}).get("poses"),
        "alignment": m.get("alignment"),
    }


def case_dir(scenario: str, seed: int) -> Path:
    """The cache folder of one scenario and seed; its name changes with what made its runs."""
    key = provenance.cache_key(provenance.scenario_text(scenario), seed, EVAL_SEED_OFFSET)
    return DATA_DIR / f"{scenario}-s{seed}-{key}"


def case_job(scenario: str, seed: int, resimulate: bool) -> list[dict[str, Any]]:
    """Both runs of one scenario and seed, every method on the evaluation run."""
    _quiet()
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.localize import localize
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    root = case_dir(scenario, seed)
    mapping, evaluation = root / "mapping", root / "evaluation"
    if resimulate or not (mapping / "sequence.yaml").is_file():
        simulate(scenario, mapping, seed=seed, detections_only=True, overwrite=True)
    if resimulate or not (evaluation / "sequence.yaml").is_file():
        simulate(
            scenario,
            evaluation,
            seed=seed + EVAL_SEED_OFFSET,
            world_seed=seed,
            detections_only=True,
            overwrite=True,
            with_laser=True,
        )
    out = root / "results"
    rows = []
    cfg = load_config(preset_for(scenario))
    t0 = time.perf_counter()
    optimize(read_sequence(mapping), cfg, out=out / "map", plots=False)
    map_s = time.perf_counter() - t0
    seq = read_sequence(evaluation)
    for method in METHODS:
        row: dict[str, Any] = {"scenario": scenario, "seed": seed, "method": method}
        t0 = time.perf_counter()
        try:
            if method == "localize":
                r = localize(seq, cfg, out / "map" / "tags.yaml", out=out / method, plots=False)
                row["update_ms_p99"] = r.report["timings"]["update_ms_p99"]
                row["frames_odometry_only"] = r.report["counts"]["frames_odometry_only"]
                row["map_s"] = map_s
            elif method == "mcl":
                cmd = [
                    sys.executable,
                    "-m",
                    "tagslam",
                    "-q",
                    "baseline",
                    "mcl",
                    str(evaluation),
                    "--out",
                    str(out / method),
                    "--no-progress",
                ]
                p = subprocess.run(cmd, capture_output=True, text=True)
                if p.returncode:
                    raise RuntimeError(
                        p.stderr.strip().splitlines()[-1]
                        if p.stderr.strip()
                        else f"exit {p.returncode}"
                    )
            else:
                r = optimize(
                    seq,
                    load_config(preset_for(scenario), extra={"backend": {"name": method}}),
                    out=out / method,
                    plots=False,
                )
                row["update_ms_p99"] = r.report["timings"]["update_ms_p99"]
            row["total_s"] = time.perf_counter() - t0
            row.update(_metrics(out / method, evaluation))
        except Exception as exc:
            row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        rows.append(row)
    return rows


def latency_job(frames: int) -> dict[str, Any]:
    """localize on a long loop (lap after lap) against the map of a first lap: latency by third."""
    _quiet()
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.localize import localize
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    key = provenance.cache_key(provenance.scenario_text("loop"), frames)
    root = DATA_DIR / f"long-loop-{frames}-{key}"
    mapping, long = root / "mapping", root / "long"
    if not (mapping / "sequence.yaml").is_file():
        simulate("loop", mapping, seed=1, detections_only=True, overwrite=True)
    if not (long / "sequence.yaml").is_file():
        laps = frames // 400 + 1  # a lap of the loop is 32 m at 0.8 m/s: 400 frames
        simulate(
            "loop",
            long,
            seed=2,
            world_seed=1,
            detections_only=True,
            overwrite=True,
            overrides={"max_frames": frames, "trajectory": {"path": {"laps": laps}}},
        )
    cfg = load_config("loop")
    optimize(read_sequence(mapping), cfg, out=root / "map", plots=False)
    r = localize(read_sequence(long), cfg, root / "map" / "tags.yaml", plots=False)
    ms = np.array([float(row[2]) for row in r.tables["latency.csv"][1]])
    thirds = np.array_split(ms, 3)
    slope = float(np.polyfit(np.arange(len(ms)), ms, 1)[0]) * 1000.0  # ms per 1000 frames
    return {
        "frames": len(ms),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "thirds_median_ms": [float(np.median(t)) for t in thirds],
        "thirds_p99_ms": [float(np.percentile(t, 99)) for t in thirds],
        "slope_ms_per_1000_frames": slope,
        "window_max": r.report["gate"].get("window_max"),
        "ate_rmse_m": (r.report.get("groundtruth") or {}).get("ate", {}).get("rmse_m"),
    }


# --- tables ------------------------------------------------------------------------------------


def _fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def markdown(data: dict[str, Any]) -> str:
    """paper.md from paper.json."""
    rows = data["rows"]
    methods = data.get("methods", METHODS)
    paper = data.get("paper_cm_per_m", PAPER)
    p99_max_ms = data.get("localize_p99_max_ms", LOCALIZE_P99_MAX_MS)
    lines = [
        "# The paper's comparison, rerun (`benchmarks/paper.py`)",
        "",
        f"{provenance.machine_line(data, data.get('machine'))}; {data['elapsed_s'] / 60:.1f} min. "
        "Evaluation runs: the mapping run's "
        "building driven again with other noise (seed + 100), detections only, with the simulated "
        "laser. Error per metre travelled (the paper's measure, cm/m; median over seeds, per seed "
        "in brackets) and ATE RMSE (cm).",
        "",
    ]
    for scenario in sorted({r["scenario"] for r in rows}):
        seeds = sorted({r["seed"] for r in rows if r["scenario"] == scenario})
        lines += [
            f"## {scenario} (seeds {', '.join(map(str, seeds))})",
            "",
            "| method | error per metre (cm/m) | ATE RMSE (cm) | the paper's (cm/m) |",
            "|---|---|---|---|",
        ]
        for method in methods:
            rs = [r for r in rows if r["scenario"] == scenario and r["method"] == method]
            errs = [r for r in rs if "error" in r]
            d = [r["drift_cm_per_m"] for r in rs if r.get("drift_cm_per_m") is not None]
            a = [r["ate_rmse_m"] for r in rs if r.get("ate_rmse_m") is not None]
            dcell = (
                f"{statistics.median(d):.2f} ({' / '.join(f'{x:.2f}' for x in d)})" if d else "-"
            )
            acell = (
                f"{100 * statistics.median(a):.2f} ({' / '.join(f'{100 * x:.2f}' for x in a)})"
                if a
                else "-"
            )
            if errs:
                dcell += f" — {len(errs)} failed: {errs[0]['error']}"
            cited = (
                f"{paper[method]} ({PAPER_LABELS.get(method, method)})" if method in paper else ""
            )
            lines.append(f"| {method} | {dcell} | {acell} | {cited} |")
        lines.append("")
    lat = data.get("latency")
    if lat:
        ok = lat["p99_ms"] < p99_max_ms
        lines += [
            "## localize: per-frame latency on a long run",
            "",
            f"The loop driven lap after lap, {lat['frames']} frames, against the map of one lap; "
            "one job, nothing else running.",
            "",
            "| | first third | second third | last third | whole run |",
            "|---|---|---|---|---|",
            "| median (ms) | "
            + " | ".join(f"{x:.3f}" for x in lat["thirds_median_ms"])
            + f" | {lat['median_ms']:.3f} |",
            "| p99 (ms) | "
            + " | ".join(f"{x:.3f}" for x in lat["thirds_p99_ms"])
            + f" | {lat['p99_ms']:.3f} |",
            "",
            "Slope of a line fitted to the per-frame latency: "
            f"{lat['slope_ms_per_1000_frames']:+.4f} ms per 1000 frames; "
            f"smoother window at most {lat['window_max']} poses; max {lat['max_ms']:.2f} ms. "
            f"Target p99 < {p99_max_ms:g} ms: **{'met' if ok else 'missed'}**.",
            "",
        ]
    return "\n".join(lines) + "\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenarios", nargs="+", default=["corridor", "loop"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--long-frames", type=int, default=6000, help="frames of the latency run (0: skip it)"
    )
    ap.add_argument("--resimulate", action="store_true")
    provenance.add_arguments(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.tables_only:
        return provenance.tables_only(args.scratch, "paper", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = [
            pool.submit(case_job, s, seed, args.resimulate)
            for s in args.scenarios
            for seed in args.seeds
        ]
        for f in futs:
            got = f.result()
            rows += got
            for r in got:
                log.info(
                    "%s s%d %-8s %s cm/m  ATE %s cm%s",
                    r["scenario"],
                    r["seed"],
                    r["method"],
                    _fmt(r.get("drift_cm_per_m")),
                    _fmt(r.get("ate_rmse_m"), 100),
                    f"  ({r['error']})" if "error" in r else "",
                )
    latency = None
    if args.long_frames:
        with ProcessPoolExecutor(max_workers=1) as pool:  # alone, for its timings
            latency = pool.submit(latency_job, args.long_frames).result()
        log.info("localize latency: %s", latency)
    data: dict[str, Any] = {
        "elapsed_s": time.perf_counter() - t0,
        "methods": list(METHODS),
        "paper_cm_per_m": PAPER,
        "localize_p99_max_ms": LOCALIZE_P99_MAX_MS,
        "rows": rows,
        "latency": latency,
    }
    _, md = provenance.write(run, "paper", data, markdown)
    print(md, end="")
    return int(any("error" in r for r in rows))


if __name__ == "__main__":
    sys.exit(main())
