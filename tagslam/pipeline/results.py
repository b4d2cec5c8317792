"""The one writer of result folders, for optimize, localize and the laser baseline alike.

A result folder holds ``tags.yaml``, ``trajectory.tum``, ``trajectory_online.tum`` (not the
laser baseline's), ``report.json`` (read back by :func:`tagslam.io.results.read_report`) and
``config.resolved.yaml``, with the evaluation and plots when the sequence has ground truth;
and TagSLAM's files (:mod:`tagslam.io.bodies`): ``camera_poses.yaml``, ``poses.yaml``,
``bodies/<name>.tum`` (with ``bodies.online``, each moving body's ``bodies/<name>_online.tum``)
and, for optimize, ``error_map.txt`` and ``factor_errors.csv``.
It is written all at once.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from tagslam.core.records import Result
from tagslam.eval.evaluate import EVALUATION_FILE, write_evaluation
from tagslam.eval.plots import PLOT_FILES
from tagslam.io.bodies import (
    CAMERA_POSES_FILE,
    ERROR_MAP_FILE,
    FACTOR_ERROR_HEADER,
    FACTOR_ERRORS_FILE,
    POSES_FILE,
    body_file,
    body_online_file,
    factor_error_rows,
    format_camera_poses,
    format_error_map,
    format_poses_yaml,
    layout_index,
)
from tagslam.io.formats import (
    atomic_write_text,
    check_output_dir,
    staging_folder,
    write_csv,
    write_json,
    write_tags_yaml,
    write_tum,
    write_yaml,
)
from tagslam.io.results import REPORT_FILE
from tagslam.pipeline.bodies import body_layout

RESULT_FILES = (
    "tags.yaml",
    "trajectory.tum",
    "trajectory_online.tum",
    REPORT_FILE,
    "config.resolved.yaml",
    CAMERA_POSES_FILE,
    POSES_FILE,
    "bodies",
)


def trajectory_arrays(result: Result, online: bool = False) -> tuple[np.ndarray, np.ndarray]:
    traj = result.T_world_robot_online if online else result.estimates.T_world_robot
    frames = sorted(traj)
    poses = np.array([traj[f] for f in frames]).reshape(-1, 4, 4)
    return result.stamps(frames), poses


def write_result(result: Result, out: Path, plots: bool = True) -> None:
    """Write tags.yaml, trajectory.tum, trajectory_online.tum (if ``result.has_online``),
    report.json, config.resolved.yaml, the ``result.tables`` (CSV), with an evaluation,
    evaluation.json and the plots, and ``result.files`` (a recording).

    All files are written into a staging folder next to ``out`` and moved in only when every
    one of them was written, so an interrupted run leaves the previous result as it was; an
    evaluation file or a recording (.rrd) of a previous result that this one does not have is
    removed.
    """
    check_output_dir(out)
    with staging_folder(out) as stage:
        write_tags_yaml(stage / "tags.yaml", result.estimates.tags.values())
        st, T = trajectory_arrays(result)
        write_tum(stage / "trajectory.tum", st, T)
        if result.has_online:
            st, T = trajectory_arrays(result, online=True)
            write_tum(stage / "trajectory_online.tum", st, T)
        written = _write_bodies(result, stage)
        write_json(stage / REPORT_FILE, result.report)
        write_yaml(stage / "config.resolved.yaml", result.config.to_dict())
        written |= set(RESULT_FILES)
        for name, (header, rows) in result.tables.items():
            write_csv(stage / name, header, rows)
            written.add(name)
        for name, (st, T) in result.sequence.baselines.items():  # e.g. /amcl_pose, for compare
            write_tum(stage / f"baseline_{name}.tum", st, T)
            written.add(f"baseline_{name}.tum")
        for name, path in result.files.items():  # finished elsewhere (a rerun recording)
            shutil.move(path, stage / name)
            written.add(name)
        if result.evaluation is not None and result.groundtruth is not None:
            written |= {
                p.name
                for p in write_evaluation(stage, result.evaluation, result.groundtruth, plots=plots)
            }
    stale_recordings = [p.name for p in out.glob("*.rrd")]  # `tagslam view` would show them
    for name in (
        EVALUATION_FILE,
        *PLOT_FILES,
        ERROR_MAP_FILE,
        FACTOR_ERRORS_FILE,
        *stale_recordings,
    ):
        if name not in written and (out / name).is_file():
            (out / name).unlink()


def _write_bodies(result: Result, stage: Path) -> set[str]:
    """TagSLAM's files of ``result`` into ``stage``, the report's ``bodies`` entry; the names of
    the optional files written."""
    st, T = trajectory_arrays(result)
    layout = body_layout(result, st, T)
    result.report["bodies"] = layout_index(layout)
    atomic_write_text(stage / CAMERA_POSES_FILE, format_camera_poses(layout.cameras))
    atomic_write_text(stage / POSES_FILE, format_poses_yaml(layout))
    for body in layout.dynamic:
        write_tum(stage / body_file(body.name), body.stamps, body.T_world_body)
    for name, poses in result.body_poses_online.items():  # bodies.online
        frames = sorted(poses)
        T = np.array([poses[f] for f in frames]).reshape(-1, 4, 4)
        write_tum(stage / body_online_file(name), result.stamps(frames), T)
    if not result.factor_errors:
        return set()
    atomic_write_text(stage / ERROR_MAP_FILE, format_error_map(result.factor_errors))
    write_csv(
        stage / FACTOR_ERRORS_FILE, FACTOR_ERROR_HEADER, factor_error_rows(result.factor_errors)
    )
    return {ERROR_MAP_FILE, FACTOR_ERRORS_FILE}
