"""The rerun sink: the one module that imports rerun.

:class:`RerunSink` is handed an explicit :class:`rerun.RecordingStream` (no global recording)
and logs a run as it is built; :func:`log_result` logs a finished result (a
:class:`~tagslam.core.records.Result` or a result folder); :func:`view_results` opens or re-logs
result folders for ``tagslam view``. Streams are made by :func:`recording_from_script_args`
from rerun's standard script arguments (``rr.script_add_args``), the same choices as
``rr.script_setup`` without its global recording.

Entity paths (under ``<root>/`` when a root is given, e.g. ``chain/`` and ``isam2/`` side by
side in one recording):

* ``world`` -- the map frame, z up.
* ``world/tags/<id>`` -- ``T_world_tag`` (Transform3D) and a box of the tag's size in the tag
  frame, labelled with the id, coloured by the tag's position uncertainty (green <= 5 mm,
  yellow 2 cm, red >= 10 cm; grey: no covariance). Live, a tag is logged when it joins the map
  and again when it moved by more than ``tag_move_m`` / ``tag_turn_deg``; its colour comes from
  the covariances the backend already holds (the gate's cached marginals); the final one from
  the result's marginals.
* ``world/robot`` -- ``T_world_robot`` now (online) with axes; ``world/robot/<camera>`` --
  ``T_robot_cam`` and the pinhole; under it ``image`` (when the frame has one),
  ``detections`` (the detected corners and the tag quads through them, coloured: used,
  rejected with the reason in the label, pending), and ``reprojected`` (the map's tags projected
  with the robot pose now).
* ``world/trajectory/online/<k>`` -- the online poses so far, in pieces of
  ``trajectory_chunk`` points (so a frame logs O(1) points, not the whole track);
  ``world/trajectory/smoothed`` -- the backend's current estimate of every past pose, logged
  when a correction moved past poses by more than ``correction_m`` (a loop closure) or every
  ``refresh_every`` frames; ``world/trajectory/final`` -- the final trajectory.
* ``world/observations/{used,rejected,pending}`` -- this frame's observation edges, from the
  camera to where the observation puts the tag; rejected ones labelled ``<id>: <reason>``.
* ``metrics/{update_ms,tags,graph_error,correction_m}`` -- scalars; ``log`` -- a text line for
  every frame that rejected something or was not placed.

Timelines: ``frame`` (the frame index, a sequence) and ``time`` (the frame stamp: a timestamp
when the stamps are Unix times, else a duration from 0).
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tagslam.backends.base import FrameOutput, LiveEstimates
from tagslam.core.errors import ConfigError, ResultError, TagslamError, ViewerError
from tagslam.core.geometry import inv_T
from tagslam.core.records import (
    Detection,
    Estimates,
    FrameInfo,
    Observation,
    Result,
    Sequence,
    TagEstimate,
)
from tagslam.io.formats import probe_writable, read_tags_yaml, read_tum
from tagslam.io.results import read_report
from tagslam.io.sequence import read_sequence

log = logging.getLogger(__name__)

APPLICATION_ID = "tagslam"
RECORDING_FILE = "recording.rrd"  # a result's recording, found by `tagslam view <result>/`
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
UNIX_STAMPS_FROM = 1e8  # stamps above this (1973) are Unix times, below a duration from 0

# colours (RGB)
USED = (70, 200, 90)
REJECTED = (235, 60, 50)
PENDING = (245, 185, 40)
REPROJECTED = (80, 170, 255)
ONLINE = (255, 140, 30)
SMOOTHED = (90, 150, 255)
FINAL = (235, 235, 235)
NO_COVARIANCE = (160, 160, 175)
SIGMA_GOOD_M, SIGMA_BAD_M = 0.005, 0.10  # tag position sigma: green at or below, red at or above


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


# --- streams ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RerunTarget:
    """Where ``--rerun`` sends a run: ``spawn``, ``save`` (``path``) or ``connect`` (``url``).
    ``into_result`` names the recording inside the result folder when ``path`` is in it: the
    pipeline writes it there with the rest of the result, all or nothing."""

    mode: str
    path: Path | None = None
    url: str | None = None
    strict: bool = False
    into_result: str | None = None


def parse_rerun_option(
    values: list[str], out: Path | None = None, strict: bool = False
) -> RerunTarget:
    """``--rerun MODE [TARGET]`` checked: ``spawn``; ``save [PATH]`` (default
    ``<out>/recording.rrd``; a folder gets ``recording.rrd`` in it); ``connect [URL]`` (default
    :data:`DEFAULT_URL`). A save path that cannot be written is a ResultError now, before any
    work; a malformed option or URL a ConfigError."""
    mode, rest = values[0], values[1:]
    if len(rest) > 1 or (mode == "spawn" and rest):
        raise ConfigError(
            f"--rerun {' '.join(values)}: expected spawn, save [PATH] or connect [URL] (give the sequence before --rerun)"
        )
    if mode == "spawn":
        return RerunTarget("spawn", strict=strict)
    if mode == "connect":
        url = rest[0] if rest else DEFAULT_URL
        _url_host_port(url)
        return RerunTarget("connect", url=url, strict=strict)
    if mode == "save":
        if not rest and out is None:
            raise ConfigError("--rerun save: give a PATH (there is no --out folder to save into)")
        path = check_recording_path(Path(rest[0]) if rest else Path(out) / RECORDING_FILE)  # type: ignore[arg-type]
        into = None
        if out is not None and path.parent.resolve() == Path(out).resolve():
            into = path.name
        return RerunTarget("save", path=path, strict=strict, into_result=into)
    raise ConfigError(f"--rerun {mode}: unknown mode; use spawn, save [PATH] or connect [URL]")


def check_recording_path(path: Path) -> Path:
    """The .rrd file a recording may be written to (a folder: ``recording.rrd`` in it), or a
    ResultError saying why not; tried, not trusted to ``os.access``."""
    path = Path(path)
    if path.is_dir() or str(path).endswith(("/", os.sep)):
        path = path / RECORDING_FILE
    if path.suffix != ".rrd":
        raise ConfigError(f"{path}: a rerun recording is an .rrd file; name it <something>.rrd")
    probe_writable(
        path,
        lambda why: ResultError(
            f"{path}: cannot write the rerun recording here ({why}); choose another --rerun save path"
        ),
    )
    return path


def script_args(target: RerunTarget) -> argparse.Namespace:
    """The ``target`` as the namespace of rerun's standard script arguments (``rr.script_add_args``)."""
    return argparse.Namespace(
        headless=False,
        connect=target.mode == "connect",
        serve=False,
        url=target.url,
        save=None if target.mode != "save" or target.into_result else str(target.path),
        stdout=False,
    )


