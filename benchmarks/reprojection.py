#!/usr/bin/env python
"""The corner-reprojection refinement against the pose-factor model: speed and accuracy.

    python benchmarks/reprojection.py                  # everything
    python benchmarks/reprojection.py --blocks speed   # one block: speed | accuracy | real
    python benchmarks/reprojection.py --seeds 1 --noise 0.3

``backend.factor_model: pose`` (one pose factor per detection, covariance from the reprojection
Jacobian) against ``corners`` (the same backend, then re-solved with each detection's 4 corner
residuals; ``tagslam/backends/reprojection.py``), every run in this process, one at a time:

- ``speed``: the refinement's own time and iterations on growing sequences (the standard
  suite's cached scaling sequences: a corridor with 30, 100 and 200 tags, the loop cut at 2000
  and 5000 frames), and the backend's ``finish()`` with and without it;
- ``accuracy``: the standard suite's detections-only sequences (dense spacing) of corridor, loop
  and room at the given noise levels and seeds, isam2 and batch: tag map RMSE and max, drift,
  ATE (``observation.pixel_sigma`` set to the simulated noise, as ``run.py`` does);
- ``real``: TagSLAM's regression cases (``../shared/data/tagslam_test``): per-tag position
  difference to TagSLAM's own ``reference.bag`` (its result, which uses corner factors: not
  ground truth), median and max, and the corners' reprojection error.

Sequences come from ``benchmarks/data`` (simulated there first when missing, as ``run.py``
would). The backends need the camera models for the corner factors: the runs here hand them
over (``backend.cameras``) by wrapping ``pipeline.make_backend``.

Writes ``benchmarks/results/reprojection.json`` and ``reprojection.md`` through ``provenance``
(only from a clean tree, unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import provenance

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(BENCH))
DATA = ROOT.parent / "shared" / "data"

log = logging.getLogger("benchmarks.reprojection")

MODELS = ("pose", "corners")


def optimize_with_cameras(seq: Any, cfg: Any) -> Any:
    """``pipeline.optimize`` with the sequence's camera models handed to the backend."""
    import tagslam.pipeline.optimize as pipeline
    from tagslam.backends import make_backend

    def make(cfg_: Any, tags: Any) -> Any:
        b = make_backend(cfg_, tags)
        if hasattr(b, "cameras"):
            b.cameras = {c.name: c for c in seq.cameras}
        return b

    original = pipeline.make_backend
    pipeline.make_backend = make  # type: ignore[assignment]
    try:
        return pipeline.optimize(seq, cfg, plots=False)
    finally:
        pipeline.make_backend = original


def run_one(
    seq: Any, preset: str, sets: list[str], method: str, model: str, extra: dict | None = None
) -> dict:
    from tagslam.core.config import load_config, merge_dicts

    over = merge_dicts(extra or {}, {"backend": {"name": method, "factor_model": model}})
    cfg = load_config(preset, overrides=sets, extra=over)
    t0 = time.perf_counter()
    res = optimize_with_cameras(seq, cfg)
    wall = time.perf_counter() - t0
    rep = res.report
    gt = rep.get("groundtruth") or {}
    info = (res.estimates.polish or {}).get("corner_refinement") or {}
    return {
        "method": method,
        "model": model,
        "wall_s": wall,
        "finish_s": rep["timings"]["finish_s"],
        "observations_used": rep["counts"]["observations_used"],
        "frames": rep["counts"]["frames"],
        "tags": rep["counts"]["tags"],
        "tag_map_rmse_m": (gt.get("tag_map") or {}).get("position_rmse_m"),
        "tag_map_max_m": (gt.get("tag_map") or {}).get("position_max_m"),
        "tag_rot_rmse_deg": (gt.get("tag_map") or {}).get("rotation_rmse_deg"),
        "drift_cm_per_m": (gt.get("drift") or {}).get("cm_per_m"),
        "ate_rmse_m": (gt.get("ate") or {}).get("rmse_m"),
        "reprojection_rms_px": rep["reprojection"]["rms_px"],
        "reprojection_median_px": rep["reprojection"]["median_px"],
        "refine": {
            k: info.get(k)
            for k in (
                "detections",
                "iterations",
                "seconds",
                "converged",
                "corner_rms_px_before",
                "corner_rms_px_after",
                "pose_factors_kept",
            )
        },
        "_result": res,
    }


def _clean(row: dict) -> dict:
    return {k: v for k, v in row.items() if not k.startswith("_")}


