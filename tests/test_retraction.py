"""The corner refinement's step (backends/retraction.py): rotation and translation apart."""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.backends.retraction import retract_split, so3_exp_batch


def _values(rng: np.random.Generator, n: int) -> tuple[gtsam.Values, gtsam.VectorValues]:
    v, d = gtsam.Values(), gtsam.VectorValues()
    for k in range(n):
        v.insert(k, gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 50.0))
        d.insert(k, np.r_[rng.normal(size=3) * 0.05, rng.normal(size=3) * 3.0])
    return v, d


def test_rotation_steps_as_exp_and_translation_on_a_straight_line_in_the_world():
    v, d = _values(np.random.default_rng(3), 20)
    out = retract_split(v, d)
    for k in range(20):
        p, xi = v.atPose3(k), d.at(k)
        R = p.rotation().matrix()
        q = out.atPose3(k)
        assert np.abs(q.rotation().matrix() - R @ gtsam.Rot3.Expmap(xi[:3]).matrix()).max() < 1e-12
        assert np.abs(q.translation() - (p.translation() + R @ xi[3:])).max() < 1e-9


def test_the_same_as_gtsam_retract_to_first_order():
    """The corner Jacobians are of ``T Exp(xi)``: the split step must agree to first order."""
    v, d = _values(np.random.default_rng(5), 5)
    for scale in (1e-3, 1e-4):
        small = gtsam.VectorValues()
        for k in range(5):
            small.insert(k, d.at(k) * scale)
        a, b = retract_split(v, small), v.retract(small)
        for k in range(5):
            gap = np.abs(a.atPose3(k).matrix() - b.atPose3(k).matrix()).max()
            assert gap < 50.0 * scale**2, (scale, gap)  # second order: 100x smaller per 10x


def test_other_values_and_keys_without_a_step():
    v, d = _values(np.random.default_rng(7), 3)
    v.insert(100, gtsam.Point3(1.0, 2.0, 3.0))
    d.insert(100, np.array([0.5, 0.0, -1.0]))
    v.insert(101, gtsam.Pose3())  # no step for it
    out = retract_split(v, d)
    assert np.allclose(out.atPoint3(100), [1.5, 2.0, 2.0])
    assert np.allclose(out.atPose3(101).matrix(), np.eye(4))
    assert out.size() == v.size()


def test_rodrigues_batch_matches_gtsam_and_the_identity_at_zero():
    w = np.array([[0.0, 0.0, 0.0], [1e-10, 0.0, 0.0], [0.3, -1.2, 2.0]])
    R = so3_exp_batch(w)
    for i in range(3):
        assert np.abs(R[i] - gtsam.Rot3.Expmap(w[i]).matrix()).max() < 1e-12
