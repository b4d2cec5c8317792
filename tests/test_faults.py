"""Fault injection in the simulator: the spec, each fault in faults.json and in the data, and a
clean part that stays bit-identical."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import one_line_error, run_cli
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import inv_T, rotation_angle, yaw_of
from tagslam.core.resources import DATASETS_DIR
from tagslam.detection.observe import make_observations
from tagslam.io.formats import read_tags_yaml, read_tum
from tagslam.io.sequence import (
    pose_from_dict,
    read_detections_csv,
    read_odometry_csv,
    read_sequence,
)
from tagslam.sim import simulate as sim
from tagslam.sim.faults import FaultSpec, parse_fault_spec, project_tag

ALL = (
    "wrong_id=0.05,flip=0.10,moved_tag=1,duplicate_id=1,blur=0.05,dark=0.02,drop=0.05,"
    "dup_in_frame=0.02,odom_slip=3"
)


def files_of(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def faults_of(root: Path, kind: str) -> list[dict]:
    return [
        e for e in json.loads((root / "faults.json").read_text())["faults"] if e["kind"] == kind
    ]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return sim.simulate("corridor", tmp_path_factory.mktemp("clean") / "seq", detections_only=True)


@pytest.fixture(scope="module")
def faulted(tmp_path_factory) -> Path:
    return sim.simulate(
        "corridor", tmp_path_factory.mktemp("faulted") / "seq", detections_only=True, faults=ALL
    )


def touched_frames(root: Path, tag_id: int) -> set[int]:
    """Frames where a detection fault involves ``tag_id`` (or a wrong id reports it), or blurred."""
    events = json.loads((root / "faults.json").read_text())["faults"]
    return {
        e["frame"]
        for e in events
        if e["kind"] == "blur"
        or (
            e["kind"] in ("wrong_id", "flip", "dup_in_frame")
            and tag_id in (e["tag_id"], e.get("reported_id"))
        )
    }


def T_cam_world_at(root: Path) -> np.ndarray:
    """(F, 4, 4) true camera-from-world of every frame (dropped ones included)."""
    seq = read_sequence(root)
    _, T_world_robot = read_tum(root / "groundtruth" / "trajectory.tum")
    return np.array([inv_T(T @ seq.camera.T_robot_cam) for T in T_world_robot])


# --- the spec ----------------------------------------------------------------------------------


def test_spec_parses_rates_counts_and_magnitudes():
    s = parse_fault_spec(" wrong_id=0.05, flip=0.1 ,moved_tag=1,odom_slip=3,slip_m=0.5")
    assert (s.wrong_id, s.flip, s.moved_tag, s.odom_slip, s.slip_m) == (0.05, 0.1, 1, 3, 0.5)
    assert isinstance(s.moved_tag, int) and s.active
    assert not parse_fault_spec("").active and not parse_fault_spec("none").active
    assert not parse_fault_spec("flip=0").active and parse_fault_spec(ALL).active


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("wrongid=0.1", "wrongid"),
        ("flip=lots", "flip"),
        ("flip=1.5", "flip"),
        ("moved_tag=0.5", "moved_tag"),
        ("odom_slip=-1", "odom_slip"),
        ("flip", "flip"),
        ("flip=0.1,flip=0.2", "flip"),
        ("drop=0.6,dark=0.6", "drop"),
        ("blur_px=0", "blur_px"),
    ],
)
def test_bad_specs_are_config_errors_naming_the_key(text, names):
    with pytest.raises(ConfigError, match=names) as exc:
        parse_fault_spec(text)
    assert "\n" not in str(exc.value)


def test_cli_bad_spec_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "seq"
    assert (
        run_cli("simulate", "corridor", "--out", out, "--detections-only", "--faults", "flip=2")
        == 2
    )
    assert "faults.flip" in one_line_error(capsys)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_odometry_slip_needs_odometry(tmp_path):
    with pytest.raises(ConfigError, match="odom_slip"):
        sim.simulate(
            "room", tmp_path / "room", detections_only=True, frames=20, faults="odom_slip=1"
        )
    assert not (tmp_path / "room").exists()


# --- no faults, and the clean part -------------------------------------------------------------


def test_no_faults_is_the_clean_run(tmp_path, clean):
    for i, faults in enumerate((None, "", "none", {"flip": 0.0}, FaultSpec())):
        out = sim.simulate("corridor", tmp_path / f"s{i}", detections_only=True, faults=faults)
        assert files_of(out) == files_of(clean)
        assert not (out / "faults.json").exists()


def test_the_clean_part_of_a_faulted_run_is_unchanged(tmp_path, clean):
    out = sim.simulate("corridor", tmp_path / "slip", detections_only=True, faults="odom_slip=2")
    a, b = files_of(clean), files_of(out)
    for name in (
        "detections.csv",
        "frames.csv",
        "groundtruth/tags.yaml",
        "groundtruth/corners.csv",
        "groundtruth/trajectory.tum",
    ):
        assert a[name] == b[name], name
    assert a["odometry.csv"] != b["odometry.csv"]
    # A wrong id changes the id of its rows and nothing else.
    out = sim.simulate("corridor", tmp_path / "wrong", detections_only=True, faults="wrong_id=0.05")
    clean_rows = [
        (d.frame, d.tag_id, d.corners_px.tobytes())
        for v in read_detections_csv(clean / "detections.csv").values()
        for d in v
    ]
    rows = [
        (d.frame, d.tag_id, d.corners_px.tobytes())
        for v in read_detections_csv(out / "detections.csv").values()
        for d in v
    ]
    changed = [(a, b) for a, b in zip(clean_rows, rows) if a != b]
    assert len(rows) == len(clean_rows) and len(changed) == len(faults_of(out, "wrong_id"))
    assert all(a[0] == b[0] and a[2] == b[2] and a[1] != b[1] for a, b in changed)


def test_faults_are_seeded_and_recorded(tmp_path, faulted):
    again = sim.simulate("corridor", tmp_path / "again", detections_only=True, faults=ALL)
    assert files_of(again) == files_of(faulted)
    other = sim.simulate("corridor", tmp_path / "other", detections_only=True, faults=ALL, seed=2)
    assert (other / "faults.json").read_bytes() != (faulted / "faults.json").read_bytes()
    data = json.loads((faulted / "faults.json").read_text())
    n_frames = len(read_tum(faulted / "groundtruth" / "trajectory.tum")[0])
    c = data["counts"]
    assert (c["moved_tag"], c["duplicate_id"], c["odom_slip"]) == (1, 1, 3)
    assert c["drop"] == round(0.05 * n_frames) and c["dark"] == round(0.02 * n_frames)
    assert c["blur"] == round(0.05 * n_frames)
    for kind in ("wrong_id", "flip", "dup_in_frame"):
        assert c[kind] > 0
    assert all({"kind", "frame", "stamp"} <= set(e) for e in data["faults"])
    # Repeatable from the resolved scenario, which records the faults.
    resolved = faulted / "groundtruth" / "scenario.resolved.yaml"
    assert yaml.safe_load(resolved.read_text())["faults"]["flip"] == 0.1
    rerun = sim.simulate(resolved, tmp_path / "rerun", detections_only=True)
    assert (rerun / "faults.json").read_bytes() == (faulted / "faults.json").read_bytes()
    assert (rerun / "detections.csv").read_bytes() == (faulted / "detections.csv").read_bytes()


# --- each fault in the data --------------------------------------------------------------------


def test_wrong_ids_carry_another_existing_id(faulted, clean):
    det = read_detections_csv(faulted / "detections.csv")
    ids = set(read_tags_yaml(faulted / "groundtruth" / "tags.yaml"))
    events = faults_of(faulted, "wrong_id")
    for e in events:
        assert e["reported_id"] != e["tag_id"] and e["reported_id"] in ids
        got = [d.tag_id for d in det[e["frame"]]]
        assert got.count(e["reported_id"]) == 1  # an id not otherwise in view
    clean_det = read_detections_csv(clean / "detections.csv")
    world = [e for e in events if e["source"] == "world"]
    lost = sum(e["tag_id"] not in [d.tag_id for d in det[e["frame"]]] for e in world)
    assert lost >= 0.9 * len(world) and all(
        e["tag_id"] in [d.tag_id for d in clean_det[e["frame"]]] for e in world
    )


def test_flipped_detections_observe_a_tilted_pose(faulted):
    seq = read_sequence(faulted)
    det = read_detections_csv(faulted / "detections.csv")
    events = faults_of(faulted, "flip")
    flipped = {(e["frame"], e["tag_id"]) for e in events}
    sub = {f: [d for d in det[f] if (f, d.tag_id) in flipped] for f in {e["frame"] for e in events}}
    res = make_observations(sub, seq, load_config("corridor").observation)
    obs = {(o.frame, o.tag_id): o for v in res.observations.values() for o in v}
    tilts: list[float] | np.ndarray
    tilts = []
    for e in events:
        assert e["tilt_deg"] >= 5.0
        T_true = pose_from_dict(e["T_cam_tag_true"], faulted, "T_cam_tag_true")
        o = obs[(e["frame"], e["tag_id"])]
        tilts.append(np.degrees(rotation_angle(T_true[:3, :3].T @ o.T_cam_tag[:3, :3])))
    tilts = np.array(tilts)
    assert np.mean(tilts > 3.0) >= 0.9 and np.median(tilts) > 10.0


def test_moved_tag_detections_fit_the_new_pose_after_k(faulted):
    (e,) = faults_of(faulted, "moved_tag")
    seq = read_sequence(faulted)
    T_cw = T_cam_world_at(faulted)
    before = pose_from_dict(e["T_world_tag_before"], faulted, "before")
    after = pose_from_dict(e["T_world_tag_after"], faulted, "after")
    assert 0.29 < np.linalg.norm(after[:3, 3] - before[:3, 3]) < 0.31
    gt = read_tags_yaml(faulted / "groundtruth" / "tags.yaml")
    assert np.allclose(gt[e["tag_id"]].T_world_tag, before, atol=1e-9)  # the truth before the move
    size = gt[e["tag_id"]].size
    det = read_detections_csv(faulted / "detections.csv")
    skip = touched_frames(faulted, e["tag_id"])
    n_before = n_after = 0
    for f, ds in det.items():
        for d in ds:
            if d.tag_id != e["tag_id"] or f in skip:
                continue
            err_old, err_new = (
                np.inf if uv is None else np.abs(uv - d.corners_px).max()
                for uv in (project_tag(seq.camera, T_cw[f] @ T, size) for T in (before, after))
            )
            if f >= e["frame"]:
                n_after += 1
                assert err_new < 5.0 and err_old > 10.0
            else:
                n_before += 1
                assert err_old < 5.0
    assert n_before >= 5 and n_after >= 5


def test_duplicated_id_is_seen_at_both_places(faulted):
    (e,) = faults_of(faulted, "duplicate_id")
    seq = read_sequence(faulted)
    T_cw = T_cam_world_at(faulted)
    orig = pose_from_dict(e["T_world_tag_original"], faulted, "original")
    copy = pose_from_dict(e["T_world_tag_duplicate"], faulted, "duplicate")
    assert np.linalg.norm(orig[:3, 3] - copy[:3, 3]) > 5.0
    gt = read_tags_yaml(faulted / "groundtruth" / "tags.yaml")
    assert np.allclose(gt[e["tag_id"]].T_world_tag, orig, atol=1e-9)
    size = gt[e["tag_id"]].size
    det = read_detections_csv(faulted / "detections.csv")
    skip = touched_frames(faulted, e["tag_id"])
    near = {"original": 0, "duplicate": 0}
    for f, ds in det.items():
        for d in ds:
            if d.tag_id != e["tag_id"] or f in skip:
                continue
            for name, T in (("original", orig), ("duplicate", copy)):
                uv = project_tag(seq.camera, T_cw[f] @ T, size)
                if uv is not None and np.abs(uv - d.corners_px).max() < 12.0:
                    near[name] += 1
    assert near["original"] >= 5 and near["duplicate"] >= 5


def test_dropped_dark_blurred_frames(faulted, clean):
    seq = read_sequence(faulted)
    frames = {f.index for f in seq.frames}
    det = read_detections_csv(faulted / "detections.csv")
    clean_det = read_detections_csv(clean / "detections.csv")
    drops = [e["frame"] for e in faults_of(faulted, "drop")]
    assert drops and not frames & set(drops) and not set(det) & set(drops) and 0 not in drops
    n_all = len(read_tum(faulted / "groundtruth" / "trajectory.tum")[0])
    assert len(frames) == n_all - len(drops)
    assert (
        len(read_odometry_csv(faulted / "odometry.csv").stamps) == n_all
    )  # odometry keeps its rows
    for e in faults_of(faulted, "dark"):
        assert e["frame"] in frames and not det.get(e["frame"])
    errs = []
    for e in faults_of(faulted, "blur"):
        assert e["frame"] in frames
        ref = {d.tag_id: d.corners_px for d in clean_det.get(e["frame"], [])}
        errs += [
            np.sqrt(np.mean((d.corners_px - ref[d.tag_id]) ** 2))
            for d in det.get(e["frame"], [])
            if d.tag_id in ref
        ]
    assert len(errs) >= 10 and 2.0 < np.median(errs) < 4.5  # blur_px = 3 more noise per coordinate


def test_duplicate_detection_in_one_frame(faulted):
    det = read_detections_csv(faulted / "detections.csv")
    events = faults_of(faulted, "dup_in_frame")
    for e in events:
        same = [d for d in det[e["frame"]] if d.tag_id == e["tag_id"]]
        assert len(same) == 2
        shift = np.abs(same[0].corners_px.mean(axis=0) - same[1].corners_px.mean(axis=0)).max()
        assert shift > 10.0  # a copy 1.5 tag edges aside


def test_odometry_slips_appear_in_odometry_csv(faulted, clean):
    odo, ref = (
        read_odometry_csv(faulted / "odometry.csv"),
        read_odometry_csv(clean / "odometry.csv"),
    )
    slips = {e["frame"]: e for e in faults_of(faulted, "odom_slip")}
    assert len(slips) == 3
    for f in range(1, len(odo.stamps)):
        d = inv_T(odo.T_odom_robot[f - 1]) @ odo.T_odom_robot[f]
        d_ref = inv_T(ref.T_odom_robot[f - 1]) @ ref.T_odom_robot[f]
        extra = inv_T(d_ref) @ d  # the step's jump, in the robot frame
        if f not in slips:
            assert np.allclose(extra, np.eye(4), atol=1e-6)
        elif slips[f]["slip"] == "forward":
            assert extra[0, 3] == pytest.approx(0.2, abs=1e-6) and abs(yaw_of(extra[:3, :3])) < 1e-6
        else:
            assert np.degrees(yaw_of(extra[:3, :3])) == pytest.approx(slips[f]["yaw_deg"], abs=1e-6)


def test_scenario_yaml_faults_and_cli(tmp_path):
    scn = yaml.safe_load((DATASETS_DIR / "corridor.yaml").read_text())
    scn["faults"] = {"drop": 0.1}
    path = tmp_path / "scn.yaml"
    path.write_text(yaml.safe_dump(scn))
    a = sim.simulate(path, tmp_path / "a", detections_only=True, frames=100)
    assert len(faults_of(a, "drop")) == 10
    # --faults adds to (and per key overrides) the scenario's faults.
    assert (
        run_cli(
            "simulate",
            path,
            "--out",
            tmp_path / "b",
            "--detections-only",
            "--frames",
            100,
            "--faults",
            "drop=0.2,wrong_id=0.1",
            "--no-progress",
        )
        == 0
    )
    b = tmp_path / "b"
    assert len(faults_of(b, "drop")) == 20 and faults_of(b, "wrong_id")
    scn["faults"] = {"flop": 0.1}
    path.write_text(yaml.safe_dump(scn))
    with pytest.raises(ConfigError, match="flop"):
        sim.simulate(path, tmp_path / "c", detections_only=True, frames=10)


def test_rendered_sequence_with_faults(tmp_path):
    spec = (
        "drop=0.1,dark=0.1,blur=0.1,wrong_id=0.1,flip=0.1,dup_in_frame=0.1,"
        "moved_tag=1,duplicate_id=1"
    )
    out = sim.simulate("corridor", tmp_path / "img", frames=30, faults=spec)
    clean = sim.simulate("corridor", tmp_path / "clean", frames=30)
    seq = read_sequence(out)
    drops = {e["frame"] for e in faults_of(out, "drop")}
    assert len(drops) == 3 and {f.index for f in seq.frames} == set(range(30)) - drops
    assert len(list((out / "images").iterdir())) == 27
    import cv2

    for e in faults_of(out, "dark"):
        img = cv2.imread(str(out / "images" / f"{e['frame']:06d}.png"), cv2.IMREAD_GRAYSCALE)
        ref = cv2.imread(str(clean / "images" / f"{e['frame']:06d}.png"), cv2.IMREAD_GRAYSCALE)
        assert img is not None and ref is not None
        assert img.mean() < 0.1 * ref.mean()
    events = json.loads((out / "faults.json").read_text())["faults"]
    physical = [e["frame"] for e in events if e["kind"] in ("moved_tag", "duplicate_id")]
    untouched = [
        f for f in range(min(physical, default=30)) if f not in {e["frame"] for e in events}
    ]
    assert untouched
    for f in untouched:  # frames without a fault (before any physical one) render as before
        assert (out / "images" / f"{f:06d}.png").read_bytes() == (
            clean / "images" / f"{f:06d}.png"
        ).read_bytes()
