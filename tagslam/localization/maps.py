"""Tag maps as files: merging two maps of overlapping areas (``tagslam merge-maps``).

A map is the ``tags.yaml`` that ``tagslam optimize`` writes
(:func:`tagslam.io.formats.read_tags_yaml`); each map has its own frame (its first tag, or
known tags). :func:`merge_maps` brings the second map into the first's frame by the rigid
transform that best fits the corners of the tags both hold (Umeyama, no scale; one shared tag
already fixes it), then:

* a shared tag whose corners still disagree by more than ``max_residual_m`` (RMS) after the fit
  was moved between the two mapping runs, or is one id on two tags: it is left out of the fit
  (the fit is redone without it), keeps the first map's pose and is reported;
* the other shared tags are fused: with both covariances, the information-weighted mean in the
  first map's tangent (a covariance in the right tangent is unchanged by moving the whole map,
  so the second map's applies as it is); without, the geodesic midpoint;
* the second map's other tags are moved into the first's frame with their covariances (the
  uncertainty of the fit itself is not added: with several shared tags it is small next to a
  tag's, with one it is not, and the report says how many there were).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import ResultError
from tagslam.core.geometry import T_to_pos_quat, interpolate_pose, local, retract
from tagslam.core.records import TagEstimate
from tagslam.eval.metrics import align_points, tag_corner_points
from tagslam.io.formats import (
    check_output_dir,
    read_tags_yaml,
    staging_folder,
    write_json,
    write_tags_yaml,
)
from tagslam.io.results import read_report

log = logging.getLogger(__name__)

MERGE_FILE = "merge.json"

MAX_RESIDUAL_M = 0.05


@dataclass
class Merge:
    """What :func:`merge_maps` returns: the merged tags and what was done."""

    tags: dict[int, TagEstimate]
    T_first_second: np.ndarray
    shared: list[int]
    residual_m: dict[int, float]  # corner RMS of each shared tag after the fit
    conflicting: list[int] = field(default_factory=list)
    added: list[int] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        p, q = T_to_pos_quat(self.T_first_second)
        used = [t for t in self.shared if t not in self.conflicting]
        rms = float(np.sqrt(np.mean([self.residual_m[t] ** 2 for t in used]))) if used else None
        return {
            "T_first_second": {"position": p.round(9).tolist(), "orientation": q.round(9).tolist()},
            "shared_tags": self.shared,
            "fit_rms_m": rms,
            "residual_m": {str(t): round(r, 6) for t, r in sorted(self.residual_m.items())},
            "conflicting_tags": self.conflicting,
            "added_tags": self.added,
            "tags": len(self.tags),
        }


def _corners(tags: dict[int, TagEstimate], ids: list[int]) -> np.ndarray:
    return np.concatenate(
        [tag_corner_points(tags[i].T_world_tag, tags[i].size or 0.2) for i in ids]
    )


def _fit(
    first: dict[int, TagEstimate], second: dict[int, TagEstimate], ids: list[int]
) -> tuple[np.ndarray, dict[int, float]]:
    T = align_points(_corners(second, ids), _corners(first, ids))
    res = {}
    for i in set(first) & set(second):
        a = tag_corner_points(first[i].T_world_tag, first[i].size or 0.2)
        b = tag_corner_points(T @ second[i].T_world_tag, first[i].size or 0.2)
        res[i] = float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))
    return T, res


def _fuse(a: TagEstimate, b: TagEstimate) -> TagEstimate:
    """``a`` and ``b`` (already in ``a``'s frame) fused."""
    xi = local(a.T_world_tag, b.T_world_tag)
    obs = a.observations + b.observations
    if a.covariance is not None and b.covariance is not None:
        try:
            K = a.covariance @ np.linalg.inv(a.covariance + b.covariance)
        except np.linalg.LinAlgError:
            K = None
        if K is not None:
            C = (np.eye(6) - K) @ a.covariance
            return TagEstimate(
                a.tag_id,
                a.family or b.family,
                a.size or b.size,
                retract(a.T_world_tag, K @ xi),
                0.5 * (C + C.T),
                obs,
            )
    return TagEstimate(
        a.tag_id,
        a.family or b.family,
        a.size or b.size,
        interpolate_pose(a.T_world_tag, b.T_world_tag, 0.5),
        None,
        obs,
    )


def merge_maps(
    first: dict[int, TagEstimate],
    second: dict[int, TagEstimate],
    max_residual_m: float = MAX_RESIDUAL_M,
    names: tuple[str, str] = ("first map", "second map"),
) -> Merge:
    """``second`` merged into ``first``'s frame (see the module notes)."""
    shared = sorted(set(first) & set(second))
    if not shared:
        raise ResultError(
            f"{names[1]} shares no tag with {names[0]}: nothing to align the two maps on "
            f"(ids {format_ids(second)} against {format_ids(first)})"
        )
    for t in shared:
        a, b = first[t].size, second[t].size
        if a > 0 and b > 0 and abs(a - b) > 1e-6:
            raise ResultError(f"tag {t}: size {a} m in {names[0]} but {b} m in {names[1]}")
    used = list(shared)
    T, res = _fit(first, second, used)
    conflicting: list[int] = []
    while len(used) > 1:
        worst = max(used, key=lambda t: res[t])
        if res[worst] <= max_residual_m:
            break
        used.remove(worst)
        conflicting.append(worst)
        T, res = _fit(first, second, used)
    if (
        len(used) == 1 and res[used[0]] > max_residual_m
    ):  # cannot happen with one tag: it fits exactly
        conflicting.append(used[0])
    for t in conflicting:
        log.warning(
            "tag %d: %.3f m apart in the two maps after aligning them on the other shared tags "
            "(moved between the runs, or one id on two tags): %s's pose kept",
            t,
            res[t],
            names[0],
        )
    if len(used) < 3:
        log.warning("the maps share %d tag(s) that agree: the alignment rests on so few", len(used))
    tags = dict(first)
    added = []
    for t, e in second.items():
        moved = TagEstimate(t, e.family, e.size, T @ e.T_world_tag, e.covariance, e.observations)
        if t not in first:
            tags[t] = moved
            added.append(t)
        elif t not in conflicting:
            tags[t] = _fuse(first[t], moved)
    return Merge(tags, T, shared, res, sorted(conflicting), sorted(added))


def format_ids(tags: Any, n: int = 8) -> str:
    """Sorted ids, the first ``n`` and how many in all."""
    s = sorted(tags)
    return ", ".join(map(str, s[:n])) + (f", ... ({len(s)} in all)" if len(s) > n else "")


def _map_file(path: Path) -> Path:
    path = Path(path)
    return path / "tags.yaml" if path.is_dir() else path


def load_map(path: Path) -> dict[int, TagEstimate]:
    """The tags of a map file (a ``tags.yaml`` written by ``optimize``, or a folder holding
    one); a malformed entry is an error naming the file and the tag."""
    path = _map_file(path)
    if not path.is_file():
        raise ResultError(
            f"{path}: map file not found (give the tags.yaml that tagslam optimize wrote)"
        )
    tags = read_tags_yaml(path)
    if not tags:
        raise ResultError(f"{path}: the map has no tags")
    for t in tags.values():
        if t.covariance is not None and not np.all(np.isfinite(t.covariance)):
            raise ResultError(f"{path}: tag {t.tag_id}: covariance is not finite")
    return tags


def map_frame_of(path: Path) -> str:
    """The map frame of the result a map file belongs to (its ``report.json``, or the
    ``merge.json`` of a merged map: the first map's), else first_tag."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    try:
        report = read_report(folder, required=False)
    except ResultError:
        report = {}
    if report:
        return str(report.get("map_frame") or "first_tag")
    try:
        merge = json.loads((folder / MERGE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "first_tag"
    return str(merge.get("map_frame") or "first_tag") if isinstance(merge, dict) else "first_tag"


def merge_map_files(
    paths: list[Path], out: Path, max_residual_m: float = MAX_RESIDUAL_M
) -> tuple[dict[int, TagEstimate], list[dict[str, Any]]]:
    """Merge the maps at ``paths`` (``tags.yaml`` files or result folders) one after another into
    the first's frame, and write ``out/tags.yaml`` and ``out/merge.json``."""
    if len(paths) < 2:
        raise ResultError("merge-maps needs at least two maps")
    files = [_map_file(p) for p in paths]
    maps = [load_map(f) for f in files]
    check_output_dir(out, marker=MERGE_FILE, what="a merged map")
    tags = maps[0]
    steps: list[dict[str, Any]] = []
    for f, second in zip(files[1:], maps[1:]):
        m = merge_maps(
            tags,
            second,
            max_residual_m,
            names=(str(files[0]) if not steps else "the merged map", str(f)),
        )
        tags = m.tags
        steps.append({"map": str(f), **m.report()})
    with staging_folder(out) as stage:
        write_tags_yaml(stage / "tags.yaml", tags.values())
        write_json(
            stage / MERGE_FILE,
            {"first": str(files[0]), "map_frame": map_frame_of(files[0]), "steps": steps},
        )
    return tags, steps
