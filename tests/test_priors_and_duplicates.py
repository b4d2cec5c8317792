"""Tags with priors are never left out; a second place needs evidence; tight priors solve with
Cholesky; a singular graph ends at once with an error naming what is not fixed.

Observations are built directly from a known world (no detector), as in ``test_backends.py``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tagslam.backends import FrameInput, make_backend
from tagslam.backends.graph_end import SUSPECT_CHI2, place_mahalanobis
from tagslam.backends.singular import (
    Undetermined,
    check_map_frame,
    map_frame_sigma_rot,
    undetermined,
)
from tagslam.core.config import load_config
from tagslam.core.errors import GraphError
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, rot_z, se3_exp
from tagslam.core.records import Observation, TagSpec

SPEC = TagSpec("tag36h11", 0.16)
COV = np.diag([1e-4] * 3 + [1e-5] * 3)
R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # tag x along the wall, tag z out of it


def wall(n_tags: int = 12, n_frames: int = 60):
    tags = {i + 3: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(n_tags)}
    traj = {f: make_T(rot_z(0.05 * np.sin(f)), [0.12 * f, 0.0, 0.0]) for f in range(n_frames)}
    return tags, traj


def observe(tags, traj, copies=(), rng=None, sigma=0.0, reach=1.0):
    """Each frame sees the tags within ``reach`` (m, along the wall); ``copies`` are
    ``(tag_id, T_world_tag, frames)``: that id seen at that pose instead in those frames (a
    second tag with the id, or the tag's sightings disagreeing with its place)."""
    out = []
    for f, T_wr in traj.items():
        obs = []
        for tid, T_wt in tags.items():
            T = next((T_c for t, T_c, fs in copies if t == tid and f in fs), T_wt)
            if abs(T[0, 3] - T_wr[0, 3]) >= reach:
                continue
            M = inv_T(T_wr) @ T
            if sigma > 0:
                M = M @ se3_exp(rng.normal(size=6) * sigma)
            obs.append(Observation(f, tid, "cam0", M, M, COV, 0.1))
        out.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return out


def known(tags, ids, sigma_trans=1e-4, sigma_rot=1e-4):
    entries = []
    for i in ids:
        p, q = T_to_pos_quat(tags[i])
        entries.append(
            {
                "id": i,
                "position": p.tolist(),
                "orientation": q.tolist(),
                "sigma_rot": sigma_rot,
                "sigma_trans": sigma_trans,
            }
        )
    return {"tags": {"known": entries}}


def solve(frames, extra=None, *sets):
    extra = {"backend": {"name": "isam2"}} | (extra or {})
    cfg = load_config("default", overrides=list(sets), extra=extra)
    b = make_backend(cfg, SPEC)
    for fi in frames:
        b.add_frame(fi)
    return b.finish(), b


# --- A: duplicate ids without losing tags ------------------------------------------------------


def test_a_known_tag_whose_sightings_disagree_by_15_cm_is_kept_and_not_suspected():
    # every other frame sees known tag 6 15 cm along the wall: a floor of a tag edge (0.16 m)
    # is not passed, so nothing is declared and the tag keeps its surveyed place
    tags, traj = wall()
    T_off = tags[6] @ make_T(np.eye(3), [0.15, 0.0, 0.0])
    frames = observe(tags, traj, copies=[(6, T_off, set(range(1, 60, 2)))])
    est, _ = solve(frames, known(tags, [3, 6, 11]))
    assert 6 in est.tags and 6 not in est.left_out_tags
    assert np.linalg.norm(est.tags[6].T_world_tag[:3, 3] - tags[6][:3, 3]) < 1e-3
    assert all(s["tag"] != 6 for s in est.suspects)


def test_a_known_tag_seen_metres_away_is_reported_with_both_places_but_kept():
    tags, traj = wall()
    T_copy = make_T(R_WALL, [5.7, 1.5, 0.4])  # between tags 12 and 13, 3.9 m from tag 6
    frames = observe(tags, traj, copies=[(6, T_copy, set(range(40, 60)))])
    est, _ = solve(frames, known(tags, [3, 6, 11]))
    (s,) = [s for s in est.suspects if s["tag"] == 6]
    assert s["kind"] == "duplicate_id" and s["has_prior"] and not s["left_out"]
    assert np.allclose(s["map_position"], tags[6][:3, 3], atol=1e-3)
    assert np.allclose(s["other_position"], T_copy[:3, 3], atol=0.02)
    assert abs(s["distance_m"] - 3.9) < 0.02 and s["floor_m"] == pytest.approx(0.16)
    assert s["mahalanobis"] ** 2 > SUSPECT_CHI2 and s["sightings"] >= 3
    assert 6 in est.tags and 6 not in est.left_out_tags


def test_a_real_duplicate_metres_away_without_a_prior_is_reported_and_left_out():
    tags, traj = wall()
    T_copy = make_T(R_WALL, [5.7, 1.5, 0.4])
    frames = observe(tags, traj, copies=[(6, T_copy, set(range(40, 60)))])
    est, _ = solve(frames, known(tags, [3, 11]))
    (s,) = [s for s in est.suspects if s["tag"] == 6]
    assert s["kind"] == "duplicate_id" and not s["has_prior"] and s["left_out"]
    assert s["distance_m"] > 3.0
    assert 6 not in est.tags and 6 in est.left_out_tags


def test_the_other_place_must_be_incompatible_under_the_combined_covariances():
    T = make_T(R_WALL, [1.0, 1.5, 0.4])
    p = T[:3, 3] + np.array([[0.30, 0.0, 0.0], [0.31, 0.0, 0.01], [0.29, 0.01, 0.0]])
    # the tag known to a millimetre: 30 cm away is far outside
    tight = np.diag([1e-6] * 3 + [1e-6] * 3)
    assert place_mahalanobis(T, tight, p, 0.005) ** 2 > SUSPECT_CHI2
    # a tag whose marginal spans 20 cm along the wall (tag x): the same place is compatible
    loose = np.diag([1e-4] * 3 + [0.2**2, 1e-6, 1e-6])
    assert place_mahalanobis(T, loose, p, 0.005) ** 2 < SUSPECT_CHI2
    # the spread of the sightings counts too
    spread = T[:3, 3] + np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [0.3, 0.0, 0.0]])
    assert place_mahalanobis(T, tight, spread, 0.005) ** 2 < SUSPECT_CHI2


