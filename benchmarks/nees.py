#!/usr/bin/env python
"""Are the covariances honest? NEES of tag and robot poses over many seeds.

    python benchmarks/nees.py                          # corridor, room, loop; seeds 1-10
    python benchmarks/nees.py --scenarios corridor --seeds 1 2 3 --sets backend.factor_model=pose

For each scenario and seed a clean detections-only sequence is simulated (0.5 px corner noise,
``--frames`` frames) and optimised with isam2 and the default config. Its report's
``groundtruth.tag_nees`` and ``robot_nees`` give the mean normalised estimation error squared of
the tags' and of a sample of robot poses, in the map's gauge (expected: 6, the pose's dof).

One run's mean is nearly one draw, not the mean of independent ones: the tags of a map share
its errors (a chain of tags bends as one), so within a run their NEES are strongly correlated
and the band a run would have if they were independent says little. The check is the mean over
seeds, with its standard error from the seed-to-seed spread.

Sequences are cached in ``benchmarks/data/nees/`` under names that hash what made them
(``provenance.cache_key``: the scenario file, seed, frames and the simulator's source). Writes
``benchmarks/results/nees.json`` and ``nees.md`` through ``provenance`` (only from a clean tree,
unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA_DIR = ROOT / "benchmarks" / "data" / "nees"
FRAMES = {"corridor": 900, "room": 600, "loop": 800}


def job(scenario: str, seed: int, frames: int, sets: list[str]) -> dict[str, Any]:
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("tagslam").setLevel(logging.ERROR)
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    key = provenance.cache_key(provenance.scenario_text(scenario), seed, frames)
    out = DATA_DIR / f"{scenario}-s{seed}-f{frames}-{key}"
    if not (out / "sequence.yaml").is_file():
        simulate(scenario, out, seed=seed, frames=frames, detections_only=True, overwrite=True)
    r = optimize(read_sequence(out), load_config("default", sets))
    g = r.report["groundtruth"]
    return {
        "scenario": scenario,
        "seed": seed,
        "tag_nees": g["tag_nees"].get("mean"),
        "robot_nees": (g.get("robot_nees") or {}).get("mean"),
        "tags": g["tag_nees"].get("poses"),
        "tag_map_rmse_m": g["tag_map"]["position_rmse_m"],
    }


def markdown(data: dict[str, Any]) -> str:
    """nees.md from nees.json."""
    rows = data["rows"]
    lines = [
        "# NEES over seeds (`benchmarks/nees.py`)",
        "",
        f"isam2, default config{' + ' + ', '.join(data['sets']) if data['sets'] else ''}; "
        f"clean detections-only sequences, 0.5 px; seeds {data['seeds'][0]}-{data['seeds'][-1]}; "
        f"{data['elapsed_s'] / 60:.1f} min. Expected 6. Mean over seeds +- its standard error; the "
        "per-seed values show how far one run's mean strays (its tags share their errors).",
        "",
        "| scenario | tags: mean over seeds | robot: mean over seeds | tags, per seed "
        "| robot, per seed |",
        "|---|---|---|---|---|",
    ]
    for sc in data["scenarios"]:
        rs = [r for r in rows if r["scenario"] == sc]
        cells = []
        for key in ("tag_nees", "robot_nees"):
            v = [r[key] for r in rs if r.get(key) is not None]
            se = statistics.stdev(v) / len(v) ** 0.5 if len(v) > 1 else float("nan")
            cells.append(f"{statistics.mean(v):.2f} +- {se:.2f}" if v else "-")
        per = [
            " / ".join(f"{r[k]:.1f}" if r.get(k) is not None else "-" for r in rs)
            for k in ("tag_nees", "robot_nees")
        ]
        lines.append(f"| {sc} | {cells[0]} | {cells[1]} | {per[0]} | {per[1]} |")
    return "\n".join(lines) + "\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenarios", nargs="+", default=list(FRAMES))
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(1, 11)))
    ap.add_argument("--sets", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=2)
    provenance.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "nees", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = [
            pool.submit(job, sc, s, FRAMES.get(sc, 600), args.sets)
            for sc in args.scenarios
            for s in args.seeds
        ]
        rows = [f.result() for f in futs]
    data = {
        "scenarios": args.scenarios,
        "seeds": args.seeds,
        "sets": args.sets,
        "rows": rows,
        "elapsed_s": time.perf_counter() - t0,
    }
    _, md = provenance.write(run, "nees", data, markdown)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