def recording_from_script_args(
    args: argparse.Namespace,
    application_id: str = APPLICATION_ID,
    recording_id: str | None = None,
    default_blueprint: rrb.Blueprint | None = None,
) -> rr.RecordingStream:
    """A new :class:`rerun.RecordingStream` (not the global one) with the sink that rerun's
    standard script arguments choose, in ``rr.script_setup``'s order: stdout, serve, connect,
    save, else spawn (unless headless). A viewer that cannot be reached (no listener at the URL,
    no display to spawn one on) is a :class:`~tagslam.core.errors.ViewerError`, found out now rather
    than after the run; a save path that cannot be written a ResultError."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4().hex)
    rec.set_log_time_enabled(False)  # wall-clock stamps would make two recordings of a run differ
    bp = {"default_blueprint": default_blueprint}
    try:
        if getattr(args, "stdout", False):
            rec.stdout(**bp)
        elif getattr(args, "serve", False):
            rr.serve_web_viewer(open_browser=True, connect_to=rec.serve_grpc(**bp))
        elif getattr(args, "connect", False):
            url = args.url or DEFAULT_URL
            check_reachable(url)
            rec.connect_grpc(url, **bp)
        elif getattr(args, "save", None):
            rec.save(check_recording_path(Path(args.save)), **bp)
        elif not getattr(args, "headless", False):
            check_display()
            rr.spawn(recording=rec, executable_path=viewer_executable(), **bp)
    except TagslamError:
        raise
    except (RuntimeError, ValueError, OSError) as exc:
        raise ViewerError(
            f"rerun: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    return rec


def open_recording(
    target: RerunTarget, recording_id: str | None = None
) -> rr.RecordingStream | None:
    """The stream ``--rerun`` asked for, or None (with one warning) when its viewer cannot be
    reached and ``target.strict`` is false; strict, that is a ViewerError. A save into the result
    folder (``target.into_result``) gets a stream with no sink yet: the pipeline attaches it."""
    try:
        if target.into_result:
            return _bare_stream(recording_id)
        if target.mode == "save" and target.path is not None:
            target.path.parent.mkdir(parents=True, exist_ok=True)  # checked writable before
        return recording_from_script_args(script_args(target), recording_id=recording_id)
    except ViewerError as exc:
        if target.strict:
            raise
        log.warning("%s; continuing without streaming (--rerun-strict stops instead)", exc)
        return None


def _bare_stream(recording_id: str | None = None) -> rr.RecordingStream:
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or uuid.uuid4().hex)
    rec.set_log_time_enabled(False)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Send what is buffered and close the sinks; a saved file is complete after this."""
    try:
        rec.flush(timeout_sec=10.0)
    except RuntimeError as exc:  # a viewer that went away: what is lost is lost
        log.warning("rerun: %s", str(exc).splitlines()[0])
    rec.disconnect()


