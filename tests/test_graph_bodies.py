"""Moving bodies with tags and a static rig (core/bodies.py, backends/graph_bodies.py).

The chain's and the corners' Jacobians against finite differences; a simulated tagged object
moving in front of two static cameras (one calibrated from a prior) against its ground truth;
TagSLAM's shared setups with moving bodies against TagSLAM's /tagslam/odom/body_<name>.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data
from tagslam.backends.body_factors import chain_batch, corner_residuals
from tagslam.backends.graph_bodies import solve_bodies
from tagslam.cli.main import main
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import inv_T, make_T, se3_exp, se3_log
from tagslam.core.records import Observation
from tagslam.eval.agreement import track_agreement
from tagslam.io.calibration import read_camera_poses
from tagslam.io.formats import read_tum
from tagslam.io.tagslam_setup import read_bodies_yaml
from tagslam.sim.bodies import T_BODY_TAG, object_camera, object_config, object_scene


def _random_pose(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    return se3_exp(rng.normal(size=6) * np.array([1, 1, 1, scale, scale, scale]))


def test_chain_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    P = np.array([[_random_pose(rng) for _ in range(4)] for _ in range(3)])
    Z, J = chain_batch(P)
    eps = 1e-6
    for i in range(4):
        for j in range(6):
            Pd = P.copy()
            xi = np.zeros(6)
            xi[j] = eps
            Pd[:, i] = P[:, i] @ se3_exp(xi)
            Zd, _ = chain_batch(Pd)
            for n in range(3):
                num = se3_log(inv_T(Z[n]) @ Zd[n]) / eps
                assert np.allclose(num, J[n, i][:, j], atol=1e-5)


def test_corner_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(4)
    Z = np.array([make_T(se3_exp(rng.normal(size=6) * 0.2)[:3, :3], [0.1, -0.05, 1.5])])
    cams, idx, size = [object_camera()], np.array([0]), np.array([0.16])
    r, A, valid = corner_residuals(Z, cams, idx, size, np.zeros((1, 4, 2)))
    assert valid.all()
    eps = 1e-7
    for j in range(6):
        xi = np.zeros(6)
        xi[j] = eps
        rd, _, _ = corner_residuals(Z @ se3_exp(xi)[None], cams, idx, size, np.zeros((1, 4, 2)))
        assert np.allclose((rd - r)[0] / eps, A[0][:, j], atol=1e-3 * (1 + np.abs(A[0][:, j])))


# --- a tagged object in front of two static cameras ----------------------------------------


def _scene(n_frames: int, pixel_noise: float):
    s = object_scene(n_frames, pixel_noise)
    return s.cameras, s.observations, s.T_world_body


def _bodies_config(amnesia: bool, cam1_prior: np.ndarray):
    return object_config(amnesia, {"cam1": (cam1_prior, 0.01, 0.01)})


def test_tracked_object_seen_by_static_cameras_recovers_truth() -> None:
    """The block's pose per frame and its two unknown tags on it, with cam1's extrinsic from a
    prior 1.2 cm / 0.7 deg off, at 0.3 px corner noise: measured 0.91 mm RMS (2.2 mm max) for the
    block, 0.17 mm for its tags, cam1 1.8 mm / 0.06 deg; bounds about 2x."""
    cams, observations, truth = _scene(40, 0.3)
    off = cams["cam1"].T_robot_cam @ se3_exp(np.array([0.01, -0.01, 0.01, 0.01, -0.01, 0.01]) * 0.7)
    cfg = _bodies_config(False, off)
    sol = solve_bodies(
        cfg, observations, cams, {"cam0": np.eye(4), "cam1": off}, {}, lambda t: "block"
    )
    track = sol.bodies["block"]
    assert set(track.T_world_body) == set(observations)
    err = [np.linalg.norm(track.T_world_body[f][:3, 3] - truth[f][:3, 3]) for f in truth]
    assert np.sqrt(np.mean(np.square(err))) < 2e-3 and max(err) < 5e-3
    for t in (1, 2):
        assert np.linalg.norm(track.T_body_tag[t][:3, 3] - T_BODY_TAG[t][:3, 3]) < 5e-4
    d = se3_log(inv_T(cams["cam1"].T_robot_cam) @ sol.T_rig_cam["cam1"])
    assert np.linalg.norm(d[3:]) < 4e-3 and np.degrees(np.linalg.norm(d[:3])) < 0.15


def test_amnesia_solves_each_frame_from_the_priors_alone() -> None:
    """With amnesia every frame starts from the priors (TagSLAM's copyPosesAndReset): a tag
    without a prior tells a frame nothing, so the block rests on tag 0 alone, in the frames that
    see it."""
    cams, observations, truth = _scene(12, 0.3)
    off = cams["cam1"].T_robot_cam @ se3_exp(np.array([0.0, 0.0, 0.0, 0.003, 0.0, 0.0]))
    cfg = _bodies_config(True, off)
    sol = solve_bodies(
        cfg, observations, cams, {"cam0": np.eye(4), "cam1": off}, {}, lambda t: "block"
    )
    track = sol.bodies["block"]
    seen0 = {o.frame for v in observations.values() for o in v if o.tag_id == 0}
    assert set(track.T_world_body) == seen0 and set(track.T_body_tag) == {0}
    err = [np.linalg.norm(track.T_world_body[f][:3, 3] - truth[f][:3, 3]) for f in seen0]
    assert max(err) < 0.06  # measured 3.8 cm: one 8 cm tag at 1.5 m, its depth


def _moving_rig_scene(n_frames: int, rig_error_m: float):
    """cam0 on a rig swaying 0.1 m, four map tags 1.8-2.4 m away around the block 1.5 m
    away: the observations, the rig's true poses and those a backend left ``rig_error_m`` off,
    and the map tags' poses."""
    from tagslam.core.records import Detection, FrameInfo, Sequence, TagSpec
    from tagslam.detection.observe import make_observations, tag_corners
    from tagslam.sim.bodies import OBJECT_TAG_SIZE

    rng = np.random.default_rng(5)
    cam = object_camera("cam0")
    facing = T_BODY_TAG[0][:3, :3]  # z towards the camera
    spots = ([-0.6, -0.4, 2.0], [0.6, -0.4, 2.4], [0.0, 0.5, 1.8], [0.6, 0.45, 2.1])
    T_world_map = {10 + i: make_T(facing, p) for i, p in enumerate(spots)}
    scene = object_scene(n_frames, 0.0)
    rig: dict[int, np.ndarray] = {}
    rig_off: dict[int, np.ndarray] = {}
    dets: dict[int, list[Detection]] = {}
    for f in range(n_frames):
        a = 2 * np.pi * f / n_frames
        rig[f] = se3_exp(np.array([0.02 * np.sin(a), 0.03 * np.cos(a), 0, 0.05 * np.cos(a), 0, 0]))
        rig_off[f] = rig[f] @ se3_exp(np.array([0, 0, 0, rig_error_m, -rig_error_m, 0]))
        tags = {**T_world_map, 0: scene.T_world_body[f] @ T_BODY_TAG[0]}
        for t, T_wt in tags.items():
            T_ct = inv_T(rig[f]) @ T_wt
            uv, _ = cam.project(tag_corners(OBJECT_TAG_SIZE) @ T_ct[:3, :3].T + T_ct[:3, 3])
            uv = uv + rng.normal(scale=0.3, size=(4, 2))
            dets.setdefault(f, []).append(Detection(f, t, uv, "cam0"))
    seq = Sequence(
        root=Path("rig"),
        name="rig",
        camera=cam,
        tags=TagSpec("tag36h11", OBJECT_TAG_SIZE),
        frames=tuple(FrameInfo(f, 0.1 * f) for f in range(n_frames)),
        frame_rate=10.0,
        cameras=(cam,),
    )
    obs = make_observations(dets, seq, load_config("default").observation).observations
    return cam, obs, rig, rig_off, T_world_map


def test_amnesia_with_a_moving_rig_solves_its_pose_and_the_map_tags_every_frame() -> None:
    """With amnesia TagSLAM restarts the map's tags from their priors every frame too: a moving
    rig's pose of a frame then rests on that frame's views of them and of the block, solved here
    (``amnesia_map``), not on the backend's pose (given 1 cm off); each map tag's copy stays
    within its 0.1 mm prior (TagSLAM's test_18 in benchmarks/tagslam_suite.py)."""
    from tagslam.core.geometry import T_to_pos_quat

    cam, obs, rig, rig_off, T_world_map = _moving_rig_scene(8, 0.01)
    p0, q0 = T_to_pos_quat(T_BODY_TAG[0])
    tag0 = {"id": 0, "position": p0.tolist(), "orientation": q0.tolist()}
    known = []
    for t, T in T_world_map.items():
        p, q = T_to_pos_quat(T)
        known.append({"id": t, "position": p.tolist(), "orientation": q.tolist()})
    extra = {
        "tags": {"known": [{**k, "sigma_rot": 1e-5, "sigma_trans": 1e-4} for k in known]},
        "bodies": {"amnesia": True, "moving": [{"name": "block", "tags": [tag0]}]},
    }
    cfg = load_config("default", extra=extra)
    moving = {f: [o for o in v if o.tag_id == 0] for f, v in obs.items()}
    on_map = {f: [o for o in v if o.tag_id != 0] for f, v in obs.items()}
    priors = {t: (T, 1e-5, 1e-4) for t, T in T_world_map.items()}
    owner = {0: "block"}.get
    args = (cfg, moving, {"cam0": cam}, {"cam0": np.eye(4)}, rig_off, owner)
    sol = solve_bodies(*args, amnesia_map=(on_map, priors))
    assert set(sol.T_world_rig_frames) == set(rig) and set(sol.map_tags) == set(T_world_map)
    err = [np.linalg.norm(sol.T_world_rig_frames[f][:3, 3] - rig[f][:3, 3]) for f in rig]
    assert max(err) < 6e-3  # measured 3.6 mm (8 cm tags 2 m away), the backend's 14 mm
    for t, T in sol.map_tags.items():
        assert np.linalg.norm(T[:3, 3] - T_world_map[t][:3, 3]) < 3e-4
    assert solve_bodies(*args).T_world_rig_frames == {}  # without: the backend's rig stays


def test_bodies_config_errors_name_the_entry() -> None:
    with pytest.raises(ConfigError, match=r"bodies.moving\[0\] \(b\): needs a tag with a pose"):
        load_config("default", extra={"bodies": {"moving": [{"name": "b", "tags": [{"id": 1}]}]}})
    known = {"tags": {"known": [{"id": 1, "position": [0, 0, 0]}]}}
    body = {"moving": [{"name": "b", "tags": [{"id": 1, "position": [0, 0, 0]}]}]}
    with pytest.raises(ConfigError, match="tag 1 is a map tag or ignored"):
        load_config("default", extra={**known, "bodies": body})


# --- TagSLAM's setups with moving bodies ------------------------------------------------------

# setup -> (body, RMS bound cm, max bound cm): about 2-3x the agreement measured with TagSLAM's
# /tagslam/odom/body_<name> (in the comment), and within issue 17's 2 cm everywhere
BODY_CASES = {
    "test_23": ("tag_board", 0.1, 0.2),  # 0.019 / 0.049 cm over 372 poses
    "test_4": ("wand", 0.15, 0.5),  # 0.042 / 0.20 cm over 101 poses
    # amnesia: TagSLAM's bag holds the last 2 frames' poses only; these see only tags with
    # 1 m / 1 rad priors through two 3300 px lenses, whose mirrored IPPE pose fits as well: a
    # tag started mirrored turned the cube 14 deg (1.41 cm) until its prior chose the solution
    "test_15": ("cube", 0.4, 0.4),  # 0.14 / 0.15 cm
    # (test_18's block, 0.044 / 0.045 cm, takes 23 s here: the suite measures it)
}


@pytest.mark.parametrize("case", list(BODY_CASES))
def test_moving_body_track_agrees_with_tagslam(tmp_path: Path, case: str) -> None:
    from tagslam.io.tagslam_reference import read_reference, reference_bag

    src = shared_data("tagslam_more", case)
    body, rms_cm, max_cm = BODY_CASES[case]
    out = tmp_path / case
    assert main(["-q", "optimize", str(src), "--out", str(out), "--no-progress", "--no-plots"]) == 0
    bag = reference_bag(src)
    assert bag is not None
    t_ref, T_ref = read_reference(bag).tracks[body]
    st, T = read_tum(out / "bodies" / f"{body}.tum")
    a = track_agreement(st, T, t_ref, T_ref)
    assert a["coverage"] == 1.0
    assert a["rms_m"] * 100 < rms_cm and a["max_m"] * 100 < max_cm
    # poses.yaml lists the body with its tags, read back as TagSLAM's bodies are
    report = json.loads((out / "report.json").read_text())
    written = read_bodies_yaml(out / "poses.yaml")[body]
    assert not written.is_static
    assert {t for t, _, _ in written.tags} == {
        int(t) for t in report["moving_bodies"][body]["tags"]
    }
    # the static cameras test_4 calibrates carry their marginal (R) in camera_poses.yaml
    if case == "test_4":
        poses = read_camera_poses(out / "camera_poses.yaml")
        covs = [c for _, c in poses.values() if c is not None]
        assert poses and len(covs) == len(poses)
        sigma_mm = [1e3 * float(np.sqrt(c[3:, 3:].diagonal().max())) for c in covs]
        assert min(sigma_mm) > 0.05 and max(sigma_mm) < 5  # 0.37-0.60 mm; 1e-3 before
        # factor_errors.csv has the wand's corner projections, marked used (1) exactly where
        # the body graph solved them (benchmarks/tagslam_suite.py's kept-corners RMS reads it)
        with (out / "factor_errors.csv").open(newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if r["kind"] == "projection"]
        assert {r["used"] for r in rows} <= {"0", "1"}
        assert sum(r["used"] == "1" for r in rows) == report["polish"]["bodies"]["observations"]


def test_frozen_config_field_is_a_dataclass() -> None:
    cfg = load_config("default")
    assert dataclasses.is_dataclass(cfg.bodies) and not cfg.bodies.moving


def test_late_observations_join_the_solve_but_place_nothing() -> None:
    """``late`` (backend.corners_steep_views): they add their corners where their frame has other
    chains and their body and tag are placed; a tag seen only by them stays out."""
    cams, observations, _ = _scene(12, 0.3)
    regular: dict[int, list[Observation]] = {}
    late: dict[int, list[Observation]] = {}
    for f, obs in observations.items():
        for o in obs:
            is_late = o.tag_id == 2 or (o.tag_id == 1 and f % 2 == 0)
            (late if is_late else regular).setdefault(f, []).append(o)
    late[99] = [dataclasses.replace(late[0][0], frame=99)]  # a frame with no other chain
    cfg = _bodies_config(False, cams["cam1"].T_robot_cam)
    T_rig_cam = {"cam0": np.eye(4), "cam1": cams["cam1"].T_robot_cam}
    sol = solve_bodies(cfg, regular, cams, T_rig_cam, {}, lambda t: "block", late)
    n_regular = sum(len(v) for v in regular.values())
    n_late_1 = sum(1 for v in late.values() for o in v if o.tag_id == 1 and o.frame != 99)
    assert sol.info["observations"] == n_regular + n_late_1
    assert (
        set(sol.bodies["block"].T_body_tag) == {0, 1} and 99 not in sol.bodies["block"].T_world_body
    )
