"""Distance and coordinate measurements (TagSLAM's): corner numbering, the factors and their
Jacobians, what they fix in a graph, their diagnostics, and TagSLAM's format read as TagSLAM
reads it."""

from __future__ import annotations

import logging

import gtsam
import numpy as np
import pytest

from conftest import shared_data
from tagslam.backends.factors import L, pose3
from tagslam.backends.measurements import coordinate_factor, distance_factor
from tagslam.backends.reprojection import split_graph
from tagslam.backends.singular import check_map_frame, map_frame_sigma_rot
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError, GraphError, SequenceError
from tagslam.core.geometry import inv_T, make_T, rot_z, se3_exp
from tagslam.core.measurements import (
    CoordinateMeasurement,
    DistanceMeasurement,
    MeasurementsConfig,
    corner_in_tag,
    corner_in_world,
    diagnostics,
)
from tagslam.io.tagslam_measurements import read_measurements
from test_backends import SPEC, observe_world, wall_world


def test_corner_numbering_is_tagslams():
    # TagSLAM's getObjectCorner: 0 bottom left, counter-clockwise seen from the front; -1 centre
    s = 0.2
    assert corner_in_tag(0, s) == pytest.approx([-0.1, -0.1, 0])
    assert corner_in_tag(1, s) == pytest.approx([0.1, -0.1, 0])
    assert corner_in_tag(2, s) == pytest.approx([0.1, 0.1, 0])
    assert corner_in_tag(3, s) == pytest.approx([-0.1, 0.1, 0])
    assert corner_in_tag(-1, s) == pytest.approx([0, 0, 0])
    # a detection's corners (OpenCV's TL, TR, BR, BL) are TagSLAM's 3, 2, 1, 0
    from tagslam.backends.reprojection import _UNIT_CORNERS

    assert np.allclose(_UNIT_CORNERS * s, [corner_in_tag(c, s) for c in (3, 2, 1, 0)])


def _numerical(f: gtsam.CustomFactor, values: gtsam.Values, key: int) -> np.ndarray:
    out = np.zeros(6)
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-7
        v = gtsam.Values(values)
        v.update(key, values.atPose3(key).retract(d))
        out[i] = (f.unwhitenedError(v)[0] - f.unwhitenedError(values)[0]) / 1e-7
    return out


def test_factor_jacobians_match_numerical():
    rng = np.random.default_rng(4)
    values = gtsam.Values()
    for k in (1, 2):
        values.insert(
            L(k), pose3(make_T(rot_z(0.3 * k), [k, 0.5, 0.2]) @ se3_exp(rng.normal(size=6)))
        )
    c1, c2 = corner_in_tag(0, 0.3), corner_in_tag(2, 0.2)
    factors = [
        distance_factor(L(1), c1, L(2), c2, 1.0, 0.01),
        coordinate_factor(L(2), c2, np.array([0.6, 0.0, 0.8]), 0.3, 0.01),
    ]
    for f in factors:
        lin = f.linearize(values)
        A, _ = lin.jacobian()
        for j, key in enumerate(f.keys()):
            # the linear factor is whitened: A = H / sigma
            assert A[0, 6 * j : 6 * j + 6] * 0.01 == pytest.approx(
                _numerical(f, values, key), abs=1e-5
            )


def test_a_distance_measurement_fixes_the_free_length():
    """Two tags whose priors leave their separation free (tag 2 slides along x): the measured
    corner distance alone fixes it."""
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose3(L(1), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    slide = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6] * 3 + [1e3, 1e-6, 1e-6]))
    g.add(gtsam.PriorFactorPose3(L(2), pose3(make_T(np.eye(3), [1.0, 0, 0])), slide))
    s = 0.2
    g.add(distance_factor(L(1), corner_in_tag(0, s), L(2), corner_in_tag(1, s), 2.5, 1e-4))
    v.insert(L(1), gtsam.Pose3())
    v.insert(L(2), pose3(make_T(np.eye(3), [1.0, 0, 0])))
    out = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    # corner 1 of tag 2 is s to the right of corner 0 of tag 1 plus the separation
    assert out.atPose3(L(2)).translation()[0] == pytest.approx(2.5 - s, abs=1e-5)


