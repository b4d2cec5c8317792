#!/usr/bin/env python
"""What streaming to rerun costs: frames/s of one run with and without ``--rerun save``.

    python benchmarks/viewer.py                          # the loop, isam2 and chain, 3 repeats
    python benchmarks/viewer.py --frames 300 --repeats 5
    python benchmarks/viewer.py --connect                # stream to a running viewer instead
    python benchmarks/viewer.py --rendered --frames 200  # with images (rendered 640x480)

The sequence is simulated once (seeded) into ``benchmarks/data/``, under a name that hashes what
made it (``provenance.cache_key``: the scenario file, seed, frames and the simulator's source).
Each backend runs once
without and once with streaming as a warm-up, then ``--repeats`` times each, alternating; the
medians are reported. "With" saves to a temporary .rrd (what ``tagslam optimize --rerun save``
does), unless rerun's standard script arguments (``--connect``, ``--save``, ``--serve``...) say
otherwise. frames/s is the sequence's frames over the wall time of ``pipeline.optimize``
(detections from the sequence's file, observations, backend, evaluation; no result written).
The sink's own share (ms/frame) and its full refreshes (the smoothed trajectory, every tag, the
graph error: O(frames)) are reported from ``report['timings']['viewer']``.

Writes ``benchmarks/results/viewer.json`` and ``viewer.md`` through ``provenance`` (only from a
clean tree, unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import rerun as rr  # noqa: E402 - a script: the path first

import provenance  # noqa: E402
from tagslam.core.config import load_config  # noqa: E402
from tagslam.io.sequence import read_sequence  # noqa: E402
from tagslam.pipeline.optimize import optimize  # noqa: E402
from tagslam.sim.simulate import simulate  # noqa: E402
from tagslam.viz.viewer import close_recording, recording_from_script_args  # noqa: E402

log = logging.getLogger("benchmarks.viewer")
DATA = ROOT / "benchmarks" / "data"


def sequence(scenario: str, seed: int, frames: int | None, rendered: bool) -> Path:
    key = provenance.cache_key(provenance.scenario_text(scenario), seed, frames, rendered)
    name = f"viewer-{scenario}-s{seed}-f{frames or 'all'}{'-rendered' if rendered else ''}-{key}"
    path = DATA / name
    if not (path / "sequence.yaml").is_file():
        simulate(
            scenario, path, seed=seed, frames=frames, detections_only=not rendered, overwrite=True
        )
    return path


def one_run(
    seq_dir: Path, backend: str, stream_args: argparse.Namespace | None, tmp: Path
) -> dict[str, Any]:
    seq = read_sequence(seq_dir)
    cfg = load_config("default", extra={"backend": {"name": backend}})
    rec, rrd = None, None
    if stream_args is not None:
        if not any(getattr(stream_args, k, None) for k in ("connect", "serve", "save", "stdout")):
            rrd = tmp / f"{backend}-{time.perf_counter_ns()}.rrd"
            stream_args = argparse.Namespace(**{**vars(stream_args), "save": str(rrd)})
        rec = recording_from_script_args(stream_args)
    t0 = time.perf_counter()
    result = optimize(seq, cfg, rerun=rec)
    if rec is not None:
        close_recording(rec)  # the file is complete only now: part of the cost
    wall = time.perf_counter() - t0
    n = len(seq.frames)
    row: dict[str, Any] = {
        "frames": n,
        "wall_s": wall,
        "fps": n / wall,
        "update_ms_median": result.report["timings"]["update_ms_median"],
    }
    v = result.report["timings"].get("viewer")
    if v is not None:
        row.update(
            {
                "viewer_ms_per_frame": v["ms_per_frame"],
                "refreshes": v["refreshes"],
                "corrections": v["corrections"],
                "refresh_ms_total": v["refresh_ms_total"],
            }
        )
    if rrd is not None:
        row["rrd_mb"] = rrd.stat().st_size / 1e6
        rrd.unlink()
    return row


def median_of(rows: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        k: statistics.median(r[k] for r in rows)
        for k in rows[0]
        if isinstance(rows[0][k], (int, float))
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="loop")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument(
        "--frames", type=int, default=None, help="stop the scenario after N frames (default: all)"
    )
    p.add_argument(
        "--rendered", action="store_true", help="rendered images (the sink logs them too)"
    )
    p.add_argument("--backends", nargs="+", default=["isam2", "chain"])
    p.add_argument("--repeats", type=int, default=3)
    provenance.add_arguments(p)
    rr.script_add_args(p)  # where "with streaming" sends: default a temporary .rrd
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "viewer", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    seq_dir = sequence(args.scenario, args.seed, args.frames, args.rendered)
    stream_args = argparse.Namespace(
        **{k: getattr(args, k) for k in ("headless", "connect", "serve", "url", "save", "stdout")}
    )
    results: dict[str, Any] = {
        "scenario": args.scenario,
        "seed": args.seed,
        "frames_cap": args.frames,
        "rendered": args.rendered,
        "repeats": args.repeats,
        "rerun_sdk": rr.__version__,
        "backends": {},
    }
    with tempfile.TemporaryDirectory(prefix="tagslam-viewer-bench-") as tmp_s:
        tmp = Path(tmp_s)
        for b in args.backends:
            one_run(seq_dir, b, None, tmp)  # warm-up: imports, caches, first-call costs
            one_run(seq_dir, b, stream_args, tmp)
            off, on = [], []
            for _ in range(args.repeats):
                off.append(one_run(seq_dir, b, None, tmp))
                on.append(one_run(seq_dir, b, stream_args, tmp))
            m_off, m_on = median_of(off), median_of(on)
            results["backends"][b] = {
                "without": m_off,
                "with": m_on,
                "runs_without": off,
                "runs_with": on,
                "slowdown": m_off["fps"] / m_on["fps"],
            }
            print(
                f"{b}: {m_off['fps']:.0f} frames/s without, {m_on['fps']:.0f} with "
                f"(x{m_off['fps'] / m_on['fps']:.2f})",
                flush=True,
            )

    json_path, md = provenance.write(run, "viewer", results, markdown)
    print(md, end="")
    print(f"wrote {json_path} and {json_path.with_suffix('.md')}")
    return 0


def markdown(r: dict[str, Any]) -> str:
    """viewer.md from viewer.json."""
    frames = next(iter(r["backends"].values()))["without"]["frames"] if r["backends"] else 0
    lines = [
        f"Streaming cost: {r['scenario']} (seed {r['seed']}, {int(frames)} frames, "
        f"{'rendered' if r['rendered'] else 'detections only'}), medians of {r['repeats']} runs, "
        f"rerun-sdk {r['rerun_sdk']}",
        "",
        "| backend | frames/s without | frames/s with `--rerun save` | slowdown | sink ms/frame "
        "| update ms median | refreshes (corrections) | refresh ms total | .rrd MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for b, d in r["backends"].items():
        w, o = d["with"], d["without"]
        lines.append(
            f"| {b} | {o['fps']:.0f} | {w['fps']:.0f} | x{d['slowdown']:.2f} "
            f"| {w.get('viewer_ms_per_frame', float('nan')):.2f} | "
            f"{o['update_ms_median']:.2f} | {w.get('refreshes', 0):.0f} "
            f"({w.get('corrections', 0):.0f}) | "
            f"{w.get('refresh_ms_total', float('nan')):.0f} | {w.get('rrd_mb', float('nan')):.1f} |"
        )
    return "\n".join(lines) + "\n" + provenance.markdown_footer(r)


if __name__ == "__main__":
    sys.exit(main())
