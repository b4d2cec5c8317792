"""A moving body's own odometry (``bodies.moving[].odometry_topic`` / ``odometry_file``).

TagSLAM binds an odometry stream to a dynamic body (its ``odom_topic``) and adds, between the
body's poses at two consecutive frames, the step ``T_body_odom dT T_body_odom^-1`` of the
stream's poses ``dT = T_odom_child(t0)^-1 T_odom_child(t1)`` (``odometry_processor.cpp``).
Here each body's stream is read from the run's bag (``odometry_topic``) or a CSV of
``stamp,x,y,z,qx,qy,qz,qw`` (``odometry_file``, relative to the sequence's folder), taken
through ``T_body_odom`` to ``T_odom_body = T_odom_child T_body_odom^-1`` and interpolated at
each frame's stamp as the rig's odometry is (:func:`tagslam.io.sequence.odometry_at`); the body
graph turns two placed frames' poses into the step
(:meth:`tagslam.backends.graph_bodies.BodyGraph.odometry_step`). tests/test_body_odometry.py.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from tagslam.core.bodies import MovingBodyConfig
from tagslam.core.config import Config
from tagslam.core.errors import SequenceError
from tagslam.core.geometry import T_from_pos_quat, inv_T
from tagslam.core.records import Odometry, Sequence
from tagslam.io.bags import read_odometry
from tagslam.io.sequence import odometry_at, read_odometry_csv

log = logging.getLogger(__name__)


def _stream(body: MovingBodyConfig, root: Path) -> Odometry:
    """The body's odometry as ``T_odom_child`` per stamp, from its topic or its file."""
    if body.odometry_topic:
        if not (root.is_file() or (root / "metadata.yaml").is_file()):
            raise SequenceError(
                f"{root}: body {body.name}'s odometry_topic {body.odometry_topic} needs a run "
                "read from a bag (a sequence folder takes odometry_file)"
            )
        try:
            stamps, T, _, _ = read_odometry(root, body.odometry_topic)
        except SequenceError as exc:  # the bag's message, and whose topic it was
            raise SequenceError(f"{exc} (body {body.name}'s odometry_topic)") from None
        if len(stamps) < 2:
            raise SequenceError(
                f"{root}: {body.odometry_topic}: body {body.name}'s odometry needs 2 messages"
            )
        return Odometry(stamps, T)
    path = Path(body.odometry_file)
    if not path.is_absolute():
        path = (root if root.is_dir() else root.parent) / path
    if not path.is_file():
        raise SequenceError(f"{path}: body {body.name}'s odometry_file is missing")
    return read_odometry_csv(path)


def body_odometry(cfg: Config, seq: Sequence) -> dict[str, dict[int, np.ndarray]]:
    """Per moving body with odometry: frame index -> ``T_odom_body`` at the frame's stamp
    (frames outside the stream or too far from its messages have none)."""
    out: dict[str, dict[int, np.ndarray]] = {}
    for body in cfg.bodies.moving:
        if not body.has_odometry():
            continue
        odo = _stream(body, Path(seq.root))
        T_body_odom = T_from_pos_quat(np.array(body.odom_position), np.array(body.odom_orientation))
        T_odom_body = odo.T_odom_robot @ inv_T(T_body_odom)
        stream = Odometry(odo.stamps, T_odom_body)
        poses = {f.index: odometry_at(stream, f.stamp) for f in seq.frames}
        out[body.name] = {f: T for f, T in poses.items() if T is not None}
        log.info(
            "body %s: odometry at %d of %d frames", body.name, len(out[body.name]), len(seq.frames)
        )
    return out
