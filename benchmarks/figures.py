#!/usr/bin/env python
"""Every measured figure of the README and docs/, generated from ``benchmarks/results/*.json``.

    python benchmarks/figures.py           # rewrite every generated block
    python benchmarks/figures.py --check   # exit 1 naming each block that differs

A generated block is the text between ``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->``
(each marker on a line of its own) in ``README.md`` or ``docs/*.md``; NAME is a key of
:data:`GENERATORS`, whose function makes the block's text from the results. Everything outside the
blocks is left as it is. ``tests/test_results.py`` runs the check: a figure edited by hand, or
results changed without the text, fail it.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import statistics
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import provenance
from tagslam.eval.metrics import resampled_interval

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
RESULTS_DIR = provenance.RESULTS_DIR

# The script that wrote a results file without provenance (which names it), by the file's stem.
LEGACY_SCRIPTS = {
    "standard": "benchmarks/run.py",
    "paper": "benchmarks/paper.py",
    "nees": "benchmarks/nees.py",
    "real": "benchmarks/real.py",
    "faults": "benchmarks/faults.py",
    "corners": "benchmarks/corners.py",
    "reprojection": "benchmarks/reprojection.py",
    "viewer": "benchmarks/viewer.py",
}

BLOCK_RE = re.compile(
    r"^<!-- generated:(?P<name>[\w.-]+) -->\n(?P<body>.*?)^<!-- /generated:(?P=name) -->$",
    re.MULTILINE | re.DOTALL,
)
BEGIN_RE = re.compile(r"^<!-- generated:([\w.-]+) -->$", re.MULTILINE)


# --- the results and the scripts that wrote them -------------------------------------------------


def load_script(script: str) -> ModuleType:
    """The benchmark script at ``script`` (relative to the repository root) as a module, loaded
    once by path (its ``markdown`` and table helpers; its ``main`` does not run)."""
    name = "benchmarks_" + Path(script).stem
    if name in sys.modules:
        return sys.modules[name]
    if str(BENCH) not in sys.path:  # the scripts import their siblings (provenance, run)
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(name, ROOT / script)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(ROOT / script)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while it loads
    spec.loader.exec_module(module)
    return module


def script_for(stem: str, data: dict[str, Any]) -> str:
    """The script that wrote results ``stem``: its provenance's, else :data:`LEGACY_SCRIPTS`'."""
    prov = data.get("provenance")
    if prov:
        return str(prov["script"])
    if stem not in LEGACY_SCRIPTS:
        raise KeyError(f"{stem}.json has no provenance and no known script")
    return LEGACY_SCRIPTS[stem]


@dataclass
class Results:
    """The results files of one folder, each read once."""

    folder: Path = RESULTS_DIR
    _cache: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __getitem__(self, stem: str) -> dict[str, Any]:
        if stem not in self._cache:
            path = self.folder / f"{stem}.json"
            self._cache[stem] = json.loads(path.read_text(encoding="utf-8"))
        return self._cache[stem]

    def script(self, stem: str) -> ModuleType:
        return load_script(script_for(stem, self[stem]))

    def has(self, stem: str) -> bool:
        """Whether ``<stem>.json`` is there (results of :data:`PENDING_STEMS` may not be yet)."""
        return stem in self._cache or (self.folder / f"{stem}.json").is_file()


# --- the generators ------------------------------------------------------------------------------


def _seeds_text(seeds: list[int]) -> str:
    """``1-3`` for consecutive seeds, else ``1, 4, 7``."""
    s = sorted(seeds)
    if len(s) > 2 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}-{s[-1]}"
    return ", ".join(map(str, s))


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    def line(cells: list[str]) -> str:
        return ("| " + " | ".join(cells)).rstrip() + " |"

    return [line(header), "|" + "---|" * len(header), *(line(r) for r in rows)]


def _paragraph(text: str) -> list[str]:
    """``text`` wrapped at 100 columns, as the documents are."""
    return textwrap.wrap(text, 100, break_long_words=False, break_on_hyphens=False)


def _source(stem: str, data: dict[str, Any]) -> list[str]:
    """The provenance line under a table."""
    return _paragraph(f"*From `benchmarks/results/{stem}.json`: {provenance.note(data)}.*")


def key_results_accuracy(results: Results) -> str:
    """isam2 and chain at medium noise, dense tags: tag map RMSE and drift, mean over seeds."""
    data, run = results["standard"], results.script("standard")
    meta = data["meta"]
    sigma = meta["noise_levels"]["medium"]
    acc = [
        r
        for r in data["rows"]
        if r["block"] == "accuracy" and r["noise"] == "medium" and r["spacing"] == "dense"
    ]
    rows = []
    for (scenario,) in run._unique((r["scenario"],) for r in acc):

        def cell(method: str, key: str, scale: float, sc: str = scenario) -> str:
            rs = [r for r in acc if r["scenario"] == sc and r["method"] == method]
            return str(run.fmt(run.mean(run.values(rs, key)), scale))

        rows.append(
            [
                scenario,
                cell("isam2", "tag_map_rmse_m", 100),
                cell("chain", "tag_map_rmse_m", 100),
                cell("isam2", "drift_cm_per_m", 1),
                cell("chain", "drift_cm_per_m", 1),
            ]
        )
    header = [
        "scenario",
        "isam2 tag map RMSE (cm)",
        "chain tag map RMSE (cm)",
        "isam2 drift (cm/m)",
        "chain drift (cm/m)",
    ]
    lines = [
        *_paragraph(
            f"Accuracy on detections-only sequences, {sigma:g} px corner noise, dense tags, mean "
            f"over seeds {_seeds_text(meta['seeds'])}:"
        ),
        "",
        *_table(header, rows),
        "",
        *_source("standard", data),
    ]
    return "\n".join(lines) + "\n"


PAPER_METHOD_LABELS = {
    "mcl": "mcl (AMCL-style, laser)",
    "chain": "chain (the paper's method)",
    "localize": "localize (against the map)",
}


def key_results_paper(results: Results) -> str:
    """The paper's comparison: error per metre of every method, median over seeds."""
    data, paper = results["paper"], results.script("paper")
    rows_in = data["rows"]
    scenarios = sorted({r["scenario"] for r in rows_in})
    seeds = sorted({r["seed"] for r in rows_in})
    cited = data.get("paper_cm_per_m", paper.PAPER)
    rows = []
    for method in data.get("methods", paper.METHODS):
        cells = [PAPER_METHOD_LABELS.get(method, method)]
        for scenario in scenarios:
            rs = [r for r in rows_in if r["scenario"] == scenario and r["method"] == method]
            d = [r["drift_cm_per_m"] for r in rs if r.get("drift_cm_per_m") is not None]
            failed = sum(1 for r in rs if "error" in r)
            cell = f"{statistics.median(d):.2f}" if d else "-"
            cells.append(cell + (f" ({failed} of {len(rs)} failed)" if failed else ""))
        label = paper.PAPER_LABELS.get(method, method)
        cells.append(f"{cited[method]} ({label})" if method in cited else "")
        rows.append(cells)
    lines = [
        *_paragraph(
            "The paper's comparison rerun: error per metre travelled (cm/m, the paper's measure), "
            f"median over seeds {_seeds_text(seeds)}, on a second drive through the mapped "
            "building:"
        ),
        "",
        *_table(["method", *scenarios, "the paper's"], rows),
        "",
        *_source("paper", data),
    ]
    return "\n".join(lines) + "\n"


