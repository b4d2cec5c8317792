#!/usr/bin/env python
"""Two commits' results side by side: what a change did to the accuracy, row by row.

    python benchmarks/compare.py standard a2f8755 HEAD          # the standard suite
    python benchmarks/compare.py tagslam_suite a2f8755 HEAD     # the TagSLAM setups
    python benchmarks/compare.py standard a2f8755 results/standard.json   # a file, not a commit
    python benchmarks/compare.py runs OLD_S1 NEW_S1 OLD_S2 NEW_S2   # result folders, in pairs

Each side is a git revision (its ``benchmarks/results/<stem>.json``) or a path to a JSON file.
Prints Markdown: for ``standard``, the accuracy block's tag map, ATE and drift per scenario,
noise, spacing and method, the mean over the seeds both sides ran, before -> after, and every
row whose figure is worse by more than ``--tolerance`` (relative) and 0.01 cm absolute; then
the scenarios whose mean over the seeds is worse by as much, and per figure the mean relative
change over the scenarios with a 95 % interval resampling them; for ``tagslam_suite``, per
setup the tags', cameras', bodies' and both reprojection figures. Times are left out: the sides
may come from different machines or loads (their provenance says which).

``runs`` takes pairs A B of ``tagslam optimize`` result folders of one simulated sequence each
(their ``report.json`` names it; its ground truth is read from there), evaluates both with
tagslam's own evaluation and gives, per pair and pooled over the pairs, B - A of the paper's
drift (cm/m), the ATE RMSE and the tag map RMSE (cm) with seeded 95 % intervals: a
moving-block bootstrap of the steps between stops and of the frames (``--blocks``, metres of
true path), the tags resampled one by one; with several pairs also a t interval over the pairs,
the seeds' own spread (docs/benchmarks.md, "Is it worse, or noise?").
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# standard: the accuracy figures compared, (key, label, scale to the unit shown)
STANDARD_FIGURES = (
    ("tag_map_rmse_m", "tag map (cm)", 100.0),
    ("ate_rmse_m", "ATE (cm)", 100.0),
    ("drift_cm_per_m", "drift (cm/m)", 1.0),
)
ABS_FLOOR = 0.01  # a worse figure counts only past this (in the unit shown): rounding is not loss
DRAWS = 2000  # bootstrap draws per interval (runs; standard's interval over the scenarios)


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
        "",
        *scenario_verdict(groups, rb, ra, tolerance),
    ]
    return "\n".join(out) + "\n"


def scenario_verdict(
    groups: dict[tuple[Any, ...], list[tuple[Any, ...]]],
    rb: dict[tuple[Any, ...], dict[str, Any]],
    ra: dict[tuple[Any, ...], dict[str, Any]],
    tolerance: float,
) -> list[str]:
    """The scenarios (scenario, noise, spacing, method) whose mean over the seeds is worse by
    more than ``tolerance`` and ``ABS_FLOOR``; and per figure the mean over the scenarios of the
    relative change of their means, with a seeded 95 % interval resampling the scenarios (a
    scenario's seeds together: they share its world)."""
    worse: list[str] = []
    rel: dict[str, list[float]] = {label: [] for _, label, _ in STANDARD_FIGURES}
    for g, keys in groups.items():
        for key, label, scale in STANDARD_FIGURES:
            ks = [k for k in keys if rb[k].get(key) is not None and ra[k].get(key) is not None]
            if not ks:
                continue
            mb = statistics.mean(scale * rb[k][key] for k in ks)
            ma = statistics.mean(scale * ra[k][key] for k in ks)
            if mb > 0:
                rel[label].append(ma / mb - 1.0)
            if ma - mb > max(ABS_FLOOR, tolerance * abs(mb)):
                worse.append(
                    f"- {' '.join(map(str, g))}: {label} {mb:.3f} -> {ma:.3f} ({len(ks)} seeds)"
                )
    out = [
        f"Scenarios whose mean over the seeds is worse by more than {100 * tolerance:.0f} % and "
        f"{ABS_FLOOR} (the unit shown): {len(worse)}" + (":" if worse else "."),
        *worse,
        "",
        f"Mean over the scenarios of the relative change of their means (95 % interval, {DRAWS} "
        "draws of the scenarios, seed 0):",
    ]
    rng = np.random.default_rng(0)
    for label, r in rel.items():
        if not r:
            continue
        x = np.asarray(r)
        lo, hi = np.percentile(
            x[rng.integers(0, len(x), size=(DRAWS, len(x)))].mean(axis=1), [2.5, 97.5]
        )
        up, down = int((x > 0).sum()), int((x < 0).sum())
        out.append(
            f"- {label}: {100 * x.mean():+.2f} % ({100 * lo:+.2f} .. {100 * hi:+.2f} %); of "
            f"{len(x)} scenarios' means {up} higher, {down} lower, {len(x) - up - down} the same"
        )
    return out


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


# --- runs: paired result folders, B - A with moving-block bootstrap intervals -----------------

DRAW_BATCH = 200  # draws resampled at once (a 10,000-frame run: 16 MB of indices a batch)
BLOCKS_M = (1.0, 10.0, 30.0)  # block lengths, metres of true path (30: about a loop lap)


@dataclass(frozen=True)
class Pair:
    """Two results of one sequence, as the series the bootstrap resamples (same order in both):
    per step between stops the paper's residuals ``step_*`` (m) and the true step lengths; per
    frame the aligned position errors ``frame_*`` (m); per tag the aligned position errors
    ``tag_*`` (m). ``m_per_frame``: path length per frame, to size the frames' blocks."""

    name: str
    sequence: str
    step_a: np.ndarray
    step_b: np.ndarray
    step_true: np.ndarray
    frame_a: np.ndarray
    frame_b: np.ndarray
    m_per_frame: float
    tag_a: np.ndarray
    tag_b: np.ndarray


def _tag_errors(ev: Any, gt: Any, ids: list[int]) -> np.ndarray:
    T = ev.track.T_world_tag
    return np.array([np.linalg.norm(T[t][:3, 3] - gt.T_world_tag[t][:3, 3]) for t in ids])


def load_pair(dir_a: Path, dir_b: Path) -> Pair:
    """Both results evaluated against their sequence's ground truth by tagslam's own
    :func:`tagslam.eval.evaluate.evaluate` (the figures of their ``evaluation.json``); the
    series kept to what both have. Results of different sequences are an error."""
    from tagslam.core.errors import ResultError
    from tagslam.eval.evaluate import evaluate, groundtruth_for, load_result

    try:
        est_a, est_b = load_result(dir_a), load_result(dir_b)
        if est_a.sequence_digest != est_b.sequence_digest or est_a.sequence_digest is None:
            raise ResultError(
                f"{dir_b}: not the sequence of {dir_a} (digest {est_b.sequence_digest} against "
                f"{est_a.sequence_digest})"
            )
        gt = groundtruth_for(est_a, None)
        ev_a, ev_b = evaluate(est_a, gt), evaluate(est_b, gt)
    except ResultError as exc:
        raise SystemExit(f"compare: {exc}") from None
    ta, tb = ev_a.track, ev_b.track
    if not np.array_equal(ta.checkpoint_stamps, tb.checkpoint_stamps):
        raise SystemExit(f"compare: {dir_b}: its drift stops are not those of {dir_a}")
    common, ia, ib = np.intersect1d(
        np.round(ta.stamps, 3), np.round(tb.stamps, 3), return_indices=True
    )
    ids = sorted(set(ta.T_world_tag) & set(tb.T_world_tag) & set(gt.T_world_tag))
    span = float(ta.distance_m[ia][-1] - ta.distance_m[ia][0]) if len(common) > 1 else 0.0
    return Pair(
        name=f"{dir_a.name} -> {dir_b.name}",
        sequence=str(est_a.sequence_path or est_a.sequence),
        step_a=np.asarray(ta.step_residual_m, float),
        step_b=np.asarray(tb.step_residual_m, float),
        step_true=np.linalg.norm(np.diff(ta.checkpoint_true, axis=0), axis=1),
        frame_a=ta.position_error_m[ia],
        frame_b=tb.position_error_m[ib],
        m_per_frame=span / max(1, len(common) - 1),
        tag_a=_tag_errors(ev_a, gt, ids),
        tag_b=_tag_errors(ev_b, gt, ids),
    )


def block_indices(rng: np.random.Generator, n: int, block: int, draws: int) -> np.ndarray:
    """``draws`` moving-block resamples of ``range(n)`` (draws x n): blocks of ``block``
    consecutive indices starting anywhere they fit, joined and cut to n; block 1 is the plain
    bootstrap (tests/test_compare.py)."""
    block = max(1, min(block, n))
    k = -(-n // block)
    starts = rng.integers(0, n - block + 1, size=(draws, k))
    return (starts[:, :, None] + np.arange(block)).reshape(draws, k * block)[:, :n]


def _drift_diff(p: Pair, idx: Any) -> np.ndarray:
    """B - A of the paper's drift (cm/m) over the steps ``idx`` (an index array, or a slice)."""
    ea, eb, g = p.step_a[idx], p.step_b[idx], p.step_true[idx]
    return np.asarray(100.0 * (eb.sum(axis=-1) - ea.sum(axis=-1)) / g.sum(axis=-1))


def _rmse_diff(a: np.ndarray, b: np.ndarray, idx: Any) -> np.ndarray:
    """B - A of the RMSE (cm) over the entries ``idx``."""
    rms = lambda x: np.sqrt(np.mean(x[idx] ** 2, axis=-1))  # noqa: E731
    return np.asarray(100.0 * (rms(b) - rms(a)))


# (label, B - A over indices, A's figure, the series' length, metres per entry or None: not
# along the path, resampled one by one)
RUN_FIGURES: tuple[tuple[str, Any, Any, Any, Any], ...] = (
    (
        "drift (cm/m)",
        _drift_diff,
        lambda p: 100.0 * p.step_a.sum() / p.step_true.sum(),
        lambda p: len(p.step_a),
        lambda p: float(p.step_true.mean()),
    ),
    (
        "ATE RMSE (cm)",
        lambda p, i: _rmse_diff(p.frame_a, p.frame_b, i),
        lambda p: 100.0 * np.sqrt(np.mean(p.frame_a**2)),
        lambda p: len(p.frame_a),
        lambda p: p.m_per_frame,
    ),
    (
        "tag map RMSE (cm)",
        lambda p, i: _rmse_diff(p.tag_a, p.tag_b, i),
        lambda p: 100.0 * np.sqrt(np.mean(p.tag_a**2)),
        lambda p: len(p.tag_a),
        lambda p: None,
    ),
)


def draws_of(p: Pair, pair: int, figure: int, block_m: float, seed: int) -> np.ndarray:
    """``DRAWS`` bootstrap values of B - A of ``RUN_FIGURES[figure]`` for the ``pair``-th pair,
    blocks of ``block_m`` metres of path (tags: one by one); seeded by the seed, the pair's
    place, the figure and the block: pairs are resampled independently of each other."""
    _, diff, _, length, m_per = RUN_FIGURES[figure]
    n, step = length(p), m_per(p)
    block = 1 if step is None or step <= 0 else max(1, round(block_m / step))
    key = [seed, pair, figure, int(1000 * block_m)]
    rng = np.random.default_rng(key)
    out = [
        diff(p, block_indices(rng, n, block, min(DRAW_BATCH, DRAWS - i)))
        for i in range(0, DRAWS, DRAW_BATCH)
    ]
    return np.concatenate(out)


def _verdict(lo: float, hi: float, ref: float, tolerance: float) -> str:
    if lo > 0:
        side = "worse"
    elif hi < 0:
        side = "better"
    else:
        side = "not resolved"
    bound = "within" if hi <= tolerance * abs(ref) else "not within"
    return f"{side}; {bound} {100 * tolerance:.0f} %"


def between_pairs(d: list[float]) -> tuple[float, float] | None:
    """The 95 % t interval (k - 1 degrees of freedom) of the mean of k pairs' B - A: the pairs'
    own spread, which the resampling within a run cannot see; None for one pair."""
    if len(d) < 2:
        return None
    # scipy ships no type information and scipy-stubs is not a dependency
    from scipy.stats import t  # type: ignore[import-untyped]

    half = float(t.ppf(0.975, len(d) - 1)) * statistics.stdev(d) / len(d) ** 0.5
    return statistics.mean(d) - half, statistics.mean(d) + half


def _run_row(name: str, label: str, a: float, d: float, iv: list[Any], verdict: str) -> str:
    cells = " | ".join(f"{i[0]:+.4f} .. {i[1]:+.4f}" if i is not None else "-" for i in iv)
    return (
        f"| {name} | {label} | {a:.4f} | {a + d:.4f} | {d:+.4f} "
        f"({100 * d / a if a else float('nan'):+.2f} %) | "
        f"{cells} | {verdict} |"
    )


def _figure_rows(
    pairs: list[Pair], f: int, tolerance: float, blocks_m: tuple[float, ...], seed: int
) -> tuple[list[str], str | None]:
    """``RUN_FIGURES[f]``'s table rows (each pair, pooled, t over the pairs) and, with several
    pairs, the note comparing the pairs' spread with the intervals within each run."""
    label, diff, ref, length, m_per = RUN_FIGURES[f]
    if any(length(p) < 2 for p in pairs):  # e.g. a truth without tags: no tag map to compare
        cells = " | ".join(["-"] * (4 + len(blocks_m)))
        return [f"| all | {label} | {cells} | not compared: a pair has fewer than 2 |"], None
    a = [float(ref(p)) for p in pairs]
    d = [float(diff(p, slice(None))) for p in pairs]
    per_block = [
        np.array([draws_of(p, i, f, b, seed) for i, p in enumerate(pairs)]) for b in blocks_m
    ]
    rows = [(p.name, a[i], d[i], [x[i] for x in per_block]) for i, p in enumerate(pairs)]
    pooled = f"pooled ({len(pairs)} pairs)"
    if len(pairs) > 1:
        rows.append(
            (pooled, statistics.mean(a), statistics.mean(d), [x.mean(0) for x in per_block])
        )
    lines, halves = [], []
    for name, va, vd, xs in rows:
        iv: list[Any] = [np.percentile(x, [2.5, 97.5]) for x in xs]
        if m_per(pairs[0]) is None:  # tags: one by one, the block columns do not apply
            iv = [iv[0]] + [None] * (len(iv) - 1)
        lo = min(i[0] for i in iv if i is not None)
        hi = max(i[1] for i in iv if i is not None)
        halves.append(0.5 * (hi - lo))
        lines.append(_run_row(name, label, va, vd, iv, _verdict(lo, hi, va, tolerance)))
    spread = between_pairs(d)
    if spread is None:
        return lines, None
    iv = [spread] + [None] * (len(blocks_m) - 1)
    verdict = _verdict(*spread, statistics.mean(a), tolerance)
    ma, md = statistics.mean(a), statistics.mean(d)
    lines.append(_run_row(f"{pooled}, t over the pairs", label, ma, md, iv, verdict))
    # a 95 % interval's half-width is about 1.96 standard errors: compare like with like
    within = statistics.mean(halves[: len(pairs)]) / 1.96
    sd = statistics.stdev(d)
    note = (
        f"- {label}: the pairs' B - A spread by {sd:.4f} (standard deviation), the standard "
        f"error within a run (half its widest interval / 1.96) {within:.4f} on average: "
        f"{sd / within if within > 0 else float('inf'):.1f}x"
    )
    return lines, note


def runs(pairs: list[Pair], tolerance: float, blocks_m: tuple[float, ...], seed: int) -> str:
    """Per pair and pooled (the mean over the pairs, each pair resampled on its own), B - A of
    drift, ATE and tag map RMSE with seeded 95 % moving-block bootstrap intervals; with more
    than one pair also the t interval of the mean over the pairs (:func:`between_pairs`) and how
    the pairs' spread compares with the intervals within each run (docs/benchmarks.md)."""
    cols = " | ".join(f"95 % interval, {b:g} m blocks" for b in blocks_m)
    lines = [
        f"| pair | figure | A | B | B - A | {cols} | verdict (widest interval) |",
        "|---" * (6 + len(blocks_m)) + "|",
    ]
    notes = []
    for f in range(len(RUN_FIGURES)):
        rows, note = _figure_rows(pairs, f, tolerance, blocks_m, seed)
        lines += rows
        notes += [note] if note else []
    if notes:
        notes = [
            "",
            "Where the seed, not the path, sets the difference, a pair's interval (its own run "
            "resampled) cannot see it. About 1x: the within-run intervals hold what changes with "
            "the seed; well above: they are too narrow for that figure, read the t interval over "
            "the pairs:",
            *notes,
        ]
    return "\n".join([_runs_head(pairs, blocks_m, seed), "", *lines, *notes, ""]) + "\n"


def _runs_head(pairs: list[Pair], blocks_m: tuple[float, ...], seed: int) -> str:
    def sizes(p: Pair) -> str:
        steps = ", ".join(
            f"{max(1, round(b / float(p.step_true.mean())))} stops / "
            f"{max(1, round(b / p.m_per_frame))} frames"
            for b in blocks_m
        )
        return (
            f"- {p.name} ({p.sequence}): {len(p.step_a)} steps between stops, "
            f"{len(p.frame_a)} frames, {len(p.tag_a)} tags; blocks {steps}; lag-1 "
            f"autocorrelation of the paired differences: steps {_lag1(p.step_b - p.step_a):.2f}, "
            f"frames {_lag1(p.frame_b - p.frame_a):.2f}"
        )

    return "\n".join(
        [
            f"Paired results B - A on the same sequence; 95 % intervals from {DRAWS} moving-block "
            f"bootstrap draws (seed {seed}) of the stops' steps and of the frames, in blocks of "
            f"{', '.join(f'{b:g}' for b in blocks_m)} m of true path, and of the tags one by one. "
            "The alignment of each result is kept fixed. Pooled: the mean over the pairs. "
            "The t interval over the pairs (in the first interval column) is the seeds' own "
            "spread of B - A. Verdict: worse / better when the widest interval excludes 0; "
            "within the tolerance when its upper end is at most the tolerance times A's figure.",
            "",
            *[sizes(p) for p in pairs],
        ]
    )


def _lag1(x: np.ndarray) -> float:
    x = np.asarray(x, float) - np.mean(x)
    den = float(np.dot(x, x))
    return float(np.dot(x[1:], x[:-1]) / den) if den > 0 else 0.0


COMPARERS = {"standard": standard, "tagslam_suite": tagslam_suite}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stem", choices=sorted([*COMPARERS, "runs"]))
    ap.add_argument(
        "sides",
        nargs="+",
        help="before and after: git revisions or results JSON files; for runs, pairs of result "
        "folders A B [A2 B2 ...]",
    )
    ap.add_argument("--tolerance", type=float, default=0.05, help="relative (default 0.05)")
    ap.add_argument(
        "--blocks",
        default=",".join(f"{b:g}" for b in BLOCKS_M),
        help="runs: block lengths in metres of true path, comma-separated (default %(default)s)",
    )
    ap.add_argument("--seed", type=int, default=0, help="runs: the bootstrap's seed")
    args = ap.parse_args(argv)
    if args.stem == "runs":
        if len(args.sides) % 2:
            ap.error("runs takes pairs of result folders: A B [A2 B2 ...]")
        dirs = [Path(s) for s in args.sides]
        pairs = [load_pair(a, b) for a, b in zip(dirs[::2], dirs[1::2])]
        blocks = tuple(float(b) for b in args.blocks.split(","))
        print(runs(pairs, args.tolerance, blocks, args.seed), end="")
        return 0
    if len(args.sides) != 2:
        ap.error(f"{args.stem} compares two sides: before after")
    before, after = load(args.stem, args.sides[0]), load(args.stem, args.sides[1])
    print(COMPARERS[args.stem](before, after, args.tolerance), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
