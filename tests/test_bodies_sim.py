"""Bodies and calibration against simulated truth, one seed each (benchmarks/bodies.py runs
them over seeds): an unknown extrinsic (tagslam/sim/rig.py), a tracked object seen by static
cameras (tagslam/sim/bodies.py), a wall with taped distances (tagslam/sim/wall.py)."""

from __future__ import annotations

import numpy as np
import pytest

from tagslam.core.geometry import make_T
from tagslam.core.measurements import corner_in_world
from tagslam.core.records import TagSpec
from tagslam.sim.bodies import run_object
from tagslam.sim.rig import run_rig
from tagslam.sim.wall import R_WALL, WallWorld, map_error, run_wall, wall_measurements


def test_an_unknown_extrinsic_is_recovered_to_2_mm_and_a_tenth_of_a_degree():
    """cam1 given as identity, 120 frames at 0.5 px: measured 1.02 mm, 0.024 deg, NEES 4.1,
    sigma 1.14 mm (seed 0; seeds 0-4: at most 1.90 mm, 0.032 deg, mean NEES 6.2)."""
    r = run_rig(0)
    assert r["trans_mm"] < 2.0 and r["rot_deg"] < 0.1
    assert r["sigma_trans_mm"] < 2.0 and 0 < r["nees"] < 30  # 6 dof: 30 is its 99.99 %


def test_a_tracked_object_with_a_calibrated_camera_is_within_1_5x_of_known():
    """The block's ATE with cam1 calibrated from a 2 deg / 3 cm guess against every extrinsic
    known: measured 1.74 / 1.58 mm (ratio 1.10), cam1 1.0 mm / 0.009 deg, NEES 4.3, the
    block's pose NEES 5.7 / 5.6 (seed 0; seeds 0-4: ratio at most 1.22)."""
    r = run_object(0, n_frames=60)  # benchmarks/bodies.py: 120 frames
    assert r["known_frames"] == r["calibrated_frames"] == 60
    assert r["ate_ratio"] <= 1.5 and r["known_ate_mm"] < 3.0
    assert r["cam1_trans_mm"] < 3.0 and r["cam1_rot_deg"] < 0.1 and 0 < r["cam1_nees"] < 30
    for mode in ("known", "calibrated"):
        assert 3.0 < r[f"{mode}_pose_nees"] < 12.0  # the mean over 60 frames: 6 if consistent


def test_the_tapes_are_read_in_tagslams_form_and_corner_numbering():
    tags = {i: make_T(R_WALL, [0.5 * i, 1.0, 1.2]) for i in range(5)}
    w = WallWorld(tags, {}, [], TagSpec("tag36h11", 0.16), 0.16)
    m = wall_measurements(w, sigma_m=1e-9)
    d = m["distances"][0]  # tag 0 corner 0 (bottom left) to tag 4 corner 1 (bottom right)
    assert (d["tag1"], d["corner1"], d["tag2"], d["corner2"]) == (0, 0, 4, 1)
    assert d["distance"] == pytest.approx(2.0 + 0.16, abs=1e-6)
    assert corner_in_world(tags[0], 0, 0.16)[2] == pytest.approx(1.2 - 0.08)
    assert map_error(tags, w)["rms_mm"] == pytest.approx(0.0, abs=1e-9)
    assert not wall_measurements(w)["coordinates"] and len(
        wall_measurements(w, plane=True)["coordinates"]
    ) == len(tags)


def test_the_tapes_fix_a_misprinted_walls_length_and_the_plane_its_bend():
    """Tags printed 1 % small: the map is 1 % long (measured 75.8 mm over 7.66 m); the tapes
    bring the length within 6 mm but bend the map off the wall (RMS 24 -> 59 mm); the plane
    with them brings it to 6 mm. Printed right: 4.7 mm RMS (a bow off the wall) with or without
    the tapes, 1.2 mm with the plane (seed 0)."""
    r = run_wall(0, size_scale=0.99)
    assert r["none"]["length_mm"] > 60 and abs(r["tapes"]["length_mm"]) < 10
    assert r["tapes_plane"]["rms_mm"] < 0.5 * r["none"]["rms_mm"]
    assert all(v["tags"] == 16 for v in r.values())
    assert np.isfinite(r["tapes"]["rms_mm"])
