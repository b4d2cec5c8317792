#!/usr/bin/env python
"""The benchmark suite: scenarios x noise x tag spacing x methods x seeds, speed, and scaling.

    python benchmarks/run.py --suite standard          # the full suite (target < 15 min, 2 cores)
    python benchmarks/run.py --suite quick --scratch /tmp/quick   # a smoke run, any tree
    python benchmarks/run.py --suite standard --seeds 1 2 3 4 5 --jobs 2
    python benchmarks/run.py --suite standard --blocks accuracy     # one block only
    python benchmarks/run.py --suite path/to/my_suite.yaml

A suite is a YAML file in ``benchmarks/suites/`` (see ``standard.yaml`` for every key). It has
three blocks:

- ``accuracy``: detections-only sequences (projected corners plus Gaussian noise of the level's
  ``pixel_sigma``; the config's ``observation.pixel_sigma`` is set to the same value) for every
  scenario x noise level x tag spacing x seed, each method on each; run ``--jobs`` at a time.
- ``rendered``: the real pipeline end to end on rendered 640x480 images (default spacing, the
  scenario's preset, the default detector), each method with a fresh detection, one at a time
  with nothing else running, for detection ms/frame and the pipeline's frames/s.
- ``scaling``: detections-only, one job at a time: total time and per-update cost against the
  number of tags (a long corridor) and the number of frames (the loop driven many laps), with the
  log-log exponent fitted to each.

``--seeds`` replaces the suite's seeds; the rendered block uses the first of them unless the
suite lists ``rendered.seeds``; the scaling block uses ``scaling.seed``.

Every job runs in a fresh interpreter (``--job``), so its peak RSS is its own. Simulated
sequences are cached in ``benchmarks/data/`` under a name that hashes the scenario file, the
overrides, the seed, the frame cap and the simulator's source (``provenance.cache_key``);
``--resimulate`` rewrites them. A job that fails is recorded with its error and marked in the
tables; the exit status is then 1.

Writes ``benchmarks/results/<suite>.json``, ``<suite>.md``, ``<suite>-accuracy.png`` and
``<suite>-scaling.png`` (for ``standard``: ``accuracy.png`` and ``scaling.png``) through
``provenance``: only from a clean tree, unless ``--scratch DIR`` sends them to DIR;
``--tables-only`` rewrites ``<suite>.md`` from ``<suite>.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

import provenance
from tagslam.sim.scenario import long_corridor_overrides

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SUITES_DIR = BENCH / "suites"
CONFIGS_DIR = ROOT / "configs"
sys.path.insert(0, str(ROOT))

log = logging.getLogger("benchmarks")

BLOCKS = ("accuracy", "rendered", "scaling")
# Relative cost of a job, to start the long ones first (better packing of the worker pool).
METHOD_COST = {"isam2": 3.0, "batch": 3.0, "chain": 1.0, "odometry": 1.0}
SCENARIO_COST = {"room": 1.5, "loop": 1.4, "corridor": 1.0}

# The issue's targets (issue 3; the last two are issue 2's).
DRIFT_MAX_CM_PER_M = 1.0
LOOP_RATIO_MAX = 1.0 / 5.0
SUITE_MAX_S = 15 * 60.0
RENDERED_FPS_MIN = 60.0
P99_200_TAGS_MAX_MS = 10.0
PAPER_CHAIN_DRIFT_CM_PER_M = 20.3


# --- the suite definition --------------------------------------------------------------------


@dataclass
class AccuracySpec:
    scenarios: list[str]
    noise: list[str]
    spacings: list[str]
    methods: list[str]
    frames: int | None = None


@dataclass
class RenderedSpec:
    scenarios: list[str]
    methods: list[str]
    seeds: list[int] | None = None  # None: the first of the suite's seeds
    frames: int | None = None


@dataclass
class SweepSpec:
    scenario: str
    sizes: list[int]
    methods: list[str]
    max_size: dict[str, int] = field(default_factory=dict)  # per method: larger sizes skipped
    family: str | None = None  # tags sweep: a family with enough ids


@dataclass
class ScalingSpec:
    seed: int
    noise: str
    parallel: bool
    tags: SweepSpec | None
    frames: SweepSpec | None


@dataclass
class Suite:
    name: str
    path: Path
    seeds: list[int]
    jobs: int
    job_timeout_s: float
    noise_levels: dict[str, float]
    accuracy: AccuracySpec | None
    rendered: RenderedSpec | None
    scaling: ScalingSpec | None


def _keys(d: dict[str, Any], allowed: Iterable[str], where: str) -> None:
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise SystemExit(
            f"suite {where}: unknown key(s) {', '.join(extra)} (known: {', '.join(allowed)})"
        )


def _sweep(d: dict[str, Any] | None, where: str) -> SweepSpec | None:
    if not d:
        return None
    _keys(d, ("scenario", "sizes", "methods", "max_size", "family"), where)
    return SweepSpec(
        scenario=str(d["scenario"]),
        sizes=sorted(int(s) for s in d["sizes"]),
        methods=[str(m) for m in d["methods"]],
        max_size={str(k): int(v) for k, v in (d.get("max_size") or {}).items()},
        family=d.get("family"),
    )


def load_suite(name_or_path: str) -> Suite:
    """A suite by name (``benchmarks/suites/<name>.yaml``) or path, checked."""
    path = Path(name_or_path)
    if not path.is_file():
        path = SUITES_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in SUITES_DIR.glob("*.yaml")))
        raise SystemExit(f"suite '{name_or_path}': no such file (known suites: {known})")
    d = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    _keys(d, ("name", "seeds", "jobs", "job_timeout_s", "noise_levels", *BLOCKS), str(path))
    levels = {str(k): float(v) for k, v in (d.get("noise_levels") or {}).items()}
    acc = d.get("accuracy")
    if acc:
        _keys(acc, ("scenarios", "noise", "spacings", "methods", "frames"), "accuracy")
        acc = AccuracySpec(**acc)
        for n in acc.noise:
            if n not in levels:
                raise SystemExit(
                    f"suite accuracy.noise: '{n}' is not in noise_levels ({', '.join(levels)})"
                )
    ren = d.get("rendered")
    if ren:
        _keys(ren, ("scenarios", "methods", "seeds", "frames"), "rendered")
        ren = RenderedSpec(**ren)
    sc = d.get("scaling")
    if sc:
        _keys(sc, ("seed", "noise", "parallel", "tags", "frames"), "scaling")
        if sc.get("noise", "medium") not in levels:
            raise SystemExit(f"suite scaling.noise: '{sc.get('noise')}' is not in noise_levels")
        sc = ScalingSpec(
            seed=int(sc.get("seed", 1)),
            noise=str(sc.get("noise", "medium")),
            parallel=bool(sc.get("parallel", False)),
            tags=_sweep(sc.get("tags"), "scaling.tags"),
            frames=_sweep(sc.get("frames"), "scaling.frames"),
        )
    return Suite(
        name=str(d.get("name", path.stem)),
        path=path,
        seeds=[int(s) for s in d.get("seeds", [1])],
        jobs=int(d.get("jobs", 2)),
        job_timeout_s=float(d.get("job_timeout_s", 1200)),
        noise_levels=levels,
        accuracy=acc or None,
        rendered=ren or None,
        scaling=sc or None,
    )


def preset_for(scenario: str) -> str:
    """The config preset named after the scenario when there is one, else ``default``."""
    return scenario if (CONFIGS_DIR / f"{scenario}.yaml").is_file() else "default"


# --- simulated sequences ---------------------------------------------------------------------


@dataclass(frozen=True)
class SeqSpec:
    """One simulated sequence; ``label`` is the readable part of its cache folder's name."""

    scenario: str
    seed: int
    label: str
    detections_only: bool
    frames: int | None = None
    overrides_json: str = "{}"

    @property
    def overrides(self) -> dict[str, Any]:
        return json.loads(self.overrides_json)

    def key(self) -> str:
        """What made the sequence: the scenario file, seed, frames, overrides and the
        simulator's source (:data:`provenance.SIMULATOR_SOURCES`)."""
        return provenance.cache_key(
            provenance.scenario_text(self.scenario),
            self.seed,
            self.detections_only,
            self.frames,
            self.overrides,
        )

    def path(self, data_dir: Path) -> Path:
        return data_dir / f"{self.scenario}-{self.label}-s{self.seed}-{self.key()}"

    def cost(self) -> float:
        """Rough simulation cost (frames x tags in view), to start the long ones first."""
        o = self.overrides
        frames = float(self.frames or o.get("max_frames") or 600)
        walls = o.get("world", {}).get("walls")
        if walls:  # the long corridor: about 35 frames and 1.7 tags per metre
            length = walls[0]["end"][0] - walls[0]["start"][0]
            frames = length * 35.0 * max(length * 1.7 / 30.0, 1.0)
        return frames * (1.0 if self.detections_only else 40.0)


