"""Finished results in the viewer: :func:`log_result` logs one (a
:class:`~tagslam.core.records.Result` or a result folder) into a stream; :func:`view_results`
is ``tagslam view``: a result's own recording opened as it is, or several results (their
recordings re-rooted, or re-logged from their files) put into one recording side by side.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from tagslam.core.camera import CameraModel
from tagslam.core.errors import ResultError, TagslamError
from tagslam.core.records import Result, Sequence, TagEstimate
from tagslam.io.formats import read_tags_yaml, read_tum
from tagslam.io.results import read_report
from tagslam.io.sequence import read_sequence
from tagslam.viz.draw import (
    FINAL,
    ONLINE,
    UNIX_STAMPS_FROM,
    default_blueprint,
    entity_path,
    log_static,
    tag_box,
    transform,
    uncertainty_colour,
)
from tagslam.viz.recording import (
    RECORDING_FILE,
    check_reachable,
    check_recording_path,
    close_recording,
    recording_from_script_args,
    spawn_viewer_on,
)

log = logging.getLogger(__name__)


# --- a finished result -----------------------------------------------------------------------


@dataclass
class _Finished:
    """What :func:`log_result` draws, from a Result or a result folder."""

    name: str
    tags: dict[int, TagEstimate]
    frames: list[int]
    stamps: np.ndarray
    T_world_robot: dict[int, np.ndarray]
    T_world_robot_online: dict[int, np.ndarray]
    cameras: list[CameraModel] = field(default_factory=list)


def _from_result(result: Result) -> _Finished:
    frames = [f.index for f in result.sequence.frames]
    return _Finished(
        name=result.method or result.config.backend.name,
        tags=result.estimates.tags,
        frames=frames,
        stamps=np.array([f.stamp for f in result.sequence.frames]),
        T_world_robot=result.estimates.T_world_robot,
        T_world_robot_online=result.T_world_robot_online,
        cameras=list(result.sequence.cameras),
    )


def _by_frame(
    frames: list[int], stamps: np.ndarray, s: np.ndarray, poses: np.ndarray
) -> dict[int, np.ndarray]:
    """Poses stamped ``s`` (n, and n x 4 x 4) by the frame whose stamp is nearest (``frames``
    and their ``stamps``, sorted)."""
    if len(s) == 0 or len(stamps) == 0:
        return {}
    i = np.clip(np.searchsorted(stamps, s), 0, len(stamps) - 1)
    j = np.clip(i - 1, 0, len(stamps) - 1)
    nearest = np.where(np.abs(stamps[j] - s) < np.abs(stamps[i] - s), j, i)
    return {frames[k]: poses[n] for n, k in enumerate(nearest)}


def _from_dir(folder: Path) -> _Finished:
    report = read_report(folder)
    tags = read_tags_yaml(folder / "tags.yaml")
    st, T = read_tum(folder / "trajectory.tum", ResultError)
    online = folder / "trajectory_online.tum"
    st_o, T_o = (
        read_tum(online, ResultError) if online.is_file() else (np.zeros(0), np.zeros((0, 4, 4)))
    )
    seq = _sequence_of(report)
    if seq is not None:
        frames = [f.index for f in seq.frames]
        stamps = np.array([f.stamp for f in seq.frames])
        cameras = list(seq.cameras)
    else:  # the stamps of the trajectories are all there is
        stamps = np.unique(np.concatenate([st, st_o]))
        frames = list(range(len(stamps)))
        cameras = []
    return _Finished(
        name=str(report.get("backend") or folder.name),
        tags=tags,
        frames=frames,
        stamps=stamps,
        T_world_robot=_by_frame(frames, stamps, st, T),
        T_world_robot_online=_by_frame(frames, stamps, st_o, T_o),
        cameras=cameras,
    )


def _sequence_of(report: dict[str, Any]) -> Sequence | None:
    """The result's sequence when it is a tagslam sequence folder that is still there (for
    the frame indices and the cameras); None otherwise."""
    p = report.get("sequence_path")
    if not p or not (Path(p) / "sequence.yaml").is_file():
        return None
    try:
        return read_sequence(Path(p))
    except TagslamError as exc:
        log.info("%s: not using its sequence (%s)", p, exc)
        return None


def log_result(
    rec: rr.RecordingStream, result: Result | Path, root: str = "", send_blueprint: bool = True
) -> None:
    """Log a finished result (a :class:`~tagslam.core.records.Result` or a result folder) under
    ``root``: the tags (static, coloured by their covariance), ``world/robot`` at every frame of
    the final trajectory, ``world/trajectory/final`` and ``world/trajectory/online``."""
    r = _from_result(result) if not isinstance(result, (str, Path)) else _from_dir(Path(result))
    root = root.strip("/")
    if send_blueprint:
        rec.send_blueprint(default_blueprint({root: [c.name for c in r.cameras]}))
    log_static(rec, root, r.cameras)
    for tid, e in sorted(r.tags.items()):
        box = tag_box(tid, e.size, uncertainty_colour(e.covariance))
        rec.log(
            entity_path(root, "world", "tags", str(tid)), transform(e.T_world_tag), box, static=True
        )
    _log_trajectories(rec, root, r)


def _log_trajectories(rec: rr.RecordingStream, root: str, r: _Finished) -> None:
    """``world/robot`` at every frame of the final trajectory (one column send), the final
    trajectory and the online one (static line strips)."""
    stamp = dict(zip(r.frames, r.stamps))
    frames = [f for f in r.frames if f in r.T_world_robot]
    if frames:
        T = np.array([r.T_world_robot[f] for f in frames])
        st = np.array([stamp[f] for f in frames])
        unix = len(r.stamps) > 0 and r.stamps[0] > UNIX_STAMPS_FROM
        rec.send_columns(
            entity_path(root, "world", "robot"),
            indexes=[
                rr.TimeColumn("frame", sequence=frames),
                rr.TimeColumn("time", timestamp=st) if unix else rr.TimeColumn("time", duration=st),
            ],
            columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]),
        )
        final = rr.LineStrips3D([T[:, :3, 3]], colors=[FINAL], radii=0.006)
        rec.log(entity_path(root, "world", "trajectory", "final"), final, static=True)
    online = [f for f in r.frames if f in r.T_world_robot_online]
    if online:
        P = np.array([r.T_world_robot_online[f][:3, 3] for f in online])
        rec.log(
            entity_path(root, "world", "trajectory", "online"),
            rr.LineStrips3D([P], colors=[ONLINE]),
            static=True,
        )


# --- tagslam view ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Input:
    path: Path
    folder: Path | None  # a result folder
    rrd: Path | None  # its recording (or the .rrd given)
    name: str


@dataclass(frozen=True)
class _Part:
    """One input as it goes into the new recording, under ``root``: its recording's chunks
    (re-rooted), or the result folder to re-log."""

    root: str
    source: list[Any] | Path
    cameras: list[str]


def _recording_in(folder: Path) -> Path | None:
    if (folder / RECORDING_FILE).is_file():
        return folder / RECORDING_FILE
    rrds = sorted(folder.glob("*.rrd"))
    return rrds[0] if len(rrds) == 1 else None


def _input(p: Path) -> _Input:
    if p.is_file() and p.suffix == ".rrd":
        return _Input(p, None, p, p.stem)
    report = read_report(p)  # a ResultError for a folder with no result
    return _Input(p, p, _recording_in(p), str(report.get("backend") or p.name))


def _roots(inputs: list[_Input]) -> list[str]:
    if len(inputs) == 1:
        return [""]
    names: list[str] = []
    for i in inputs:
        n = rr.escape_entity_path_part(i.name)
        if n in names:
            n = rr.escape_entity_path_part(f"{i.name}_{i.path.name}")
        while n in names:
            n += "_"
        names.append(n)
    return names


def _chunks_under(rrd: Path, root: str) -> tuple[list[Any], list[str]]:
    """The chunks of a recording with their entity paths under ``root``, and its cameras (the
    children of ``world/robot`` that hold a pinhole)."""
    from rerun.chunk import RrdReader

    chunks, cameras = [], set()
    try:
        for c in RrdReader(rrd).stream():
            p = c.entity_path
            if p.startswith("/__"):  # recording properties: the new recording has its own
                continue
            parts = p.strip("/").split("/")
            if (
                len(parts) == 3
                and parts[:2] == ["world", "robot"]
                and any(n.startswith("Pinhole:") for n in c.to_record_batch().schema.names)
            ):
                cameras.add(parts[2])
            chunks.append(c.with_entity_path(f"/{root}{p}") if root else c)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ResultError(
            f"{rrd}: not a readable rerun recording ({str(exc).splitlines()[0]})"
        ) from None
    return chunks, sorted(cameras)


def _part(inp: _Input, root: str, relog: bool) -> _Part:
    """``inp`` under ``root``: its recording re-rooted, or (``relog``, or no recording) its
    result folder to re-log, with the cameras of its sequence when that is still there."""
    if inp.rrd is not None and (not relog or inp.folder is None):
        chunks, cams = _chunks_under(inp.rrd, root)
        return _Part(root, chunks, cams)
    assert inp.folder is not None
    seq = _sequence_of(read_report(inp.folder))
    return _Part(root, inp.folder, [c.name for c in seq.cameras] if seq is not None else [])


def view_results(
    paths: list[Path],
    *,
    save: Path | None = None,
    connect: str | None = None,
    relog: bool = False,
) -> Path | None:
    """Open results in the viewer: one result's recording as it is; several results (or
    ``relog``, or a result without a recording) re-logged or re-rooted into one recording,
    each under its backend's name. With ``save``, write that recording there instead (returns
    the path); with ``connect``, send it to the viewer at that URL. Errors before any work:
    a path with no result, an unwritable ``save``, an unreachable ``connect``."""
    inputs = [_input(Path(p)) for p in paths]
    if save is not None:
        save = check_recording_path(Path(save))
    if connect is not None:
        check_reachable(connect)
    if len(inputs) == 1 and inputs[0].rrd is not None and not relog and connect is None:
        rrd = inputs[0].rrd
        if save is None:
            spawn_viewer_on(rrd)
            return None
        if rrd.resolve() != save.resolve():
            shutil.copyfile(rrd, save)
        return save
    parts = [_part(inp, root, relog) for inp, root in zip(inputs, _roots(inputs))]
    blueprint = default_blueprint({p.root: p.cameras for p in parts})
    args = argparse.Namespace(
        headless=False,
        connect=connect is not None,
        serve=False,
        url=connect,
        save=None if save is None else str(save),
        stdout=False,
    )
    rec = recording_from_script_args(args)
    rec.send_blueprint(blueprint)  # one blueprint, made active
    for p in parts:
        if isinstance(p.source, Path):
            log_result(rec, p.source, root=p.root, send_blueprint=False)
        else:
            rec.send_chunks(p.source)
    close_recording(rec)
    return save
