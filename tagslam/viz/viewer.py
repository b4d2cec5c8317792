"""The rerun viewer's public names in one place (the viz stage is the only one that imports
rerun). They live in:

* :mod:`tagslam.viz.recording` -- ``--rerun`` parsed and checked, streams opened and closed,
  the native viewer found and spawned;
* :mod:`tagslam.viz.draw` -- what is drawn where (entity paths, timelines), the blueprint,
  colours and archetypes;
* :mod:`tagslam.viz.sink` -- :class:`RerunSink`, which logs a run frame by frame as it is built;
* :mod:`tagslam.viz.view` -- finished results logged (:func:`log_result`) and ``tagslam view``
  (:func:`view_results`).
"""

from __future__ import annotations

from tagslam.viz.draw import default_blueprint
from tagslam.viz.recording import (
    APPLICATION_ID,
    DEFAULT_URL,
    RECORDING_FILE,
    RerunTarget,
    close_recording,
    open_recording,
    parse_rerun_option,
    recording_from_script_args,
    viewer_executable,
)
from tagslam.viz.sink import RerunSink, SinkStats, StreamOptions
from tagslam.viz.view import log_result, view_results

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_URL",
    "RECORDING_FILE",
    "RerunSink",
    "RerunTarget",
    "SinkStats",
    "StreamOptions",
    "close_recording",
    "default_blueprint",
    "log_result",
    "open_recording",
    "parse_rerun_option",
    "recording_from_script_args",
    "view_results",
    "viewer_executable",
]
