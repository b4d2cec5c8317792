"""What the builder and the isam2 backend do to save time gives bit for bit what the plain
computation gives (issue 19: TagSLAM's test_5, test_6 and test_14 rows unchanged)."""

from __future__ import annotations

import dataclasses

import numpy as np

from tagslam.backends.camera_factors import Extrinsics, _allclose
from tagslam.backends.factors import X
from tagslam.backends.graph import _gap
from tagslam.backends.isam2 import ISAM2Backend
from tagslam.core.config import load_config
from tagslam.core.geometry import se3_exp
from tagslam.core.records import Observation
from tagslam.sim.rig import rig_world


def _plain_gap(placed: list[int], frame: int) -> int:
    """The nearest placed frame, as revisit's scan computed it before."""
    import bisect

    i = bisect.bisect_left(placed, frame)
    near = placed[max(i - 1, 0) : i + 1]
    return min((abs(frame - f) for f in near), default=0)


def test_the_gap_to_the_nearest_placed_frame():
    rng = np.random.default_rng(0)
    for _ in range(200):
        placed = sorted({int(f) for f in rng.integers(0, 50, size=int(rng.integers(0, 6)))})
        frame = int(rng.integers(-5, 55))
        assert _gap(placed, frame) == _plain_gap(placed, frame)


def test_allclose_is_numpys():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = se3_exp(rng.normal(size=6))
        b = a + rng.choice([0.0, 1e-9, 1e-6, 1e-3]) * rng.normal(size=(4, 4))
        assert _allclose(a, b) == np.allclose(a, b)


def _observation(rng: np.random.Generator, frame: int, ambiguous: bool) -> Observation:
    T = se3_exp(rng.normal(size=6))
    A = rng.normal(size=(6, 6))
    cov = 1e-4 * (A @ A.T + np.eye(6))
    alt = se3_exp(rng.normal(size=6)) if ambiguous else None
    return Observation(
        frame, 3, "cam1", T, T, cov, 0.4, alt, 0.5, 0.1, cov if ambiguous else None, ambiguous
    )


def test_observations_through_an_extrinsic_in_a_batch_are_those_one_by_one():
    """``Extrinsics.in_robot_many`` (the held observations replayed when a camera joins) makes
    the observations ``in_robot`` makes one at a time, to the bit."""
    cfg = load_config("default", extra={"calibration": {"cameras": [{"name": "cam1"}]}})
    rng = np.random.default_rng(2)
    obs = [_observation(rng, f, f % 2 == 0) for f in range(6)]
    ex = Extrinsics(cfg)
    cam = ex.get("cam1")
    assert cam is not None
    A = rng.normal(size=(6, 6))
    cam.cov = 1e-5 * (A @ A.T)
    T_robot_cam = se3_exp(rng.normal(size=6))
    batch = ex.in_robot_many(obs, cam, T_robot_cam)
    for o, b in zip(obs, batch, strict=True):
        one = ex.in_robot(o, cam, T_robot_cam)
        for f in dataclasses.fields(Observation):
            x, y = getattr(one, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                assert x.tobytes() == y.tobytes() and not y.flags.writeable, f.name
                assert x.flags.c_contiguous == y.flags.c_contiguous, f.name
            else:
                assert x == y, f.name


def test_an_estimate_read_twice_between_updates_is_gtsams():
    """The isam2 backend computes a variable's estimate once between two updates; what it hands
    out is GTSAM's, values and memory order (numpy's products round by the order), and a copy."""
    cfg = load_config("default")
    world = rig_world(cfg, n_frames=6, pixel_sigma=0.5, seed=3)
    b = ISAM2Backend(cfg, world.tags)
    checked = 0
    for f in world.frames:
        b.add_frame(f)
        key = X(f.frame)
        if not b._isam.valueExists(key):  # not a keyframe
            continue
        checked += 1
        gtsam_T = b._isam.calculateEstimatePose3(key).matrix()
        first, second = b._estimate(key), b._estimate(key)
        first[0, 3] += 1.0  # a caller's change stays its own
        assert second.tobytes() == gtsam_T.tobytes()
        assert second.flags.f_contiguous == gtsam_T.flags.f_contiguous
        assert b._estimate(key).tobytes() == gtsam_T.tobytes()
    assert checked >= 2