def sequences(
    kind: str, noise: list[float], seeds: list[int], data_dir: Path
) -> list[tuple[dict, Any]]:
    """(labels, SeqSpec) of the standard suite's sequences this block needs.

    Sequences not yet on disk are simulated.
    """
    import run as suite_run

    suite = suite_run.load_suite("standard")
    specs: list[tuple[dict, Any]] = []
    if kind == "accuracy":
        for job in suite_run.accuracy_jobs(suite, seeds, {"isam2"}):
            if job.labels["spacing"] == "dense" and job.labels["pixel_sigma"] in noise:
                specs.append((dict(job.labels, preset=job.preset), job.seq))
    else:
        for job in suite_run.scaling_jobs(suite, {"isam2"}):
            wanted = {"tags": (30, 100, 200), "frames": (2000, 5000)}
            if job.labels["size"] in wanted.get(job.labels["sweep"], ()):
                specs.append((dict(job.labels, preset=job.preset, sets=job.sets), job.seq))
    errors = suite_run.prepare_data([s for _, s in specs], data_dir, 2, 1800.0, False)
    bad = [s.path(data_dir).name for s, e in errors.items() if e]
    if bad:
        log.error("could not simulate %s", ", ".join(bad))
    return [(lab, s) for lab, s in specs if not errors.get(s)]


def speed_block(data_dir: Path) -> list[dict]:
    from tagslam.io.sequence import read_sequence

    rows = []
    for labels, spec in sequences("speed", [], [], data_dir):
        seq = read_sequence(spec.path(data_dir))
        sets = list(labels.get("sets") or [])
        for model in MODELS:
            r = _clean(run_one(seq, labels["preset"], sets, "isam2", model))
            r["sequence"] = spec.path(data_dir).name
            rows.append(r)
            log.info(
                "speed %s %s: finish %.2f s %s", r["sequence"], model, r["finish_s"], r["refine"]
            )
    return rows


def accuracy_block(
    data_dir: Path, noise: list[float], seeds: list[int], methods: list[str]
) -> list[dict]:
    from tagslam.io.sequence import read_sequence

    rows = []
    for labels, spec in sequences("accuracy", noise, seeds, data_dir):
        seq = read_sequence(spec.path(data_dir))
        sets = [f"observation.pixel_sigma={labels['pixel_sigma']}"]
        for method in methods:
            for model in MODELS:
                r = _clean(run_one(seq, labels["preset"], sets, method, model))
                r.update(
                    scenario=labels["scenario"],
                    pixel_sigma=labels["pixel_sigma"],
                    seed=labels["seed"],
                )
                rows.append(r)
                log.info(
                    "accuracy %s %.1f px s%d %s %s: map %.2f mm, drift %.3f cm/m",
                    r["scenario"],
                    r["pixel_sigma"],
                    r["seed"],
                    method,
                    model,
                    1e3 * (r["tag_map_rmse_m"] or np.nan),
                    r["drift_cm_per_m"] or np.nan,
                )
    return rows


def real_block(methods: list[str]) -> tuple[list[dict], list[str]]:
    from tagslam.core.config import load_config
    from tagslam.io.sources import SourceOptions, open_source
    from tagslam.io.tagslam_reference import reference_tag_poses

    cases = sorted((DATA / "tagslam_test").glob("test_*"), key=lambda c: int(c.name.split("_")[1]))
    if not cases:
        return [], [f"tagslam_test: {DATA / 'tagslam_test'} is absent"]
    rows = []
    for case in cases:
        # cameras without an extrinsic (test_2, test_7) are left out: --allow-unsupported
        allow = load_config("default", overrides=["input.allow_unsupported=true"])
        seq, setup_cfg = open_source(case, allow, SourceOptions())
        ref = reference_tag_poses(case / "reference.bag")
        for method in methods:
            for model in MODELS:
                try:
                    r = run_one(seq, "default", [], method, model, extra=setup_cfg)
                except Exception as exc:  # a failed case is a row, not the end of the benchmark
                    rows.append(
                        {"case": case.name, "method": method, "model": model, "error": str(exc)}
                    )
                    continue
                est = r["_result"].estimates
                d = [
                    float(np.linalg.norm(est.tags[i].T_world_tag[:3, 3] - T[:3, 3]))
                    for i, T in ref.items()
                    if i in est.tags
                ]
                r = _clean(r)
                r.update(
                    case=case.name,
                    reference_tags=len(ref),
                    compared_tags=len(d),
                    vs_reference_median_cm=100 * float(np.median(d)) if d else None,
                    vs_reference_max_cm=100 * max(d) if d else None,
                )
                rows.append(r)
                log.info(
                    "real %s %s %s: median %.3f max %.3f cm",
                    case.name,
                    method,
                    model,
                    r["vs_reference_median_cm"] or np.nan,
                    r["vs_reference_max_cm"] or np.nan,
                )
    return rows, []


