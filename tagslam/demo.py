"""``make demo``: simulate the paper's corridor, optimise it with isam2, chain, batch and odometry
only, and compare them (a table here, plots in ``<out>/<scenario>-compare/``).

Run as ``python -m tagslam.demo [--out runs/demo] [--seed 1] [--frames N]``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tagslam.demo", description=__doc__)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--scenario", default="corridor")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from .config import load_config
    from .errors import TagslamError
    from .evaluate import compare_results
    from .pipeline import optimize
    from .sequence import read_sequence
    from .simulate import simulate
    from .summary import format_side_by_side

    out = Path(args.out)
    try:
        t0 = time.perf_counter()
        seq_dir = simulate(args.scenario, out / args.scenario, seed=args.seed, frames=args.frames, overwrite=True, progress=True)
        print(f"simulated {seq_dir} in {time.perf_counter() - t0:.1f} s")
        seq = read_sequence(seq_dir)
        reports, names, dirs = [], [], []
        for backend in ("isam2", "chain", "batch", "odometry"):
            cfg = load_config("default", extra={"backend": {"name": backend}})
            t1 = time.perf_counter()
            res = optimize(seq, cfg, out=out / f"{args.scenario}-{backend}", progress=True)
            print(f"{backend}: {time.perf_counter() - t1:.1f} s -> {res.out}")
            reports.append(res.report)
            names.append(backend)
            dirs.append(res.out)
        _, _, cmp_dir = compare_results(dirs, seq_dir, out / f"{args.scenario}-compare")
    except TagslamError as exc:
        print(f"tagslam: error: {exc}", file=sys.stderr)
        return 2
    print()
    print(f"'{args.scenario}' (seed {args.seed}, {len(seq.frames)} frames), the paper's chaining vs the factor graph:")
    print(format_side_by_side(reports, names))
    print("\n(the paper reports 20.3 cm/m for its chaining and 26.5 cm/m for AMCL on its real corridor)")
    print(f"plots of all four: {cmp_dir}/ (the paper's Figures 7-9, map_topdown.png, error_vs_distance.png)")
    print(f"demo total {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
