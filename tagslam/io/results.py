"""Result folders as files: the one reader of ``report.json`` (evaluation, the viewer and maps
use it).

The writer is :func:`tagslam.pipeline.results.write_result` (it needs the evaluation's files too).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import ResultError
from tagslam.core.geometry import T_from_pos_quat

REPORT_FILE = "report.json"


def read_report(folder: Path, *, required: bool = True) -> dict[str, Any]:
    """The ``report.json`` of a result folder.

    A folder without one is a :class:`ResultError` when ``required`` (saying how to make one),
    else ``{}``; a report that cannot be read or parsed is a ResultError naming the file.
    """
    folder = Path(folder)
    f = folder / REPORT_FILE
    if not f.is_file():
        if not required:
            return {}
        if not folder.is_dir():
            raise ResultError(f"{folder}: no such result folder")
        raise ResultError(
            f"{folder}: no tagslam result here (no {REPORT_FILE}); write one with tagslam optimize "
            f"--out {folder}"
        )
    try:
        report = json.loads(f.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ResultError(f"{f}: not UTF-8 text") from None
    except (OSError, ValueError) as exc:
        raise ResultError(f"{f}: unreadable ({exc})") from None
    if not isinstance(report, dict):
        raise ResultError(f"{f}: expected a JSON object")
    return report


def calibrated_extrinsics(report: dict[str, Any]) -> dict[str, np.ndarray]:
    """``T_robot_cam`` of each camera the run calibrated (``report.json`` ``cameras``), by name.

    The input's extrinsic of such a camera is only its starting point (or none): a comparison of
    a result takes these instead (``tests/test_tagslam_suite.py``)."""
    out = {}
    for name, c in (report.get("cameras") or {}).items():
        if c.get("calibrated"):
            pose = c["T_robot_cam"]
            out[name] = T_from_pos_quat(np.array(pose["position"]), np.array(pose["orientation"]))
    return out
