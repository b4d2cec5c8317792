#!/usr/bin/env python
"""Two commits' results side by side: what a change did to the accuracy, row by row.

    python benchmarks/compare.py standard a2f8755 HEAD          # the standard suite
    python benchmarks/compare.py tagslam_suite a2f8755 HEAD     # the TagSLAM setups
    python benchmarks/compare.py standard a2f8755 results/standard.json   # a file, not a commit

Each side is a git revision (its ``benchmarks/results/<stem>.json``) or a path to a JSON file.
Prints Markdown: for ``standard``, the accuracy block's tag map, ATE and drift per scenario,
noise, spacing and method, the mean over the seeds both sides ran, before -> after, and every
row whose figure is worse by more than ``--tolerance`` (relative) and 0.01 cm absolute; for
``tagslam_suite``, per setup the tags', cameras', bodies' and both reprojection figures. Times
are left out: the sides may come from different machines or loads (their provenance says which).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

# standard: the accuracy figures compared, (key, label, scale to the unit shown)
STANDARD_FIGURES = (
    ("tag_map_rmse_m", "tag map (cm)", 100.0),
    ("ate_rmse_m", "ATE (cm)", 100.0),
    ("drift_cm_per_m", "drift (cm/m)", 1.0),
)
ABS_FLOOR = 0.01  # a worse figure counts only past this (in the unit shown): rounding is not loss


def load(stem: str, side: str) -> dict[str, Any]:
    """``side``'s results of ``stem``: a JSON file's path, else a git revision's."""
    path = Path(side)
    if path.suffix == ".json" and path.is_file():
        return dict(json.loads(path.read_text(encoding="utf-8")))
    try:
        text = subprocess.run(
            ["git", "show", f"{side}:benchmarks/results/{stem}.json"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except subprocess.CalledProcessError as exc:
        raise SystemExit(
            f"compare: {side}: no benchmarks/results/{stem}.json ({exc.stderr.strip()})"
        ) from None
    return dict(json.loads(text))


def commit_of(data: dict[str, Any]) -> str:
    prov = data.get("provenance") or {}
    commit = prov.get("commit") or (data.get("meta") or {}).get("git") or "?"
    return str(commit)[:10]


def _standard_key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r["scenario"], r["noise"], r["spacing"], r["method"])


def standard(before: dict[str, Any], after: dict[str, Any], tolerance: float) -> str:
    """The accuracy block of two standard-suite results, side by side."""

    def rows(d: dict[str, Any]) -> dict[tuple[Any, ...], dict[str, Any]]:
        return {
            (*_standard_key(r), r["seed"]): r
            for r in d["rows"]
            if r.get("block") == "accuracy" and r.get("tag_map_rmse_m") is not None
        }

    rb, ra = rows(before), rows(after)
    both = sorted(set(rb) & set(ra), key=str)
    groups: dict[tuple[Any, ...], list[tuple[Any, ...]]] = {}
    for k in both:
        groups.setdefault(k[:4], []).append(k)
    head = "| scenario | noise | spacing | method | seeds | " + " | ".join(
        label for _, label, _ in STANDARD_FIGURES
    )
    lines = [head + " |", "|---" * (5 + len(STANDARD_FIGURES)) + "|"]
    worse: list[str] = []
    for g, keys in groups.items():
        cells = []
        for key, label, scale in STANDARD_FIGURES:
            b = [scale * rb[k][key] for k in keys if rb[k].get(key) is not None]
            a = [scale * ra[k][key] for k in keys if ra[k].get(key) is not None]
            cells.append(
                f"{statistics.mean(b):.2f} -> {statistics.mean(a):.2f}" if a and b else "-"
            )
            for k in keys:
                vb, va = rb[k].get(key), ra[k].get(key)
                if vb is None or va is None:
                    continue
                vb, va = scale * vb, scale * va
                if va - vb > max(ABS_FLOOR, tolerance * abs(vb)):
                    worse.append(
                        f"- {' '.join(map(str, k[:4]))} seed {k[4]}: {label} {vb:.3f} -> {va:.3f}"
                    )
        lines.append(f"| {' | '.join(map(str, g))} | {len(keys)} | " + " | ".join(cells) + " |")
    only = sorted(set(rb) ^ set(ra), key=str)
    out = [
        f"Standard suite, accuracy block: {commit_of(before)} -> {commit_of(after)}; mean over "
        f"the seeds both ran ({len(both)} runs; {len(only)} in one side only).",
        "",
        *lines,
        "",
        f"Runs worse by more than {100 * tolerance:.0f} % and {ABS_FLOOR} (the unit shown): "
        f"{len(worse)}" + (":" if worse else "."),
        *worse,
    ]
    return "\n".join(out) + "\n"


def _suite_cells(run: dict[str, Any] | None) -> list[str]:
    if run is None or run.get("status") != "ok":
        return [str((run or {}).get("status", "-"))] + ["-"] * 4
    c = run.get("comparison") or {}
    tags, cams = c.get("tags") or {}, c.get("cameras") or {}
    bodies = c.get("bodies") or {}
    rep, kept = c.get("reprojection") or {}, c.get("reprojection_kept") or {}

    def rms(r: dict[str, Any]) -> str:
        if not r:
            return "-"
        return f"{r['tagslam']['rms_px']:.3f} / {r['reference']['rms_px']:.3f}"

    def cm(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.2f}"

    body = ", ".join(
        f"{n} {100 * b['rms_m']:.2f}" for n, b in bodies.items() if b.get("rms_m") is not None
    )
    return [
        f"{cm(tags.get('median_m'))} / {cm(tags.get('max_m'))}"
        + (f" ({len(tags['missing'])} missing)" if tags.get("missing") else ""),
        f"{100 * cams['max_m']:.2f} / {cams['max_deg']:.2f}"
        if cams.get("max_m") is not None
        else "-",
        body or "-",
        rms(rep),
        rms(kept),
    ]


def tagslam_suite(before: dict[str, Any], after: dict[str, Any], tolerance: float) -> str:
    """Per TagSLAM setup, the default run's figures of both results, before over after."""
    del tolerance  # every figure is shown

    def runs(d: dict[str, Any]) -> dict[str, dict[str, Any] | None]:
        return {r["setup"]: next(iter(r["runs"]), None) for r in d["rows"]}

    rb, ra = runs(before), runs(after)
    header = [
        "setup",
        "side",
        "tags vs TagSLAM median / max (cm)",
        "cameras max (cm / deg)",
        "bodies RMS (cm)",
        "reprojection tagslam / TagSLAM (px)",
        "over tagslam's kept corners (px)",
    ]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for setup in sorted(set(rb) | set(ra), key=lambda s: (len(s), s)):
        for side, run in ((commit_of(before), rb.get(setup)), (commit_of(after), ra.get(setup))):
            lines.append(f"| {setup} | {side} | " + " | ".join(_suite_cells(run)) + " |")
    return (
        f"TagSLAM suite: {commit_of(before)} -> {commit_of(after)}.\n\n" + "\n".join(lines) + "\n"
    )


COMPARERS = {"standard": standard, "tagslam_suite": tagslam_suite}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stem", choices=sorted(COMPARERS))
    ap.add_argument("before", help="a git revision or a results JSON file")
    ap.add_argument("after", help="a git revision or a results JSON file")
    ap.add_argument("--tolerance", type=float, default=0.05, help="relative (default 0.05)")
    args = ap.parse_args(argv)
    before, after = load(args.stem, args.before), load(args.stem, args.after)
    print(COMPARERS[args.stem](before, after, args.tolerance), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