def _spec(
    scenario: str,
    seed: int,
    label: str,
    detections_only: bool,
    frames: int | None,
    overrides: dict[str, Any],
) -> SeqSpec:
    return SeqSpec(
        scenario, seed, label, detections_only, frames, json.dumps(overrides, sort_keys=True)
    )


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def tag_sweep_spec(n_tags: int, seed: int, sigma: float, family: str | None) -> SeqSpec:

    over = _merge(long_corridor_overrides(n_tags), {"detections": {"pixel_sigma": sigma}})
    if family:
        over = _merge(over, {"tags": {"family": family}})
    return _spec("corridor", seed, f"tags{n_tags}-px{sigma:g}", True, None, over)


def frame_sweep_spec(scenario: str, n_frames: int, seed: int, sigma: float) -> SeqSpec:
    # The loop is about 390 frames a lap: enough laps for n_frames, cut at n_frames.
    laps = math.ceil(n_frames / 300) + 1
    over = {
        "max_frames": n_frames,
        "trajectory": {"path": {"laps": laps}},
        "detections": {"pixel_sigma": sigma},
    }
    return _spec(scenario, seed, f"frames{n_frames}-px{sigma:g}", True, n_frames, over)


# --- jobs: one fresh interpreter each ------------------------------------------------------------


