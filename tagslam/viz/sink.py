"""The live rerun sink: a run logged frame by frame as the backend builds it.

What goes where is in :mod:`tagslam.viz.draw`. The backend's whole estimate (the smoothed
trajectory, every tag, the graph error) is asked for only on a refresh: every ``refresh_every``
frames, or sooner when a probed past pose moved by more than ``correction_m`` (a loop closure);
in between, a frame logs its own pose, edges and detections and the tags it moved.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from tagslam.backends.base import FrameOutput, LiveEstimates
from tagslam.core.camera import CameraModel
from tagslam.core.records import Detection, Estimates, FrameInfo, Observation, Sequence
from tagslam.viz.draw import (
    FINAL,
    NO_COVARIANCE,
    ONLINE,
    PENDING,
    REJECTED,
    SMOOTHED,
    UNIX_STAMPS_FROM,
    USED,
    camera_part,
    clear_entity,
    closed,
    default_blueprint,
    detection_drawing,
    edge_strips,
    entity_path,
    log_static,
    reprojected_quads,
    reprojected_strips,
    tag_box,
    tag_corners_m,
    transform,
    uncertainty_colour,
)


@dataclass(frozen=True)
class StreamOptions:
    """How much the live sink logs, and when it asks the backend for the whole estimate."""

    refresh_every: int = 100  # frames between two full refreshes (smoothed track, all tags, error)
    correction_m: float = 0.05  # a probed past pose moved this much: refresh now (a loop closure)
    probes: int = 8  # past frames checked for a correction ...
    probe_every: int = 5  # ... every this many frames
    min_refresh_gap: int = 10  # frames between two refreshes triggered by a correction
    tag_move_m: float = 0.005  # a tag is re-logged when it moved more than this ...
    tag_turn_deg: float = 0.5  # ... or turned more than this
    trajectory_chunk: int = 100  # points per piece of the online trajectory
    images: bool = True  # log the frames' images (when the sequence has image files)
    reprojection: bool = True  # project the map's tags into every camera


@dataclass
class _TagState:
    T_world_tag: np.ndarray
    colour: tuple[int, int, int]
    corners_world: np.ndarray  # 4x3, for the reprojection


@dataclass
class SinkStats:
    """What streaming cost: wall time in the sink, and the full refreshes it made."""

    frames: int = 0
    ms: float = 0.0
    refreshes: int = 0
    refresh_ms: float = 0.0
    corrections: int = 0  # refreshes a moved past pose triggered

    def as_dict(self) -> dict[str, Any]:
        n = max(self.frames, 1)
        return {
            "frames": self.frames,
            "ms_per_frame": self.ms / n,
            "refreshes": self.refreshes,
            "refresh_ms_total": self.refresh_ms,
            "corrections": self.corrections,
        }


class RerunSink:
    """Logs a run into ``rec`` frame by frame (what goes where: :mod:`tagslam.viz.draw`).

    ``root`` prefixes every entity path (two runs in one recording); ``seq`` gives the cameras,
    the stamps and the images; ``save_to`` is an .rrd file to stream into (attached before
    anything is logged). Call :meth:`log_frame` after every ``backend.add_frame`` and
    :meth:`log_final` with the estimates; a backend that answers
    :class:`~tagslam.backends.base.LiveEstimates` also gives the current tags and corrections.
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        seq: Sequence,
        *,
        root: str = "",
        options: StreamOptions | None = None,
        send_blueprint: bool = True,
        save_to: Path | None = None,
    ) -> None:
        self.rec = rec
        self.seq = seq
        self.root = root.strip("/")
        self.opts = options or StreamOptions()
        self.stats = SinkStats()
        self._unix = bool(seq.frames) and seq.frames[0].stamp > UNIX_STAMPS_FROM
        self._cams = {c.name: c for c in seq.cameras}
        self._tags: dict[int, _TagState] = {}
        self._colours: dict[int, tuple[int, int, int]] = {}  # by tag, from the covariances at hand
        self._corners: tuple[list[int], np.ndarray] | None = None  # map ids, corners (4n x 3)
        self._online: list[np.ndarray] = []  # the current piece of the online track
        self._piece = 0
        self._since_refresh = 0
        self._probe_pos: dict[int, np.ndarray] = {}  # frame -> position at the last refresh
        self._smoothed: dict[int, np.ndarray] = {}
        self._nonempty: set[str] = set()
        self._n_tags_logged = -1
        self._blueprint = default_blueprint({self.root: [c.name for c in seq.cameras]})
        if save_to is not None:  # before anything is logged
            rec.save(save_to)
        if send_blueprint:
            rec.send_blueprint(self._blueprint)
        self._log_static()

    def path(self, *parts: str) -> str:
        return entity_path(self.root, *parts)

    def _log_static(self) -> None:
        log_static(self.rec, self.root, self.seq.cameras)

    def set_time(self, frame: int, stamp: float) -> None:
        self.rec.set_time("frame", sequence=int(frame))
        if self._unix:
            self.rec.set_time("time", timestamp=float(stamp))
        else:
            self.rec.set_time("time", duration=float(stamp))

    def _log_or_clear(self, path: str, make: Callable[[], Any], nonempty: bool) -> None:
        """Log ``make()``, or clear the entity once when there is nothing (latest-at would keep
        the last frame's otherwise); archetypes are slow to build, so only what is logged is."""
        if nonempty:
            what = make()
            self.rec.log(path, *(what if isinstance(what, list) else [what]))
            self._nonempty.add(path)
        elif path in self._nonempty:
            self.rec.log(path, clear_entity())
            self._nonempty.discard(path)

    # --- one frame ---------------------------------------------------------------------------

    def log_frame(
        self,
        frame: FrameInfo,
        out: FrameOutput,
        detections: Iterable[Detection] = (),
        detection_rejected: dict[tuple[int, str], str] | None = None,
        backend: object | None = None,
    ) -> None:
        """Log one frame: ``out`` is what the backend said about it (pose, observations used
        and rejected), ``detections`` the frame's detections and ``detection_rejected`` why
        those that made no observation were dropped ((tag id, camera) -> reason)."""
        t0 = time.perf_counter()
        self.set_time(frame.index, frame.stamp)
        T = out.T_world_robot
        if T is not None:
            self.rec.log(self.path("world", "robot"), transform(T))
            self._append_online(T[:3, 3])
        self._log_edges(out, T)
        live = backend if isinstance(backend, LiveEstimates) else None
        if live is not None:
            ids = {o.tag_id for o in out.used} | set(out.new_tags)
            if out.new_tags:
                self._set_covariances(live.current_tag_covariances())
            self._log_tags(live.current_tags(ids))
        self._log_cameras(frame, out, list(detections), detection_rejected or {}, T)
        self.rec.log(self.path("metrics", "update_ms"), rr.Scalars(out.update_ms))
        if len(self._tags) != self._n_tags_logged:  # a step series: logged when it steps
            self._n_tags_logged = len(self._tags)
            self.rec.log(self.path("metrics", "tags"), rr.Scalars(len(self._tags)))
        self._log_text(frame, out, detection_rejected or {})
        if live is not None:
            self._maybe_refresh(live)
        self.stats.frames += 1
        self.stats.ms += (time.perf_counter() - t0) * 1e3

    def log_bodies(self, poses: dict[str, np.ndarray]) -> None:
        """The moving bodies' online poses of the frame (``bodies.online``): ``world/bodies/
        <name>``, the frame's time as :meth:`log_frame` set it."""
        for name, T in poses.items():
            self.rec.log(self.path("world", "bodies", name), transform(T))

    def _append_online(self, p: np.ndarray) -> None:
        self._online.append(np.asarray(p, dtype=np.float64))
        piece = self.path("world", "trajectory", "online", str(self._piece))
        self.rec.log(piece, rr.LineStrips3D([np.array(self._online)], colors=[ONLINE]))
        if len(self._online) >= self.opts.trajectory_chunk:  # the next piece starts where this ends
            self._online = [self._online[-1]]
            self._piece += 1

    def _log_edges(self, out: FrameOutput, T: np.ndarray | None) -> None:
        groups: dict[str, tuple[list[np.ndarray], list[str]]] = {
            "used": ([], []),
            "rejected": ([], []),
            "pending": ([], []),
        }
        if T is not None:
            items: list[tuple[Observation, str]] = [(o, "") for o in out.used] + list(out.rejected)
            for o, why in items:
                cam = self._cams.get(o.camera, self.seq.camera)
                start = (T @ cam.T_robot_cam)[:3, 3]
                end = (T @ o.T_robot_tag)[:3, 3]
                kind = (
                    "used" if not why else ("pending" if why == "new_tag_pending" else "rejected")
                )
                groups[kind][0].append(np.array([start, end]))
                groups[kind][1].append(
                    str(o.tag_id) if kind != "rejected" else f"{o.tag_id}: {why}"
                )
        colours = {"used": USED, "rejected": REJECTED, "pending": PENDING}
        for kind, (strips, labels) in groups.items():
            self._log_or_clear(
                self.path("world", "observations", kind),
                functools.partial(edge_strips, strips, labels, colours[kind]),
                bool(strips),
            )

    def _set_covariances(self, covs: dict[int, np.ndarray]) -> None:
        self._colours = {t: uncertainty_colour(C) for t, C in covs.items()}

    def _log_tags(self, tags: dict[int, np.ndarray], force: bool = False) -> None:
        cos_turn = np.cos(np.radians(self.opts.tag_turn_deg))
        for tid, T in tags.items():
            colour = self._colours.get(tid, NO_COVARIANCE)
            old = self._tags.get(tid)
            if old is not None and not force and old.colour == colour:
                moved = float(np.linalg.norm(T[:3, 3] - old.T_world_tag[:3, 3]))
                turned_cos = 0.5 * (float(np.trace(old.T_world_tag[:3, :3].T @ T[:3, :3])) - 1.0)
                if moved <= self.opts.tag_move_m and turned_cos >= cos_turn:
                    continue
            if old is None or force or old.colour != colour:
                box = tag_box(tid, self.seq.tags.size_of(tid), colour)
                self.rec.log(self.path("world", "tags", str(tid)), transform(T), box)
            else:  # only the pose changed: the box (in the tag frame) stays
                self.rec.log(self.path("world", "tags", str(tid)), transform(T))
            T = np.array(T, dtype=np.float64)
            corners = tag_corners_m(self.seq.tags.size_of(tid)) @ T[:3, :3].T + T[:3, 3]
            self._tags[tid] = _TagState(T, colour, corners)
            self._corners = None

    def _log_cameras(
        self,
        frame: FrameInfo,
        out: FrameOutput,
        detections: list[Detection],
        det_rejected: dict[tuple[int, str], str],
        T: np.ndarray | None,
    ) -> None:
        first = self.seq.camera.name
        why_of: dict[tuple[int, str], str] = {(o.tag_id, o.camera): "" for o in out.used}
        why_of.update({(o.tag_id, o.camera): w for o, w in out.rejected})
        why_of.update(det_rejected)
        for c in self.seq.cameras:
            base = self.path("world", "robot", camera_part(c.name))
            if c.name == first and frame.image is not None and self.opts.images:
                self.rec.log(f"{base}/image", rr.EncodedImage(path=frame.image))
            dets = [d for d in detections if (d.camera or first) == c.name]
            quads, labels, colours = [], [], []
            for d in dets:
                why = why_of.get((d.tag_id, c.name), "not_used")
                colour = USED if not why else (PENDING if why == "new_tag_pending" else REJECTED)
                quads.append(closed(d.corners_px))
                labels.append(
                    str(d.tag_id) if not why or why == "new_tag_pending" else f"{d.tag_id}: {why}"
                )
                colours.append(colour)
            self._log_or_clear(  # the quads and their corners: one entity, one log call
                f"{base}/detections",
                functools.partial(detection_drawing, quads, labels, colours, dets),
                bool(quads),
            )
            strips, ids = (
                self._reprojected(c, T) if self.opts.reprojection and T is not None else ([], [])
            )
            self._log_or_clear(
                f"{base}/reprojected",
                functools.partial(reprojected_strips, strips, ids),
                bool(strips),
            )

    def _reprojected(
        self, cam: CameraModel, T_world_robot: np.ndarray
    ) -> tuple[list[np.ndarray], list[int]]:
        """The map's tags as the camera would see them from ``T_world_robot`` (distorted px)."""
        if not self._tags:
            return [], []
        if self._corners is None:
            ids = sorted(self._tags)
            self._corners = ids, np.concatenate([self._tags[t].corners_world for t in ids])
        ids, pts = self._corners  # (4n, 3) in the world
        return reprojected_quads(cam, T_world_robot, ids, pts)

    def _log_text(
        self, frame: FrameInfo, out: FrameOutput, det_rejected: dict[tuple[int, str], str]
    ) -> None:
        bad = [(o.tag_id, w) for o, w in out.rejected if w != "new_tag_pending"]
        bad += [(t, w) for (t, _), w in det_rejected.items()]
        if not bad and out.status in ("ok", "odometry_only"):
            return
        text = f"frame {frame.index}: {out.status}"
        if bad:
            text += "; rejected " + ", ".join(f"tag {t} ({w})" for t, w in sorted(bad))
        self.rec.log(
            self.path("log"),
            rr.TextLog(text, level="WARN" if out.T_world_robot is None else "INFO"),
        )

    # --- corrections of the past ---------------------------------------------------------------

    def _maybe_refresh(self, live: LiveEstimates) -> None:
        self._since_refresh += 1
        due = self._since_refresh >= self.opts.refresh_every or not self._smoothed
        if (
            not due
            and self._probe_pos
            and self._since_refresh >= self.opts.min_refresh_gap
            and self._since_refresh % self.opts.probe_every == 0
        ):
            now = live.current_robot_poses(list(self._probe_pos))
            moved = max(
                float(np.linalg.norm(now[f][:3, 3] - p)) for f, p in self._probe_pos.items()
            )
            if moved > self.opts.correction_m:
                due = True
                self.stats.corrections += 1
        if due:
            self.refresh(live)

    def refresh(self, live: LiveEstimates) -> None:
        """Log the backend's current estimate of every past pose (``world/trajectory/smoothed``),
        how far the largest moved since the last refresh (``metrics/correction_m``), every tag
        and the graph error: O(frames + tags)."""
        t0 = time.perf_counter()
        traj = live.current_robot_poses()
        if not traj:
            return
        frames = sorted(traj)
        P = np.array([traj[f][:3, 3] for f in frames])
        self.rec.log(
            self.path("world", "trajectory", "smoothed"),
            rr.LineStrips3D([P], colors=[SMOOTHED], radii=0.006),
        )
        common = [i for i, f in enumerate(frames) if f in self._smoothed]
        if common:
            moved = max(float(np.linalg.norm(P[i] - self._smoothed[frames[i]])) for i in common)
            self.rec.log(self.path("metrics", "correction_m"), rr.Scalars(moved))
        self._smoothed = dict(zip(frames, P))
        pick = sorted(
            set(
                np.linspace(0, len(frames) - 1, min(self.opts.probes, len(frames)))
                .round()
                .astype(int)
                .tolist()
            )
        )
        self._probe_pos = {frames[i]: P[i] for i in pick}
        self._set_covariances(live.current_tag_covariances())
        self._log_tags(live.current_tags())
        err = live.current_graph_error()
        if err is not None:
            self.rec.log(self.path("metrics", "graph_error"), rr.Scalars(err))
        self._since_refresh = 0
        self.stats.refreshes += 1
        self.stats.refresh_ms += (time.perf_counter() - t0) * 1e3

    # --- the end -----------------------------------------------------------------------------

    def log_final(self, est: Estimates) -> None:
        """The final map and trajectory, at the time of the last frame logged: every tag with its
        final pose and covariance colour, ``world/trajectory/final``, the final graph error."""
        t0 = time.perf_counter()
        self._set_covariances(
            {t: e.covariance for t, e in est.tags.items() if e.covariance is not None}
        )
        self._log_tags({t: e.T_world_tag for t, e in est.tags.items()}, force=True)
        for tid in sorted(set(self._tags) - set(est.tags)):  # placed live, left out at the end
            self.rec.log(self.path("world", "tags", str(tid)), clear_entity())
            del self._tags[tid]
        frames = sorted(est.T_world_robot)
        if frames:
            P = np.array([est.T_world_robot[f][:3, 3] for f in frames])
            self.rec.log(
                self.path("world", "trajectory", "final"),
                rr.LineStrips3D([P], colors=[FINAL], radii=0.006),
            )
        if self._smoothed:
            self.rec.log(self.path("world", "trajectory", "smoothed"), rr.LineStrips3D([]))
        if est.graph_error is not None:
            self.rec.log(self.path("metrics", "graph_error"), rr.Scalars(est.graph_error))
        self.rec.log(self.path("metrics", "tags"), rr.Scalars(len(est.tags)))
        self.stats.ms += (time.perf_counter() - t0) * 1e3
