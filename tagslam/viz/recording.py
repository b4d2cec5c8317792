"""Rerun recording streams and the viewer they go to: ``--rerun`` parsed and checked, a stream
opened and closed, the native viewer found, checked for a display and spawned.

Streams are explicit :class:`rerun.RecordingStream` objects (never rerun's global recording),
made by :func:`recording_from_script_args` from rerun's standard script arguments
(``rr.script_add_args``): the same choices as ``rr.script_setup`` without its global recording.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import socket
import subprocess
import sys
import urllib.parse
import uuid
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from tagslam.core.errors import ConfigError, ResultError, TagslamError, ViewerError
from tagslam.io.formats import probe_writable

log = logging.getLogger(__name__)

APPLICATION_ID = "tagslam"
RECORDING_FILE = "recording.rrd"  # a result's recording, found by `tagslam view <result>/`
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"


# --- --rerun ---------------------------------------------------------------------------------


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
            f"--rerun {' '.join(values)}: expected spawn, save [PATH] or connect [URL] "
            "(give the sequence before --rerun)"
        )
    if mode == "spawn":
        return RerunTarget("spawn", strict=strict)
    if mode == "connect":
        url = rest[0] if rest else DEFAULT_URL
        _url_host_port(url)
        return RerunTarget("connect", url=url, strict=strict)
    if mode == "save":
        if rest:
            path = check_recording_path(Path(rest[0]))
        elif out is not None:
            path = check_recording_path(Path(out) / RECORDING_FILE)
        else:
            raise ConfigError("--rerun save: give a PATH (there is no --out folder to save into)")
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
            f"{path}: cannot write the rerun recording here ({why}); "
            "choose another --rerun save path"
        ),
    )
    return path


def script_args(target: RerunTarget) -> argparse.Namespace:
    """The ``target`` as the namespace of rerun's standard script arguments
    (``rr.script_add_args``)."""
    return argparse.Namespace(
        headless=False,
        connect=target.mode == "connect",
        serve=False,
        url=target.url,
        save=None if target.mode != "save" or target.into_result else str(target.path),
        stdout=False,
    )


# --- streams ---------------------------------------------------------------------------------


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
    bp = default_blueprint
    try:
        if getattr(args, "stdout", False):
            rec.stdout(default_blueprint=bp)
        elif getattr(args, "serve", False):
            rr.serve_web_viewer(open_browser=True, connect_to=rec.serve_grpc(default_blueprint=bp))
        elif getattr(args, "connect", False):
            url = args.url or DEFAULT_URL
            check_reachable(url)
            rec.connect_grpc(url, default_blueprint=bp)
        elif getattr(args, "save", None):
            rec.save(check_recording_path(Path(args.save)), default_blueprint=bp)
        elif not getattr(args, "headless", False):
            check_display()
            rr.spawn(recording=rec, executable_path=viewer_executable(), default_blueprint=bp)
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


# --- the viewer ------------------------------------------------------------------------------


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
            "no display to open the rerun viewer on ($DISPLAY is not set); "
            "use --rerun save PATH or --rerun connect URL"
        )


def spawn_viewer_on(rrd: Path) -> None:
    """Open ``rrd`` in the native viewer, detached."""
    check_display()
    subprocess.Popen([viewer_executable(), str(rrd)], start_new_session=True)
