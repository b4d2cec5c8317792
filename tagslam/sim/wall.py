"""A wall of tags with taped distances: TagSLAM's ``distance_measurements`` against the truth.

``n_tags`` tags (``tag_size`` m) in a row ``spacing_m`` apart on a wall, at 1.2 and 1.6 m
alternately; one camera (:func:`tagslam.sim.rig.corner_frames`'s corners, Gaussian pixel
noise) walks along it ``distance_m`` away, swaying in yaw and height, so the map is a chain of
overlapping views whose error grows along the wall. :func:`wall_measurements` writes the tapes in
TagSLAM's form (``distance_measurements: [{name: {tag1, corner1, tag2, corner2, distance,
noise}}]``, TagSLAM's corner numbering: 0 bottom left, counter-clockwise seen from the front)
and reads them as a setup's are (:func:`tagslam.io.tagslam_measurements.read_measurements`);
:func:`map_error` compares a map with the truth. benchmarks/bodies.py, tests/test_bodies_sim.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.backends import make_backend
from tagslam.backends.base import FrameInput
from tagslam.core.config import Config, load_config
from tagslam.core.geometry import inv_T, make_T, rot_x, rot_z, se3_log
from tagslam.core.measurements import corner_in_world
from tagslam.core.records import Estimates, TagSpec
from tagslam.eval.metrics import align_points
from tagslam.io.tagslam_measurements import read_measurements
from tagslam.sim.rig import R_FORWARD, corner_frames, rig_camera

# wall 0 of tagslam/sim/rig.py turned to face -y: tag z out of the wall, tag y up
R_WALL = rot_z(np.pi / 2) @ np.array([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])
# the taped pairs: (tag index from the left, TagSLAM corner) to (tag index, corner)
TAPES = ((0, 0, -1, 1), (0, 3, -1, 2), (0, 1, "mid", 0), ("mid", 1, -1, 0))


@dataclass(frozen=True)
class WallWorld:
    """The truth of a simulated wall run and its observations, frame by frame."""

    T_world_tag: dict[int, np.ndarray]
    T_world_robot: dict[int, np.ndarray]
    frames: list[FrameInput]
    tags: TagSpec  # as the run is told
    true_size: float  # m, the tags' printed size


def wall_world(
    cfg: Config,
    n_frames: int = 150,
    pixel_sigma: float = 0.5,
    seed: int = 0,
    n_tags: int = 16,
    spacing_m: float = 0.5,
    tag_size: float = 0.16,
    distance_m: float = 1.0,
    size_scale: float = 1.0,
) -> WallWorld:
    """The simulated run (see the module docstring); observations with ``cfg.observation``;
    the tags are printed ``size_scale`` times ``tag_size``, the size the run is told."""
    rng = np.random.default_rng(seed)
    tags = {
        i: make_T(R_WALL, [i * spacing_m, distance_m, 1.2 + 0.4 * (i % 2)]) for i in range(n_tags)
    }
    length = (n_tags - 1) * spacing_m
    traj = {}
    for f in range(n_frames):
        s = f / (n_frames - 1)
        a = 2 * np.pi * 3 * s
        # the robot's x looks along +y, at the wall
        R = rot_z(np.pi / 2 + 0.25 * np.sin(a)) @ rot_x(0.05 * np.cos(a))
        traj[f] = make_T(R, [-0.3 + (length + 0.6) * s, 0.1 * np.sin(a / 2), 1.4])
    cams = (rig_camera("cam0", make_T(R_FORWARD, [0.0, 0.0, 0.0])),)
    spec = TagSpec("tag36h11", tag_size)
    frames = corner_frames(cfg, cams, cams, tags, traj, spec, pixel_sigma, rng, size_scale)
    return WallWorld(tags, traj, frames, spec, tag_size * size_scale)


def wall_measurements(
    w: WallWorld, plane: bool = False, sigma_m: float = 0.002, seed: int = 0
) -> dict[str, Any]:
    """The ``measurements`` config section of the :data:`TAPES` between the wall's tags, each
    the true corner distance plus Gaussian noise of ``sigma_m`` (a tape read to 2 mm), via
    TagSLAM's ``distance_measurements`` document; with ``plane`` also TagSLAM's
    ``plane_measurements`` of every tag's centre on the wall (the map frame is the first tag's,
    so the wall is its z = 0), to 1 mm."""
    rng = np.random.default_rng(1000 + seed)
    ids = sorted(w.T_world_tag)
    pick = {0: ids[0], -1: ids[-1], "mid": ids[len(ids) // 2]}
    size = w.true_size
    doc: dict[str, list[dict[str, Any]]] = {"distance_measurements": []}
    for k, (a, ca, b, cb) in enumerate(TAPES):
        t1, t2 = pick[a], pick[b]
        p1 = corner_in_world(w.T_world_tag[t1], ca, size)
        p2 = corner_in_world(w.T_world_tag[t2], cb, size)
        d = float(np.linalg.norm(p2 - p1)) + sigma_m * float(rng.normal())
        m = {"tag1": t1, "corner1": ca, "tag2": t2, "corner2": cb, "distance": d, "noise": sigma_m}
        doc["distance_measurements"].append({f"tape_{k}": m})
    if plane:
        wall: dict[str, Any] = {"tags": ids, "distance": 0.0, "noise": 0.001}
        doc["plane_measurements"] = [{"wall": wall | {"direction": [0.0, 0.0, 1.0]}}]
    return read_measurements(doc, Path("wall/tagslam.yaml"), set(ids), set(), True)


def map_error(T_world_tag: dict[int, np.ndarray], w: WallWorld) -> dict[str, float]:
    """A map's tag corners against the truth after the rigid fit of all of them (mm): RMS and
    max, and the wall's length (tag ``first`` corner 0 to tag ``last`` corner 1) error."""
    ids = sorted(set(T_world_tag) & set(w.T_world_tag))
    size = w.true_size
    est = np.array([corner_in_world(T_world_tag[t], c, size) for t in ids for c in range(4)])
    true = np.array([corner_in_world(w.T_world_tag[t], c, size) for t in ids for c in range(4)])
    T = align_points(est, true)
    d = np.linalg.norm(apply_points(T, est) - true, axis=1)
    first, last = sorted(w.T_world_tag)[0], sorted(w.T_world_tag)[-1]

    def length(m: dict[int, np.ndarray]) -> float:
        p, q = corner_in_world(m[first], 0, size), corner_in_world(m[last], 1, size)
        return float(np.linalg.norm(q - p))

    return {
        "tags": len(ids),
        "rms_mm": 1000 * float(np.sqrt(np.mean(d**2))),
        "max_mm": 1000 * float(d.max()),
        "length_mm": 1000 * (length(T_world_tag) - length(w.T_world_tag)),
    }


