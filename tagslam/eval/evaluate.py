"""Evaluation stage: a result against ground truth, as numbers (:mod:`tagslam.eval.metrics`) and as
the series the plots draw (:mod:`tagslam.eval.plots`).

    ground truth (sequence folder or its groundtruth/) + result folder (or an optimize Result)
        -> Estimate -> evaluate() -> Evaluation (metrics dict + Track in the truth's frame)
        -> evaluation.json + PNG plots next to the result

``optimize`` calls :func:`evaluate` for its report, ``tagslam evaluate`` for any result folder
and ``tagslam compare`` for several results of one sequence; all three use the same code.

Alignment: ``auto`` is ``none`` when the result's map frame was fixed by the user (an anchor
tag with a given pose, known tags, or a given occupancy map (:mod:`tagslam.localization.mcl`):
the estimate is then already in the world frame) and ``se3`` otherwise (the map frame is the
first tag seen). ``se3`` fits the shared tags' corners, or the
trajectory when no tag is shared (see :mod:`tagslam.eval.metrics`).
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import ResultError
from tagslam.core.geometry import inv_T
from tagslam.core.records import Estimate, Evaluation, GroundTruth, TagEstimate, Track
from tagslam.eval.metrics import (
    align_tag_maps,
    align_trajectories,
    apply_alignment,
    associate,
    ate_from_associated,
    checkpoints_every,
    distance_along,
    final_position_error,
    nees,
    paper_drift,
    rpe,
    tag_map_error,
)
from tagslam.eval.plots import write_plots  # light: plots imports matplotlib only when drawing
from tagslam.io.formats import (
    atomic_write_text,
    check_output_dir,
    read_tags_yaml,
    read_tum,
    read_yaml,
    staging_folder,
    write_json,
)
from tagslam.io.results import read_report
from tagslam.io.sequence import read_stops_csv

log = logging.getLogger(__name__)

ALIGNMENTS = ("auto", "se3", "none")
EVALUATION_FILE = "evaluation.json"


# --- reading ------------------------------------------------------------------------------------


def sequence_digest(stamps: np.ndarray) -> str:
    """A short fingerprint of a sequence's frame stamps: results of one sequence share it."""
    s = np.round(np.asarray(stamps, float), 6)
    return hashlib.sha1(s.tobytes()).hexdigest()[:16]


def load_groundtruth(path: Path) -> GroundTruth:
    """Ground truth from a sequence folder (its ``groundtruth/``) or a groundtruth folder.

    ``trajectory.tum`` is required; ``tags.yaml`` and ``stops.csv`` are used when present.
    """

    path = Path(path)
    if not path.exists():
        raise ResultError(f"{path}: ground truth not found")
    gt_dir = path / "groundtruth" if (path / "groundtruth").is_dir() else path
    traj = gt_dir / "trajectory.tum"
    if not traj.is_file():
        raise ResultError(f"{path}: no ground truth here (expected {traj})")
    stamps, T = read_tum(traj, error=ResultError)
    if len(stamps) < 2:
        raise ResultError(f"{traj}: needs at least 2 poses, has {len(stamps)}")
    tags: dict[int, np.ndarray] = {}
    size = 0.2
    if (gt_dir / "tags.yaml").is_file():
        true_tags = read_tags_yaml(gt_dir / "tags.yaml")
        tags = {t: e.T_world_tag for t, e in true_tags.items()}
        if true_tags:
            size = float(np.median([e.size for e in true_tags.values()]))
    stops = read_stops_csv(gt_dir / "stops.csv") if (gt_dir / "stops.csv").is_file() else None
    return GroundTruth(gt_dir, stamps, T, tags, stops or None, size)


RESULT_REQUIRED = ("tags.yaml", "trajectory.tum")
# Map frames in the world's frame already: an anchor tag's given pose, known tags, or a given
# occupancy map (tagslam.localization.mcl, whose map is the world's).
ANCHORED_MAP_FRAMES = ("anchor_pose", "known_tags", "given_map")