def key_results_real(results: Results) -> str:
    """TagSLAM's regression cases: tags, and the tags' distance to TagSLAM's result."""
    data, real = results["real"], results.script("real")
    cases = [r for r in data["rows"] if str(r["case"]).startswith("test_")]
    tags, vs = ["tags"], ["vs TagSLAM, median / max (cm)"]
    for r in cases:
        if "error" in r:
            tags.append("failed")
            vs.append("failed")
            continue
        tags.append(real.fmt(r.get("tags")))
        vs.append(
            f"{real.fmt(r.get('tag_vs_reference_median_cm'))} / "
            f"{real.fmt(r.get('tag_vs_reference_max_cm'))}"
        )
    lines = [
        *_table(["case", *(str(r["case"]) for r in cases)], [tags, vs]),
        "",
        *_source("real", data),
    ]
    return "\n".join(lines) + "\n"


def _suite_status(runs: list[dict[str, Any]], suite: ModuleType) -> str:
    """A setup's status as is, and with --allow-unsupported where it was run so."""
    text = suite.status_text(runs[0])
    allowed = [r for r in runs[1:] if r["mode"] == "allow_unsupported"]
    return text + "".join(f"; with --allow-unsupported: {suite.status_text(r)}" for r in allowed)


def tagslam_suite(results: Results) -> str:
    """The TagSLAM regression suite: per setup its status, the static tags against TagSLAM's,
    the reprojection of both over the same corners, the wall time (a line saying it is not
    measured yet while ``tagslam_suite.json`` is absent)."""
    script = "benchmarks/tagslam_suite.py"
    if not results.has("tagslam_suite"):
        return (
            "\n".join(
                _paragraph(
                    f"The TagSLAM regression suite is not yet measured at a clean commit: `python "
                    f"{script}` writes `benchmarks/results/tagslam_suite.json`."
                )
            )
            + "\n"
        )
    data, suite = results["tagslam_suite"], load_script(script)
    rows = []
    keys = ("median_max", "missing", "cameras", "track", "reproj", "reproj_kept", "wall")
    for row in data["rows"]:
        # the run as is (or with --allow-unsupported), then any on TagSLAM's frames alone or
        # with TagSLAM's odometry pairing
        again = ("tagslam_sync", "tagslam_pairing")
        main = [r for r in row["runs"] if r["mode"] not in again]
        last = suite.summary(main[-1])
        rows.append([row["setup"], _suite_status(main, suite), *[last[k] for k in keys]])
        for r in row["runs"]:
            if r["mode"] in again:
                c = suite.summary(r)
                label = f"{row['setup']}, {suite.MODE_TEXT[r['mode']]}"
                rows.append([label, suite.status_text(r), *[c[k] for k in keys]])
    header = [
        "setup",
        "status",
        "tags vs TagSLAM, median / max (cm)",
        "missing",
        "cameras vs TagSLAM (cm / deg)",
        "moving bodies vs TagSLAM, RMS / max (cm, coverage)",
        "reprojection RMS tagslam / TagSLAM (px)",
        "the same over the corners tagslam kept (px)",
        "wall (s)",
    ]
    lines = [
        *_paragraph(
            "Every shared TagSLAM setup run as it is (isam2, default config); a setup that needs "
            "a setting tagslam does not implement stops, and its figures are those of the run "
            "with `--allow-unsupported`. Static tags without a prior against TagSLAM's "
            "`reference.bag`; the largest camera extrinsic difference (cameras TagSLAM calibrates "
            "are calibrated by tagslam too); each moving body's track against TagSLAM's "
            "`/tagslam/odom/body_<name>`; reprojection of both results over the same corners, "
            "and over those of them tagslam's final solves used (its gate's rejections out; "
            "`-` until measured). Where TagSLAM's synchroniser leaves out frames tagslam uses, "
            "a second row gives the run on TagSLAM's frames alone (`input.tagslam_sync`), the "
            "same input as TagSLAM's; where the rig has an odometry topic, another with its "
            "messages paired with the frames as TagSLAM pairs them "
            "(`input.tagslam_odometry_pairing`; docs/real-data.md, test_22):"
        ),
        "",
        *_table(header, rows),
        "",
        *_source("tagslam_suite", data),
    ]
    return "\n".join(lines) + "\n"