# --- B: tight priors solve with Cholesky; singular graphs end at once --------------------------


@pytest.mark.parametrize("sigma_trans,sigma_rot", [(1e-4, 1e-5), (1e-5, 1e-6)])
def test_tight_priors_solve_with_cholesky_and_match_qr(sigma_trans, sigma_rot):
    tags, traj = wall(n_tags=20, n_frames=100)
    frames = observe(tags, traj, rng=np.random.default_rng(0), sigma=0.003)
    extra = known(tags, [t for t in tags if t % 4 == 0], sigma_trans, sigma_rot)
    maps = {}
    for fact in ("cholesky", "qr"):
        est, b = solve(frames, extra, f"backend.factorization={fact}", "backend.polish=false")
        assert b._factorization == fact  # Cholesky did not fall back to QR
        maps[fact] = est.tags
    assert set(maps["cholesky"]) == set(maps["qr"]) == set(tags)
    for tid in tags:
        d = maps["cholesky"][tid].T_world_tag[:3, 3] - maps["qr"][tid].T_world_tag[:3, 3]
        assert np.linalg.norm(d) < 1e-4, tid  # measured 1e-15 m


def test_a_map_frame_the_priors_do_not_fix_is_a_graph_error_at_once():
    # TagSLAM's test_20: one known tag with a 1 rad rotation sigma (its README: singular on
    # purpose); Cholesky failed on it, and QR took minutes to return a map turned at random
    tags, traj = wall()
    loose = known(tags, [5], sigma_trans=1e-3, sigma_rot=1.0)
    cfg = load_config("default", extra=loose)
    assert map_frame_sigma_rot(cfg) == pytest.approx(1.0)
    t0 = time.perf_counter()
    with pytest.raises(GraphError, match=r"singular.*tag 5 \(sigma_rot 1 rad.*rotation"):
        solve(observe(tags, traj), loose)
    assert time.perf_counter() - t0 < 1.0
    # three known tags not on one line fix the rotation from their positions alone
    spread = dict(tags)
    spread[8] = make_T(R_WALL, [3.0, 1.5, 2.0])
    ok = load_config("default", extra=known(spread, [3, 8, 12], sigma_trans=1e-3, sigma_rot=1.0))
    assert map_frame_sigma_rot(ok) < 0.01
    check_map_frame(ok)
    # on one line, the rotation about it is left free
    line = load_config("default", extra=known(tags, [3, 8, 12], sigma_trans=1e-3, sigma_rot=1.0))
    with pytest.raises(GraphError, match="not all on one line"):
        check_map_frame(line)