def child_main(payload: dict[str, Any]) -> dict[str, Any]:
    """Run one job in this (fresh) process: a simulation or one method on one sequence."""
    import resource

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if payload["kind"] == "simulate":
        from tagslam.sim.simulate import simulate

        t0 = time.perf_counter()
        out = simulate(
            payload["scenario"],
            Path(payload["out"]),
            seed=payload["seed"],
            frames=payload["frames"],
            detections_only=payload["detections_only"],
            overwrite=True,
            overrides=payload["overrides"],
            progress=False,
        )
        return {"path": str(out), "simulate_s": time.perf_counter() - t0}

    import tagslam.pipeline.optimize as pipeline
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence

    seq = read_sequence(Path(payload["seq"]))
    cfg = load_config(
        payload["preset"], overrides=payload["set"], extra={"backend": {"name": payload["method"]}}
    )
    t0, c0 = time.perf_counter(), time.process_time()
    res = pipeline.optimize(seq, cfg, overwrite_cache=payload["fresh_detection"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rep = res.report
    # The evaluation against ground truth is timed apart (timings.evaluation_s): a real run has
    # none, so it is not part of the pipeline's time.
    ev = rep.get("timings", {}).get("evaluation_s")
    run_s = wall - (ev or 0.0)
    cpu_s = cpu - (rep.get("timings", {}).get("evaluation_cpu_s") or 0.0)
    counts, tim, gt = rep.get("counts", {}), rep.get("timings", {}), rep.get("groundtruth") or {}
    tm, ate = gt.get("tag_map") or {}, gt.get("ate") or {}
    rpe_m = (gt.get("rpe") or {}).get("per_m") or {}
    frames = counts.get("frames")
    return {
        "frames": frames,
        "tags": counts.get("tags"),
        "observations_used": counts.get("observations_used"),
        "tag_map_rmse_m": tm.get("position_rmse_m"),
        "tag_map_max_m": tm.get("position_max_m"),
        "tag_rot_rmse_deg": tm.get("rotation_rmse_deg"),
        "ate_rmse_m": ate.get("rmse_m"),
        "rpe_1m_trans_rmse_m": rpe_m.get("trans_rmse_m"),
        "rpe_1m_rot_rmse_deg": rpe_m.get("rot_rmse_deg"),
        "final_pct_of_distance": (gt.get("final_position") or {}).get("percent_of_distance"),
        "drift_cm_per_m": (gt.get("drift") or {}).get("cm_per_m"),
        "detection_source": tim.get("detection_source"),
        "detection_ms_per_frame": tim.get("detection_ms_per_frame"),
        "observation_ms_per_frame": tim.get("observation_ms_per_frame"),
        "update_ms_median": tim.get("update_ms_median"),
        "update_ms_p99": tim.get("update_ms_p99"),
        "update_ms_max": tim.get("update_ms_max"),
        "finish_s": tim.get("finish_s"),
        "evaluation_s": ev,
        "total_s": run_s,  # optimize() without the evaluation against ground truth
        "frames_per_s": frames / run_s if frames and run_s > 0 else None,
        # CPU time (all threads) over wall time: well under 1 for a one-thread job means it
        # waited for a core, i.e. other work was running on the machine.
        "cpu_s": cpu_s,
        "cpu_per_wall": cpu_s / run_s if run_s > 0 else None,
        "load_average_1m": os.getloadavg()[0],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def run_child(payload: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """Run :func:`child_main` in a new interpreter; failures come back as ``{"error": ...}``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--job", json.dumps(payload)]
    env = dict(os.environ, MPLBACKEND="Agg")
    t0 = time.perf_counter()
    try:
        out = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, env=env, check=False
        )
    except subprocess.TimeoutExpired:
        return {
            "error": f"timed out after {timeout_s:.0f} s",
            "process_s": time.perf_counter() - t0,
        }
    process_s = time.perf_counter() - t0
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else ""
    try:
        row = json.loads(last)
    except json.JSONDecodeError:
        lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
        row = {"error": (lines[-1] if lines else f"exit status {out.returncode}")}
    if out.returncode != 0 and "error" not in row:
        row["error"] = f"exit status {out.returncode}"
    row["process_s"] = process_s
    return row


@dataclass
class Job:
    block: str
    labels: dict[str, Any]
    seq: SeqSpec
    method: str
    preset: str
    sets: list[str]
    fresh_detection: bool = False
    cost: float = 1.0

    def describe(self) -> str:
        parts = [f"{k}={v}" for k, v in self.labels.items() if k not in ("block",)]
        return " ".join([*parts, self.method])


def run_jobs(
    jobs: list[Job], data_dir: Path, workers: int, timeout_s: float
) -> list[dict[str, Any]]:
    """Each job in its own process, ``workers`` at a time (1: strictly one after the other)."""
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    done = [0]
    lock = threading.Lock()
    order = (
        sorted(range(len(jobs)), key=lambda i: -jobs[i].cost)
        if workers > 1
        else list(range(len(jobs)))
    )

    def one(i: int) -> None:
        j = jobs[i]
        payload = {
            "kind": "run",
            "seq": str(j.seq.path(data_dir)),
            "method": j.method,
            "preset": j.preset,
            "set": j.sets,
            "fresh_detection": j.fresh_detection,
        }
        r = run_child(payload, timeout_s)
        row = {
            "block": j.block,
            **j.labels,
            "method": j.method,
            "preset": j.preset,
            "sequence": j.seq.path(data_dir).name,
            **r,
        }
        rows[i] = row
        with lock:
            done[0] += 1
            if "error" in r:
                log.error(
                    "[%s %d/%d] %s: FAILED: %s",
                    j.block,
                    done[0],
                    len(jobs),
                    j.describe(),
                    r["error"],
                )
            else:
                log.info(
                    "[%s %d/%d] %s: tag map %s cm, drift %s cm/m, update p99 %s ms, %s s",
                    j.block,
                    done[0],
                    len(jobs),
                    j.describe(),
                    fmt(r.get("tag_map_rmse_m"), 100),
                    fmt(r.get("drift_cm_per_m")),
                    fmt(r.get("update_ms_p99"), 1, 2),
                    fmt(r.get("total_s"), 1, 1),
                )

    if workers <= 1:
        for i in order:
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(one, order))
    return [r for r in rows if r is not None]


def prepare_data(
    specs: Iterable[SeqSpec], data_dir: Path, workers: int, timeout_s: float, resimulate: bool
) -> dict[SeqSpec, str | None]:
    """Simulate what is not cached yet, ``workers`` at a time; returns spec -> error or None."""
    unique = sorted(set(specs), key=lambda s: -s.cost())
    todo = [s for s in unique if resimulate or not (s.path(data_dir) / "sequence.yaml").is_file()]
    log.info(
        "data: %d sequences, %d cached, %d to simulate",
        len(unique),
        len(unique) - len(todo),
        len(todo),
    )
    errors: dict[SeqSpec, str | None] = dict.fromkeys(unique)
    data_dir.mkdir(parents=True, exist_ok=True)

    def one(s: SeqSpec) -> None:
        payload = {
            "kind": "simulate",
            "scenario": s.scenario,
            "out": str(s.path(data_dir)),
            "seed": s.seed,
            "frames": s.frames,
            "detections_only": s.detections_only,
            "overrides": s.overrides,
        }
        r = run_child(payload, timeout_s)
        if "error" in r:
            errors[s] = f"simulation failed: {r['error']}"
            log.error("simulate %s: FAILED: %s", s.path(data_dir).name, r["error"])
        else:
            log.info("simulated %s in %.1f s", s.path(data_dir).name, r["simulate_s"])

    with ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        list(pool.map(one, todo))
    return errors


def sequence_frames(path: Path) -> int | None:
    f = path / "frames.csv"
    if not f.is_file():
        return None
    with f.open() as fh:
        return max(sum(1 for _ in fh) - 1, 0)


def backend_available(method: str) -> bool:
    """Whether the config accepts ``backend.name = method`` (the odometry baseline may be new)."""
    from tagslam.core.config import load_config
    from tagslam.core.errors import ConfigError

    try:
        load_config("default", extra={"backend": {"name": method}})
    except ConfigError as exc:
        log.warning("method '%s' skipped everywhere: %s", method, exc)
        return False
    return True


def needs_odometry(method: str) -> bool:
    return method == "odometry"


@functools.cache
def preset_uses_odometry(preset: str) -> bool:
    from tagslam.core.config import load_config

    return bool(load_config(preset).odometry.use)


# --- building the blocks -------------------------------------------------------------------------


def accuracy_jobs(suite: Suite, seeds: list[int], methods_ok: set[str]) -> list[Job]:
    spec = suite.accuracy
    assert spec is not None
    jobs = []
    for scenario in spec.scenarios:
        preset = preset_for(scenario)
        for noise in spec.noise:
            sigma = suite.noise_levels[noise]
            for spacing in spec.spacings:
                for seed in seeds:
                    over = {"detections": {"pixel_sigma": sigma}, "tags": {"spacing": spacing}}
                    seq = _spec(
                        scenario, seed, f"det-{spacing}-px{sigma:g}", True, spec.frames, over
                    )
                    for method in spec.methods:
                        if method not in methods_ok:
                            continue
                        labels = {
                            "scenario": scenario,
                            "noise": noise,
                            "pixel_sigma": sigma,
                            "spacing": spacing,
                            "seed": seed,
                        }
                        cost = METHOD_COST.get(method, 2.0) * SCENARIO_COST.get(scenario, 1.0)
                        jobs.append(
                            Job(
                                "accuracy",
                                labels,
                                seq,
                                method,
                                preset,
                                [f"observation.pixel_sigma={sigma}"],
                                False,
                                cost,
                            )
                        )
    return jobs


def rendered_jobs(suite: Suite, seeds: list[int], methods_ok: set[str]) -> list[Job]:
    spec = suite.rendered
    assert spec is not None
    jobs = []
    for scenario in spec.scenarios:
        for seed in spec.seeds or seeds[:1]:
            seq = _spec(scenario, seed, "img-default", False, spec.frames, {})
            for method in spec.methods:
                if method in methods_ok:
                    labels = {"scenario": scenario, "spacing": "default", "seed": seed}
                    jobs.append(
                        Job("rendered", labels, seq, method, preset_for(scenario), [], True)
                    )
    return jobs


def scaling_jobs(suite: Suite, methods_ok: set[str]) -> list[Job]:
    spec = suite.scaling
    assert spec is not None
    sigma = suite.noise_levels[spec.noise]
    sets = [f"observation.pixel_sigma={sigma}"]
    jobs = []
    for sweep_name, sweep in (("tags", spec.tags), ("frames", spec.frames)):
        if sweep is None:
            continue
        for size in sweep.sizes:
            if sweep_name == "tags":
                seq = tag_sweep_spec(size, spec.seed, sigma, sweep.family)
            else:
                seq = frame_sweep_spec(sweep.scenario, size, spec.seed, sigma)
            for method in sweep.methods:
                if method not in methods_ok or size > sweep.max_size.get(method, size):
                    continue
                labels = {
                    "sweep": sweep_name,
                    "size": size,
                    "scenario": seq.scenario,
                    "seed": spec.seed,
                }
                jobs.append(
                    Job(
                        "scaling",
                        labels,
                        seq,
                        method,
                        preset_for(seq.scenario),
                        sets,
                        False,
                        float(size),
                    )
                )
    return jobs


# --- aggregation, targets --------------------------------------------------------------------


def ok(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in rows if "error" not in r]


def values(rows: Iterable[dict[str, Any]], key: str) -> list[float]:
    return [r[key] for r in ok(rows) if r.get(key) is not None]


def mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def fit_exponent(xs: list[float], ys: list[float | None]) -> float | None:
    """Slope of log y against log x (np.polyfit); None with fewer than two usable points."""
    import numpy as np

    pts = [(x, y) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def scaling_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for sweep in ("tags", "frames"):
        for method in sorted({r["method"] for r in rows if r.get("sweep") == sweep}):
            rs = sorted(
                ok(r for r in rows if r.get("sweep") == sweep and r["method"] == method),
                key=lambda r: r["size"],
            )
            if not rs:
                continue
            xs = [float(r["size"]) for r in rs]
            entry = {
                "sweep": sweep,
                "method": method,
                "sizes": [r["size"] for r in rs],
                "exponent_total_s": fit_exponent(xs, [r.get("total_s") for r in rs]),
                "exponent_update_p99": fit_exponent(xs, [r.get("update_ms_p99") for r in rs]),
                "exponent_update_median": fit_exponent(xs, [r.get("update_ms_median") for r in rs]),
                "last_total_s": rs[-1].get("total_s"),
                "local_exponent_total_s": fit_exponent(
                    xs[-2:], [r.get("total_s") for r in rs[-2:]]
                ),
            }
            out.append(entry)
    return out


def extrapolations(fits: list[dict[str, Any]], suite: Suite) -> list[str]:
    """For a method stopped short of a sweep's largest n: where its fitted line would be there."""
    notes = []
    sc = suite.scaling
    for e in fits:
        sweep = getattr(sc, e["sweep"], None) if sc else None
        if sweep is None or not e["sizes"] or e["exponent_total_s"] is None:
            continue
        last, top = e["sizes"][-1], sweep.sizes[-1]
        if last < top and e.get("last_total_s"):
            k, t = e["exponent_total_s"], e["last_total_s"]
            text = (
                f"{e['sweep']} sweep: `{e['method']}` measured up to n = {last}; "
                f"extrapolated to n = {top}, its "
                f"total would be about {t * (top / last) ** k:.0f} s with the fitted k = {k:.2f}"
            )
            k2 = e.get("local_exponent_total_s")
            if k2 is not None and k2 > k:
                text += (
                    f", {t * (top / last) ** k2:.0f} s with the slope of its last two points "
                    f"(k = {k2:.2f})"
                )
            notes.append(text + " — an extrapolation, not a measurement.")
    return notes


def _target(
    name: str, threshold: str, measured: str, met: bool | None, **extra: Any
) -> dict[str, Any]:
    return {"target": name, "threshold": threshold, "measured": measured, "met": met, **extra}


def evaluate_targets(
    rows: list[dict[str, Any]], suite: Suite, wall_s: float
) -> list[dict[str, Any]]:
    targets: list[dict[str, Any]] = []
    acc = [r for r in rows if r["block"] == "accuracy"]
    medium = suite.noise_levels.get("medium")
    spacings = sorted({r["spacing"] for r in acc})
    # 1. corridor, medium noise: isam2 drift under 1 cm/m, every seed and the mean.
    for spacing in spacings:
        rs = [
            r
            for r in acc
            if r["scenario"] == "corridor"
            and r["noise"] == "medium"
            and r["spacing"] == spacing
            and r["method"] == "isam2"
        ]
        name = f"corridor, medium noise ({medium:g} px), {spacing} tags: isam2 drift (cm/m)"
        d = {r["seed"]: r.get("drift_cm_per_m") for r in rs}
        vals = [v for v in d.values() if v is not None]
        if not rs:
            continue
        m = mean(vals)
        met = bool(vals) and len(vals) == len(rs) and max(vals) < DRIFT_MAX_CM_PER_M
        targets.append(
            _target(
                name,
                f"< {DRIFT_MAX_CM_PER_M:g} every seed and mean "
                f"(paper's chain: {PAPER_CHAIN_DRIFT_CM_PER_M} cm/m)",
                f"mean {fmt(m)}; per seed "
                + ", ".join(f"s{s}: {fmt(v)}" for s, v in sorted(d.items())),
                met,
                mean=m,
                per_seed=d,
            )
        )
    # 2. loop: isam2 tag map RMSE at most a fifth of chain's, ratio of the means and per seed.
    for spacing in spacings:
        sel = [
            r
            for r in acc
            if r["scenario"] == "loop" and r["noise"] == "medium" and r["spacing"] == spacing
        ]
        # RMSE per seed, None where a run has none; `seeds` keeps the seeds where both are known
        iv: dict[int, Any] = {
            r["seed"]: r.get("tag_map_rmse_m") for r in ok(sel) if r["method"] == "isam2"
        }
        cv: dict[int, Any] = {
            r["seed"]: r.get("tag_map_rmse_m") for r in ok(sel) if r["method"] == "chain"
        }
        seeds = sorted(s for s in iv if s in cv and iv[s] is not None and cv[s])
        if not sel:
            continue
        per_seed = {s: iv[s] / cv[s] for s in seeds}
        ratio = (sum(iv[s] for s in seeds) / sum(cv[s] for s in seeds)) if seeds else None
        n_expected = len({r["seed"] for r in sel})
        met = (
            ratio is not None
            and len(seeds) == n_expected
            and ratio <= LOOP_RATIO_MAX
            and max(per_seed.values()) <= LOOP_RATIO_MAX
        )
        targets.append(
            _target(
                f"loop, medium noise ({medium:g} px), {spacing} tags: isam2 / chain tag map RMSE",
                "<= 1/5 = 0.2 (ratio of the means and every seed)",
                f"ratio of means {fmt(ratio, 1, 3)} "
                f"(isam2 {fmt(mean([iv[s] for s in seeds]), 100)} cm, chain "
                f"{fmt(mean([cv[s] for s in seeds]), 100)} cm); per seed "
                + ", ".join(f"s{s}: {per_seed[s]:.3f}" for s in seeds),
                met,
                ratio_of_means=ratio,
                per_seed=per_seed,
            )
        )
    # 3. issue 2: the rendered pipeline's frames/s for isam2, detection included.
    ren = [r for r in rows if r["block"] == "rendered" and r["method"] == "isam2"]
    if ren:
        fps = {f"{r['scenario']} s{r['seed']}": r.get("frames_per_s") for r in ren}
        vals = [v for v in fps.values() if v is not None]
        met = bool(vals) and len(vals) == len(ren) and min(vals) >= RENDERED_FPS_MIN
        targets.append(
            _target(
                "rendered pipeline frames/s, isam2, detection included (every rendered run)",
                f">= {RENDERED_FPS_MIN:g}",
                ", ".join(f"{k}: {fmt(v, 1, 1)}" for k, v in fps.items()),
                met,
                per_run=fps,
            )
        )
    # 4. issue 2: isam2's per-update p99 with 200 tags.
    p200 = [
        r
        for r in rows
        if r["block"] == "scaling"
        and r.get("sweep") == "tags"
        and r["size"] == 200
        and r["method"] == "isam2"
    ]
    if p200:
        v = p200[0].get("update_ms_p99")
        targets.append(
            _target(
                "isam2 update p99 with 200 tags "
                f"(ms; detections-only corridor, {p200[0].get('frames')} frames)",
                f"< {P99_200_TAGS_MAX_MS:g}",
                fmt(v, 1, 2),
                v is not None and v < P99_200_TAGS_MAX_MS,
                value=v,
            )
        )
    targets.append(
        _target(
            "suite wall time (min)",
            f"< {SUITE_MAX_S / 60:g}",
            f"{wall_s / 60:.1f}",
            wall_s < SUITE_MAX_S,
            value_s=wall_s,
        )
    )
    return targets


# --- output ------------------------------------------------------------------------------------


def fmt(v: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None else f"{v * scale:.{digits}f}"


def agg(rows: list[dict[str, Any]], key: str, scale: float = 1.0, digits: int = 2) -> str:
    """Mean (min-max) over the rows that have ``key``."""
    xs = values(rows, key)
    if not xs:
        return "-"
    if len(xs) == 1:
        return fmt(xs[0], scale, digits)
    return (
        f"{fmt(mean(xs), scale, digits)} "
        f"({fmt(min(xs), scale, digits)}–{fmt(max(xs), scale, digits)})"
    )


def seeds_cell(rows: list[dict[str, Any]]) -> str:
    bad = [r for r in rows if "error" in r]
    return f"{len(rows) - len(bad)}/{len(rows)}" + (" **FAILED**" if bad else "")


def markdown(result: dict[str, Any]) -> str:
    meta, rows = result["meta"], result["rows"]
    suite_levels = meta["noise_levels"]
    L: list[str] = [
        f"# Benchmark suite `{meta['suite']}`",
        "",
        f"{provenance.machine_line(result, meta.get('machine'))}; "
        f"git {provenance.commit_line(result, meta.get('git_commit'))}; "
        f"seeds {meta['seeds']}; suite wall time "
        f"{meta['wall_s'] / 60:.1f} min ({meta['wall_s']:.0f} s; "
        f"simulation {meta['data_s']:.0f} s of it, {meta['simulated']} sequences simulated, "
        f"{meta['cached']} cached). Command: `{meta['command']}`.",
        "",
        "How it is run: every job is its own Python process (peak RSS is that job's). "
        "Config preset: the one named after the scenario (`configs/corridor.yaml`, `loop.yaml`, "
        "`room.yaml`); the method is `backend.name`. Noise levels (detections-only runs): "
        + ", ".join(f"{k} = {v:g} px" for k, v in suite_levels.items())
        + " of Gaussian corner noise, and `observation.pixel_sigma` set to the same value. "
        f"The accuracy block runs {meta['jobs']} jobs at a time, so its timings are not quoted; "
        "the rendered block (speed) runs one job at a time with nothing else of the suite running, "
        "and so does the scaling "
        f"block{' (here in parallel: see the note)' if meta.get('scaling_parallel') else ''}. "
        "Times exclude the evaluation against ground truth (a real run has none); the rendered "
        "frames/s include detection. CPU/wall: the job's CPU time (all threads) over its wall "
        "time; the backends use one thread, so well under 1 means the job waited for a core "
        f"(other work on the machine; 1-min load average {meta['load_average_before'][0]:.1f} "
        f"at the start, {meta['load_average_after'][0]:.1f} at the end). Tag map error after "
        "SE(3) alignment; drift is the paper's metric (cm per metre between stops; every 1 m "
        "where there are none); RPE over 1 m of path.",
        "",
    ]
    if meta.get("notes"):
        L += ["Notes:", ""] + [f"- {n}" for n in meta["notes"]] + [""]

    L += ["## Targets", "", "| target | threshold | measured | met |", "|---|---|---|---|"]
    for t in result["targets"]:
        met = "-" if t["met"] is None else ("yes" if t["met"] else "**no**")
        L.append(f"| {t['target']} | {t['threshold']} | {t['measured']} | {met} |")
    L.append("")

    acc = [r for r in rows if r["block"] == "accuracy"]
    if acc:
        L += [
            "## Accuracy (detections-only)",
            "",
            "Mean (min–max) over the seeds. `seeds` is how many succeeded.",
            "",
            "| scenario | noise (px) | spacing | method | frames | tags | tag map RMSE (cm) "
            "| ATE RMSE (cm) | drift (cm/m) | RPE 1 m (cm) | seeds |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for key in _unique((r["scenario"], r["noise"], r["spacing"], r["method"]) for r in acc):
            rs = [r for r in acc if (r["scenario"], r["noise"], r["spacing"], r["method"]) == key]
            sc, noise, spacing, method = key
            fr, tg = mean(values(rs, "frames")), mean(values(rs, "tags"))
            L.append(
                f"| {sc} | {noise} {suite_levels.get(noise, 0):g} | {spacing} | {method} "
                f"| {int(fr) if fr is not None else '-'} "
                f"| {round(tg) if tg is not None else '-'} | {agg(rs, 'tag_map_rmse_m', 100)} "
                f"| {agg(rs, 'ate_rmse_m', 100)} "
                f"| {agg(rs, 'drift_cm_per_m')} | {agg(rs, 'rpe_1m_trans_rmse_m', 100)} "
                f"| {seeds_cell(rs)} |"
            )
        L.append("")

    ren = [r for r in rows if r["block"] == "rendered"]
    if ren:
        L += [
            "## Speed: the rendered pipeline end to end",
            "",
            "Rendered 640x480 images, default tag spacing, the scenario's preset with the default "
            "detector (edge refinement, 2 detection threads), a fresh detection for every method, "
            "one job at a time. "
            "frames/s = frames / (detection + observations + updates + final solve).",
            "",
            "| scenario | seed | method | frames | tags | detection (ms/frame) "
            "| update median (ms) | update p99 (ms) | finish (s) | total (s) | frames/s | CPU/wall "
            "| peak RSS (MB) | tag map RMSE (cm) | drift (cm/m) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in ren:
            if "error" in r:
                L.append(
                    f"| {r['scenario']} | {r['seed']} | {r['method']} | **FAILED**: {r['error']} |"
                    + " |" * 11
                )
                continue
            L.append(
                f"| {r['scenario']} | {r['seed']} | {r['method']} | {r.get('frames')} "
                f"| {r.get('tags')} "
                f"| {fmt(r.get('detection_ms_per_frame'))} "
                f"| {fmt(r.get('update_ms_median'), 1, 3)} "
                f"| {fmt(r.get('update_ms_p99'), 1, 3)} | {fmt(r.get('finish_s'), 1, 2)} "
                f"| {fmt(r.get('total_s'), 1, 2)} "
                f"| {fmt(r.get('frames_per_s'), 1, 1)} | {fmt(r.get('cpu_per_wall'))} "
                f"| {fmt(r.get('peak_rss_mb'), 1, 0)} "
                f"| {fmt(r.get('tag_map_rmse_m'), 100)} | {fmt(r.get('drift_cm_per_m'))} |"
            )
        L.append("")

    sca = [r for r in rows if r["block"] == "scaling"]
    if sca:
        L += [
            "## Scaling (detections-only)",
            "",
            "Tags: a straight corridor holding n tags (`long_corridor_overrides`; the corridor, "
            "and so the number of frames, grows with n), tag family `"
            + str(meta.get("scaling_family") or "scenario's")
            + "` for enough ids. Frames: the loop (72 tags) "
            "driven as many laps as needed and cut at n frames. Exponent k: slope of the log-log "
            "fit (`np.polyfit`), time ∝ n^k. Total = detections read + observations + every update "
            "+ final solve with marginals (`backend.covariances` true: the final solve is a small "
            "part, see finish).",
            "",
            "| sweep | n | method | frames | tags | total (s) | update median (ms) "
            "| update p99 (ms) | finish (s) | CPU/wall | peak RSS (MB) | tag map RMSE (cm) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(sca, key=lambda r: (r["sweep"] != "tags", r["method"], r["size"])):
            if "error" in r:
                L.append(
                    f"| {r['sweep']} | {r['size']} | {r['method']} | **FAILED**: {r['error']} |"
                    + " |" * 8
                )
                continue
            L.append(
                f"| {r['sweep']} | {r['size']} | {r['method']} | {r.get('frames')} "
                f"| {r.get('tags')} | {fmt(r.get('total_s'), 1, 2)} "
                f"| {fmt(r.get('update_ms_median'), 1, 3)} | {fmt(r.get('update_ms_p99'), 1, 3)} "
                f"| {fmt(r.get('finish_s'), 1, 2)} "
                f"| {fmt(r.get('cpu_per_wall'))} | {fmt(r.get('peak_rss_mb'), 1, 0)} "
                f"| {fmt(r.get('tag_map_rmse_m'), 100)} |"
            )
        L += [
            "",
            "| sweep | method | n | exponent: total time | exponent: update p99 "
            "| exponent: update median |",
            "|---|---|---|---|---|---|",
        ]
        for e in result["scaling_fit"]:
            L.append(
                f"| {e['sweep']} | {e['method']} | {e['sizes'][0]}–{e['sizes'][-1]} "
                f"| {fmt(e['exponent_total_s'])} "
                f"| {fmt(e['exponent_update_p99'])} | {fmt(e['exponent_update_median'])} |"
            )
        L.append("")
        for n in meta.get("scaling_notes", []):
            L.append(f"- {n}")
        L.append("")

    failed = [r for r in rows if "error" in r]
    if failed:
        L += ["## Failed jobs", ""]
        for r in failed:
            what = ", ".join(
                f"{k}={r[k]}"
                for k in (
                    "block",
                    "scenario",
                    "noise",
                    "spacing",
                    "sweep",
                    "size",
                    "seed",
                    "method",
                )
                if k in r
            )
            L.append(f"- {what}: `{r['error']}`")
        L.append("")
    if meta.get("figures"):
        L += ["Figures: " + ", ".join(f"`{f}`" for f in meta["figures"]), ""]
    return "\n".join(L) + provenance.markdown_footer(result)


def _unique(items: Iterable[tuple]) -> list[tuple]:
    seen: dict[tuple, None] = {}
    for it in items:
        seen.setdefault(it, None)
    return list(seen)


def _figure(
    width: float, height: float, ncols: int, nrows: int = 1
) -> tuple[Any, Any, Callable[[Path], None]]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)

    def save(path: Path) -> None:
        from matplotlib.ticker import FuncFormatter, NullFormatter

        for ax in axes.flat:  # plain numbers on the log axes, not 6x10^0
            for axis in (ax.xaxis, ax.yaxis):
                if axis.get_scale() == "log":
                    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                    axis.set_minor_formatter(NullFormatter())
        with provenance.atomic_path(path) as tmp:
            canvas.print_png(str(tmp))

    return fig, axes, save


def plot_accuracy(rows: list[dict[str, Any]], levels: dict[str, float], path: Path) -> bool:
    import numpy as np

    acc = [r for r in ok(rows) if r["block"] == "accuracy" and r.get("tag_map_rmse_m")]
    scenarios = _unique((r["scenario"],) for r in acc)
    if not scenarios:
        return False
    methods = [m for (m,) in _unique((r["method"],) for r in acc)]
    _fig, axes, save = _figure(5.0 * len(scenarios), 4.2, len(scenarios))
    for ax, (sc,) in zip(axes[0], scenarios):
        groups = _unique((r["noise"], r["spacing"]) for r in acc if r["scenario"] == sc)
        width = 0.8 / max(len(methods), 1)
        for k, m in enumerate(methods):
            xs, ys, lo, hi = [], [], [], []
            for g, (noise, spacing) in enumerate(groups):
                v = [
                    r["tag_map_rmse_m"] * 100
                    for r in acc
                    if (r["scenario"], r["noise"], r["spacing"], r["method"])
                    == (sc, noise, spacing, m)
                ]
                if v:
                    xs.append(g + (k - (len(methods) - 1) / 2) * width)
                    ys.append(float(np.mean(v)))
                    lo.append(ys[-1] - min(v))
                    hi.append(max(v) - ys[-1])
            if xs:
                ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=m, color=f"C{k}")
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels([f"{levels.get(n, 0):g} px\n{s}" for n, s in groups], fontsize=8)
        ax.set_xlabel("corner noise, tag spacing")
        ax.set_yscale("log")
        ax.set_title(sc)
        ax.set_ylabel("tag map RMSE (cm), mean and min–max over seeds")
        ax.grid(True, axis="y", which="both", alpha=0.3)
        ax.legend(fontsize=8)
    save(path)
    return True


def plot_scaling(rows: list[dict[str, Any]], fits: list[dict[str, Any]], path: Path) -> bool:
    sca = [r for r in ok(rows) if r["block"] == "scaling"]
    sweeps = [s for s in ("tags", "frames") if any(r["sweep"] == s for r in sca)]
    if not sweeps:
        return False
    cols = [
        ("total_s", "total time (s)", "exponent_total_s"),
        ("update_ms_p99", "update p99 (ms)", "exponent_update_p99"),
    ]
    _fig, axes, save = _figure(11.0, 4.2 * len(sweeps), 2, len(sweeps))
    for i, sweep in enumerate(sweeps):
        for j, (key, label, ek) in enumerate(cols):
            ax = axes[i][j]
            for k, m in enumerate(sorted({r["method"] for r in sca if r["sweep"] == sweep})):
                rs = sorted(
                    (r for r in sca if r["sweep"] == sweep and r["method"] == m and r.get(key)),
                    key=lambda r: r["size"],
                )
                e = next((f[ek] for f in fits if f["sweep"] == sweep and f["method"] == m), None)
                ax.loglog(
                    [r["size"] for r in rs],
                    [r[key] for r in rs],
                    "o-",
                    color=f"C{k}",
                    label=f"{m} (k = {fmt(e)})",
                )
            ax.set_xlabel("tags" if sweep == "tags" else "frames")
            ax.set_ylabel(label)
            ax.set_title(f"{label} vs {sweep}")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
    save(path)
    return True


# --- main -------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--suite", default="standard", help="a suite name in benchmarks/suites/ or a YAML path"
    )
    p.add_argument("--seeds", type=int, nargs="+", help="override the suite's seeds")
    p.add_argument(
        "--jobs", type=int, help="parallel workers for the accuracy block (default: the suite's, 2)"
    )
    p.add_argument(
        "--blocks", nargs="+", choices=BLOCKS, default=list(BLOCKS), help="run only these blocks"
    )
    p.add_argument("--data", default=str(BENCH / "data"), help="cache of simulated sequences")
    p.add_argument("--resimulate", action="store_true", help="simulate again even when cached")
    p.add_argument("--job", help=argparse.SUPPRESS)
    provenance.add_arguments(p)
    args = p.parse_args(argv)

    if args.job:  # a child: one job, its JSON row on stdout
        try:
            print(json.dumps(child_main(json.loads(args.job))))
            return 0
        except Exception as exc:
            msg = (str(exc).strip().splitlines() or [""])[0]
            print(json.dumps({"error": f"{type(exc).__name__}: {msg}"}))
            import traceback

            traceback.print_exc()
            return 1

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    suite = load_suite(args.suite)
    if args.tables_only:
        return provenance.tables_only(args.scratch, suite.name, markdown)
    run = provenance.start(__file__, argv, args.scratch)
    t_start = time.perf_counter()
    seeds = args.seeds or suite.seeds
    workers = args.jobs or suite.jobs
    data_dir, out_dir = Path(args.data), run.results_dir
    blocks = [b for b in args.blocks if getattr(suite, b) is not None]
    notes: list[str] = []
    load_before = os.getloadavg()

    all_methods = set()
    if suite.accuracy:
        all_methods |= set(suite.accuracy.methods)
    if suite.rendered:
        all_methods |= set(suite.rendered.methods)
    if suite.scaling:
        for sw in (suite.scaling.tags, suite.scaling.frames):
            if sw:
                all_methods |= set(sw.methods)
    methods_ok = {m for m in all_methods if backend_available(m)}
    for m in sorted(all_methods - methods_ok):
        notes.append(
            f"method `{m}` skipped: the installed tagslam does not accept `backend.name: {m}`."
        )

    jobs: dict[str, list[Job]] = {}
    if "accuracy" in blocks:
        jobs["accuracy"] = accuracy_jobs(suite, seeds, methods_ok)
    if "rendered" in blocks:
        jobs["rendered"] = rendered_jobs(suite, seeds, methods_ok)
    if "scaling" in blocks:
        jobs["scaling"] = scaling_jobs(suite, methods_ok)

    # Simulate every sequence first (cached ones are skipped), `workers` at a time.
    t_data = time.perf_counter()
    specs = [j.seq for js in jobs.values() for j in js]
    n_cached = sum(
        1
        for s in set(specs)
        if (s.path(data_dir) / "sequence.yaml").is_file() and not args.resimulate
    )
    sim_errors = prepare_data(specs, data_dir, workers, suite.job_timeout_s, args.resimulate)
    data_s = time.perf_counter() - t_data

    # Odometry-only only where the sequence has odometry and the preset uses it.
    rows: list[dict[str, Any]] = []
    skipped: set[tuple[str, str]] = set()
    for block, js in jobs.items():
        keep = []
        for j in js:
            seq_path = j.seq.path(data_dir)
            if sim_errors.get(j.seq):
                rows.append(
                    {
                        "block": block,
                        **j.labels,
                        "method": j.method,
                        "preset": j.preset,
                        "sequence": seq_path.name,
                        "error": sim_errors[j.seq],
                    }
                )
                continue
            if needs_odometry(j.method) and not (
                (seq_path / "odometry.csv").is_file() and preset_uses_odometry(j.preset)
            ):
                skipped.add((j.seq.scenario, j.method))
                continue
            keep.append(j)
        jobs[block] = keep
    for scenario, method in sorted(skipped):
        log.info("%s skipped on %s: the scenario has no odometry", method, scenario)
        notes.append(f"`{method}` is not run on `{scenario}`: that scenario has no odometry.")

    scaling_parallel = bool(suite.scaling and suite.scaling.parallel)
    for block in BLOCKS:
        if block not in jobs:
            continue
        n_workers = (
            workers if block == "accuracy" or (block == "scaling" and scaling_parallel) else 1
        )
        log.info("%s: %d jobs, %d at a time", block, len(jobs[block]), n_workers)
        t_block = time.perf_counter()
        rows += run_jobs(jobs[block], data_dir, n_workers, suite.job_timeout_s)
        log.info("%s: done in %.0f s", block, time.perf_counter() - t_block)

    scaling_notes: list[str] = []
    if suite.scaling:
        for name, sw in (("tags", suite.scaling.tags), ("frames", suite.scaling.frames)):
            if not sw:
                continue
            for m, cap in sw.max_size.items():
                if any(s > cap for s in sw.sizes):
                    scaling_notes.append(
                        f"{name} sweep: `{m}` stops at n = {cap} "
                        "(larger n would not fit the suite's time budget); "
                        f"the other methods go to n = {sw.sizes[-1]}."
                    )
        for r in rows:
            if (
                r["block"] == "scaling"
                and r.get("sweep") == "frames"
                and "error" not in r
                and r.get("frames") != r["size"]
            ):
                scaling_notes.append(
                    f"frames sweep n = {r['size']}: the sequence has {r.get('frames')} frames."
                )
        scaling_notes += extrapolations(scaling_summary(rows), suite)
        if scaling_parallel:
            scaling_notes.append(
                f"the scaling jobs ran {workers} at a time (suite setting `scaling.parallel`)."
            )
        else:
            scaling_notes.append("the scaling jobs ran one at a time.")

    wall_s = time.perf_counter() - t_start
    result: dict[str, Any] = {
        "meta": {
            "suite": suite.name,
            "suite_file": str(suite.path.relative_to(ROOT))
            if suite.path.is_relative_to(ROOT)
            else str(suite.path),
            "command": run.command,
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
            "seeds": seeds,
            "jobs": workers,
            "blocks": blocks,
            "noise_levels": suite.noise_levels,
            "presets": {s: preset_for(s) for s in ("corridor", "loop", "room")},
            "scaling_parallel": scaling_parallel,
            "scaling_family": suite.scaling.tags.family
            if suite.scaling and suite.scaling.tags
            else None,
            "scaling_notes": scaling_notes,
            "notes": notes,
            "wall_s": wall_s,
            "data_s": data_s,
            "simulated": len(set(specs)) - n_cached,
            "cached": n_cached,
            "failed_jobs": sum(1 for r in rows if "error" in r),
        },
        "targets": evaluate_targets(rows, suite, wall_s),
        "scaling_fit": scaling_summary(rows),
        "rows": rows,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = suite.name
    figs: list[Path] = []
    try:
        acc_png = out_dir / ("accuracy.png" if stem == "standard" else f"{stem}-accuracy.png")
        sca_png = out_dir / ("scaling.png" if stem == "standard" else f"{stem}-scaling.png")
        if plot_accuracy(rows, suite.noise_levels, acc_png):
            figs.append(acc_png)
        if plot_scaling(rows, result["scaling_fit"], sca_png):
            figs.append(sca_png)
    except ImportError as exc:
        log.warning("no plots: %s", exc)
    result["meta"]["figures"] = [f.name for f in figs]
    json_path, md = provenance.write(run, stem, result, markdown, artifacts=figs)
    log.info(
        "wrote %s and %s (%s) in %.1f min",
        json_path,
        json_path.with_suffix(".md"),
        ", ".join(f.name for f in figs),
        wall_s / 60,
    )
    print(md)
    failed = result["meta"]["failed_jobs"]
    if failed:
        log.error("%d job(s) failed", failed)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