def _url_host_port(url: str) -> tuple[str, int]:
    u = urllib.parse.urlsplit(url)
    if u.scheme not in ("rerun", "rerun+http", "rerun+https") or not u.hostname:
        raise ConfigError(f"{url}: not a rerun viewer URL; it looks like {DEFAULT_URL}")
    try:
        port = u.port
    except ValueError:
        raise ConfigError(f"{url}: the port is not a number; it looks like {DEFAULT_URL}") from None
    return u.hostname, port or (9876 if u.scheme == "rerun+http" else 443)


def check_reachable(url: str, timeout_s: float = 1.0) -> None:
    """A ViewerError unless something listens at the URL's host and port (rerun's own connect
    returns at once and retries in the background, so a wrong URL would go unnoticed)."""
    host, port = _url_host_port(url)
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise ViewerError(
            f"cannot reach a rerun viewer at {url} ({exc.strerror or exc}); start one with `rerun`"
        ) from None


def viewer_executable() -> str:
    """The native viewer: ``rerun`` on the PATH, else the one bundled with the SDK (``rerun_cli``),
    which is not on the PATH when tagslam runs from a virtualenv that is not activated."""
    found = shutil.which("rerun")
    if found:
        return found
    import rerun_cli

    bundled = Path(rerun_cli.__file__).parent / (
        "rerun.exe" if sys.platform == "win32" else "rerun"
    )
    if not bundled.is_file():
        raise ViewerError(
            "no rerun viewer executable (neither `rerun` on the PATH nor the SDK's rerun_cli)"
        )
    return str(bundled)


