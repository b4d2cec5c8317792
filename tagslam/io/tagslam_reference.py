"""TagSLAM's own result beside a setup (``reference.bag``): its ``/tf`` tree and its bodies' tracks.

A TagSLAM result bag holds ``/tf`` (``map -> body`` for every body, ``body -> tag_N`` for the
tags of a body, ``body -> cam`` for the cameras on a body; one message per frame, the
static parts repeated) and ``/tagslam/odom/body_<name>`` (each moving body's ``T_map_body`` per
frame). It is a regression baseline, not ground truth. :func:`read_reference` keeps the last
value of each transform and every body's track; the functions below compose them to the map.
``tests/test_tagslam_suite.py`` checks them on a tiny bag.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tagslam.io.bags import inspect_bag, read_odometry, read_static_transforms, read_transforms
from tagslam.io.compressed import decompressed

MAP_FRAME = "map"
TRACK_PREFIX = "/tagslam/odom/body_"
_MAX_DEPTH = 16  # a /tf chain longer than this is a loop


@dataclass(frozen=True)
class Reference:
    """TagSLAM's result: ``transforms`` child -> (parent, T_parent_child), the last value of
    each; ``tracks`` body -> (stamps s, T_map_body Nx4x4)."""

    transforms: dict[str, tuple[str, np.ndarray]] = field(default_factory=dict)
    tracks: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def reference_bag(root: Path) -> Path | None:
    """TagSLAM's result beside a setup (``reference.bag``, or compressed ``reference.bag.bz2``)."""
    for name in ("reference.bag", "reference.bag.bz2"):
        if (Path(root) / name).is_file():
            return Path(root) / name
    return None


def read_reference(bag: Path) -> Reference:
    """The ``/tf_static`` and ``/tf`` tree (last values) and ``/tagslam/odom/body_*`` tracks of
    a result bag (a bag without ``/tf``, as test_20's, gives an empty tree)."""
    bag = decompressed(bag)
    topics = {t.topic for t in inspect_bag(bag).topics}
    transforms: dict[str, tuple[str, np.ndarray]] = {}
    if "/tf_static" in topics:  # tagslam export writes the static parts there; TagSLAM does not
        for (parent, child), T in read_static_transforms(bag).items():
            transforms[child] = (parent, T)
    if "/tf" in topics:
        for _, parent, child, T in read_transforms(bag):
            transforms[child] = (parent, T)
    tracks = {}
    for topic in sorted(t for t in topics if t.startswith(TRACK_PREFIX)):
        stamps, T, _, _ = read_odometry(bag, topic)
        tracks[topic[len(TRACK_PREFIX) :]] = (stamps, T)
    return Reference(transforms, tracks)


def frame_in_map(ref: Reference, frame: str) -> np.ndarray | None:
    """``T_map_frame`` composed up the tree (None: not connected to ``map``)."""
    T = np.eye(4)
    for _ in range(_MAX_DEPTH):
        if frame == MAP_FRAME:
            return T
        if frame not in ref.transforms:
            return None
        frame, T_parent_child = ref.transforms[frame]
        T = T_parent_child @ T
    return None


def reference_tags(ref: Reference) -> dict[int, tuple[str, np.ndarray]]:
    """``id -> (body, T_map_tag)`` of every ``tag_N`` frame connected to the map (a moving
    body's tags at its last pose)."""
    out = {}
    for child, (parent, _) in ref.transforms.items():
        if child.startswith("tag_") and child[4:].isdigit():
            T_map_tag = frame_in_map(ref, child)
            if T_map_tag is not None:
                out[int(child[4:])] = (parent, T_map_tag)
    return out


def reference_tag_poses(bag: Path) -> dict[int, np.ndarray]:
    """``T_map_tag`` of every ``tag_N`` frame in a TagSLAM result bag's /tf (the last value of
    each transform; tags hang off their body, ``map -> body -> tag_N``)."""
    return {t: T for t, (_, T) in reference_tags(read_reference(bag)).items()}


def reference_cameras(ref: Reference, names: list[str]) -> dict[str, tuple[str, np.ndarray]]:
    """``camera -> (body, T_body_cam)`` of the cameras ``names`` that ``/tf`` holds."""
    return {n: ref.transforms[n] for n in names if n in ref.transforms}


def reference_camera_poses(bag: Path, names: list[str]) -> dict[str, np.ndarray]:
    """TagSLAM's ``T_body_cam`` of the cameras ``names`` in a result bag (its calibration of
    the cameras it estimated)."""
    return {n: T for n, (_, T) in reference_cameras(read_reference(bag), names).items()}


def reference_trajectory(
    bag: Path, body: str | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(stamps, T_map_body)`` of ``body``'s ``/tagslam/odom/body_<body>`` (without ``body``:
    the first such topic), None when there is none."""
    tracks = read_reference(bag).tracks
    if body is None:
        return next(iter(tracks.values()), None)
    return tracks.get(body)