# the real sets' per-sighting squared residuals, by the RMS key they sum to (corners.py)
# and how many squared residuals each sighting's entry sums: ba_lens 4 corner distances,
# square (OpenCV's reprojectionError, over coordinates) their mean, one
SIGHTING_SS = {
    "ba_lens_rms_px": ("ba_lens_sighting_ss", 4),
    "square_rms_px": ("square_sighting_ss", 1),
}


def _default_vs_best(rows: list[dict[str, Any]], key: str, default: str) -> list[str] | None:
    """``[default's value, best config, best's value, default - best, its 95 % interval]`` over
    ``rows`` by ``key`` (lower is better; rows without it are left out; the interval over the
    sightings resampled where the rows list them, else ``-``); None when the default's row is
    absent. The RMS over corners differs from the per-sighting resampling's centre only by the
    weights of the sightings (equal here)."""
    scored = [r for r in rows if r.get(key) is not None]
    mine = next((r for r in scored if r["config"] == default), None)
    if mine is None or not scored:
        return None
    best = min(scored, key=lambda r: r[key])
    same = best["config"] == default or best[key] == mine[key]
    name = "the default" if same else str(best["config"])
    ss = SIGHTING_SS.get(key)
    ci = None
    if ss and not same and ss[0] in mine and ss[0] in best:
        ci = resampled_interval(mine[ss[0]], best[ss[0]], ss[1])
    interval = f"{ci[0]:+.3f} to {ci[1]:+.3f}" if ci else "-"
    return [f"{mine[key]:.3f}", name, f"{best[key]:.3f}", f"+{mine[key] - best[key]:.3f}", interval]


