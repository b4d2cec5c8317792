"""The simulator: sequence folders that tagslam reads, consistent ground truth, seeded output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from tagslam.core.errors import ConfigError, SequenceError, TagslamError
from tagslam.core.geometry import inv_T, transform_points
from tagslam.core.resources import DATASETS_DIR
from tagslam.io.formats import read_tags_yaml, read_tum
from tagslam.io.sequence import read_detections_csv, read_sequence, read_stops_csv
from tagslam.sim import simulate as sim
from tagslam.sim.scenario import (
    OdometrySpec,
    list_scenarios,
    load_scenario,
    long_corridor_overrides,
)
from tagslam.sim.trajectory import simulate_odometry
from tagslam.sim.world import build_world


def files_of(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def counts_per_frame(root: Path) -> np.ndarray:
    seq = read_sequence(root)
    det = read_detections_csv(root / "detections.csv")
    return np.array([len(det.get(f.index, [])) for f in seq.frames])


@pytest.fixture(scope="module")
def corridor(tmp_path_factory) -> Path:
    """The whole default corridor, detections only (fast)."""
    return sim.simulate(
        "corridor", tmp_path_factory.mktemp("sim") / "corridor", detections_only=True
    )


def test_scenarios_are_listed_and_unknown_names_rejected():
    assert {"corridor", "loop", "room"} <= set(list_scenarios())
    with pytest.raises(ConfigError, match="corridor"):
        load_scenario("no_such_scenario")


def test_corridor_folder_reads_back_as_a_sequence(corridor):
    seq = read_sequence(corridor)
    assert seq.name == "corridor" and seq.frame_rate == 10.0
    assert 500 <= len(seq.frames) <= 600
    assert not seq.has_images and seq.detections_file is not None
    assert seq.odometry is not None and len(seq.odometry.stamps) == len(seq.frames)
    assert seq.tags.family == "tag36h11" and seq.tags.default_size == 0.16
    cam = seq.camera
    assert (cam.width, cam.height, cam.fx, cam.cx) == (640, 480, 525.0, 319.5)
    assert cam.distortion == (0.05, -0.1, 0.001, -0.001, 0.0)
    # Camera 0.4 m up, optical axis horizontal and 70 deg left of the robot's x.
    assert cam.T_robot_cam[2, 3] == pytest.approx(0.4)
    z_robot = cam.T_robot_cam[:3, 2]
    assert np.degrees(np.arctan2(z_robot[1], z_robot[0])) == pytest.approx(70.0)
    for name in (
        "trajectory.tum",
        "tags.yaml",
        "corners.csv",
        "stops.csv",
        "scenario.resolved.yaml",
    ):
        assert (corridor / "groundtruth" / name).is_file()


def test_corridor_world_and_route(corridor):
    tags = read_tags_yaml(corridor / "groundtruth" / "tags.yaml")
    ids = sorted(tags)
    assert ids == list(range(len(ids))) and len(ids) >= 25
    xs = [tags[i].T_world_tag[0, 3] for i in ids]
    assert (
        np.all(np.diff(xs) > 0.5) and xs[0] >= 0.0 and xs[-1] <= 20.0
    )  # ids in order along the wall
    for t in tags.values():
        assert t.T_world_tag[1, 3] == pytest.approx(1.5)
        assert np.allclose(t.T_world_tag[:3, 2], [0, -1, 0], atol=1e-9)  # facing into the corridor
        assert t.T_world_tag[:3, 1] == pytest.approx([0, 0, 1], abs=0.02)  # upright
        assert t.observations > 0
    stamps, T = read_tum(corridor / "groundtruth" / "trajectory.tum")
    assert np.allclose(T[:, 2, 3], 0.0) and np.allclose(T[:, 1, 3], 0.0)
    assert T[0, 0, 3] == pytest.approx(2.0) and T[-1, 0, 3] == pytest.approx(18.0)
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / np.diff(stamps)
    assert speed.max() <= 0.5 + 1e-9


def test_corridor_stops_every_metre(corridor):
    stops = read_stops_csv(corridor / "groundtruth" / "stops.csv")
    stamps, T = read_tum(corridor / "groundtruth" / "trajectory.tum")
    assert len(stops) == 17  # x = 2, 3, ..., 18
    positions = []
    for a, b in stops:
        assert b - a == pytest.approx(1.0)
        inside = (stamps >= a - 1e-9) & (stamps <= b + 1e-9)
        assert inside.sum() >= 10
        p = T[inside, :3, 3]
        assert np.ptp(p, axis=0).max() < 1e-9  # stationary
        positions.append(p[0, 0])
    assert np.allclose(np.diff(positions), 1.0)


def test_corridor_always_sees_two_tags(corridor):
    counts = counts_per_frame(corridor)
    assert counts.min() >= 2


def test_loop_sees_two_tags_round_the_corners_and_revisits(tmp_path):
    out = sim.simulate("loop", tmp_path / "loop", detections_only=True)
    counts = counts_per_frame(out)
    assert 700 <= len(counts) <= 800
    assert np.mean(counts < 2) <= 0.01
    det = read_detections_csv(out / "detections.csv")
    half = len(counts) // 2
    lap1 = {d.tag_id for f, ds in det.items() if f < half for d in ds}
    lap2 = {d.tag_id for f, ds in det.items() if f >= half for d in ds}
    assert len(lap1 & lap2) >= 0.9 * len(lap1)  # the second lap closes the loop
    _, T = read_tum(out / "groundtruth" / "trajectory.tum")
    assert np.linalg.norm(T[0, :3, 3] - T[-1, :3, 3]) < 1e-6  # back where it started


def test_room_is_handheld_without_odometry(tmp_path):
    out = sim.simulate("room", tmp_path / "room", detections_only=True, frames=200)
    seq = read_sequence(out)
    assert seq.odometry is None and not (out / "odometry.csv").exists()
    assert not (out / "groundtruth" / "stops.csv").exists()
    _, T = read_tum(out / "groundtruth" / "trajectory.tum")
    assert np.ptp(T[:, 2, 3]) > 0.05  # it moves in height too
    assert counts_per_frame(out).min() >= 2
    # Larger tags on one wall: per-tag sizes in sequence.yaml and tags.yaml agree.
    tags = read_tags_yaml(out / "groundtruth" / "tags.yaml")
    assert seq.tags.sizes and all(
        seq.tags.size_of(i) == pytest.approx(t.size) for i, t in tags.items()
    )
    assert min(tags) == 100


def test_odometry_drifts_but_not_wildly(corridor):
    seq = read_sequence(corridor)
    assert seq.odometry is not None
    _, T_gt = read_tum(corridor / "groundtruth" / "trajectory.tum")
    T_world_odom = T_gt[0]  # odometry starts at identity at the first pose
    est = np.array([T_world_odom @ T for T in seq.odometry.T_odom_robot])
    err = np.linalg.norm(est[:, :3, 3] - T_gt[:, :3, 3], axis=1)
    distance = np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()
    assert 0.005 * distance < err[-1] < 0.15 * distance
    assert np.allclose(seq.odometry.T_odom_robot[0], np.eye(4))
    # Stationary at the stops: odometry does not move either.
    stops = read_stops_csv(corridor / "groundtruth" / "stops.csv")
    a, b = stops[3]
    inside = (seq.odometry.stamps >= a - 1e-9) & (seq.odometry.stamps <= b + 1e-9)
    p = seq.odometry.T_odom_robot[inside, :3, 3]
    assert np.ptp(p, axis=0).max() < 1e-9


def test_motion_model_noise_matches_its_alphas():
    """One straight step per draw.

    Translation noise sd = sqrt(a3) * trans, rotation noise sd = sqrt(a2) * trans.
    """
    spec = OdometrySpec(alphas=[0.0, 0.004, 0.01, 0.0])
    n = 4000
    xy_yaw = np.zeros((n, 3))
    xy_yaw[:, 0] = 0.1 * np.arange(n)
    T = simulate_odometry(xy_yaw, spec, np.random.default_rng(3))
    rel = np.array([inv_T(T[i]) @ T[i + 1] for i in range(n - 1)])
    trans = np.linalg.norm(rel[:, :2, 3], axis=1)
    yaw = np.arctan2(rel[:, 1, 0], rel[:, 0, 0])
    assert np.std(trans) == pytest.approx(0.1 * np.sqrt(0.01), rel=0.1)
    # yaw change per step = rot1 + rot2, two independent draws of sd sqrt(a2) * trans each
    assert np.std(yaw) == pytest.approx(np.sqrt(2.0) * 0.1 * np.sqrt(0.004), rel=0.1)


def test_detections_are_the_projection_of_the_ground_truth(tmp_path):
    exact = sim.simulate(
        "corridor",
        tmp_path / "exact",
        frames=80,
        detections_only=True,
        overrides={"detections": {"pixel_sigma": 0.0}},
    )
    noisy = sim.simulate("corridor", tmp_path / "noisy", frames=80, detections_only=True)
    seq = read_sequence(exact)
    cam = seq.camera
    tags = read_tags_yaml(exact / "groundtruth" / "tags.yaml")
    _, T_world_robot = read_tum(exact / "groundtruth" / "trajectory.tum")
    det_exact = read_detections_csv(exact / "detections.csv")
    det_noisy = read_detections_csv(noisy / "detections.csv")
    assert (exact / "detections.csv").read_bytes() == (
        exact / "groundtruth" / "corners.csv"
    ).read_bytes()
    residuals: list[np.ndarray] | np.ndarray
    residuals = []
    for f, dets in det_exact.items():
        T_cam_world = inv_T(T_world_robot[f] @ cam.T_robot_cam)
        noisy_by_id = {d.tag_id: d.corners_px for d in det_noisy[f]}
        assert set(noisy_by_id) == {d.tag_id for d in dets}
        for d in dets:
            tag = tags[d.tag_id]
            s = tag.size / 2
            corners = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
            uv, in_front = cam.project(transform_points(T_cam_world @ tag.T_world_tag, corners))
            assert in_front.all()
            assert np.abs(d.corners_px - uv).max() < 1e-3  # csv keeps 4 decimals
            residuals.append(noisy_by_id[d.tag_id] - uv)
    residuals = np.array(residuals)
    assert residuals.std() == pytest.approx(0.5, rel=0.1)
    assert abs(residuals.mean()) < 0.05
    # observations in tags.yaml count the frames that see the tag
    counts: dict[int, int] = {}
    for dets in det_exact.values():
        for d in dets:
            counts[d.tag_id] = counts.get(d.tag_id, 0) + 1
    assert {i: t.observations for i, t in tags.items() if t.observations} == counts


def test_same_seed_same_bytes_and_another_seed_differs(tmp_path):
    a = sim.simulate("corridor", tmp_path / "a", seed=7, frames=3)
    b = sim.simulate("corridor", tmp_path / "b", seed=7, frames=3)
    fa, fb = files_of(a), files_of(b)
    assert "images/000000.png" in fa and "images/000002.png" in fa and "odometry.csv" in fa
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k] == fb[k], k
    da = sim.simulate("corridor", tmp_path / "da", seed=7, frames=50, detections_only=True)
    db = sim.simulate("corridor", tmp_path / "db", seed=7, frames=50, detections_only=True)
    dc = sim.simulate("corridor", tmp_path / "dc", seed=8, frames=50, detections_only=True)
    for name in ("frames.csv", "odometry.csv", "detections.csv", "groundtruth/tags.yaml"):
        assert (da / name).read_bytes() == (db / name).read_bytes()
    assert (da / "detections.csv").read_bytes() != (dc / "detections.csv").read_bytes()
    assert (da / "odometry.csv").read_bytes() != (dc / "odometry.csv").read_bytes()


def test_cutting_the_run_keeps_earlier_frames(tmp_path):
    short = sim.simulate("loop", tmp_path / "short", frames=40, detections_only=True)
    long = sim.simulate("loop", tmp_path / "long", frames=90, detections_only=True)
    for name in ("frames.csv", "odometry.csv", "groundtruth/trajectory.tum"):
        s_lines = (short / name).read_text().splitlines()
        l_lines = (long / name).read_text().splitlines()
        assert len(s_lines) < len(l_lines) and l_lines[: len(s_lines)] == s_lines
    s_det = read_detections_csv(short / "detections.csv")
    l_det = read_detections_csv(long / "detections.csv")
    for f, dets in s_det.items():
        assert [(d.tag_id, d.corners_px.tolist()) for d in dets] == [
            (d.tag_id, d.corners_px.tolist()) for d in l_det[f]
        ]


def test_resolved_scenario_repeats_the_run(tmp_path):
    first = sim.simulate("loop", tmp_path / "first", seed=3, frames=60, detections_only=True)
    resolved = first / "groundtruth" / "scenario.resolved.yaml"
    meta = yaml.safe_load(resolved.read_text())
    assert meta["simulation"]["seed"] == 3 and meta["simulation"]["mode"] == "detections"
    again = sim.simulate(resolved, tmp_path / "again", seed=3, detections_only=True)
    assert files_of(first).keys() == files_of(again).keys()
    for name in ("detections.csv", "odometry.csv", "groundtruth/tags.yaml", "sequence.yaml"):
        assert (first / name).read_bytes() == (again / name).read_bytes()


def test_images_mode_writes_images_that_match_frames_csv(tmp_path):
    out = sim.simulate("room", tmp_path / "room", frames=2)  # room saves JPEG
    seq = read_sequence(out)
    assert seq.has_images and seq.detections_file is None
    assert [f.image.name if f.image else None for f in seq.frames] == ["000000.jpg", "000001.jpg"]
    assert all(f.image is not None and f.image.is_file() for f in seq.frames)
    png = sim.simulate(
        "room", tmp_path / "png", frames=1, overrides={"render": {"jpeg_quality": None}}
    )
    assert (png / "images" / "000000.png").is_file()


def test_spacing_presets_and_numbers(tmp_path):
    def n_tags(spacing):
        s = load_scenario("corridor", {"tags": {"spacing": spacing}})
        return len(build_world(s, np.random.default_rng(0)).tag_ids)

    assert n_tags("dense") > n_tags("default") > n_tags("sparse") > 10
    assert n_tags(2.0) == 9  # 17.4 m of wall between the end margins: 9 tags 2 m apart
    with pytest.raises(ConfigError, match=r"tags\.spacing: 'roomy' is not"):
        n_tags("roomy")
    # Sparse tags still leave two in view in the corridor.
    out = sim.simulate(
        "corridor",
        tmp_path / "sparse",
        detections_only=True,
        overrides={"tags": {"spacing": "sparse"}},
    )
    assert np.mean(counts_per_frame(out) >= 2) > 0.95


def test_unknown_and_malformed_keys_name_their_path(tmp_path):
    with pytest.raises(ConfigError, match=r"tags\.spacingg: unknown key"):
        load_scenario("corridor", {"tags": {"spacingg": 1.0}})
    bad = tmp_path / "bad.yaml"
    text = (DATASETS_DIR / "corridor.yaml").read_text().replace("facing: right", "facingg: right")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"bad\.yaml: world\.walls\[0\]\.facingg: unknown key"):
        load_scenario(bad)
    with pytest.raises(ConfigError, match=r"tags\.size: expected a finite number"):
        load_scenario("corridor", {"tags": {"size": "big"}})
    with pytest.raises(ConfigError, match=r"render\.blur_sigma"):
        load_scenario("corridor", {"render": {"blur_sigma": -1.0}})
    with pytest.raises(ConfigError, match=r"odometry\.enabled"):
        load_scenario("room", {"odometry": {"enabled": True}})
    with pytest.raises(ConfigError, match=r"ids up to"):
        sim.simulate(
            "corridor", tmp_path / "x", detections_only=True, overrides={"tags": {"first_id": 580}}
        )
    bad.write_text("tags: [1, 2\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_scenario(bad)


def test_non_empty_output_is_refused_unless_overwrite(tmp_path):
    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SequenceError, match=r"not empty.*--overwrite") as info:
        sim.simulate("corridor", out, frames=5, detections_only=True)
    assert isinstance(info.value, TagslamError) and "\n" not in str(info.value)
    assert (out / "keep.txt").read_text() == "mine"
    sim.simulate("corridor", out, frames=5, detections_only=True, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "sequence.yaml").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temporary folders left
    empty = tmp_path / "empty"
    empty.mkdir()
    sim.simulate("corridor", empty, frames=5, detections_only=True)  # an empty folder is fine


def test_a_failed_run_leaves_nothing_behind(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(sim, "_write_common", boom)
    with pytest.raises(RuntimeError):
        sim.simulate("corridor", tmp_path / "seq", frames=5, detections_only=True)
    assert list(tmp_path.iterdir()) == []


def test_tag_corner_zero_is_top_left_in_the_image(corridor):
    det = read_detections_csv(corridor / "groundtruth" / "corners.csv")
    for dets in list(det.values())[:20]:
        for d in dets:
            c = d.corners_px
            assert c[0, 0] < c[1, 0] and c[3, 0] < c[2, 0]  # left before right
            assert c[0, 1] < c[3, 1] and c[1, 1] < c[2, 1]  # top above bottom


def test_long_corridor_overrides_hold_the_asked_number_of_tags(tmp_path):
    out = sim.simulate(
        "corridor", tmp_path / "long", detections_only=True, overrides=long_corridor_overrides(60)
    )
    tags = read_tags_yaml(out / "groundtruth" / "tags.yaml")
    assert len(tags) == 60 and all(t.observations > 0 for t in tags.values())
    assert counts_per_frame(out).min() >= 2


def test_a_folder_named_like_the_scenario_does_not_shadow_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sim.simulate("corridor", Path("corridor"), frames=3, detections_only=True)
    sim.simulate("corridor", Path("corridor"), frames=3, detections_only=True, overwrite=True)
    with pytest.raises(ConfigError, match="scenario file not found"):
        load_scenario("missing.yaml")
