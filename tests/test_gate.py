"""The chi-square gate, the consensus of a frame's sources, new tags on probation, and the
faults of the simulator each caught and counted (issue 5)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data
from tagslam.backends.gate import (
    Hypothesis,
    Sighting,
    agreeing_sightings,
    consensus,
    placing_sightings,
    robot_from_tag,
    tag_from_robot,
)
from tagslam.core.config import load_config
from tagslam.core.geometry import make_T, rot_z, se3_exp
from tagslam.io.sequence import read_sequence
from tagslam.pipeline.optimize import optimize
from tagslam.sim.simulate import simulate

CHI2 = 27.86
C = np.diag([1e-4] * 3 + [1e-4] * 3)  # 1 cm, 0.6 deg


def hyp(x: float, tag: int | None, index: int, solution: int = 0, yaw: float = 0.0) -> Hypothesis:
    return Hypothesis(make_T(rot_z(yaw), [x, 0.0, 0.0]), C, tag, index, solution)


def test_the_largest_agreeing_set_places_the_frame_and_the_others_are_left_out():
    # three tags agree, one (a wrong id) puts the robot 2 m away
    c = consensus(
        [hyp(0.0, 1, 0), hyp(0.005, 2, 1), hyp(-0.004, 3, 2), hyp(2.0, 4, 3)], CHI2, 0.5, 30.0
    )
    assert c is not None and c.solutions == {0: 0, 1: 0, 2: 0} and c.conflict
    # a tag's other IPPE solution is what agrees: it is taken
    c = consensus([hyp(0.0, 1, 0), hyp(0.3, 2, 1, 0), hyp(0.002, 2, 1, 1)], CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 0, 1: 1}


def test_one_tag_against_odometry_wins_a_slip_and_loses_a_jump():
    slip = consensus([hyp(0.0, 1, 0), hyp(0.2, None, -1)], CHI2, 0.5, 30.0)
    assert slip is not None and slip.solutions == {0: 0} and not slip.odometry  # wheels slip
    jump = consensus([hyp(0.0, 1, 0), hyp(3.0, None, -1)], CHI2, 0.5, 30.0)
    assert (
        jump is not None and jump.solutions == {} and jump.odometry
    )  # a tag 3 m off: a misread id


def test_one_tag_solved_two_ways_against_odometry_is_judged_by_the_slip():
    # a tag that entered the map mirrored puts the robot metres off by both its solutions:
    # odometry places the frame (it once lost to the best-fitting solution, and a new tag
    # placed from there landed 2.5 m off on the faulted loop)
    far = [hyp(2.0, 1, 0, 0, yaw=1.4), hyp(2.4, 1, 0, 1, yaw=1.6), hyp(0.0, None, -1)]
    c = consensus(far, CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {} and c.odometry
    # within a slip of odometry, the tag's solution that is within it wins (the wheels slipped)
    near = [hyp(2.0, 1, 0, 0, yaw=1.4), hyp(0.2, 1, 0, 1), hyp(0.0, None, -1)]
    c = consensus(near, CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 1} and not c.odometry


def test_odometry_that_agrees_with_both_solutions_picks_the_nearer():
    # a far tag alone (TagSLAM's test_14: weak perspective) fits its mirror as well as the
    # truth, 3 m apart; loose odometry (1 m per step) agrees with both and tells which is nearer
    loose = np.eye(6)
    odo = Hypothesis(make_T(np.eye(3), [0.0, 0.0, 0.0]), loose, None)

    def pair(m1: float | None) -> list[Hypothesis]:
        return [
            Hypothesis(make_T(np.eye(3), [3.0, 0, 0]), C, 1, 0, 0, 0.0 if m1 is not None else None),
            Hypothesis(make_T(np.eye(3), [0.05, 0, 0]), C, 1, 0, 1, m1),
            odo,
        ]

    c = consensus(pair(0.01), CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 1} and c.odometry
    # a solution that fits its corners clearly worse (chi-square 30 more) loses to the distance
    c = consensus(pair(30.0), CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 0} and c.odometry
    # misfits not known: the best-fitting solution, as before
    c = consensus(pair(None), CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 0}


def test_two_solutions_that_agree_keep_the_best_fitting_one_whatever_odometry_says():
    # a frontal view: both solutions a few millimetres apart, each within the gate of the other
    # and of odometry, the other one nearer to odometry. The best-fitting one stays (taking the
    # nearer to odometry here made the 10,000-frame loop's tag map 0.48 -> 0.68 cm)
    odo = Hypothesis(make_T(np.eye(3), [0.004, 0.0, 0.0]), C, None)
    hyps = [
        Hypothesis(make_T(np.eye(3), [0.0, 0, 0]), C, 1, 0, 0, 0.0),
        Hypothesis(make_T(np.eye(3), [0.003, 0, 0]), C, 1, 0, 1, 0.01),
        odo,
    ]
    c = consensus(hyps, CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 0} and c.odometry


def test_tagslam_test_14_single_tag_frame_follows_the_fake_odometry_not_the_mirror():
    # frames 150-259 of TagSLAM's test_14: frame 206 sees tag 44 alone (cam0, 2.37 m, small in
    # the image: both solutions fit at 0.566 px); the fake odometry (1 m, 1 rad per step) agrees
    # with both. The best-fitting one was 4.59 m from TagSLAM's rig; the nearer is 6 cm
    import dataclasses

    from tagslam.io.sources import open_source
    from tagslam.io.tagslam_reference import read_reference, reference_bag

    src = shared_data("tagslam_more", "test_14")
    seq, setup_cfg = open_source(src, load_config("default"))
    keep = range(150, 260)
    seq = dataclasses.replace(
        seq,
        frames=tuple(f for f in seq.frames if f.index in keep),
        detections={k: v for k, v in (seq.detections or {}).items() if k in keep},
    )
    est = optimize(seq, load_config("default", extra=setup_cfg), plots=False).estimates
    ref = reference_bag(src)
    assert ref is not None
    t_ref, T_ref = read_reference(ref).tracks["rig"]
    k = int(np.argmin(np.abs(t_ref - seq.frames[206 - 150].stamp)))
    assert np.linalg.norm(est.T_world_robot[206][:3, 3] - T_ref[k][:3, 3]) < 0.2


def test_two_tags_that_disagree_alone_cannot_be_told_apart():
    assert consensus([hyp(0.0, 1, 0), hyp(1.0, 2, 1)], CHI2, 0.5, 30.0) is None


def test_covariances_carried_between_robot_and_tag_are_first_order_right():
    rng = np.random.default_rng(0)
    T_world_tag, M = make_T(rot_z(0.3), [2.0, 1.0, 0.5]), make_T(rot_z(-0.2), [1.0, 0.2, 0.1])
    C_obs = np.diag([1e-4, 2e-4, 3e-4, 1e-4, 4e-4, 2e-4])
    T_wr, C_wr = robot_from_tag(T_world_tag, np.zeros((6, 6)), M, C_obs)
    from tagslam.core.geometry import inv_T, se3_log

    xs = np.array(
        [
            se3_log(
                inv_T(T_wr)
                @ T_world_tag
                @ inv_T(M @ se3_exp(rng.multivariate_normal(np.zeros(6), C_obs)))
            )
            for _ in range(4000)
        ]
    )
    assert np.allclose(np.cov(xs.T), C_wr, atol=4e-5)
    T_wt, C_wt = tag_from_robot(T_wr, C_wr, M, C_obs)
    assert np.allclose(T_wt, T_world_tag) and np.all(np.linalg.eigvalsh(C_wt - C_obs) > -1e-12)


def test_a_new_tag_joins_only_where_two_sightings_agree():
    T = make_T(np.eye(3), [1.0, 0.0, 0.0])
    bad = make_T(np.eye(3), [1.5, 0.0, 0.0])
    s = [
        Sighting(1, ((bad, C),), False),
        Sighting(2, ((T, C),), False),
        Sighting(3, ((T, C),), False),
    ]
    members = agreeing_sightings(s, CHI2)
    assert members is not None and sorted(k for k, _ in members) == [
        1,
        2,
    ]  # the bad first one is out
    assert agreeing_sightings(s[:1], CHI2) is None


def test_both_solutions_of_first_sightings_vote_and_only_best_fitting_ones_place_the_tag():
    truth = make_T(np.eye(3), [1.0, 0.0, 0.0])
    mirror = make_T(rot_z(0.8), [1.0, 0.0, 0.0])
    s = [
        Sighting(1, ((truth, C), (mirror, C)), False, (0.0, 6.6)),  # a near view: clear
        Sighting(
            2, ((mirror, C), (truth, C)), False, (0.0, 1.3)
        ),  # a far one: its best is the mirror
        Sighting(3, ((mirror, C), (truth, C)), False, (0.0, 3.0)),  # a flipped one
    ]
    # by their best solutions alone, the far and the flipped views placed the tag on the mirror;
    # with both, as many agree on the truth, and its set fits the corners better (4.3 < 6.6 px^2)
    members = agreeing_sightings(s, CHI2)
    assert members is not None and sorted(members) == [(0, 0), (1, 1), (2, 1)]
    # but one sighting agreeing by its best solution does not place a tag; a second one does
    assert placing_sightings(s, CHI2, need=2) is None
    s.append(Sighting(4, ((truth, C), (mirror, C)), False, (0.0, 5.0)))
    members = placing_sightings(s, CHI2, need=2)
    assert members is not None and sorted(members) == [(0, 0), (1, 1), (2, 1), (3, 0)]


# --- on the simulator's faults ---------------------------------------------------------------


@pytest.fixture(scope="module")
def corridors(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("gate")
    specs = {
        "clean": None,
        "ids_flips": "wrong_id=0.05,flip=0.10",
        "moved": "moved_tag=1",
        "duplicate": "duplicate_id=1",
        "slips": "odom_slip=3",
        "frames": "dup_in_frame=0.02,dark=0.02,drop=0.05",
    }
    return {
        k: simulate("corridor", root / k, seed=1, frames=600, detections_only=True, faults=v)
        for k, v in specs.items()
    }


def run(seq: Path, backend: str, *sets: str):
    r = optimize(read_sequence(seq), load_config("corridor", [f"backend.name={backend}", *sets]))
    return r.report, r.report["groundtruth"]["tag_map"]["position_rmse_m"]


def test_wrong_ids_and_flips_leave_the_isam2_map_within_1_5x_of_clean_while_the_chain_degrades(
    corridors,
):
    # the default, corner refinement: measured 0.40 -> 0.52 cm (1.29x; seed 1, 600 frames; seeds
    # 2-5 1.17, 1.26, 0.93, 1.16x). Before the first sightings weighed both solutions and the
    # rejected observations were taken back at the end, 0.46 -> 0.80 cm (1.76x)
    _, corners_clean = run(corridors["clean"], "isam2")
    report, corners_faulty = run(corridors["ids_flips"], "isam2")
    assert corners_faulty < 1.5 * corners_clean, (corners_faulty, corners_clean)
    rej = report["counts"]["rejected"]
    assert rej["gate_chi2"] > 20 and rej["same_place_as_other_tag"] > 10
    assert report["ambiguity"]["switched"] > 20  # flipped poses taken as their other solution
    assert report["gate"]["readmitted"] > 20  # rejected as they came, agreeing with the end
    # the pose-factor graph: measured 2.05 -> 2.06 cm; the corners' clean map is 5x better
    _, clean = run(corridors["clean"], "isam2", "backend.factor_model=pose")
    _, faulty = run(corridors["ids_flips"], "isam2", "backend.factor_model=pose")
    assert faulty < 1.5 * clean and corners_clean < 0.5 * clean, (faulty, clean, corners_clean)
    _, chain_clean = run(corridors["clean"], "chain")
    _, chain_faulty = run(corridors["ids_flips"], "chain")
    assert chain_faulty > 2.0 * chain_clean  # the paper's chain takes every sighting as it comes


def test_misread_ids_of_a_bigger_tag_are_caught_in_a_hand_held_room(tmp_path):
    # the room's south wall has 0.24 m tags, the others 0.20 m: a south tag read as another id
    # is solved 17 % short, too far from its own place for the "where a mapped tag is" check
    # (seen: such a quad seen once placed tag 138 4.7 m off at the end and skewed the map,
    # 0.80 -> 126 cm); that check now scales the quad to each candidate's size
    clean = simulate("room", tmp_path / "clean", seed=3, frames=80, detections_only=True)
    faulty = simulate(
        "room",
        tmp_path / "faulty",
        seed=3,
        frames=80,
        detections_only=True,
        faults="wrong_id=0.05,flip=0.10",
    )
    r_clean = optimize(read_sequence(clean), load_config("room"))
    r = optimize(read_sequence(faulty), load_config("room"))
    err, err_clean = (x.report["groundtruth"]["tag_map"]["position_rmse_m"] for x in (r, r_clean))
    assert err < 1.5 * err_clean, (err, err_clean)  # measured 0.82 against 0.80 cm
    assert r.report["counts"]["rejected"]["same_place_as_other_tag"] >= 3


def test_a_moved_tag_is_flagged_with_the_frame_it_moved_and_kept_out_of_the_map(corridors):
    fault = next(
        f
        for f in json.loads((corridors["moved"] / "faults.json").read_text())["faults"]
        if f["kind"] == "moved_tag"
    )
    report, err = run(corridors["moved"], "isam2")
    (s,) = report["suspect_tags"]
    assert (
        s["tag"] == fault["tag_id"]
        and s["kind"] == "moved"
        and abs(s["frame"] - fault["frame"]) <= 3
    )
    _, clean = run(corridors["clean"], "isam2")
    assert err < 1.5 * clean


def test_one_id_on_two_tags_is_reported_with_both_places_and_kept_out_of_the_map(corridors):
    fault = next(
        f
        for f in json.loads((corridors["duplicate"] / "faults.json").read_text())["faults"]
        if f["kind"] == "duplicate_id"
    )
    r = optimize(read_sequence(corridors["duplicate"]), load_config("corridor"))
    (s,) = r.report["suspect_tags"]
    assert s["tag"] == fault["tag_id"] and s["kind"] == "duplicate_id"
    assert np.linalg.norm(np.subtract(s["map_position"], s["other_position"])) > 2.0
    # nobody can tell which of the two is "the" tag, nor could a robot seeing the id later
    assert (
        fault["tag_id"] not in r.estimates.tags
        and fault["tag_id"] in r.report["counts"]["left_out_tags"]
    )
    _, clean = run(corridors["clean"], "isam2")
    err = r.report["groundtruth"]["tag_map"]["position_rmse_m"]
    assert err < 1.5 * clean, (err, clean)  # measured 0.59 against 0.40 cm (the copy first: 124 cm)


def test_odometry_slips_and_frame_faults_are_counted(corridors):
    report, _ = run(corridors["slips"], "isam2")
    assert (
        report["counts"]["rejected"]["odometry_step_rejected"] >= 1
        and report["gate"]["odometry_rejected"] >= 1
    )
    report, _ = run(corridors["frames"], "isam2")
    c = report["counts"]
    assert c["rejected"]["duplicate_id_in_frame"] > 0 and c["frames_without_tags"] > 0


def test_the_gate_off_takes_every_observation(corridors):
    r = optimize(
        read_sequence(corridors["ids_flips"]), load_config("corridor", ["backend.gate_chi2=0"])
    )
    assert "gate_chi2" not in r.report["counts"]["rejected"] and r.report["gate"]["rejected"] == 0


@pytest.mark.parametrize(
    "kernel,param", [("tukey", 4.685), ("geman_mcclure", 1.0), ("cauchy", 1.0)]
)
def test_every_robust_kernel_solves_the_clean_corridor(corridors, kernel, param):
    # Tukey's weight is zero past its threshold: built with it, a tag whose factors start out
    # large had no constraint left (a GraphError on this clean corridor); it is now applied in
    # the final solve, from the converged estimate (backends/graph.py REDESCENDING)
    sets = (
        "backend.factor_model=pose",
        f"backend.robust_kernel={kernel}",
        f"backend.robust_param={param}",
    )
    _, huber = run(corridors["clean"], "isam2", "backend.factor_model=pose")
    _, err = run(corridors["clean"], "isam2", *sets)
    assert err < 1.5 * huber, (err, huber)  # measured: tukey 1.60 cm against huber 2.09 (seed 1)


def test_a_suspect_is_a_duplicate_when_seen_again_at_its_place_or_metres_away():
    from tagslam.backends.graph_end import SUSPECT_DUPLICATE_M, suspect_kind

    assert suspect_kind(seen_after=0, sightings=10, distance_m=0.5) == "moved"
    assert suspect_kind(seen_after=2, sightings=10, distance_m=0.5) == "moved"  # a fifth: noise
    assert suspect_kind(seen_after=3, sightings=10, distance_m=0.5) == "duplicate_id"
    # a tag found metres from its map place and never back is taken for a second tag, and left
    # out of the map: nobody carries a tag that far (the duplicate_id report names both places)
    assert suspect_kind(0, 10, SUSPECT_DUPLICATE_M + 0.01) == "duplicate_id"
    assert suspect_kind(0, 10, SUSPECT_DUPLICATE_M - 0.01) == "moved"


def test_rejected_sightings_are_placed_at_the_final_estimate_through_the_extrinsic_found():
    # a calibrated camera's sighting rejected while its extrinsic was a first guess 2 m off:
    # placed at the end through the extrinsic found, it is at the tag's map place, not 2 m off
    from types import SimpleNamespace

    import gtsam

    from tagslam.backends.camera_factors import C as C_key
    from tagslam.backends.factors import X
    from tagslam.backends.graph_end import EndOfRun
    from tagslam.core.records import Observation

    T_world_robot, T_robot_cam = make_T(rot_z(0.3), [1.0, 0.0, 0.0]), make_T(rot_z(0.5), [0, 1, 0])
    T_cam_tag = make_T(np.eye(3), [0.0, 0.0, 2.0])
    T_guess = make_T(np.eye(3), [2.0, 0.0, 0.0])  # the extrinsic when the sighting was rejected
    o = Observation(3, 7, "cam1", T_cam_tag, T_guess @ T_cam_tag, C, 0.5)
    cam_key = C_key(1)
    values = gtsam.Values()
    values.insert(X(3), gtsam.Pose3(T_world_robot))
    values.insert(cam_key, gtsam.Pose3(T_robot_cam))
    b = SimpleNamespace(
        _gate_rejects={7: [(3, T_world_robot @ o.T_robot_tag), (4, np.eye(4))]},
        _rejected_obs=[
            (o, "gate_chi2"),
            (Observation(4, 7, "cam0", np.eye(4), np.eye(4), C, 0.5), "gate_chi2"),
        ],
        extrinsics=SimpleNamespace(
            variable=lambda n: SimpleNamespace(key=cam_key) if n == "cam1" else None
        ),
    )
    places = EndOfRun._rejected_places(b, values)  # type: ignore[arg-type]
    (f3, T3), (f4, T4) = places[7]
    assert (f3, f4) == (3, 4)
    assert np.allclose(T3, T_world_robot @ T_robot_cam @ T_cam_tag)
    assert np.allclose(T4, np.eye(4))  # a frame not in the estimate keeps its rejected place
