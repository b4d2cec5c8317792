#!/usr/bin/env python
"""Robustness benchmark: every simulator fault kind alone and all together, every backend.

    python benchmarks/faults.py                                  # corridor + loop, 3 seeds
    python benchmarks/faults.py --scenarios corridor --seeds 1 --backends isam2
    python benchmarks/faults.py --cases none flip all --jobs 2
    python benchmarks/faults.py --tables-only                    # faults.md from faults.json

For each scenario x fault case x seed a detections-only sequence is simulated with
``tagslam.sim.simulate.simulate(..., faults=SPEC)`` (cached in ``benchmarks/data/faults/`` under a
name that hashes the scenario file, the spec, the seed and the simulator's source:
``provenance.cache_key``), then
``tagslam.pipeline.optimize`` runs each backend on it with the scenario's config preset and
``observation.pixel_sigma`` equal to the simulated corner noise. Jobs run ``--jobs`` at a time,
each in a worker process.

The error is measured against ``groundtruth/``, i.e. the true *unfaulted* world: a moved tag's
pose before the move, a duplicated id's original tag (see :mod:`tagslam.sim.faults`). Writes
``benchmarks/results/faults.json`` (every run, with ``report["counts"]["rejected"]``) and
``faults.md``: tag map position RMSE (cm) and drift (cm/m, the paper's measure) per fault case
x backend, medians over the seeds, and the rejection counts. Both are written through
``provenance`` (only from a clean tree, unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

log = logging.getLogger("benchmarks.faults")

DATA_DIR = ROOT / "benchmarks" / "data" / "faults"
PIXEL_SIGMA = 0.5  # px, the scenarios' detections.pixel_sigma

# Each fault alone at the level of tagslam.sim.faults' example, then all together.
CASES: dict[str, str] = {
    "none": "",
    "wrong_id": "wrong_id=0.05",
    "flip": "flip=0.10",
    "moved_tag": "moved_tag=1",
    "duplicate_id": "duplicate_id=1",
    "blur": "blur=0.05",
    "dark": "dark=0.02",
    "drop": "drop=0.05",
    "dup_in_frame": "dup_in_frame=0.02",
    "odom_slip": "odom_slip=3",
}
CASES["all"] = ",".join(v for v in CASES.values() if v)


def preset_for(scenario: str) -> str:
    return scenario if (ROOT / "configs" / f"{scenario}.yaml").is_file() else "default"


def sequence_path(scenario: str, case: str, seed: int) -> Path:
    """Cache folder of one simulated sequence; the name changes with what made it."""
    key = provenance.cache_key(provenance.scenario_text(scenario), CASES[case], seed)
    return DATA_DIR / f"{scenario}-{case}-s{seed}-{key}"


def simulate_job(scenario: str, case: str, seed: int, resimulate: bool) -> dict[str, Any]:
    from tagslam.sim.simulate import simulate

    out = sequence_path(scenario, case, seed)
    t0 = time.perf_counter()
    if resimulate or not (out / "sequence.yaml").is_file():
        logging.getLogger("tagslam").setLevel(logging.ERROR)
        simulate(
            scenario,
            out,
            seed=seed,
            detections_only=True,
            overwrite=True,
            faults=CASES[case] or None,
        )
    counts = {}
    if (out / "faults.json").is_file():
        counts = {
            k: v for k, v in json.loads((out / "faults.json").read_text())["counts"].items() if v
        }
    return {"path": str(out), "simulate_s": time.perf_counter() - t0, "injected": counts}


def run_job(scenario: str, case: str, seed: int, backend: str, path: str) -> dict[str, Any]:
    """One backend on the sequence at ``path``; errors come back as ``{"error": ...}``."""
    logging.basicConfig(level=logging.ERROR)
    logging.getLogger("tagslam").setLevel(logging.ERROR)
    row: dict[str, Any] = {"scenario": scenario, "case": case, "seed": seed, "backend": backend}
    try:
        from tagslam.core.config import load_config
        from tagslam.io.sequence import read_sequence
        from tagslam.pipeline.optimize import optimize

        seq = read_sequence(Path(path))
        cfg = load_config(
            preset_for(scenario),
            overrides=[f"observation.pixel_sigma={PIXEL_SIGMA}"],
            extra={"backend": {"name": backend}},
        )
        t0 = time.perf_counter()
        res = optimize(seq, cfg)
        row["total_s"] = time.perf_counter() - t0
    except Exception as exc:
        row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        return row
    rep = res.report
    counts, gt = rep.get("counts", {}), rep.get("groundtruth") or {}
    row.update(
        {
            "frames": counts.get("frames"),
            "frames_with_pose": counts.get("frames_with_pose"),
            "tags": counts.get("tags"),
            "left_out_tags": counts.get("left_out_tags"),
            "detections": counts.get("detections"),
            "observations_used": counts.get("observations_used"),
            "rejected": counts.get("rejected") or {},
            "tag_map_rmse_m": (gt.get("tag_map") or {}).get("position_rmse_m"),
            "tag_map_max_m": (gt.get("tag_map") or {}).get("position_max_m"),
            "tag_rot_rmse_deg": (gt.get("tag_map") or {}).get("rotation_rmse_deg"),
            "ate_rmse_m": (gt.get("ate") or {}).get("rmse_m"),
            "drift_cm_per_m": (gt.get("drift") or {}).get("cm_per_m"),
        }
    )
    return row


# --- tables ------------------------------------------------------------------------------------


def _median(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else None


def _fmt(x: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "-" if x is None else f"{x * scale:.{digits}f}"


def markdown(data: dict[str, Any]) -> str:
    """faults.md from faults.json."""
    rows, meta = data["rows"], data["meta"]
    specs: dict[str, str] = meta["cases"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    backends = list(dict.fromkeys(r["backend"] for r in rows))
    cases = [c for c in specs if any(r["case"] == c for r in rows)]
    lines = [
        "# Fault injection: tag map error and drift per fault kind and backend",
        "",
        f"Seeds {', '.join(map(str, meta['seeds']))}; detections only, {meta['pixel_sigma']} px "
        "corner "
        "noise, "
        "each scenario's config preset. Medians over the seeds: tag map position RMSE in cm "
        "(worst seed in brackets), drift in cm/m (the paper's measure). Errors are against the "
        "*unfaulted* ground truth: a moved tag counts at its pose before the move, a duplicated "
        "id at its original tag. `FAIL n` = n seeds failed.",
        "",
        "Fault cases (tagslam.sim.faults SPEC): "
        + "; ".join(f"`{c}`: `{specs[c] or '-'}`" for c in cases if c != "all")
        + "; `all`: all of them.",
        "",
    ]
    for scn in scenarios:
        lines += [f"## {scn}", ""]
        head = "| faults | " + " | ".join(f"{b} map cm | {b} drift cm/m" for b in backends) + " |"
        lines += [head, "|" + "---|" * (1 + 2 * len(backends))]
        for c in cases:
            cells = [f"`{c}`"]
            for b in backends:
                rs = [r for r in rows if (r["scenario"], r["case"], r["backend"]) == (scn, c, b)]
                good = [r for r in rs if "error" not in r]
                fail = len(rs) - len(good)
                tm = [r.get("tag_map_rmse_m") for r in good]
                worst = max((x for x in tm if x is not None), default=None)
                m = f"{_fmt(_median(tm), 100)} ({_fmt(worst, 100)})" if good else "-"
                d = _fmt(_median([r.get("drift_cm_per_m") for r in good]), 1, 2)
                if fail:
                    m, d = f"{m} FAIL {fail}", f"{d} FAIL {fail}"
                cells += [m, d]
            lines.append("| " + " | ".join(cells) + " |")
        lines += [
            "",
            f"Rejections ({scn}; report counts.rejected, mean per run over the seeds):",
            "",
        ]
        lines += [
            "| faults | injected (seed mean) | " + " | ".join(backends) + " |",
            "|" + "---|" * (2 + len(backends)),
        ]
        for c in cases:
            inj = meta["injected"].get(scn, {}).get(c, {})
            cells = [f"`{c}`", ", ".join(f"{k} {v:.3g}" for k, v in sorted(inj.items())) or "-"]
            for b in backends:
                good = [
                    r
                    for r in rows
                    if (r["scenario"], r["case"], r["backend"]) == (scn, c, b) and "error" not in r
                ]
                tot: dict[str, float] = {}
                for r in good:
                    for k, v in (r.get("rejected") or {}).items():
                        tot[k] = tot.get(k, 0.0) + v / len(good)
                cells.append(", ".join(f"{k} {v:.3g}" for k, v in sorted(tot.items())) or "-")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    errors = [r for r in rows if "error" in r]
    if errors:
        lines += ["## Failures", ""]
        lines += [
            f"- {r['scenario']} {r['case']} seed {r['seed']} {r['backend']}: {r['error']}"
            for r in errors
        ]
        lines.append("")
    machine: dict[str, Any] = (data.get("provenance") or {}).get("machine") or {}
    cpus, python = machine.get("cores", meta.get("cpus")), machine.get("python", meta.get("python"))
    lines.append(
        f"Wall time {meta['wall_s'] / 60:.1f} min on {cpus} CPUs ({meta['jobs']} jobs); "
        f"python {python}."
    )
    return "\n".join(lines) + "\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["corridor", "loop"])
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--backends", nargs="+", default=["chain", "isam2", "batch"])
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--resimulate", action="store_true", help="rewrite the cached sequences")
    provenance.add_arguments(p)
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "faults", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("tagslam").setLevel(logging.ERROR)

    t0 = time.perf_counter()
    DATA_DIR.mkdir(parents=True, exist_ok=True)
    combos = [(s, c, seed) for s in args.scenarios for c in args.cases for seed in args.seeds]
    ctx = multiprocessing.get_context("spawn")
    injected: dict[str, dict[str, dict[str, float]]] = {}
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        sims = list(
            pool.map(simulate_job, *zip(*[(s, c, seed, args.resimulate) for s, c, seed in combos]))
        )
        for (s, c, _), r in zip(combos, sims):
            acc = injected.setdefault(s, {}).setdefault(c, {})
            for k, v in r["injected"].items():
                acc[k] = acc.get(k, 0.0) + v / len(args.seeds)
        log.info("%d sequences ready in %.0f s", len(sims), time.perf_counter() - t0)
        paths = {combo: r["path"] for combo, r in zip(combos, sims)}
        jobs = [
            (s, c, seed, b, paths[(s, c, seed)]) for s, c, seed in combos for b in args.backends
        ]
        rows = []
        for i, row in enumerate(pool.map(run_job, *zip(*jobs)), start=1):
            rows.append(row)
            if "error" in row:
                log.error(
                    "[%d/%d] %s %s s%d %s: FAILED %s",
                    i,
                    len(jobs),
                    row["scenario"],
                    row["case"],
                    row["seed"],
                    row["backend"],
                    row["error"],
                )
            else:
                log.info(
                    "[%d/%d] %s %s s%d %s: map %s cm, drift %s cm/m, %.1f s",
                    i,
                    len(jobs),
                    row["scenario"],
                    row["case"],
                    row["seed"],
                    row["backend"],
                    _fmt(row["tag_map_rmse_m"], 100),
                    _fmt(row["drift_cm_per_m"], 1, 2),
                    row["total_s"],
                )
    meta = {
        "scenarios": args.scenarios,
        "cases": {c: spec for c, spec in CASES.items() if c in args.cases},
        "seeds": args.seeds,
        "backends": args.backends,
        "pixel_sigma": PIXEL_SIGMA,
        "jobs": args.jobs,
        "wall_s": time.perf_counter() - t0,
        "injected": injected,
    }
    json_path, _ = provenance.write(run, "faults", {"meta": meta, "rows": rows}, markdown)
    log.info("wrote %s and its .md in %.1f min", json_path, meta["wall_s"] / 60)
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
