"""Boards whose pose is unknown (``tags.boards``): a few views of a few tags place every tag.

Synthetic observations are built from a known world, as in ``test_priors_and_duplicates.py``;
TagSLAM's test_24 (ten staggered boards, one of them posed) is the real case.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_data
from tagslam.backends import FrameInput, make_backend
from tagslam.backends.isam2 import ISAM2Backend
from tagslam.core.boards import grid_layout
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, rot_z, se3_exp
from tagslam.core.records import Observation, TagSpec
from tagslam.io.formats import read_tags_yaml

SPEC = TagSpec("tag36h11", 0.1)
COV = np.diag([1e-4] * 3 + [1e-5] * 3)
R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # tag x along the wall, z out of it
T_WORLD_BOARD = make_T(R_WALL @ rot_z(0.1), [1.0, 1.5, 0.3])
LAYOUT = dict(grid_layout(20, 3, 4, 0.1, 0.5))  # ids 20..31, pitch 0.15 m
SEEN = {20, 21, 25, 26}  # the only board tags any frame sees


def _pose_entry(tid: int, T: np.ndarray, sigma: float) -> dict:
    p, q = T_to_pos_quat(T)
    return {
        "id": tid,
        "position": p.tolist(),
        "orientation": q.tolist(),
        "sigma_rot": sigma,
        "sigma_trans": sigma,
    }


def _world(layout_sigma: float = 1e-5) -> tuple[dict[int, np.ndarray], dict]:
    """A known tag (1) on the wall, a board beside it, and the config that says so."""
    tags = {1: make_T(R_WALL, [0.4, 1.5, 0.3])}
    tags |= {tid: T_WORLD_BOARD @ T for tid, T in LAYOUT.items()}
    board = [_pose_entry(t, T, layout_sigma) for t, T in LAYOUT.items()]
    extra = {
        "tags": {
            "known": [_pose_entry(1, tags[1], 1e-4)],
            "boards": [{"name": "wall", "tags": board}],
        }
    }
    return tags, extra


def _frames(tags: dict[int, np.ndarray], n: int = 12, sigma: float = 0.002) -> list[FrameInput]:
    """Frames along the wall, each seeing tag 1 and the SEEN board tags within 0.6 m of it."""
    rng = np.random.default_rng(3)
    out = []
    for f in range(n):
        T_wr = make_T(rot_z(0.03 * np.sin(f)), [0.3 + 0.08 * f, 0.0, 0.3])
        obs = []
        for tid, T_wt in tags.items():
            if (tid != 1 and tid not in SEEN) or abs(T_wt[0, 3] - T_wr[0, 3]) > 0.6:
                continue
            M = inv_T(T_wr) @ T_wt @ se3_exp(rng.normal(size=6) * sigma)
            obs.append(Observation(f, tid, "cam0", M, M, COV, 0.1))
        out.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return out


@pytest.mark.parametrize("backend,sigma", [("isam2", 1e-5), ("isam2", 1e-6), ("batch", 1e-5)])
def test_a_few_views_of_a_few_board_tags_place_every_tag_of_it(backend, sigma):
    tags, extra = _world(sigma)
    cfg = load_config("default", extra={"backend": {"name": backend}} | extra)
    b = make_backend(cfg, SPEC)
    for fi in _frames(tags):
        b.add_frame(fi)
    est = b.finish()
    assert set(est.tags) == set(tags)  # the 8 board tags never seen too
    err = {
        t: float(np.linalg.norm(est.tags[t].T_world_tag[:3, 3] - T[:3, 3])) for t, T in tags.items()
    }
    assert max(err.values()) < 0.005, err  # measured 0.96 mm, both backends
    if backend == "isam2":
        assert isinstance(b, ISAM2Backend)
        # layout sigmas of 1e-6 are held at MIN_LAYOUT_SIGMA (1e-5): no fallback to QR
        assert b._factorization == "cholesky"


def test_the_chain_backend_maps_board_tags_as_independent_tags():
    tags, extra = _world()
    b = make_backend(load_config("default", extra={"backend": {"name": "chain"}} | extra), SPEC)
    for fi in _frames(tags):
        b.add_frame(fi)
    assert set(b.finish().tags) == {1} | SEEN


def test_board_tags_without_a_board_are_not_placed():
    tags, extra = _world()
    extra["tags"].pop("boards")
    b = make_backend(load_config("default", extra=extra), SPEC)
    for fi in _frames(tags):
        b.add_frame(fi)
    assert set(b.finish().tags) == {1} | SEEN


def test_a_board_tag_may_be_neither_known_nor_on_two_boards():
    _, extra = _world()
    extra["tags"]["known"].append(extra["tags"]["boards"][0]["tags"][0])
    with pytest.raises(ConfigError, match="tag 20 is on a board and known"):
        load_config("default", extra=extra)
    _, extra = _world()
    board = extra["tags"]["boards"][0]
    extra["tags"]["boards"].append({"name": "again", "tags": board["tags"][:1]})
    with pytest.raises(ConfigError, match="tag 20 is on a board twice"):
        load_config("default", extra=extra)


def report_refined_small_tags(out) -> bool:
    """The corner refinement took more detections than the observations used: the small ones."""
    report = json.loads((out / "report.json").read_text())
    refined = report["polish"]["corner_refinement"]["detections"]
    return refined > report["counts"]["observations_used"]


def test_tagslam_test_24_staggered_boards_agree_with_tagslam(tmp_path):
    """Nine staggered boards of tag36h11 (one posed, eight estimated) and two of another family
    (ids 2080-2113, past tag36h11's: a setup's ids are TagSLAM's, not checked against a
    family), with the setup's plane and distance measurements, and its detections below
    minimum_tag_area in the corner refinement as TagSLAM keeps them."""
    from tagslam.cli.main import main
    from test_tagslam_data import agreement

    src = shared_data("tagslam_more", "test_24")
    out = tmp_path / "out"
    args = ["-q", "optimize", str(src), "--out", str(out), "--no-progress", "--allow-unsupported"]
    assert main(args) == 0
    got = agreement(src, out)
    assert got["missing"] == []
    est = read_tags_yaml(out / "tags.yaml")
    assert {153, 156, 161} <= set(est)  # never detected: placed by their board's layout
    # measured 0.83 / 1.24 cm, 1.27 deg (the small detections left out of the refinement:
    # 2.13 / 5.16 cm; before boards: 9.1 / 28.7 cm, 64 tags missing)
    assert got["median_m"] < 0.02 and got["max_m"] < 0.03 and got["rot_max_deg"] < 2.5, got
    assert report_refined_small_tags(out)
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["frames_with_pose"] == report["counts"]["frames"]