def corners(results: Results) -> str:
    """The default detector's corner error against the best configuration measured, per image
    set of ``corners.json`` (a line saying the phone photos are not measured yet while its
    results predate that block)."""
    data, script = results["corners"], results.script("corners")
    sets: list[tuple[str, str, list[dict[str, Any]], str, str]] = [
        (f"rendered: {b['name']}", "RMSE to truth", b["rows"], "rmse_px", script.DEFAULT_RENDERED)
        for b in data["rendered"]
    ]
    sets.append(
        (
            "rendered AprilGrid 960x720",
            "RMSE to truth",
            data["aprilgrid"]["rows"],
            "rmse_px",
            script.DEFAULT_GRID,
        )
    )
    if "aprilgrid_640" in data:
        sets.append(
            (
                "rendered AprilGrid 640x480",
                "RMSE to truth",
                data["aprilgrid_640"]["rows"],
                "rmse_px",
                script.DEFAULT_GRID,
            )
        )
    phone = data.get("phone") or {}
    if "rows" in phone:
        sets.append(
            (
                "real: 5 phone photos of one AprilGrid",
                "board-fit RMS",
                phone["rows"],
                "rmse_px",
                script.DEFAULT_GRID,
            )
        )
    # pytagmapper's camera has no lens model: the map fit with one fitted, where the results have
    # it (the fit without one mostly measures the lens)
    lens = all("ba_lens_rms_px" in r for r in data["pytagmapper"].get("rows", [{}]))
    ptm_key, ptm_measure = (
        ("ba_lens_rms_px", "map-fit RMS, lens fitted") if lens else ("ba_rms_px", "map-fit RMS")
    )
    for stem, key, measure, label in (
        (
            "dt_apriltags",
            "square_rms_px",
            "square-fit RMS per coordinate",
            "real: dt_apriltags' photos",
        ),
        ("pytagmapper", ptm_key, ptm_measure, "real: pytagmapper's table photos"),
    ):
        if "rows" in data[stem]:
            sets.append((label, measure, data[stem]["rows"], key, script.DEFAULT_RENDERED))
    rows = []
    for name, measure, block, key, default in sets:
        cells = _default_vs_best(block, key, default)
        if cells is not None:
            rows.append([name, f"{measure} (px)", default, *cells])
    header = [
        "images",
        "measure",
        "default",
        "its value",
        "best measured",
        "its value",
        "default - best",
        "95 % interval",
    ]
    lines = [
        *_paragraph(
            "Corner error of the default detector (`detector.engine: auto`, `corner_refinement: "
            "edges`) against the best engine or refinement measured on the same images "
            "([corners.md](benchmarks/results/corners.md)); lower is better. On the real sets, "
            "whose measure is a fit over sightings, the 95 % interval of default - best over the "
            "sightings resampled with replacement (2,000 draws): an interval holding 0 is a "
            "difference the photos cannot tell from none:"
        ),
        "",
        *_table(header, rows),
        "",
    ]
    if "rows" not in phone:
        lines += [
            *_paragraph(
                "The phone photos' board fit (one AprilGrid seen five times, no truth needed) "
                "is not yet in these results: `python benchmarks/corners.py` adds it."
            ),
            "",
        ]
    lines += _source("corners", data)
    return "\n".join(lines) + "\n"


