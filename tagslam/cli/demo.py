"""``tagslam demo`` (``make demo``): simulate the paper's corridor, optimise it with isam2, chain,
batch and odometry only, and compare them (a table here, plots in ``<out>/<scenario>-compare/``)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tagslam.cli.common import Command, show_progress

BACKENDS = ("isam2", "chain", "batch", "odometry")


def add_parser(command: Command) -> None:
    p = command("demo", "simulate the paper's corridor and compare the chain with the factor graph")
    p.add_argument("--out", default="runs/demo", help="folder for the sequence and the results")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--scenario", default="corridor")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tagslam.core.config import load_config
    from tagslam.eval.evaluate import compare_results
    from tagslam.eval.summary import format_side_by_side
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    out, progress = Path(args.out), show_progress(args)
    t0 = time.perf_counter()
    seq_dir = simulate(
        args.scenario,
        out / args.scenario,
        seed=args.seed,
        frames=args.frames,
        overwrite=True,
        progress=progress,
    )
    print(f"simulated {seq_dir} in {time.perf_counter() - t0:.1f} s")
    seq = read_sequence(seq_dir)
    reports, dirs = [], []
    for backend in BACKENDS:
        cfg = load_config("default", extra={"backend": {"name": backend}})
        t1 = time.perf_counter()
        res = optimize(seq, cfg, out=out / f"{args.scenario}-{backend}", progress=progress)
        print(f"{backend}: {time.perf_counter() - t1:.1f} s -> {res.out}")
        reports.append(res.report)
        dirs.append(out / f"{args.scenario}-{backend}")
    _, _, cmp_dir = compare_results(dirs, seq_dir, out / f"{args.scenario}-compare")
    print()
    print(
        f"'{args.scenario}' (seed {args.seed}, {len(seq.frames)} frames), the paper's chaining vs "
        "the factor graph:"
    )
    print(format_side_by_side(reports, list(BACKENDS)))
    print(
        "\n(the paper reports 20.3 cm/m for its chaining and 26.5 cm/m for AMCL on its real "
        "corridor)"
    )
    print(
        f"plots of all four: {cmp_dir}/ (the paper's Figures 7-9, map_topdown.png, "
        "error_vs_distance.png)"
    )
    print(f"demo total {time.perf_counter() - t0:.1f} s")
    return 0