def load_result(path: Path) -> Estimate:
    """An :class:`Estimate` from a result folder written by ``tagslam optimize``, or from a
    bare TUM trajectory (a baseline such as the ``baseline_amcl_pose.tum`` a bag's
    ``/amcl_pose`` gives; it has no tags, so it is aligned by its trajectory).

    The method name is the resolved config's ``backend.name`` (a TUM file's: its name).
    """
    path = Path(path)
    if path.is_file() and path.suffix == ".tum":  # a bare trajectory: a baseline (e.g. AMCL's)
        stamps, T = read_tum(path, error=ResultError)
        return Estimate(
            method=path.stem.removeprefix("baseline_"),
            tags={},
            stamps=stamps,
            T_world_robot=T,
            path=path,
        )
    if not path.is_dir():
        raise ResultError(f"{path}: result folder not found")
    for name in RESULT_REQUIRED:
        if not (path / name).is_file():
            raise ResultError(f"{path}: not a tagslam result, {name} is missing")
    tags = read_tags_yaml(path / "tags.yaml")
    stamps, T = read_tum(path / "trajectory.tum", error=ResultError)
    report = read_report(path, required=False)
    cfg: dict[str, Any] = {}
    if (path / "config.resolved.yaml").is_file():
        cfg = read_yaml(path / "config.resolved.yaml", error=ResultError) or {}
    method = str(
        report.get("method")
        or (cfg.get("backend") or {}).get("name")
        or report.get("backend")
        or path.name
    )
    anchored = (
        report.get("map_frame") in ANCHORED_MAP_FRAMES
        if "map_frame" in report
        else ((cfg.get("anchor") or {}).get("tag_id") is not None)
    )
    return Estimate(
        method=method,
        tags=tags,
        stamps=stamps,
        T_world_robot=T,
        anchored=bool(anchored),
        sequence=report.get("sequence"),
        sequence_digest=report.get("sequence_digest"),
        path=path,
        sequence_path=Path(report["sequence_path"]) if report.get("sequence_path") else None,
    )


def groundtruth_for(est: Estimate, groundtruth: Path | None) -> GroundTruth:
    """The ground truth given, or else that of the sequence the result was made from."""
    if groundtruth is not None:
        return load_groundtruth(groundtruth)
    if (
        est.sequence_path is None
        or not (est.sequence_path / "groundtruth" / "trajectory.tum").is_file()
    ):
        raise ResultError(
            f"{est.path}: no --groundtruth given, and the result's sequence "
            f"({est.sequence_path or 'unknown: no report.json names it'}) has no "
            "groundtruth/trajectory.tum"
        )
    return load_groundtruth(est.sequence_path)


# --- evaluating ---------------------------------------------------------------------------------


def _tag_cov_xyz(tag: TagEstimate, T_true_est: np.ndarray) -> np.ndarray | None:
    """Position covariance of a tag in the truth's frame: the right tangent's translation block
    is in the tag's frame, so it is rotated by R_true_est R_world_tag."""
    if tag.covariance is None:
        return None
    R = T_true_est[:3, :3] @ tag.T_world_tag[:3, :3]
    return R @ np.asarray(tag.covariance)[3:6, 3:6] @ R.T


def map_gauge(est: Estimate, gt: GroundTruth) -> tuple[np.ndarray, int | None]:
    """``T_est_true`` that carries the truth into the gauge the estimate's covariances are in,
    and the tag that fixes it: with a user-given map frame, the identity; else the anchor (the
    tag with the smallest covariance: its prior holds it to 1e-6), whose estimate and truth
    then coincide, so every other tag's error is relative to it, as its marginal is."""
    if est.anchored:
        return np.eye(4), None
    cands = [t for t, e in est.tags.items() if e.covariance is not None and t in gt.T_world_tag]
    if not cands:
        return np.eye(4), None
    g = min(cands, key=lambda t: float(np.trace(np.asarray(est.tags[t].covariance))))
    return est.tags[g].T_world_tag @ inv_T(gt.T_world_tag[g]), g


def tag_nees(est: Estimate, gt: GroundTruth) -> dict[str, Any]:
    """NEES of the tag poses in the map's gauge (:func:`map_gauge`; the gauge tag left out)."""
    T_est_true, g = map_gauge(est, gt)
    tags = {t: e for t, e in est.tags.items() if t != g and e.covariance is not None}
    out = nees(
        {t: e.T_world_tag for t, e in tags.items()},
        {t: e.covariance for t, e in tags.items()},  # type: ignore[misc]
        gt.T_world_tag,
        T_est_true,
    )
    out["gauge_tag"] = g
    return out