def _coordinate_run(name: str, measured: bool, sigma: float = 1e-4):
    tags, traj = wall_world()
    rng = np.random.default_rng(7)
    frames = observe_world(tags, traj, rng=rng, sigma=0.004)
    T_map = {t: inv_T(tags[3]) @ T for t, T in tags.items()}  # the map frame is tag 3's
    truth = corner_in_world(T_map[9], 2, 0.16)
    m = (
        {
            "coordinates": [
                {
                    "name": "c9",
                    "tag": 9,
                    "corner": 2,
                    "direction": [0, 1, 0],
                    "length": float(truth[1]),
                    "sigma": sigma,
                }
            ]
        }
        if measured
        else {}
    )
    cfg = load_config("default", extra={"backend": {"name": name}, "measurements": m})
    from tagslam.backends import make_backend

    b = make_backend(cfg, SPEC)
    for f in frames:
        b.add_frame(f)
    est = b.finish()
    return est, truth, cfg


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_a_coordinate_measurement_pins_a_corner(name):
    est0, truth, _ = _coordinate_run(name, measured=False)
    est, truth, cfg = _coordinate_run(name, measured=True)
    y0 = corner_in_world(est0.tags[9].T_world_tag, 2, 0.16)[1]
    y = corner_in_world(est.tags[9].T_world_tag, 2, 0.16)[1]
    # measured: 0.06 um from the truth with the measurement (sigma 0.1 mm), 1.4 mm without
    assert abs(y - truth[1]) < 1e-5 and abs(y0 - truth[1]) > 1e-3
    (row,) = diagnostics(
        cfg.measurements, {t: e.T_world_tag for t, e in est.tags.items()}, lambda t: 0.16
    )
    assert row["name"] == "c9" and row["kind"] == "coordinate"
    assert row["optimised"] == pytest.approx(y) and row["measured"] == pytest.approx(truth[1])
    assert row["error"] == pytest.approx(0.5 * (row["diff"] / 1e-4) ** 2)


def test_the_corner_refinement_keeps_the_measurements():
    g = gtsam.NonlinearFactorGraph()
    g.add(coordinate_factor(L(1), np.zeros(3), np.array([0, 0, 1.0]), 0.0, 0.01))
    kept, cs, _ = split_graph(g, [], {})
    assert kept.size() == 1 and len(cs) == 0


def test_diagnostics_of_a_tag_not_in_the_map():
    m = MeasurementsConfig(
        distances=[DistanceMeasurement("d", 1, 0, 2, 3, 1.0, 0.01)],
        coordinates=[CoordinateMeasurement("c", 1, -1, [1.0, 0, 0], 0.5, 0.01)],
    )
    rows = diagnostics(m, {1: make_T(np.eye(3), [0.5, 0, 0])}, lambda t: 0.2)
    assert rows[0]["optimised"] is None and rows[0]["error"] is None
    assert rows[1]["optimised"] == pytest.approx(0.5) and rows[1]["error"] == pytest.approx(0.0)


def test_bad_measurements_are_config_errors():
    bad = [
        ({"distances": [{"tag1": 1, "tag2": 1, "distance": 1, "sigma": 0.1}]}, "both tag 1"),
        ({"distances": [{"tag1": 1, "tag2": 2, "distance": 1, "sigma": 0}]}, "sigma"),
        ({"coordinates": [{"tag": 1, "corner": 4, "length": 1, "sigma": 1}]}, "corners are 0..3"),
        ({"coordinates": [{"tag": 1, "direction": [0, 0, 2], "length": 1, "sigma": 1}]}, "unit"),
        ({"coordinates": [{"tag": 1, "length": 1}]}, "needs tag, length and sigma"),
    ]
    for section, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            load_config("default", extra={"measurements": section})


BODIES = {"static": {1, 2, 3}, "moving": {9}}


def _read(doc: dict, default: bool = True):
    from pathlib import Path

    return read_measurements(
        doc, Path("x/tagslam.yaml"), BODIES["static"], BODIES["moving"], default
    )


def test_tagslams_format_is_read_as_tagslam_reads_it():
    doc = {
        "distance_measurements": [
            {
                "d01": {
                    "tag1": 1,
                    "tag2": 2,
                    "corner1": 0,
                    "corner2": 3,
                    "distance": 6.017,
                    "noise": 0.0002,
                }
            }
        ],
        "coordinate_measurements": [
            {
                "tag6_z": {
                    "tag": 3,
                    "corner": 1,
                    "length": 2.07,
                    "noise": 0.01,
                    "direction": [0.0, 0.0, 1.0],
                }
            }
        ],
        "plane_measurements": [
            {"wall": {"tags": [1, 5], "distance": 0.7, "noise": 0.01, "direction": [0, 1, 0]}}
        ],
    }
    out = _read(doc)
    assert out["distances"] == [
        {
            "name": "d01",
            "tag1": 1,
            "corner1": 0,
            "tag2": 2,
            "corner2": 3,
            "distance": 6.017,
            "sigma": 0.0002,
        }
    ]
    c = out["coordinates"]
    assert c[0] == {
        "name": "tag6_z",
        "tag": 3,
        "corner": 1,
        "direction": [0.0, 0.0, 1.0],
        "length": 2.07,
        "sigma": 0.01,
    }
    # a plane: one coordinate measurement of each tag's centre (tag 5: the default body's)
    assert [(m["name"], m["tag"], m["corner"], m["length"]) for m in c[1:]] == [
        ("wall_tag_1", 1, -1, 0.7),
        ("wall_tag_5", 5, -1, 0.7),
    ]
    cfg = load_config("default", extra={"measurements": out})
    assert len(cfg.measurements.coordinates) == 3