def test_undetermined_variables_are_found_from_their_marginals():
    from tagslam.backends.factors import L, X

    cov = {
        L(3): np.diag([1e-4] * 3 + [1e-6] * 3),
        L(7): np.diag([25.0] * 3 + [1e-6] * 3),  # 5 rad: no information on its rotation
        X(4): np.diag([1e-4] * 3 + [np.nan] * 3),
    }

    def marginal(key):
        if key == X(9):
            raise RuntimeError("Indeterminant linear system")
        return cov[key]

    found = undetermined(marginal, [L(3), L(7), X(4), X(9)])
    assert [u.key for u in found] == [L(7), X(4), X(9)]
    assert found[0].key == L(7)
    assert found[0].sigma_rot_rad == pytest.approx(5.0)
    assert found[0].sigma_trans_m == pytest.approx(1e-3)
    assert found[2].sigma_rot_rad is None


def test_a_graph_error_names_the_variable_and_what_holds_it():
    from tagslam.backends.factors import L, X
    from tagslam.backends.singular import singular_error

    tags, traj = wall(n_tags=4, n_frames=20)
    _, b = solve(observe(tags, traj))
    found = [Undetermined(L(4), 4.0, 9.0), Undetermined(X(12), None, None)]
    text = str(singular_error(b._builder, b._all_factors, found, 12))
    assert "\n" not in text and text.startswith("the factor graph is singular at frame 12: tag 4")
    n = b._builder.n_obs[4]
    why = f"(rotation sigma 4 rad, position sigma 9 m; {n} observations in {n} frames from cam0"
    assert f"{why}, no prior)" in text
    seen = sum(1 for o in b._builder.used_observations if o.frame == 12)
    assert f"frame 12 (no marginal even by QR; {seen} tag observations, 0 odometry steps)" in text


def test_a_map_frame_fixed_only_by_known_tags_seen_later_is_not_an_error(caplog):
    # three known tags, not on one line, with loose rotations: until the second is seen the map
    # turns freely (Cholesky fails on it); that is said, and QR carries on until they fix it
    tags, traj = wall(n_tags=20, n_frames=100)
    tags[8] = make_T(R_WALL, [3.0, 1.5, 1.0])
    tags[16] = make_T(R_WALL, [7.8, 1.5, 1.2])
    frames = observe(tags, traj, rng=np.random.default_rng(0), sigma=0.003)
    est, b = solve(frames, known(tags, [3, 8, 16], sigma_trans=1e-3, sigma_rot=10.0))
    assert set(est.tags) == set(tags) and b._factorization == "qr"
    assert "map's rotation is not fixed yet (it rests on tag 3: prior sigma_rot 10" in caplog.text
    for tid, t in est.tags.items():
        assert np.linalg.norm(t.T_world_tag[:3, 3] - tags[tid][:3, 3]) < 0.02, tid