def evaluate(
    est: Estimate, gt: GroundTruth, align: str = "auto", step_m: float = 1.0
) -> Evaluation:
    """All metrics of one estimate against the ground truth (docs/design.md, "Evaluation").

    A ground truth that shares no stamp with the estimate is an error: there is nothing to
    compare and an empty table would hide it.
    """
    if align not in ALIGNMENTS:
        raise ResultError(f"alignment '{align}' is not one of {', '.join(ALIGNMENTS)}")
    where = est.path or est.method
    i_est, i_true = associate(est.stamps, gt.stamps)
    if len(i_est) == 0:
        span = lambda s: f"{s.min():.3f}-{s.max():.3f} s" if len(s) else "empty"  # noqa: E731
        raise ResultError(
            f"{where}: no pose within 1 ms of a ground-truth stamp (estimate {span(est.stamps)}, "
            f"truth {span(gt.stamps)} in {gt.root}); is this the right sequence?"
        )
    T_est_all = np.asarray(est.T_world_robot).reshape(-1, 4, 4)
    Te, Tt = T_est_all[i_est], gt.T_world_robot[i_true]
    stamps = est.stamps[i_est]
    est_tags = {t: e.T_world_tag for t, e in est.tags.items()}

    mode = ("none" if est.anchored else "se3") if align == "auto" else align
    T_align: np.ndarray | None
    if mode == "none":
        T_align, alignment = np.eye(4), "none"
    else:
        T_align = align_tag_maps(est_tags, gt.T_world_tag, gt.tag_size) if gt.T_world_tag else None
        alignment = "se3_tag_corners"
        if T_align is None:
            if len(i_est) < 3:
                raise ResultError(
                    f"{where}: {len(i_est)} pose(s) shared with the truth, too few to align"
                )
            T_align, alignment = align_trajectories(Te, Tt), "se3_trajectory"

    metrics: dict[str, Any] = {"method": est.method, "alignment": alignment}
    if gt.T_world_tag:
        metrics["tag_map"] = tag_map_error(est_tags, gt.T_world_tag, T_align)
        metrics["tag_nees"] = tag_nees(est, gt)
    Te_al = apply_alignment(T_align, Te)
    metrics["ate"] = ate_from_associated(stamps, Te_al, Tt)
    metrics["ate"]["alignment"] = alignment
    metrics["ate"]["coverage"] = float(len(np.unique(i_true)) / len(gt.stamps))
    metrics["rpe"] = rpe(stamps, Te, Tt)
    metrics["final_position"] = final_position_error(Te_al, Tt)

    stops = gt.stops if gt.stops else checkpoints_every(gt.stamps, gt.T_world_robot, step_m)
    drift = paper_drift(stamps, Te_al, gt.stamps, gt.T_world_robot, stops)
    drift["checkpoints"] = "stops" if gt.stops else f"every {step_m:g} m"
    series = drift.pop("series")
    assert isinstance(series, dict)  # paper_drift's checkpoints: stamps, est and true positions
    metrics["drift"] = drift

    d_true = distance_along(gt.T_world_robot[:, :3, 3])
    p_est, p_true = Te_al[:, :3, 3], Tt[:, :3, 3]
    track = Track(
        T_true_est=T_align,
        alignment=alignment,
        stamps=stamps,
        p_est=p_est,
        p_true=p_true,
        distance_m=d_true[i_true],
        position_error_m=np.linalg.norm(p_est - p_true, axis=1),
        checkpoint_stamps=np.asarray(series["stamps"], float),
        checkpoint_est=np.asarray(series["est"], float).reshape(-1, 3),
        checkpoint_true=np.asarray(series["true"], float).reshape(-1, 3),
        checkpoint_distance_m=np.interp(series["stamps"], gt.stamps, d_true)
        if series["stamps"]
        else np.zeros(0),
        step_residual_m=np.asarray(drift.get("step_residual_m", []), float),
        cumulative_error_m=np.asarray(drift.get("cumulative_error_m", []), float),
        T_world_tag={t: T_align @ T for t, T in est_tags.items()},
        tag_cov_xyz={
            t: c for t, e in est.tags.items() if (c := _tag_cov_xyz(e, T_align)) is not None
        },
    )
    return Evaluation(est.method, metrics, track)


def evaluate_result(
    result: Path, groundtruth: Path | None = None, align: str = "auto", plots: bool = True
) -> Evaluation:
    """``tagslam evaluate``: evaluate a result folder and write evaluation.json and the plots
    into it."""
    est = load_result(result)
    gt = groundtruth_for(est, groundtruth)
    ev = evaluate(est, gt, align)
    check_output_dir(Path(result), marker="tags.yaml")
    with staging_folder(Path(result)) as stage:
        write_evaluation(stage, ev, gt, plots)
    return ev


COMPARE_MARKER = "compare.json"