def _mean_of(rows: list[dict[str, Any]], key: str) -> float:
    """The mean of ``key`` over ``rows``."""
    return statistics.mean(float(r[key]) for r in rows)


def bodies(results: Results) -> str:
    """Bodies and calibration against simulated truth: the unknown extrinsic and the tracked
    object calibrated against known, means over seeds, with the worst seed."""
    data = results["bodies"]
    rig = [r for r in data["rows"] if r["scenario"] == "rig"]
    obj = [r for r in data["rows"] if r["scenario"] == "object"]
    seeds = _seeds_text([int(s) for s in data["seeds"]])
    ratio = [float(r["ate_ratio"]) for r in obj]
    text = (
        f"Against simulated truth (0.5 px corner noise, seeds {seeds}): a rig camera's unknown "
        f"extrinsic is recovered within {_mean_of(rig, 'trans_mm'):.2f} mm and "
        f"{_mean_of(rig, 'rot_deg'):.3f} deg on average (worst seed "
        f"{max(float(r['trans_mm']) for r in rig):.2f} mm, "
        f"{max(float(r['rot_deg']) for r in rig):.3f} deg; NEES {_mean_of(rig, 'nees'):.1f}, "
        "6 if honest); a tagged object tracked by two static cameras, one of them calibrated "
        f"in the same solve, has {statistics.mean(ratio):.2f}x (worst {max(ratio):.2f}x) the "
        f"ATE of the run with both extrinsics known ({_mean_of(obj, 'calibrated_ate_mm'):.2f} / "
        f"{_mean_of(obj, 'known_ate_mm'):.2f} mm; the calibrated camera's NEES "
        f"{_mean_of(obj, 'cam1_nees'):.1f})."
    )
    return "\n".join([*_paragraph(text), "", *_source("bodies", data)]) + "\n"


def frames_sweep(results: Results) -> str:
    """The standard suite's frames sweep: each method's exponents and its largest run."""
    data = results["standard"]
    rows = [
        r
        for r in data["rows"]
        if r.get("block") == "scaling" and r.get("sweep") == "frames" and "error" not in r
    ]
    parts = []
    for e in (e for e in data["scaling_fit"] if e["sweep"] == "frames"):
        top = max((r for r in rows if r["method"] == e["method"]), key=lambda r: r["size"])
        parts.append(
            f"{e['method']} to {top['size']:,} frames: total time n^{e['exponent_total_s']:.2f}, "
            f"update p99 n^{e['exponent_update_p99']:.2f} ({top['update_ms_p99']:.1f} ms, "
            f"total {top['total_s']:.0f} s at {top['size']:,})"
        )
    text = (
        "The loop (72 tags) driven as many laps as it takes, one job at a time (the standard "
        "suite's frames sweep, `python benchmarks/run.py --suite standard`): "
        + "; ".join(parts)
        + "."
    )
    return "\n".join([*_paragraph(text), "", *_source("standard", data)]) + "\n"


