"""A result's bodies in TagSLAM's own files: ``camera_poses.yaml``, ``poses.yaml``,
``bodies/<name>.tum`` and ``error_map.txt``, written by every result folder and read back by
``tagslam export``.

TagSLAM's words: a *body* is static (the lab, a board: one pose) or dynamic (the camera rig, a
wand: a pose per frame); tags sit on a body (``T_body_tag``), cameras on a body
(``T_body_cam``, TagSLAM's ``T_rig_cam``). A pose in TagSLAM's YAML is ``position`` (m) and
``rotation`` (angle-axis, rad) mappings of x, y, z.

* ``camera_poses.yaml`` (TagSLAM's ``writeCameraPoses``)::

      cam0:
        pose:
          position: {x: .., y: .., z: ..}     # T_body_cam translation, m
          rotation: {x: .., y: .., z: ..}     # T_body_cam angle-axis, rad
          R: [36 numbers, column by column]   # square-root information, [rot; trans]

  ``R`` is TagSLAM's: the upper Cholesky factor of the *inverse* covariance (``R^T R =
  Sigma^-1``, GTSAM's right tangent, rotation first), written column by column, as TagSLAM
  reads it back (its Eigen map is column-major), so that TagSLAM and
  :func:`tagslam.io.calibration.read_camera_poses` both get ``Sigma``. A camera whose extrinsic
  was not estimated (tagslam holds it fixed) gets ``R = 1e6 I`` (sigma 1e-6), what TagSLAM's own
  setups write for a known camera.
* ``poses.yaml`` (TagSLAM's ``writePoses``): ``bodies:``, a list of ``- name: {...}`` with
  ``type``, ``is_static``, ``default_tag_size``; a static body also its ``pose`` (``T_map_body``)
  and ``tags`` (``id``, ``size``, ``pose`` = ``T_body_tag``), each pose with its
  ``position_noise`` / ``rotation_noise`` sigmas (m, rad; the square roots of the marginal's
  diagonal, as TagSLAM 2 writes them) where there is a covariance. Pasted into a
  ``tagslam.yaml``'s ``bodies``, it is a map TagSLAM (and tagslam) start from;
  :func:`tagslam.io.tagslam_setup.read_bodies_yaml` reads it back.
* ``bodies/<name>.tum``: every dynamic body's ``T_map_body`` per frame (TUM rows, see
  :mod:`tagslam.io.formats`); the rig's is ``trajectory.tum`` again.
* ``error_map.txt`` (TagSLAM's ``writeErrorMap``): one factor a line, smallest error first,
  ``error stamp label``: error ``0.5 r^T Sigma^-1 r`` (GTSAM's factor error) as ``%8.3f``,
  stamp as ``sec.nsec``, the label as TagSLAM names factors (``proj:cam0-tag:3``,
  ``prior:tag:3``). ``factor_errors.csv`` holds the same rows with their columns apart.

The report's ``bodies`` entry (:func:`layout_index`) says which body is the rig, which bodies
are static and dynamic, and which body each camera is on (TagSLAM's ``rig_body``, which
``camera_poses.yaml`` does not say).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import ResultError, SequenceError
from tagslam.core.geometry import so3_log
from tagslam.core.records import FactorError
from tagslam.io.calibration import read_camera_poses
from tagslam.io.formats import read_tum
from tagslam.io.results import read_report
from tagslam.io.tagslam_setup import read_bodies_yaml

CAMERA_POSES_FILE = "camera_poses.yaml"
POSES_FILE = "poses.yaml"
ERROR_MAP_FILE = "error_map.txt"
FACTOR_ERRORS_FILE = "factor_errors.csv"
BODIES_DIR = "bodies"
FIXED_SIGMA = 1e-6  # what a fixed extrinsic or body pose is written with (m and rad)


@dataclass(frozen=True)
class BodyTag:
    """A tag on a body: ``T_body_tag`` and its 6x6 covariance ([rot; trans], tag frame) or None."""

    tag_id: int
    size: float
    T_body_tag: np.ndarray
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class StaticBody:
    """A static body: ``T_world_body`` (fixed: written with :data:`FIXED_SIGMA`, or the sigmas
    ``(position m, rotation rad)`` of its prior) and its tags."""

    name: str
    T_world_body: np.ndarray
    tags: tuple[BodyTag, ...] = ()
    default_tag_size: float = 0.0
    sigmas: tuple[float, float] = (FIXED_SIGMA, FIXED_SIGMA)
    kind: str = "simple"


@dataclass(frozen=True)
class DynamicBody:
    """A moving body: ``T_world_body`` (N, 4, 4) at ``stamps`` (N, s), and its tags."""

    name: str
    stamps: np.ndarray
    T_world_body: np.ndarray
    kind: str = "simple"
    tags: tuple[BodyTag, ...] = ()


@dataclass(frozen=True)
class CameraPose:
    """A camera on a body: ``T_body_cam`` and its 6x6 covariance, None when held fixed."""

    name: str
    body: str
    T_body_cam: np.ndarray
    covariance: np.ndarray | None = None


@dataclass
class BodyLayout:
    """Every body of a result: the rig (the dynamic body the cameras are on), the others."""

    rig: str
    static: list[StaticBody] = field(default_factory=list)
    dynamic: list[DynamicBody] = field(default_factory=list)
    cameras: list[CameraPose] = field(default_factory=list)


def layout_index(layout: BodyLayout) -> dict[str, Any]:
    """The report's ``bodies`` entry: names only (the poses are in the files)."""
    return {
        "rig": layout.rig,
        "static": [b.name for b in layout.static],
        "dynamic": [b.name for b in layout.dynamic],
        "cameras": {c.name: c.body for c in layout.cameras},
    }