def test_tagslams_format_errors_name_the_measurement(caplog):
    one = {"tag": 1, "corner": 0, "length": 1.0, "noise": 0.01, "direction": [0, 0, 1]}
    cases = [
        ({"m": {**one, "direction": [0, 0, 0.9]}}, "coordinate_measurements.m: direction"),
        ({"m": {k: v for k, v in one.items() if k != "noise"}}, "m: needs noise"),
        ({"m": {**one, "corner": -1}}, "corners are 0..3"),
        ({"m": {**one, "tag": 9}}, "tag 9 is on a moving body"),
    ]
    for item, msg in cases:
        with pytest.raises(SequenceError, match=msg):
            _read({"coordinate_measurements": [item]})
    with caplog.at_level(logging.WARNING):  # no default body: TagSLAM ignores it, with a warning
        assert _read({"coordinate_measurements": [{"m": {**one, "tag": 7}}]}, False) == {
            "distances": [],
            "coordinates": [],
        }
    assert "tag 7 is on no body" in caplog.text
    plane = {"p": {"tags": [7], "distance": 0.0, "noise": 0.01, "direction": [0, 0, 1]}}
    with pytest.raises(SequenceError, match="no default_body"):
        _read({"plane_measurements": [plane]}, False)


def test_test_24s_distance_measurement_is_read():
    from tagslam.io.tagslam_setup import read_tagslam_setup

    setup = read_tagslam_setup(shared_data("tagslam_more", "test_24"))
    m = setup.config["measurements"]
    assert m["distances"] == [
        {
            "name": "rectangle_measurement_01",
            "tag1": 0,
            "corner1": 0,
            "tag2": 17,
            "corner2": 0,
            "distance": 0.72111,
            "sigma": 0.01,
        }
    ]
    assert [c["tag"] for c in m["coordinates"]] == [0, 36, 72, 108, 180, 216, 252, 288, 324]
    assert not any("measurements" in k for f in setup.findings for k in f.keys)


def test_coordinate_measurements_count_in_the_map_frame_check():
    # one known tag with a loose rotation (1 rad, test_20's): singular without measurements;
    # vertical coordinates fix roll and pitch but not the turn about the vertical
    known = {
        "tags": {
            "known": [{"id": 45, "position": [0, 0, 0], "sigma_rot": 1.0, "sigma_trans": 0.001}]
        }
    }
    up = {"tag": 1, "length": 0.0, "sigma": 0.01, "direction": [0, 0, 1]}
    side = {**up, "direction": [1, 0, 0]}
    cfg = load_config("default", extra=known)
    assert map_frame_sigma_rot(cfg) == pytest.approx(1.0)
    cfg = load_config("default", extra={**known, "measurements": {"coordinates": [up]}})
    with pytest.raises(GraphError, match="blind to turns about their directions"):
        check_map_frame(cfg)
    cfg = load_config("default", extra={**known, "measurements": {"coordinates": [up, side]}})
    assert map_frame_sigma_rot(cfg) == 0.0
    check_map_frame(cfg)


def test_test_20_stays_a_clear_error_within_seconds(capsys, tmp_path):
    # TagSLAM's test_20 is singular on purpose (its README): one known tag whose rotation sigma
    # is 1 rad, and a plane measurement, blind to turns about the vertical
    import time

    from conftest import one_line_error, run_cli

    src = shared_data("tagslam_more", "test_20")
    t0 = time.perf_counter()
    out = tmp_path / "out"
    assert run_cli("optimize", src, "--out", out, "--allow-unsupported", "--no-progress") != 0
    assert not out.exists()  # nothing written
    assert time.perf_counter() - t0 < 60
    line = one_line_error(capsys)
    assert "singular" in line and "32 coordinate measurement(s) (blind to turns" in line