# The results files of the repository, in the order docs/benchmarks.md lists them.
RESULTS_STEMS = (
    "standard",
    "paper",
    "real",
    "faults",
    "nees",
    "reprojection",
    "corners",
    "viewer",
    "tagslam_suite",
    "bodies",
    "bodies_online",
    "pipeline_speed",
)
# Results whose script exists but which are still to be made at a clean commit: their blocks and
# rows say so until then (move a stem into RESULTS_STEMS once its results are committed).
PENDING_STEMS: tuple[str, ...] = ()


def benchmark_runs(results: Results) -> str:
    """Every results file: the commit, date, machine and wall time that made it."""
    rows = []
    for stem in (*RESULTS_STEMS, *PENDING_STEMS):
        if stem in PENDING_STEMS and not results.has(stem):
            rows.append([f"{stem}.md", f"`benchmarks/{stem}.py`", "not yet run", "-", "-", "-"])
            continue
        data = results[stem]
        prov = data.get("provenance")
        link = f"[{stem}.md](../benchmarks/results/{stem}.md)"
        if not prov:
            rows.append([link, f"`{script_for(stem, data)}`", "predates provenance", "-", "-", "-"])
            continue
        rows.append(
            [
                link,
                f"`{prov['script']}`",
                f"`{str(prov['commit'])[:10]}`",
                prov["finished"][:10],
                provenance.machine_text(prov["machine"]),
                f"{prov['wall_s'] / 60:.1f} min",
            ]
        )
    header = ["results", "script", "commit", "date", "machine", "wall time"]
    return "\n".join(_table(header, rows)) + "\n"


GENERATORS: dict[str, Callable[[Results], str]] = {
    "key-results-accuracy": key_results_accuracy,
    "key-results-paper": key_results_paper,
    "key-results-real": key_results_real,
    "tagslam_suite": tagslam_suite,
    "corners": corners,
    "bodies": bodies,
    "frames-sweep": frames_sweep,
    "benchmark-runs": benchmark_runs,
}


# --- the documents -------------------------------------------------------------------------------


def documents(root: Path = ROOT) -> list[Path]:
    """The files whose blocks are generated: README.md and docs/*.md."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


class BlockError(ValueError):
    """A malformed block: an unknown NAME or a begin marker without its end."""


def render(text: str, results: Results, where: str = "") -> tuple[str, list[str]]:
    """``text`` with every generated block made anew, and the names of the blocks that changed."""
    closed = {m.start() for m in BLOCK_RE.finditer(text)}
    for m in BEGIN_RE.finditer(text):
        if m.start() not in closed:
            raise BlockError(f"{where}: <!-- generated:{m.group(1)} --> has no end marker")
    changed: list[str] = []

    def one(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in GENERATORS:
            raise BlockError(f"{where}: unknown block {name!r} (known: {', '.join(GENERATORS)})")
        body = GENERATORS[name](results)
        if body != m.group("body"):
            changed.append(name)
        return f"<!-- generated:{name} -->\n{body}<!-- /generated:{name} -->"

    return BLOCK_RE.sub(one, text), changed


def check(paths: list[Path] | None = None, results: Results | None = None) -> list[str]:
    """``FILE: generated:NAME`` for every block that differs from what the results give."""
    results = results or Results()
    out = []
    for path in paths if paths is not None else documents():
        _, changed = render(path.read_text(encoding="utf-8"), results, str(path))
        rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        out += [f"{rel}: generated:{name}" for name in changed]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--check", action="store_true", help="change nothing; exit 1 naming each block that differs"
    )
    args = p.parse_args(argv)
    results = Results()
    try:
        if args.check:
            stale = check(results=results)
            for s in stale:
                print(f"{s} differs from benchmarks/results (python benchmarks/figures.py)")
            return 1 if stale else 0
        for path in documents():
            text = path.read_text(encoding="utf-8")
            new, changed = render(text, results, str(path))
            if changed:
                provenance.atomic_write_text(path, new)
                print(f"{path.relative_to(ROOT)}: {', '.join(changed)}")
    except BlockError as exc:
        print(f"figures: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