# --- writing ------------------------------------------------------------------------------------


def _num(x: float, fmt: str = ".9f") -> str:
    v = float(x)
    return format(0.0 if v == 0.0 else v, fmt)  # no "-0.000000000"


def _xyz_lines(prefix: str, key: str, v: np.ndarray, fmt: str = ".9f") -> list[str]:
    return [f"{prefix}{key}:", *(f"{prefix}  {a}: {_num(x, fmt)}" for a, x in zip("xyz", v))]


def _pose_lines(prefix: str, T: np.ndarray) -> list[str]:
    return [
        *_xyz_lines(prefix, "position", np.asarray(T)[:3, 3]),
        *_xyz_lines(prefix, "rotation", so3_log(np.asarray(T)[:3, :3])),
    ]


def sqrt_information(covariance: np.ndarray | None) -> np.ndarray:
    """TagSLAM's ``R`` of a 6x6 covariance: upper triangular, ``R^T R = covariance^-1``; of None
    (held fixed) ``I / FIXED_SIGMA``."""
    if covariance is None:
        return np.eye(6) / FIXED_SIGMA
    info = np.linalg.inv(0.5 * (np.asarray(covariance) + np.asarray(covariance).T))
    return np.linalg.cholesky(0.5 * (info + info.T)).T  # L L^T = info, so R = L^T


def format_camera_poses(cameras: list[CameraPose]) -> str:
    lines: list[str] = []
    for c in cameras:
        R = sqrt_information(c.covariance)
        rows = [", ".join(_num(v, ".10g") for v in col) for col in R.T]  # column-major
        lines += [f"{c.name}:", "  pose:", *_pose_lines("    ", c.T_body_cam), "    R:"]
        lines += [
            f"      [ {rows[0]},",
            *(f"        {r}," for r in rows[1:5]),
            f"        {rows[5]} ]",
        ]
    return "\n".join(lines) + "\n"


