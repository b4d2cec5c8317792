"""``tagslam evaluate`` (one result against ground truth) and ``tagslam compare`` (several)."""

from __future__ import annotations

import argparse
from pathlib import Path

from tagslam.cli.common import Command

GT_HELP = (
    "sequence folder (or its groundtruth/) with the truth (default: the result's own sequence)"
)
ALIGN_HELP = "auto: none when the map was anchored with a given pose, else se3 (default auto)"


def add_parsers(command: Command) -> None:
    e = command("evaluate", "metrics and plots of one result against ground truth")
    e.add_argument("result", help="result folder written by tagslam optimize")
    e.add_argument("--groundtruth", help=GT_HELP)
    e.add_argument("--align", choices=["auto", "se3", "none"], default="auto", help=ALIGN_HELP)
    e.add_argument("--no-plots", action="store_true")
    e.set_defaults(func=run_evaluate)

    c = command("compare", "several results of one sequence: one table, overlaid plots")
    c.add_argument("results", nargs="+", help="result folders of the same sequence")
    c.add_argument("--groundtruth", help=GT_HELP)
    c.add_argument(
        "--out",
        help="folder for compare.md/json and plots (default <sequence>-compare next to the first)",
    )
    c.add_argument("--align", choices=["auto", "se3", "none"], default="auto", help=ALIGN_HELP)
    c.set_defaults(func=run_compare)


def run_evaluate(args: argparse.Namespace) -> int:
    from tagslam.eval.evaluate import evaluate_result, format_markdown

    gt = Path(args.groundtruth) if args.groundtruth else None
    ev = evaluate_result(Path(args.result), gt, align=args.align, plots=not args.no_plots)
    print(format_markdown([ev]), end="")
    what = "evaluation.json and plots" if not args.no_plots else "evaluation.json"
    print(f"wrote {what} to {args.result}/")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from tagslam.eval.evaluate import compare_results

    gt = Path(args.groundtruth) if args.groundtruth else None
    out = Path(args.out) if args.out else None
    _, md, written = compare_results([Path(r) for r in args.results], gt, out, args.align)
    print(md, end="")
    print(f"wrote {written}/ (compare.md, compare.json, plots)")
    return 0