# --- the report --------------------------------------------------------------------------------


def fmt(v: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v * scale:.{digits}f}"


def _mean(xs: list[float | None]) -> float | None:
    vals = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(vals)) if vals else None


def markdown(result: dict) -> str:
    """reprojection.md from reprojection.json."""
    prov = result.get("provenance") or {}
    lines = [
        "# Corner reprojection factors vs pose factors",
        "",
        f"{provenance.machine_line(result, result.get('machine'))}; "
        f"`{prov.get('command', result.get('command'))}`, {result['wall_min']:.1f} min, "
        f"`tagslam/backends/graph.py` sha1 {result['graph_py_sha1']}. `pose`: one "
        "`BetweenFactorPose3` per detection with the Jacobian covariance (the default); "
        "`corners`: the same backend, then re-solved with the 4 corner residuals of every "
        "detection (`backend.factor_model: corners`, `tagslam/backends/reprojection.py`).",
        "",
    ]
    speed = result.get("speed") or []
    if speed:
        lines += [
            "## Speed (isam2, medium noise 0.3 px)",
            "",
            "Refinement = the corner re-solve alone (matching, LM iterations, final marginals); "
            "finish = the backend's whole `finish()` (isam2's estimate, its LM polish, then the "
            "refinement).",
            "",
            "| sequence | frames | tags | detections | iterations | refinement (s) "
            "| ms/iteration | finish pose (s) | finish corners (s) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        by_seq: dict[str, dict[str, dict]] = {}
        for r in speed:
            by_seq.setdefault(r["sequence"], {})[r["model"]] = r
        for name, m in by_seq.items():
            p, c = m.get("pose", {}), m.get("corners", {})
            ref = c.get("refine") or {}
            it = ref.get("iterations") or 0
            per_it = (
                1e3 * ref["seconds"] / (it + 1) if ref.get("seconds") and it else None
            )  # +1: marginals
            lines.append(
                f"| {name.rsplit('-', 1)[0]} | {c.get('frames', '-')} | {c.get('tags', '-')} "
                f"| {ref.get('detections', '-')} | {it} | {fmt(ref.get('seconds'))} "
                f"| {fmt(per_it, digits=0)} | {fmt(p.get('finish_s'))} | {fmt(c.get('finish_s'))} |"
            )
        lines.append("")
    acc = result.get("accuracy") or []
    if acc:
        seeds = sorted({r["seed"] for r in acc})
        lines += [
            "## Accuracy on simulated sequences (dense tags, "
            f"seeds {', '.join(map(str, seeds))}; means)",
            "",
            "Tag map RMSE and max (mm), tag rotation RMSE (deg), drift (cm/m), ATE (mm); `wins` = "
            "seeds on which corners has the lower tag map RMSE.",
            "",
            "| scenario | noise (px) | method | map RMSE pose | map RMSE corners | map max pose "
            "| map max corners | rot pose | rot corners | drift pose | drift corners | ATE pose "
            "| ATE corners | wins | refinement (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        keys = sorted(
            {(r["scenario"], r["pixel_sigma"], r["method"]) for r in acc},
            key=lambda k: (
                ["corridor", "loop", "room"].index(k[0])
                if k[0] in ("corridor", "loop", "room")
                else 9,
                k[1],
                k[2],
            ),
        )
        for sc, sig, meth in keys:
            rs = [
                r for r in acc if (r["scenario"], r["pixel_sigma"], r["method"]) == (sc, sig, meth)
            ]
            pose_rs = [r for r in rs if r["model"] == "pose"]
            corner_rs = [r for r in rs if r["model"] == "corners"]

            def mean_of(rows: list[dict], key: str) -> float | None:
                return _mean([r.get(key) for r in rows])

            pairs = {(r["seed"]): r for r in pose_rs}
            wins = sum(
                1
                for r in corner_rs
                if r["seed"] in pairs
                and r["tag_map_rmse_m"] is not None
                and pairs[r["seed"]]["tag_map_rmse_m"] is not None
                and r["tag_map_rmse_m"] < pairs[r["seed"]]["tag_map_rmse_m"]
            )
            lines.append(
                f"| {sc} | {sig:g} | {meth} | {fmt(mean_of(pose_rs, 'tag_map_rmse_m'), 1e3)} "
                f"| {fmt(mean_of(corner_rs, 'tag_map_rmse_m'), 1e3)} "
                f"| {fmt(mean_of(pose_rs, 'tag_map_max_m'), 1e3)} "
                f"| {fmt(mean_of(corner_rs, 'tag_map_max_m'), 1e3)} "
                f"| {fmt(mean_of(pose_rs, 'tag_rot_rmse_deg'), digits=3)} "
                f"| {fmt(mean_of(corner_rs, 'tag_rot_rmse_deg'), digits=3)} "
                f"| {fmt(mean_of(pose_rs, 'drift_cm_per_m'), digits=3)} "
                f"| {fmt(mean_of(corner_rs, 'drift_cm_per_m'), digits=3)} "
                f"| {fmt(mean_of(pose_rs, 'ate_rmse_m'), 1e3)} "
                f"| {fmt(mean_of(corner_rs, 'ate_rmse_m'), 1e3)} | {wins}/{len(corner_rs)} "
                f"| {fmt(_mean([(r['refine'] or {}).get('seconds') for r in corner_rs]))} |"
            )
        lines.append("")
    real = result.get("real") or []
    if real:
        lines += [
            "## TagSLAM's regression cases",
            "",
            "Per-tag position difference to TagSLAM's `reference.bag` (cm; TagSLAM's own result, "
            "which uses corner factors, not ground truth) and the report's corner reprojection "
            "error (px, all detections of estimated frames and tags).",
            "",
            "| case | method | tags (vs ref) | median pose | median corners | max pose "
            "| max corners | reproj. RMS pose | reproj. RMS corners | reproj. median pose "
            "| reproj. median corners | refinement (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for case in sorted({r["case"] for r in real}, key=lambda c: int(c.split("_")[1])):
            for meth in sorted({r["method"] for r in real if r["case"] == case}):
                m = {r["model"]: r for r in real if r["case"] == case and r["method"] == meth}
                p, c = m.get("pose", {}), m.get("corners", {})
                if "error" in p or "error" in c:
                    lines.append(
                        f"| {case} | {meth} | failed: {p.get('error') or c.get('error')} |"
                        + " |" * 9
                    )
                    continue
                lines.append(
                    f"| {case} | {meth} | {c.get('tags')} "
                    f"({c.get('compared_tags')}/{c.get('reference_tags')}) "
                    f"| {fmt(p.get('vs_reference_median_cm'))} "
                    f"| {fmt(c.get('vs_reference_median_cm'))} "
                    f"| {fmt(p.get('vs_reference_max_cm'))} | {fmt(c.get('vs_reference_max_cm'))} "
                    f"| {fmt(p.get('reprojection_rms_px'), digits=3)} "
                    f"| {fmt(c.get('reprojection_rms_px'), digits=3)} "
                    f"| {fmt(p.get('reprojection_median_px'), digits=3)} "
                    f"| {fmt(c.get('reprojection_median_px'), digits=3)} "
                    f"| {fmt((c.get('refine') or {}).get('seconds'))} |"
                )
        lines.append("")
    if result.get("skipped"):
        lines += ["Skipped: " + "; ".join(result["skipped"]), ""]
    return "\n".join(lines) + "\n" + provenance.markdown_footer(result)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--blocks",
        nargs="+",
        default=["speed", "accuracy", "real"],
        choices=["speed", "accuracy", "real"],
    )
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument(
        "--noise",
        nargs="+",
        type=float,
        default=[0.3, 1.0],
        help="pixel sigmas of the suite (0.1 0.3 1)",
    )
    p.add_argument("--methods", nargs="+", default=["isam2", "batch"])
    p.add_argument("--data", default=str(BENCH / "data"))
    provenance.add_arguments(p)
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "reprojection", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for name in ("tagslam",):
        logging.getLogger(name).setLevel(logging.ERROR)
    t0 = time.perf_counter()
    data_dir = Path(args.data)
    result: dict[str, Any] = {
        "skipped": [],
        # graph.py builds the pose graph both models start from; it changes often, so say which
        "graph_py_sha1": hashlib.sha1(
            (ROOT / "tagslam" / "backends" / "graph.py").read_bytes()
        ).hexdigest()[:10],
    }
    if "speed" in args.blocks:
        result["speed"] = speed_block(data_dir)
    if "accuracy" in args.blocks:
        result["accuracy"] = accuracy_block(data_dir, args.noise, args.seeds, args.methods)
    if "real" in args.blocks:
        result["real"], skipped = real_block(args.methods)
        result["skipped"] += skipped
    result["wall_min"] = (time.perf_counter() - t0) / 60.0
    _, md = provenance.write(run, "reprojection", result, markdown)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