def check_display() -> None:
    """A ViewerError when the native viewer has no display to open on (Linux without X/Wayland)."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise ViewerError(
            "no display to open the rerun viewer on ($DISPLAY is not set); use --rerun save PATH or --rerun connect URL"
        )


# --- the blueprint ---------------------------------------------------------------------------


def _join(root: str, *parts: str) -> str:
    return "/".join([root, *parts] if root else parts)


def _camera_part(name: str) -> str:
    return rr.escape_entity_path_part(name or "camera")


def default_blueprint(cameras: dict[str, list[str]]) -> rrb.Blueprint:
    """3D view, camera view and time series, per root (``cameras``: root -> camera names; ""
    is no root). Several roots: their 3D views side by side over their cameras and series."""
    views3d, below = [], []
    for root, cams in cameras.items():
        title = root or "tagslam"
        views3d.append(rrb.Spatial3DView(origin=_join(root, "world"), name=f"{title}: 3D"))
        for c in cams:
            origin = _join(root, "world", "robot", _camera_part(c))
            below.append(rrb.Spatial2DView(origin=origin, name=f"{title}: {c or 'camera'}"))
        m = _join(root, "metrics")
        below.append(
            rrb.Tabs(
                rrb.TimeSeriesView(origin=f"{m}/update_ms", name=f"{title}: update ms"),
                rrb.TimeSeriesView(origin=f"{m}/tags", name=f"{title}: tags"),
                rrb.TimeSeriesView(origin=f"{m}/graph_error", name=f"{title}: graph error"),
                rrb.TimeSeriesView(origin=f"{m}/correction_m", name=f"{title}: correction m"),
                rrb.TextLogView(origin=_join(root, "log"), name=f"{title}: log"),
            )
        )
    if len(views3d) == 1:
        layout = rrb.Horizontal(views3d[0], rrb.Vertical(*below), column_shares=[3, 2])
    else:
        layout = rrb.Vertical(rrb.Horizontal(*views3d), rrb.Horizontal(*below), row_shares=[3, 2])
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="frame"), collapse_panels=False)


# --- what is drawn ---------------------------------------------------------------------------


def uncertainty_colour(covariance: np.ndarray | None) -> tuple[int, int, int]:
    """Green to yellow to red with the largest position sigma of a [rot; trans] covariance, on a
    log scale from ``SIGMA_GOOD_M`` to ``SIGMA_BAD_M``; grey without one."""
    if covariance is None:
        return NO_COVARIANCE
    C = np.asarray(covariance)[3:, 3:]  # [rot; trans]: the translation block
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (C + C.T)).max(), 0.0)))
    t = float(
        np.clip(
            np.log(max(sigma, 1e-12) / SIGMA_GOOD_M) / np.log(SIGMA_BAD_M / SIGMA_GOOD_M), 0.0, 1.0
        )
    )
    green, yellow, red = np.array([50, 200, 80]), np.array([240, 200, 40]), np.array([230, 50, 40])
    c = green + (yellow - green) * (2 * t) if t < 0.5 else yellow + (red - yellow) * (2 * t - 1)
    return (int(c[0]), int(c[1]), int(c[2]))


def transform(T_parent_child: np.ndarray) -> rr.Transform3D:
    """A pose ``T_parent_child`` as rerun's Transform3D (child to parent, rerun's default)."""
    T = np.asarray(T_parent_child, dtype=np.float64)
    # the rotation matrix as it is: no quaternion ordering to convert, and 4x cheaper to build
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def _tag_archetypes(tag_id: int, size: float, colour: tuple[int, int, int]) -> rr.Boxes3D:
    half = 0.5 * size
    return rr.Boxes3D(half_sizes=[[half, half, 0.02 * size]], labels=[str(tag_id)], colors=[colour])


def tag_corners_m(size: float) -> np.ndarray:
    """4x3 corners of a tag in its frame, in the detections' order (TL, TR, BR, BL)."""
    s = 0.5 * size
    return np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])