def tag_nees(est: Estimates, w: WallWorld) -> float:
    """The mean NEES of the map's tags but its anchor under their marginals, against the truth
    in the anchor's frame (the map's gauge); 6 if consistent, NaN without marginals."""
    a = est.anchor_tag if est.anchor_tag is not None else min(w.T_world_tag)
    T_anchor_world = inv_T(w.T_world_tag[a])
    nees = [
        float(d @ np.linalg.solve(e.covariance, d))
        for t, e in est.tags.items()
        if e.covariance is not None and t != a and t in w.T_world_tag
        for d in [se3_log(inv_T(T_anchor_world @ w.T_world_tag[t]) @ e.T_world_tag)]
    ]
    return float(np.mean(nees)) if nees else float("nan")


def apply_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def run_wall(seed: int, size_scale: float = 1.0, n_frames: int = 150) -> dict[str, Any]:
    """The wall's run (:func:`wall_world`, tags printed ``size_scale`` times their declared
    size) by the isam2 backend three times: without measurements, with the tapes, with the
    tapes and the wall's plane; each one's :func:`map_error` and :func:`tag_nees`.
    benchmarks/bodies.py,
    tests/test_bodies_sim.py."""
    w = wall_world(load_config("default"), n_frames=n_frames, seed=seed, size_scale=size_scale)
    out: dict[str, Any] = {}
    for name, m in (
        ("none", {}),
        ("tapes", wall_measurements(w, seed=seed)),
        ("tapes_plane", wall_measurements(w, plane=True, seed=seed)),
    ):
        b = make_backend(load_config("default", extra={"measurements": m}), w.tags)
        for f in w.frames:
            b.add_frame(f)
        est = b.finish()
        out[name] = map_error({t: e.T_world_tag for t, e in est.tags.items()}, w)
        out[name]["tag_nees"] = tag_nees(est, w)
    return out
