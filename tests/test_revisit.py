"""Kept frames revisited once the map reaches them: those two agreeing map tags place go first,
nearest in time to the frames of the graph, so that a frame placed from one view alone (whose
best-fitting solution can be the mirror) seeds no tags (tagslam/backends/graph.py ``revisit``).

The scene is the simulated two-camera rig (tagslam/sim/rig.py), cam1's extrinsic unknown, the
map fixed by tag 2, which cam0 first sees at frame 29: every frame before it is kept and
revisited then. Frames 0 and 1 are made to see one more tag of the map, tag 0, through a pose
that puts the rig 90 degrees and a metre off (as in TagSLAM's test_5, where frame 96 was placed
95 degrees off from one view of tag 15), with the true pose as the other IPPE solution fitting
its corners alike.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tagslam.backends import make_backend
from tagslam.core.config import load_config
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, rot_z
from tagslam.core.records import Observation
from tagslam.io.sequence import read_sequence
from tagslam.pipeline.optimize import optimize
from tagslam.sim.rig import RigWorld, extrinsic_error, rig_world
from tagslam.sim.simulate import simulate

KNOWN = 2  # the anchor
BAD_FRAMES = (0, 1)
# the world as frames 0 and 1 are made to see it: turned 90 degrees about z and moved
G = make_T(rot_z(np.pi / 2), [1.0, 0.5, 0.0])


def _mirrored(world: RigWorld, frame: int, tag: int) -> Observation:
    """A cam0 observation of ``tag`` from ``frame`` that places the rig at ``G T_world_robot``,
    its other solution the true pose, fitting the corners nearly as well."""
    inp = world.frames[frame]
    real = next(o for o in inp.observations if o.camera == "cam0")
    T_robot_cam = world.cameras[0].T_robot_cam
    T_world_robot = world.T_world_robot[frame]
    T_robot_tag = inv_T(G @ T_world_robot) @ world.T_world_tag[tag]
    T_robot_tag_true = inv_T(T_world_robot) @ world.T_world_tag[tag]
    return dataclasses.replace(
        real,
        tag_id=tag,
        T_cam_tag=inv_T(T_robot_cam) @ T_robot_tag,
        T_robot_tag=T_robot_tag,
        reprojection_error_px=0.5,
        T_cam_tag_alt=inv_T(T_robot_cam) @ T_robot_tag_true,
        reprojection_error_alt_px=0.55,
        covariance_alt=real.covariance,
        corners_px=None,
    )


@pytest.fixture(scope="module")
def world() -> RigWorld:
    w = rig_world(load_config("default"), n_frames=80, pixel_sigma=0.5, seed=3)
    frames = list(w.frames)
    for f in BAD_FRAMES:
        frames[f] = dataclasses.replace(
            frames[f], observations=(*frames[f].observations, _mirrored(w, f, 0))
        )
    return dataclasses.replace(w, frames=frames)


def test_a_frame_placed_from_one_mirrored_view_seeds_no_tags(world):
    """Frames 0 and 1 placed first (the earliest kept frames that see a tag of the map) put
    frames 0-28 1-2 m off and tags 8-20 3-7 m off, with tags 6, 7 and 21 lost; revisited from
    the frames next to those of the graph, two agreeing tags placing each, every tag is within
    14 cm (the drift of this run without the polish) and frames 0 and 1 are placed by the tags
    the map confirms, their mirrored view rejected. cam1's extrinsic, initialised from live
    frames after the revisit, ends within millimetres either way."""
    p, q = T_to_pos_quat(world.T_world_tag[KNOWN])
    cfg = load_config(
        "default",
        overrides=["backend.name=isam2", "backend.polish=false", "backend.keyframes=false"],
        extra={
            "calibration": {"cameras": [{"name": "cam1"}]},
            "anchor": {"tag_id": KNOWN, "position": list(p), "orientation": list(q)},
        },
    )
    b = make_backend(cfg, world.tags)
    b.cameras = world.given_cameras()  # type: ignore[attr-defined]
    for f in world.frames:
        b.add_frame(f)
    est = b.finish()
    assert set(est.tags) == set(world.T_world_tag)
    for tid, T in world.T_world_tag.items():
        assert np.linalg.norm(est.tags[tid].T_world_tag[:3, 3] - T[:3, 3]) < 0.2, tid
    for f in BAD_FRAMES:
        assert np.linalg.norm(est.T_world_robot[f][:3, 3] - world.T_world_robot[f][:3, 3]) < 0.1
    r = est.extrinsics["cam1"]
    err = extrinsic_error(world.cameras[1].T_robot_cam, r["T_robot_cam"], r["covariance"])
    assert err["trans_mm"] < 4.0 and err["rot_deg"] < 0.1, err


@pytest.mark.parametrize("backend", ["isam2", "batch"])
def test_a_kept_frame_one_view_would_place_waits_for_its_other_tags(backend, tmp_path):
    """The room at 1 px (seed 3, dense tags, 40 frames): the map is anchored at frame 1 by one
    of its ten tags, and frame 0, kept before the anchor, sees that tag and nine not in the map
    yet. Placed then from that one view, it took the mirror 2.5 m off, which batch's solve never
    left (ATE 176 cm here, 12.5 cm over the whole run); waiting for its other tags it is placed
    by them (graph.py ``revisit``)."""
    seq_dir = simulate(
        "room",
        tmp_path / "room",
        seed=3,
        frames=40,
        detections_only=True,
        overrides={"detections": {"pixel_sigma": 1.0}, "tags": {"spacing": "dense"}},
    )
    cfg = load_config("room", overrides=["observation.pixel_sigma=1", f"backend.name={backend}"])
    res = optimize(read_sequence(seq_dir), cfg, cache_dir=tmp_path / "cache")
    assert res.report["groundtruth"]["ate"]["rmse_m"] < 0.03