def log_static(rec: rr.RecordingStream, root: str, cameras: Iterable[Any]) -> None:
    """What does not change: the world's axes (z up), the robot's axes, every camera's
    ``T_robot_cam`` and pinhole (OpenCV optical frame: x right, y down, z forward)."""
    rec.log(_join(root, "world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(_join(root, "world", "robot"), rr.TransformAxes3D(0.3), static=True)
    for c in cameras:
        pinhole = rr.Pinhole(
            image_from_camera=c.K,
            resolution=[c.width, c.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.25,
        )
        rec.log(
            _join(root, "world", "robot", _camera_part(c.name)),
            transform(c.T_robot_cam),
            pinhole,
            static=True,
        )


def _closed(quad: np.ndarray) -> np.ndarray:
    return np.vstack([quad, quad[:1]])


@functools.cache
def _clear() -> rr.Clear:
    """What an entity whose drawing is empty this frame is cleared with (its own data, not its
    children); made once, when first needed (building it imports pandas)."""
    return rr.Clear(recursive=False)


# --- the live sink ---------------------------------------------------------------------------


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
    """Logs a run into ``rec`` frame by frame (see the module notes for what goes where).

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
        self._corners: tuple[list[int], np.ndarray] | None = (
            None  # the map's corners (4n x 3), cached
        )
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
        return _join(self.root, *parts)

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
            self.rec.log(path, _clear())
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
                lambda: rr.LineStrips3D(
                    np.stack(strips), labels=labels, colors=[colours[kind]], radii=0.004
                ),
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
                box = _tag_archetypes(tid, self.seq.tags.size_of(tid), colour)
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
            base = self.path("world", "robot", _camera_part(c.name))
            if c.name == first and frame.image is not None and self.opts.images:
                self.rec.log(f"{base}/image", rr.EncodedImage(path=frame.image))
            dets = [d for d in detections if (d.camera or first) == c.name]
            quads, labels, colours = [], [], []
            for d in dets:
                why = why_of.get((d.tag_id, c.name), "not_used")
                colour = USED if not why else (PENDING if why == "new_tag_pending" else REJECTED)
                quads.append(_closed(d.corners_px))
                labels.append(
                    str(d.tag_id) if not why or why == "new_tag_pending" else f"{d.tag_id}: {why}"
                )
                colours.append(colour)
            self._log_or_clear(  # the quads and their corners: one entity, one log call
                f"{base}/detections",
                lambda: [
                    rr.LineStrips2D(np.stack(quads), labels=labels, colors=colours, radii=1.0),
                    rr.Points2D(
                        np.vstack([d.corners_px for d in dets]),
                        colors=np.repeat(colours, 4, axis=0),
                        radii=2.5,
                    ),
                ],
                bool(quads),
            )
            strips, ids = (
                self._reprojected(c, T) if self.opts.reprojection and T is not None else ([], [])
            )
            self._log_or_clear(
                f"{base}/reprojected",
                lambda: rr.LineStrips2D(
                    np.stack(strips), labels=list(map(str, ids)), colors=[REPROJECTED], radii=1.0
                ),
                bool(strips),
            )

    def _reprojected(
        self, cam: Any, T_world_robot: np.ndarray
    ) -> tuple[list[np.ndarray], list[int]]:
        """The map's tags as the camera would see them from ``T_world_robot`` (distorted px)."""
        if not self._tags:
            return [], []
        if self._corners is None:
            ids = sorted(self._tags)
            self._corners = ids, np.concatenate([self._tags[t].corners_world for t in ids])
        ids, pts = self._corners  # (4n, 3) in the world
        T_cam_world = inv_T(T_world_robot @ cam.T_robot_cam)
        p_cam = pts @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        front = (p_cam[:, 2] > 1e-3).reshape(-1, 4).all(axis=1)
        if not front.any():
            return [], []
        keep = np.repeat(front, 4)
        uv, ok = cam.project(p_cam[keep])
        # far off the axis a polynomial distortion folds back into the image: judge by the pinhole
        uv_pin = cam.project_pinhole(p_cam[keep])
        near = (
            np.abs(uv_pin - [0.5 * cam.width, 0.5 * cam.height]) <= [cam.width, cam.height]
        ).all(axis=1)
        inside = cam.in_image(uv).reshape(-1, 4).any(axis=1) & (np.asarray(ok) & near).reshape(
            -1, 4
        ).all(axis=1)
        kept_ids = [t for t, f in zip(ids, front) if f]
        quads = uv.reshape(-1, 4, 2)
        return [_closed(q) for q, i in zip(quads, inside) if i], [
            t for t, i in zip(kept_ids, inside) if i
        ]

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
            self.rec.log(self.path("world", "tags", str(tid)), _clear())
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
    cameras: list[Any] = field(default_factory=list)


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

    def by_frame(s: np.ndarray, poses: np.ndarray) -> dict[int, np.ndarray]:
        if len(s) == 0 or len(stamps) == 0:
            return {}
        i = np.clip(np.searchsorted(stamps, s), 0, len(stamps) - 1)
        j = np.clip(i - 1, 0, len(stamps) - 1)
        nearest = np.where(np.abs(stamps[j] - s) < np.abs(stamps[i] - s), j, i)
        return {frames[k]: poses[n] for n, k in enumerate(nearest)}

    return _Finished(
        name=str(report.get("backend") or folder.name),
        tags=tags,
        frames=frames,
        stamps=stamps,
        T_world_robot=by_frame(st, T),
        T_world_robot_online=by_frame(st_o, T_o),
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
        box = _tag_archetypes(tid, e.size, uncertainty_colour(e.covariance))
        rec.log(_join(root, "world", "tags", str(tid)), transform(e.T_world_tag), box, static=True)
    stamp = dict(zip(r.frames, r.stamps))
    frames = [f for f in r.frames if f in r.T_world_robot]
    if frames:
        T = np.array([r.T_world_robot[f] for f in frames])
        st = np.array([stamp[f] for f in frames])
        unix = len(r.stamps) > 0 and r.stamps[0] > UNIX_STAMPS_FROM
        rec.send_columns(
            _join(root, "world", "robot"),
            indexes=[
                rr.TimeColumn("frame", sequence=frames),
                rr.TimeColumn("time", timestamp=st) if unix else rr.TimeColumn("time", duration=st),
            ],
            columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]),
        )
        final = rr.LineStrips3D([T[:, :3, 3]], colors=[FINAL], radii=0.006)
        rec.log(_join(root, "world", "trajectory", "final"), final, static=True)
    online = [f for f in r.frames if f in r.T_world_robot_online]
    if online:
        P = np.array([r.T_world_robot_online[f][:3, 3] for f in online])
        rec.log(
            _join(root, "world", "trajectory", "online"),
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
            if len(parts) == 3 and parts[:2] == ["world", "robot"]:
                if any(n.startswith("Pinhole:") for n in c.to_record_batch().schema.names):
                    cameras.add(parts[2])
            chunks.append(c.with_entity_path(f"/{root}{p}") if root else c)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ResultError(
            f"{rrd}: not a readable rerun recording ({str(exc).splitlines()[0]})"
        ) from None
    return chunks, sorted(cameras)


def spawn_viewer_on(rrd: Path) -> None:
    """Open ``rrd`` in the native viewer, detached."""
    check_display()
    subprocess.Popen([viewer_executable(), str(rrd)], start_new_session=True)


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
    roots = _roots(inputs)
    parts: list[tuple[_Input, str, list[Any] | None, list[str]]] = []
    for inp, root in zip(inputs, roots):
        if inp.rrd is not None and (not relog or inp.folder is None):
            chunks, cams = _chunks_under(inp.rrd, root)
            parts.append((inp, root, chunks, cams))
        else:
            assert inp.folder is not None
            seq = _sequence_of(read_report(inp.folder))
            parts.append(
                (inp, root, None, [c.name for c in seq.cameras] if seq is not None else [])
            )
    blueprint = default_blueprint({root: cams for _, root, _, cams in parts})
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
    for inp, root, chunks, _ in parts:
        if chunks is not None:
            rec.send_chunks(chunks)
        else:
            log_result(rec, inp.folder, root=root, send_blueprint=False)  # type: ignore[arg-type]
    close_recording(rec)
    return save