def _sigmas(covariance: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    """(position, rotation) sigmas of a [rot; trans] covariance, or None."""
    if covariance is None:
        return None
    sig = np.sqrt(np.clip(np.diag(np.asarray(covariance)), 0.0, None))
    return sig[3:], sig[:3]


def _pose_with_noise(
    prefix: str, T: np.ndarray, sigmas: tuple[np.ndarray, np.ndarray] | None
) -> list[str]:
    lines = _pose_lines(prefix, T)
    if sigmas is not None:
        lines += _xyz_lines(prefix, "position_noise", sigmas[0], ".6g")
        lines += _xyz_lines(prefix, "rotation_noise", sigmas[1], ".6g")
    return lines


def format_poses_yaml(layout: BodyLayout) -> str:
    """TagSLAM's ``poses.yaml`` of a layout: the static bodies first, with their tags."""
    lines = ["bodies:"]
    for b in layout.static:
        lines += [
            f" - {b.name}:",
            f"     type: {b.kind}",
            "     is_static: true",
            f"     default_tag_size: {_num(b.default_tag_size, '.6g')}",
            "     pose:",
        ]
        sig = (np.full(3, b.sigmas[0]), np.full(3, b.sigmas[1]))
        lines += _pose_with_noise("       ", b.T_world_body, sig)
        lines.append("     tags:" if b.tags else "     tags: []")
        for t in sorted(b.tags, key=lambda t: t.tag_id):
            lines += [f"       - id: {t.tag_id}", f"         size: {_num(t.size, '.6g')}"]
            lines += [
                "         pose:",
                *_pose_with_noise("           ", t.T_body_tag, _sigmas(t.covariance)),
            ]
    for d in layout.dynamic:
        lines += [f" - {d.name}:", f"     type: {d.kind}", "     is_static: false"]
        if d.tags:  # a moving body's tags on it (the body graph's), as TagSLAM writes them
            lines.append("     tags:")
        for t in sorted(d.tags, key=lambda t: t.tag_id):
            lines += [f"       - id: {t.tag_id}", f"         size: {_num(t.size, '.6g')}"]
            lines += ["         pose:", *_pose_with_noise("           ", t.T_body_tag, None)]
    return "\n".join(lines) + "\n"


def _stamp_text(stamp: float) -> str:
    """TagSLAM's ``sec.nsec`` of a stamp in s."""
    ns = max(round(float(stamp) * 1e9), 0)
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def format_error_map(rows: list[FactorError]) -> str:
    return "".join(
        f"{r.error:8.3f} {_stamp_text(r.stamp)}  {r.label}\n"
        for r in sorted(rows, key=lambda r: r.error)
    )


FACTOR_ERROR_HEADER = [
    *("error", "stamp", "kind", "factor", "frame", "camera", "tag", "rms_px", "used")
]


def factor_error_rows(rows: list[FactorError]) -> list[list[Any]]:
    """``factor_errors.csv``'s rows (:data:`FACTOR_ERROR_HEADER`), largest error first."""
    return [
        [
            f"{r.error:.6g}",
            f"{r.stamp:.9f}",
            r.kind,
            r.label,
            "" if r.frame is None else r.frame,
            r.camera,
            "" if r.tag_id is None else r.tag_id,
            "" if r.rms_px is None or not math.isfinite(r.rms_px) else f"{r.rms_px:.4f}",
            "" if r.used is None else int(r.used),
        ]
        for r in sorted(rows, key=lambda r: -r.error)
    ]


def body_file(name: str) -> str:
    """``bodies/<name>.tum``; a name that is no plain file name is a ResultError."""
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ResultError(f"body name '{name}' cannot be a file name")
    return f"{BODIES_DIR}/{name}.tum"


def body_online_file(name: str) -> str:
    """``bodies/<name>_online.tum``: a moving body's online track (``bodies.online``)."""
    return body_file(name)[: -len(".tum")] + "_online.tum"


# --- reading back -------------------------------------------------------------------------------


def read_result_layout(folder: Path) -> BodyLayout:
    """The bodies of a result folder from its own files: the report's ``bodies`` entry,
    ``camera_poses.yaml``, ``poses.yaml`` and ``bodies/<name>.tum``. A folder written before
    these files existed, or with one of them missing or malformed, is a ResultError naming it."""
    folder = Path(folder)
    index = read_report(folder).get("bodies")
    if not isinstance(index, dict) or not isinstance(index.get("rig"), str):
        raise ResultError(
            f"{folder}: the result has no bodies (written before tagslam wrote TagSLAM's files); "
            "run tagslam optimize again"
        )
    try:
        poses = read_camera_poses(folder / CAMERA_POSES_FILE)
        bodies = read_bodies_yaml(folder / POSES_FILE)
    except SequenceError as exc:  # CalibrationError too
        raise ResultError(str(exc)) from None
    layout = BodyLayout(rig=index["rig"])
    for cam, body in (index.get("cameras") or {}).items():
        if cam not in poses:
            raise ResultError(f"{folder / CAMERA_POSES_FILE}: no camera '{cam}'")
        layout.cameras.append(CameraPose(cam, str(body), *poses[cam]))
    for name in index.get("static") or []:
        b = bodies.get(name)
        if b is None or b.pose is None:
            raise ResultError(f"{folder / POSES_FILE}: no static body '{name}' with a pose")
        tags = tuple(
            BodyTag(tid, float(size or 0.0), pose[0]) for tid, size, pose in b.tags if pose
        )
        layout.static.append(StaticBody(name, b.pose[0], tags, b.default_tag_size or 0.0))
    for name in index.get("dynamic") or []:
        st, T = read_tum(folder / body_file(name), ResultError)
        layout.dynamic.append(DynamicBody(name, st, T))
    return layout