def compare_results(
    results: list[Path],
    groundtruth: Path | None = None,
    out: Path | None = None,
    align: str = "auto",
) -> tuple[list[Evaluation], str, Path]:
    """``tagslam compare``: several results of one sequence in one table and one set of plots.

    Writes ``compare.md``, ``compare.json`` and the overlaid plots into ``out`` (default
    ``<first result's folder>/../<sequence>-compare``). Returns (evaluations, markdown, out).
    """
    if len(results) < 2:
        raise ResultError("compare needs at least two result folders")
    if len({Path(r).resolve() for r in results}) != len(results):
        raise ResultError("compare: the same result folder is given twice")
    ests = [load_result(r) for r in results]
    check_same_sequence(ests)
    gt = groundtruth_for(ests[0], groundtruth)
    names = unique_method_names(ests)
    evs = []
    for name, e in zip(names, ests):
        ev = evaluate(e, gt, align)
        ev.method = name
        ev.metrics["method"] = name
        evs.append(ev)
    seq = ests[0].sequence or gt.root.parent.name
    out = Path(out) if out is not None else Path(results[0]).resolve().parent / f"{seq}-compare"
    check_output_dir(out, marker=COMPARE_MARKER, what="a tagslam comparison")
    md = format_markdown(evs, title=f"{seq}: {', '.join(names)} (ground truth {gt.root})")
    doc = {
        "sequence": seq,
        "groundtruth": str(gt.root),
        "results": {n: str(e.path) for n, e in zip(names, ests)},
        "methods": [ev.metrics for ev in evs],
    }
    with staging_folder(out) as stage:
        write_json(stage / COMPARE_MARKER, doc)
        atomic_write_text(stage / "compare.md", md)
        write_plots(stage, gt, evs)
    return evs, md, out


def write_evaluation(
    out: Path, evaluation: Evaluation, gt: GroundTruth, plots: bool = True
) -> list[Path]:
    """``evaluation.json`` and (with ``plots``) the PNG plots, into the result folder ``out``."""
    out = Path(out)
    written = [out / EVALUATION_FILE]
    doc = {"groundtruth": str(gt.root), **evaluation.metrics}
    write_json(out / EVALUATION_FILE, doc)
    if plots:
        written += write_plots(out, gt, [evaluation])
    return written


def check_same_sequence(estimates: list[Estimate]) -> None:
    """Refuse to compare results of different sequences (by the stamps' fingerprint, or name)."""
    ref = estimates[0]
    for e in estimates[1:]:
        if ref.sequence_digest and e.sequence_digest and ref.sequence_digest != e.sequence_digest:
            raise ResultError(
                f"{e.path}: a result of another sequence ('{e.sequence}') "
                f"than {ref.path} ('{ref.sequence}')"
            )
        if (
            (not ref.sequence_digest or not e.sequence_digest)
            and ref.sequence
            and e.sequence
            and ref.sequence != e.sequence
        ):
            raise ResultError(
                f"{e.path}: a result of sequence '{e.sequence}', {ref.path} is of '{ref.sequence}'"
            )


def unique_method_names(estimates: list[Estimate]) -> list[str]:
    """Method names for a table: the backend name, with the folder name where two share one."""
    names = [e.method for e in estimates]
    return [
        f"{n} ({e.path.name})" if names.count(n) > 1 and e.path is not None else n
        for n, e in zip(names, estimates)
    ]


def format_markdown(evaluations: list[Evaluation], title: str = "") -> str:
    """One Markdown table row per method: the headline metrics."""

    def f(v: Any, scale: float = 1.0, digits: int = 2) -> str:
        return "-" if v is None else f"{float(v) * scale:.{digits}f}"

    lines = [f"## {title}", ""] if title else []
    lines += [
        "| method | tag map RMSE (cm) | tag rot RMSE (deg) "
        "| ATE RMSE (cm) | ATE median (cm) | ATE max (cm) "
        "| RPE 1 m (cm) | RPE 1 m (deg) | drift (cm/m) "
        "| final error (% of distance) | poses | alignment |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ev in evaluations:
        m = ev.metrics
        tm, a, r, d, fp = m.get("tag_map", {}), m["ate"], m["rpe"], m["drift"], m["final_position"]
        lines.append(
            f"| {ev.method} | {f(tm.get('position_rmse_m'), 100)} "
            f"| {f(tm.get('rotation_rmse_deg'))} "
            f"| {f(a['rmse_m'], 100)} | {f(a['median_m'], 100)} | {f(a['max_m'], 100)} "
            f"| {f(r['per_m']['trans_rmse_m'], 100)} | {f(r['per_m']['rot_rmse_deg'])} "
            f"| {f(d['cm_per_m'])} "
            f"| {f(fp['percent_of_distance'])} | {a['poses']} | {m['alignment']} |"
        )
    return "\n".join(lines) + "\n"
