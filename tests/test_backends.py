"""Every backend on the same observations: noise-free exactness, the paper's formula, graph errors.

Observations are built directly from a known world (no detector), so the only error is what a
backend adds.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from tagslam.backends import FrameInput, make_backend
from tagslam.backends.graph import X, explain_gtsam_error, noise_from_covariance
from tagslam.core.config import load_config
from tagslam.core.errors import GraphError
from tagslam.core.geometry import inv_T, local, make_T, rot_z, se3_exp
from tagslam.core.records import Observation, TagSpec

BACKENDS = ["chain", "isam2", "batch"]
COV = np.diag([1e-4] * 3 + [1e-5] * 3)
SPEC = TagSpec("tag36h11", 0.16)

# tag frame -> world: tag x along world x, tag y up (world z), tag z out of the wall (-y)
R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def wall_world(n_tags: int = 10, n_frames: int = 40, wobble: float = 0.05):
    tags = {i + 3: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(n_tags)}
    traj = {f: make_T(rot_z(wobble * np.sin(f)), [0.12 * f, 0.0, 0.0]) for f in range(n_frames)}
    return tags, traj


def observe_world(tags, traj, rng=None, sigma=0.0, reach=1.0, skip=()):
    frames = []
    for f, T_wr in traj.items():
        obs = []
        for tid, T_wt in tags.items():
            if tid in skip or abs(T_wt[0, 3] - T_wr[0, 3]) >= reach:
                continue
            M = inv_T(T_wr) @ T_wt
            if sigma > 0:
                M = M @ se3_exp(rng.normal(size=6) * sigma)
            obs.append(Observation(f, tid, "cam0", M, M, COV, 0.1))
        frames.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return frames


def run(name, frames, **overrides):
    sets = [f"{k}={v}" for k, v in overrides.items()]
    cfg = load_config("default", overrides=sets, extra={"backend": {"name": name}})
    b = make_backend(cfg, SPEC)
    outs = [b.add_frame(fi) for fi in frames]
    return b.finish(), outs


@pytest.mark.parametrize("name", BACKENDS)
def test_noise_free_recovers_truth(name):
    tags, traj = wall_world()
    est, _ = run(name, observe_world(tags, traj))
    T_first = tags[3]  # the first tag seen (lowest id in the first frame) is the origin
    assert set(est.tags) == set(tags)
    for tid, t in est.tags.items():
        assert np.abs(t.T_world_tag - inv_T(T_first) @ tags[tid]).max() < 1e-6
    for f, T in traj.items():
        assert np.abs(est.T_world_robot[f] - inv_T(T_first) @ T).max() < 1e-6
    if name != "chain":
        assert est.graph_error is not None and est.graph_error < 1e-12
        assert all(
            t.covariance is not None and t.covariance.shape == (6, 6) for t in est.tags.values()
        )


def test_chain_is_the_papers_formula():
    """T_n = T_{n-1} M_{n-1}^-1 M_n with the first sighting, never revised.

    The robot is placed off the last known tag.
    """
    rng = np.random.default_rng(3)
    tags, traj = wall_world()
    frames = observe_world(tags, traj, rng, sigma=0.01)
    est, _outs = run("chain", frames)
    placed: dict[int, np.ndarray] = {}
    order: list[int] = []
    for fi in frames:
        if not placed:
            first = min(fi.observations, key=lambda o: o.tag_id)
            placed[first.tag_id] = np.eye(4)
            order.append(first.tag_id)
        known = [o for o in fi.observations if o.tag_id in placed]
        ref = max(known, key=lambda o: order.index(o.tag_id))
        T_robot = placed[ref.tag_id] @ inv_T(ref.T_robot_tag)
        assert np.array_equal(est.T_world_robot[fi.frame], T_robot)
        for o in fi.observations:
            if o.tag_id not in placed:
                placed[o.tag_id] = placed[ref.tag_id] @ inv_T(ref.T_robot_tag) @ o.T_robot_tag
                order.append(o.tag_id)
    for tid, T in placed.items():
        assert np.array_equal(est.tags[tid].T_world_tag, T)


def test_graph_beats_chain_on_noisy_observations():
    rng = np.random.default_rng(7)
    tags, traj = wall_world(n_tags=20, n_frames=100, wobble=0.02)
    frames = observe_world(tags, traj, rng, sigma=0.01)
    errs = {}
    for name in BACKENDS:
        est, _ = run(name, frames)
        d = [
            np.linalg.norm((inv_T(tags[3]) @ tags[t])[:3, 3] - e.T_world_tag[:3, 3])
            for t, e in est.tags.items()
        ]
        errs[name] = float(np.sqrt(np.mean(np.square(d))))
    assert errs["isam2"] < errs["chain"] / 2
    assert errs["batch"] < errs["chain"] / 2
    assert abs(errs["isam2"] - errs["batch"]) < 0.2 * errs["batch"] + 1e-4


def test_between_factor_error_lives_in_the_measurements_right_tangent():
    """GTSAM's BetweenFactorPose3 error is Log(measured^-1 x^-1 l): the covariance's space."""
    rng = np.random.default_rng(1)
    T_x, M = se3_exp(rng.normal(size=6)), se3_exp(rng.normal(size=6))
    xi = rng.normal(size=6) * 0.01
    T_l = T_x @ M @ se3_exp(xi)
    f = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(M), noise_from_covariance(np.eye(6)))
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(T_x))
    v.insert(2, gtsam.Pose3(T_l))
    assert np.allclose(f.unwhitenedError(v), xi, atol=1e-9)
    assert np.allclose(local(M, inv_T(T_x) @ T_l), xi, atol=1e-9)


@pytest.mark.parametrize("name", BACKENDS)
def test_disconnected_tags_are_left_out_by_name(name):
    tags, traj = wall_world()
    frames = list(observe_world(tags, traj))
    # a far group of tags seen only in two extra frames that see none of the map's tags
    far = {100: make_T(R_WALL, [50, 1.5, 0.4]), 101: make_T(R_WALL, [50.5, 1.5, 0.4])}
    T_far = make_T(np.eye(3), [50.2, 0, 0])
    for k in range(2):
        obs = tuple(
            Observation(100 + k, t, "c", inv_T(T_far) @ T, inv_T(T_far) @ T, COV, 0.1)
            for t, T in far.items()
        )
        frames.append(FrameInput(100 + k, 20.0 + k, obs, None))
    est, outs = run(name, frames)
    assert est.left_out_tags == [100, 101]
    assert outs[-1].status == "not_connected" and outs[-1].T_world_robot is None
    assert 100 not in est.tags


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_odometry_carries_frames_without_tags(name):
    tags, traj = wall_world()
    frames = []
    for fi in observe_world(tags, traj):
        T_odom = traj[fi.frame]  # perfect odometry, odom frame = world frame
        obs = () if 15 <= fi.frame < 20 else fi.observations
        frames.append(FrameInput(fi.frame, fi.stamp, obs, T_odom))
    est, outs = run(name, frames)
    assert [o.status for o in outs[15:20]] == ["odometry_only"] * 5
    T0 = inv_T(tags[3])
    for f in range(15, 20):
        assert np.abs(est.T_world_robot[f] - T0 @ traj[f]).max() < 1e-5


def test_chain_has_no_pose_without_a_known_tag():
    tags, traj = wall_world()
    frames = [
        FrameInput(f.frame, f.stamp, () if f.frame == 5 else f.observations, None)
        for f in observe_world(tags, traj)
    ]
    est, outs = run("chain", frames)
    assert 5 not in est.T_world_robot and outs[5].status == "not_connected"


def test_configured_anchor_tag_fixes_the_map_frame():
    tags, traj = wall_world()
    T_anchor = tags[6]
    from tagslam.core.geometry import T_to_pos_quat

    p, q = T_to_pos_quat(T_anchor)
    for name in BACKENDS:
        cfg = load_config(
            "default",
            extra={
                "backend": {"name": name},
                "anchor": {"tag_id": 6, "position": p.tolist(), "orientation": q.tolist()},
            },
        )
        b = make_backend(cfg, SPEC)
        for fi in observe_world(tags, traj):
            b.add_frame(fi)
        est = b.finish()
        # frames before tag 6 is first seen have no pose; the map is in the world frame
        for tid, t in est.tags.items():
            assert np.abs(t.T_world_tag - tags[tid]).max() < 1e-6, name


def test_indeterminant_error_names_the_tag():
    msg = (
        "Indeterminant linear system detected while working near variable"
        " 7782220156096217095 (Symbol: l7)."
    )
    e = explain_gtsam_error(RuntimeError(msg))
    assert isinstance(e, GraphError) and "tag 7" in str(e) and "Symbol" not in str(e)
    e = explain_gtsam_error(RuntimeError("Indeterminant linear system ... (Symbol: x12)."))
    assert "frame 12" in str(e)


def test_isam2_online_pose_equals_batch_on_exact_data():
    tags, traj = wall_world()
    frames = observe_world(tags, traj)
    est, outs = run("isam2", frames)
    # the map is anchored once a tag is seen in a second frame (a misread id is one frame's):
    # the first frame has no online pose, and is placed at the end like any kept frame
    assert outs[0].T_world_robot is None and outs[0].status == "before_anchor"
    for o in outs[1:]:
        assert np.abs(o.T_world_robot - inv_T(tags[3]) @ traj[o.frame]).max() < 1e-6
    assert np.abs(est.T_world_robot[0] - inv_T(tags[3]) @ traj[0]).max() < 1e-6
    assert X(3) != X(4)


# --- known tags (issue 4): priors fix the map frame; groups tied only by priors ---------------


def known_cfg_extra(tags, ids, sigma=1e-4):
    from tagslam.core.geometry import T_to_pos_quat

    known = []
    for i in ids:
        p, q = T_to_pos_quat(tags[i])
        known.append(
            {
                "id": i,
                "position": p.tolist(),
                "orientation": q.tolist(),
                "sigma_rot": sigma,
                "sigma_trans": sigma,
            }
        )
    return {"tags": {"known": known}}


def run_extra(name, frames, extra):
    cfg = load_config("default", extra={**extra, "backend": {"name": name}})
    b = make_backend(cfg, SPEC)
    outs = [b.add_frame(fi) for fi in frames]
    return b.finish(), outs


@pytest.mark.parametrize("name", BACKENDS)
def test_known_tags_put_the_map_in_their_frame(name):
    """With a known tag the estimate is in the world frame itself: no alignment, no origin tag."""
    tags, traj = wall_world()
    G = make_T(rot_z(0.7), [5.0, -2.0, 0.0])  # the building frame: not the first tag's
    tags = {i: G @ T for i, T in tags.items()}
    traj = {f: G @ T for f, T in traj.items()}
    est, _ = run_extra(name, observe_world(tags, traj), known_cfg_extra(tags, [5]))
    for tid, t in est.tags.items():
        assert np.abs(local(tags[tid], t.T_world_tag)).max() < 1e-6, (name, tid)
    for f, T in est.T_world_robot.items():
        assert np.abs(local(traj[f], T)).max() < 1e-6, (name, f)


def test_groups_never_seen_together_are_each_placed_by_their_known_tag():
    """Two walls 20 m apart, never in one frame, no odometry: each is placed by its own known
    tag, and a third group without one is left out rather than linked by invention."""
    tags = {i: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(5)}
    tags |= {10 + i: make_T(R_WALL, [20 + 0.6 * i, 1.5, 0.4]) for i in range(5)}
    tags |= {30 + i: make_T(R_WALL, [40 + 0.6 * i, 1.5, 0.4]) for i in range(5)}
    traj = {f: make_T(np.eye(3), [0.1 * f, 0.0, 0.0]) for f in range(30)}
    traj |= {100 + f: make_T(np.eye(3), [20 + 0.1 * f, 0.0, 0.0]) for f in range(30)}
    traj |= {200 + f: make_T(np.eye(3), [40 + 0.1 * f, 0.0, 0.0]) for f in range(30)}
    frames = observe_world(tags, traj)
    from tagslam.backends.base import covisibility_groups

    groups = covisibility_groups({fi.frame: list(fi.observations) for fi in frames})
    assert groups == [[0, 1, 2, 3, 4], [10, 11, 12, 13, 14], [30, 31, 32, 33, 34]]
    est, outs = run_extra("isam2", frames, known_cfg_extra(tags, [2, 12]))
    assert sorted(est.tags) == [0, 1, 2, 3, 4, 10, 11, 12, 13, 14]
    assert est.left_out_tags == [30, 31, 32, 33, 34]
    for tid, t in est.tags.items():
        assert np.abs(local(tags[tid], t.T_world_tag)).max() < 1e-6, tid
    assert {o.status for o in outs if o.frame >= 200} == {"not_connected"}


def test_known_and_anchor_together_is_a_config_error():
    from tagslam.core.errors import ConfigError

    tags, _ = wall_world()
    with pytest.raises(ConfigError, match="use one of them"):
        load_config("default", overrides=["anchor.tag_id=3"], extra=known_cfg_extra(tags, [4]))
    with pytest.raises(ConfigError, match=r"tags.known\[0\]: needs an 'id' and a 'position'"):
        load_config("default", extra={"tags": {"known": [{"id": 3}]}})


# --- planar ambiguity (issue 5): both IPPE solutions, the right one chosen or none -------------

from tagslam.core.geometry import rot_x, rot_y  # noqa: E402


def ambiguous(o: Observation, wrong_first: bool, axis_angle: tuple[str, float]) -> Observation:
    """``o`` as an ambiguous observation: the true pose and a wrong one (the tag turned about
    its own x or y axis, as the planar ambiguity does), the wrong one first if asked."""
    axis, deg = axis_angle
    R = rot_x(np.radians(deg)) if axis == "x" else rot_y(np.radians(deg))
    wrong = o.T_robot_tag @ make_T(R, [0, 0, 0])
    best, alt = (wrong, o.T_robot_tag) if wrong_first else (o.T_robot_tag, wrong)
    return Observation(
        o.frame,
        o.tag_id,
        "cam0",
        best,
        best,
        COV,
        0.1,
        T_cam_tag_alt=alt,
        reprojection_error_alt_px=0.11,
        tag_size=0.16,
        covariance_alt=COV,
        ambiguous=True,
    )


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_ambiguous_sightings_of_a_mapped_tag_take_the_solution_the_map_predicts(name):
    tags, traj = wall_world()
    frames = observe_world(tags, traj)
    out = []
    for k, fi in enumerate(frames):  # tag 6: every sighting ambiguous, the wrong one first in half
        # (and mirrored a different way in every third view, as the wrong solution of each view is)
        wrong = ("y", 25.0) if k % 3 else ("x", -20.0)
        obs = tuple(
            ambiguous(o, k % 2 == 0, wrong) if o.tag_id == 6 else o for o in fi.observations
        )
        out.append(FrameInput(fi.frame, fi.stamp, obs, None))
    est, _ = run(name, out)
    assert (
        np.abs(local(inv_T(tags[3]) @ tags[6], est.tags[6].T_world_tag)).max() < 1e-6
    )  # tag 3 is the origin
    a = est.ambiguity
    assert (
        a["switched"] > 0
        and a["kept_best"] > 0
        and a["switched"] + a["kept_best"] == a["ambiguous"]
    )


def test_a_new_tag_seen_ambiguously_is_not_guessed_but_settled_by_two_views():
    """A tag first seen only ambiguously does not join on a guess; two views, whose wrong
    solutions disagree (each mirrored about its own line of sight), settle it."""
    tags, traj = wall_world()
    frames = observe_world(tags, traj)
    out = []
    for fi in frames:
        obs = []
        for o in fi.observations:
            if o.tag_id == 9:  # tilt the wrong solution a different way in every frame
                axis = (
                    ("x", 20.0)
                    if fi.frame % 3 == 0
                    else (("y", -22.0) if fi.frame % 3 == 1 else ("x", -18.0))
                )
                o = ambiguous(o, fi.frame % 2 == 1, axis)
            obs.append(o)
        out.append(FrameInput(fi.frame, fi.stamp, tuple(obs), None))
    est, _ = run("isam2", out)
    assert np.abs(local(inv_T(tags[3]) @ tags[9], est.tags[9].T_world_tag)).max() < 1e-6
    assert est.ambiguity["resolved_later"] >= 2 and est.ambiguity["unresolved"] == 0

    once = [out[0]] + [
        FrameInput(fi.frame, fi.stamp, tuple(o for o in fi.observations if o.tag_id != 9), None)
        for fi in out[1:]
    ]
    first9 = next(i for i, fi in enumerate(out) if any(o.tag_id == 9 for o in fi.observations))
    once[first9] = out[first9]  # tag 9 sighted exactly once, ambiguously
    est, _ = run("isam2", once)
    assert 9 not in est.tags and 9 in est.left_out_tags
    assert est.ambiguity["unresolved"] == 1 and est.rejected["ambiguous_unresolved"] == 1


def test_the_chain_ignores_the_alternative_as_the_paper_does():
    tags, traj = wall_world()
    frames = observe_world(tags, traj)
    out = [
        FrameInput(
            fi.frame,
            fi.stamp,
            tuple(
                ambiguous(o, False, ("y", 25.0)) if o.tag_id == 6 else o for o in fi.observations
            ),
            None,
        )
        for fi in frames
    ]
    est, _ = run("chain", out)  # the paper's chain ignores the alternative
    assert np.abs(local(inv_T(tags[3]) @ tags[6], est.tags[6].T_world_tag)).max() < 1e-6


def test_the_anchor_is_the_configured_tag_else_a_known_one_else_the_first_seen():
    from tagslam.backends.base import pick_anchor

    T = make_T(np.eye(3), [0.0, 0.0, 2.0])
    tight, loose = COV * 0.25, COV * 4.0
    obs = (
        Observation(0, 9, "cam0", T, T, loose, 0.1),
        Observation(0, 4, "cam0", T, T, loose, 0.1),
        Observation(0, 7, "cam0", T, T, tight, 0.1),
    )

    def anchor_id(
        observations: tuple[Observation, ...],
        anchor_tag: int | None,
        known: dict[int, np.ndarray] | None = None,
        best_constrained: bool = False,
    ) -> int | None:
        o = pick_anchor(observations, anchor_tag, known, best_constrained)
        return None if o is None else o.tag_id

    assert pick_anchor((), None) is None
    assert anchor_id(obs, 9) == 9  # the configured tag
    assert anchor_id(obs, 5) is None  # configured but not in view: not this frame
    assert anchor_id(obs, None, known={7: T, 9: T}) == 7  # the first known, by id
    assert anchor_id(obs, None, known={11: T}) is None
    assert anchor_id(obs, None) == 4  # the paper's: the lowest id in the frame
    # the graph's: the best-measured rotation (every later pose descends from this sighting)
    assert anchor_id(obs, None, best_constrained=True) == 7
    same = tuple(Observation(0, t, "cam0", T, T, COV, 0.1) for t in (8, 6))
    assert anchor_id(same, None, best_constrained=True) == 6  # ties: the lowest id


@pytest.mark.parametrize("name", BACKENDS)
def test_a_single_photo_is_anchored_at_the_end(name):
    """One frame, no tag seen twice: the graphs' anchor waits for a repeat (a misread id is one
    frame's), and at the end of the run anchors at the first kept frame; every tag is mapped
    relative to the anchor as seen."""
    tags, traj = wall_world(n_tags=4, n_frames=1)
    est, _ = run(name, observe_world(tags, traj, reach=10.0))
    assert set(est.tags) == set(tags) and 0 in est.T_world_robot
    T_a = inv_T(est.tags[3].T_world_tag)
    for tid, t in est.tags.items():
        assert np.abs(T_a @ t.T_world_tag - inv_T(tags[3]) @ tags[tid]).max() < 1e-6
