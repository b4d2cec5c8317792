"""The TagSLAM settings table (tagslam/io/tagslam_settings.py) and what tagslam does with each
setting: every key of every shared setup is in the table; what is not implemented stops the run
with one line naming it (--allow-unsupported runs without it); what is honoured changes the
sequence or the config as TagSLAM would (hamming filter, id remaps, boards, noise overrides,
odometry noise); inspect lists every setting with its status."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from conftest import SHARED_DATA, one_line_error, shared_data
from tagslam.cli.main import main
from tagslam.core.config import load_config
from tagslam.core.errors import SequenceError
from tagslam.io.bags import read_transforms
from tagslam.io.compressed import decompressed
from tagslam.io.sources import SourceOptions, open_source
from tagslam.io.tagslam_settings import (
    CAMERA_POSES_YAML,
    CAMERAS_YAML,
    HONOURED,
    MEASUREMENTS,
    NO_EFFECT,
    NOT_IMPLEMENTED,
    SETTINGS,
    TAGSLAM_YAML,
    find_setting,
    status_counts,
)
from tagslam.io.tagslam_setup import (
    Remap,
    Squash,
    TagslamSetup,
    board_layout,
    read_tagslam_setup,
    select_detections,
)

SHARED_SETUPS = sorted(
    p for s in ("tagslam_test", "tagslam_more") for p in (SHARED_DATA / s).glob("test_*")
)


def _leaf_keys(file: str, doc: Any) -> set[str]:
    """Every leaf key of a setup file, generic: body, camera and measurement names replaced by
    <b>, <cam>, <m>, items of lists of mappings by []."""
    out: set[str] = set()

    def walk(x: Any, key: str) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{key}.{k}" if key else str(k))
        elif isinstance(x, list) and x and all(isinstance(i, dict) for i in x):
            for item in x:
                if key == "bodies" or key in MEASUREMENTS:
                    ((_, v),) = item.items()
                    walk(v, f"{key}.<b>" if key == "bodies" else f"{key}[].<m>")
                else:
                    walk(item, f"{key}[]")
        elif x is not None:
            out.add(key)

    if file == TAGSLAM_YAML:
        walk(doc, "")
    else:
        for v in (doc or {}).values():
            walk(v, "<cam>")
    return out


def test_every_key_of_every_shared_setup_is_in_the_table():
    if not SHARED_SETUPS:
        pytest.skip(f"real data not available: no TagSLAM setups under {SHARED_DATA}")
    missing = []
    for root in SHARED_SETUPS:
        for file in (TAGSLAM_YAML, CAMERAS_YAML, CAMERA_POSES_YAML):
            doc = yaml.safe_load((root / file).read_text())
            missing += [
                f"{root.name}/{file}: {k}"
                for k in sorted(_leaf_keys(file, doc))
                if find_setting(file, k) is None
            ]
    assert not missing, missing


def test_the_table_has_one_status_and_one_line_per_key():
    keys = [(s.file, s.key) for s in SETTINGS]
    assert len(keys) == len(set(keys))
    for s in SETTINGS:
        assert s.status in (HONOURED, NO_EFFECT, NOT_IMPLEMENTED), s
        assert s.what and "\n" not in s.what, s
    counts = status_counts()
    assert sum(counts.values()) == len(SETTINGS) and counts[HONOURED] and counts[NO_EFFECT]
    # what is not implemented is a case of an honoured key (its ``unless``), none a key itself
    assert counts[NOT_IMPLEMENTED] == 0 and any(s.unless for s in SETTINGS)
    # generic names are recognised: list items, bodies, cameras, the x/y/z of a pose
    assert find_setting(TAGSLAM_YAML, "bodies.<b>.tags[].pose.position.x") is not None
    assert find_setting(TAGSLAM_YAML, "bodies.<b>.tags[].pose.positon.x") is None
    assert find_setting(CAMERA_POSES_YAML, "<cam>.pose.R") is not None


def _rig_with_tags(doc: dict) -> None:
    # a moving rig that carries tags: not implemented
    _body(doc, "rig")["tags"] = [{"id": 99, "size": 0.1}]


def test_unsupported_settings_stop_with_one_line_naming_them(capsys, tmp_path):
    src = _setup_like_test_1(tmp_path, _rig_with_tags)
    assert main(["optimize", str(src), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    line = one_line_error(capsys)
    assert line.startswith(f"tagslam: error: {src}/tagslam.yaml: bodies.rig (a moving rig"), line
    assert line.endswith("not implemented; rerun with --allow-unsupported to run without them")
    assert not (tmp_path / "out").exists()


def test_allow_unsupported_runs_without_them_after_one_warning(caplog, tmp_path):
    src = _setup_like_test_1(tmp_path, _rig_with_tags)
    cfg = load_config("default", overrides=["input.allow_unsupported=true"])
    with caplog.at_level(logging.WARNING):
        seq, _ = open_source(src, cfg, SourceOptions())
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "(a moving rig with tags)" in warnings[0], warnings
    assert "TagSLAM settings tagslam does not use" not in warnings[0]
    assert seq.frames


def test_setups_that_flex_squash_and_fake_odometry_read_as_they_are(caplog):
    # test_2, test_7, test_14, test_20, test_21: the wiggle, the fake and the adaptive odometry
    # and squash are honoured, so they read without a finding and without a warning
    for case in ("tagslam_test/test_2", "tagslam_test/test_7", "tagslam_more/test_21"):
        with caplog.at_level(logging.WARNING):
            setup = read_tagslam_setup(shared_data(*case.split("/")), allow_unsupported=False)
        assert setup.findings == (), case
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    # test_2: cam1 is calibrated (not in camera_poses.yaml), both cameras flex 0.01 rad / 0.01 m
    cfg = read_tagslam_setup(shared_data("tagslam_test", "test_2")).config
    flex = [{"name": n, "sigma_rot": 0.01, "sigma_trans": 0.01} for n in ("cam0", "cam1")]
    assert cfg["calibration"] == {"cameras": [{"name": "cam1"}], "wiggle": flex}
    assert cfg["observation"] == {"pixel_sigma": 1.0, "min_view_angle_deg": 12.0}
    assert load_config("default", extra=cfg).calibration.wiggle[1].sigma_trans == 0.01
    # TagSLAM's corner factors are plain Gaussian: no robust kernel; its steep views join the
    # graph once their poses are placed; every detection is a corner factor, a misread quad too
    assert cfg["backend"] == {
        "robust_kernel": "none",
        "corners_steep_views": True,
        "corners_switched_views": True,
    }
    # test_21: odom_acceleration 1, odom_angular_acceleration 1 (max 10 x min, TagSLAM's)
    odo = read_tagslam_setup(shared_data("tagslam_more", "test_21")).config["odometry"]
    assert odo["adaptive"] is True and odo["planar"] is False
    assert (odo["acceleration_min"], odo["acceleration_max"]) == (1.0, 10.0)
    assert (odo["angular_acceleration_min"], odo["angular_acceleration_max"]) == (1.0, 10.0)
    # test_14: fake odometry of 1 m / 1 rad, no odom_topic
    setup = read_tagslam_setup(shared_data("tagslam_more", "test_14"), allow_unsupported=False)
    odo = setup.config["odometry"]
    assert setup.fake_odometry and setup.odometry_topic is None and odo["at_rest"] is True
    assert (odo["min_sigma_trans"], odo["min_sigma_rot"]) == (1.0, 1.0)
    assert [odo[f"alpha{i}"] for i in range(1, 5)] == [0.0] * 4 and odo["planar"] is False
    # test_20: its two squash times
    setup = read_tagslam_setup(shared_data("tagslam_more", "test_20"), allow_unsupported=False)
    assert sorted((sorted(sq.tags), sq.camera) for sq in setup.squash) == [
        ([11], None),
        ([26], None),
    ]
    t26 = next(sq.time for sq in setup.squash if 26 in sq.tags)
    assert t26 is not None and abs(t26 - 1533224423.510462496) < 1e-6


def test_ids_of_a_setup_are_not_checked_against_a_family(caplog):
    # test_24: tag36h11 boards and two circle boards of ids 2080-2113 (TagSLAM's ids are plain
    # integers); tag36h11 has 587 ids, and those detections were once dropped
    src = shared_data("tagslam_more", "test_24")
    with caplog.at_level(logging.WARNING):
        seq, cfg = open_source(src, load_config("default"), SourceOptions())
    ids = {d.tag_id for dets in (seq.detections or {}).values() for d in dets}
    assert {2080, 2105} <= ids and max(ids) < 2114
    assert not [r for r in caplog.records if "ids not in" in r.getMessage()]
    # minimum_tag_area 2000 (TagSLAM's doubled area): 1000 px^2, the smaller ones kept for the
    # corner refinement (tests/test_tagslam_data.py runs it against TagSLAM's result)
    assert cfg["observation"]["min_tag_area_px"] == 1000.0
    assert cfg["backend"] == {
        "robust_kernel": "none",
        "corners_steep_views": True,
        "corners_switched_views": True,
        "corners_small_tags": True,
    }


def test_fake_odometry_is_a_stream_at_rest_through_every_frame(tmp_path):
    def edit(doc: dict) -> None:
        _body(doc, "rig").update(fake_odom_translation_noise=0.5, fake_odom_rotation_noise=0.2)

    src = _setup_like_test_1(tmp_path, edit)
    seq, cfg = open_source(src, load_config("default"), SourceOptions())
    assert seq.odometry is not None and len(seq.odometry.stamps) == len(seq.frames)
    assert np.allclose(seq.odometry.stamps, [f.stamp for f in seq.frames])
    assert np.allclose(seq.odometry.T_odom_robot, np.eye(4))
    odo = load_config("default", extra=cfg).odometry
    assert (odo.min_sigma_trans, odo.min_sigma_rot, odo.alpha3) == (0.5, 0.2, 0.0)
    # one of the two at 0 or below: TagSLAM's fake odometry is off
    src = _setup_like_test_1(
        tmp_path / "off", lambda d: _body(d, "rig").update(fake_odom_translation_noise=0.5)
    )
    assert open_source(src, load_config("default"), SourceOptions())[0].odometry is None


def test_supported_setups_read_without_a_warning(caplog):
    for case in ("test_1", "test_16", "test_22"):
        with caplog.at_level(logging.WARNING):
            setup = read_tagslam_setup(shared_data("tagslam_test", case), allow_unsupported=False)
        assert setup.findings == ()
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []


def test_fixed_odometry_noise_is_the_step_sigma():
    # test_22: odom_translation_noise 0.02 m and odom_rotation_noise 0.02 rad per step
    setup = read_tagslam_setup(shared_data("tagslam_test", "test_22"), allow_unsupported=False)
    odo = setup.config["odometry"]
    assert odo["min_sigma_trans"] == 0.02 and odo["min_sigma_rot"] == 0.02
    assert [odo[f"alpha{i}"] for i in range(1, 5)] == [0.0] * 4 and odo["planar"] is False
    cfg = load_config("default", extra=setup.config)
    assert cfg.odometry.min_sigma_trans == 0.02 and not cfg.odometry.planar
    # a setup without odom_topic uses no odometry, whatever its bag holds
    assert "odometry" not in read_tagslam_setup(shared_data("tagslam_test", "test_1")).config


# --- synthetic setups: test_1 with other settings ------------------------------------------------


def _setup_like_test_1(tmp_path: Path, edit: Any) -> Path:
    """test_1's setup in ``tmp_path`` (its bag linked), ``edit(tagslam.yaml doc)`` applied."""
    src = shared_data("tagslam_test", "test_1")
    dst = tmp_path / "setup"
    dst.mkdir(parents=True)
    for f in (CAMERAS_YAML, CAMERA_POSES_YAML):
        shutil.copy(src / f, dst / f)
    (dst / "tag_detections.bag").symlink_to(src / "tag_detections.bag")
    doc = yaml.safe_load((src / TAGSLAM_YAML).read_text())
    edit(doc)
    (dst / TAGSLAM_YAML).write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst


def _ids(path: Path, allow: bool = False) -> list[int]:
    cfg = load_config("default", overrides=[f"input.allow_unsupported={str(allow).lower()}"])
    seq, _ = open_source(path, cfg, SourceOptions())
    return [d.tag_id for dets in (seq.detections or {}).values() for d in dets]


def _body(doc: dict, name: str) -> dict:
    return next(e[name] for e in doc["bodies"] if name in e)


def test_max_hamming_distance_drops_detections_as_read(tmp_path):
    base = _ids(_setup_like_test_1(tmp_path / "a", lambda d: None))
    strict = _ids(_setup_like_test_1(tmp_path / "b", lambda d: d.update(max_hamming_distance=0)))
    assert len(base) == 772 and len(strict) == 662  # test_1: 52 with hamming 2, 58 with 1


def test_tag_id_remap_and_no_default_body(tmp_path):
    def edit(doc: dict) -> None:
        doc["tag_id_remap"] = [
            {
                "id": 1,
                "remaps": [
                    {"remap_id": 501, "start_time": 0.0, "end_time": 2e9},
                    {"remap_id": 502, "camera": "cam0", "start_time": 0.0, "end_time": 2e9},
                ],
            },
            {"id": 2, "remaps": [{"remap_id": 7, "start_time": 0.0, "end_time": 1.0}]},
        ]

    base = _ids(_setup_like_test_1(tmp_path / "a", lambda d: None))
    ids = _ids(_setup_like_test_1(tmp_path / "b", edit))
    # later entries win; a window that misses keeps the id (another camera's entry does not
    # apply: test_select_detections_in_tagslams_order; a camera cameras.yaml lacks is an error:
    # tests/test_tagslam_setup_errors.py)
    assert 1 not in ids and ids.count(502) == base.count(1) and 501 not in ids
    assert ids.count(2) == base.count(2) and 7 not in ids

    def no_default(doc: dict) -> None:
        del doc["default_body"]

    assert set(_ids(_setup_like_test_1(tmp_path / "c", no_default))) == {0}  # the one listed tag


def test_select_detections_in_tagslams_order():
    setup = TagslamSetup(
        root=Path("x"),
        bag=Path("x.bag"),
        cameras=(),
        tag_topics={},
        config={},
        max_hamming=1,
        remaps=(Remap(5, 6, 10.0, 20.0), Remap(6, 8, 0.0, 100.0), Remap(5, 9, 20.0, 30.0, "cam1")),
        listed_ids=frozenset({6, 8, 9}),
    )
    c = np.zeros((4, 2))
    found = [(5, c, 0), (5, c, 2), (6, c, 1), (7, c, 0)]
    counts: dict[str, int] = {}

    def ids(camera: str, stamp: float) -> list[int]:
        return [i for i, _ in select_detections(setup, camera, stamp, found, counts)]

    # no chaining (5 -> 6 is not then 6 -> 8); inclusive windows; a later match wins
    assert ids("cam0", 10.0) == [6, 8]
    assert ids("cam1", 20.0) == [9, 8]
    assert ids("cam0", 25.0) == [8]  # 5 is not listed: dropped
    assert counts["hamming"] == 3 and counts["unlisted"] == 4


def test_squash_drops_ids_by_stamp_and_camera_before_the_remaps():
    setup = TagslamSetup(
        root=Path("x"),
        bag=Path("x.bag"),
        cameras=(),
        tag_topics={},
        config={},
        remaps=(Remap(5, 6, 0.0, 100.0),),
        squash=(
            Squash(frozenset({5}), None, 10.0),  # at 10 s, from every camera
            Squash(frozenset({7}), "cam1", 20.0),  # at 20 s, from cam1
            Squash(frozenset({8}), "cam0"),  # always, from cam0
        ),
    )
    c = np.zeros((4, 2))
    found = [(5, c, 0), (7, c, 0), (8, c, 0)]
    counts: dict[str, int] = {}

    def ids(camera: str, stamp: float) -> list[int]:
        return [i for i, _ in select_detections(setup, camera, stamp, found, counts)]

    # the original id is squashed (5, not its remap 6); a stamp matches within 1e-6 s
    assert ids("cam0", 10.0 + 4e-7) == [7]
    assert ids("cam1", 10.0) == [7, 8]
    assert ids("cam1", 20.0) == [6, 8] and ids("cam0", 20.0) == [6, 7]
    assert ids("cam1", 10.00001) == [6, 7, 8]
    assert counts["squashed"] == 5 and counts["remapped"] == 3


def test_squash_of_a_setup_is_read_as_tagslam_reads_it(tmp_path):
    seq, _ = open_source(shared_data("tagslam_test", "test_1"), load_config("default"))
    dets = seq.detections or {}
    frame = next(f for f in seq.frames if len(dets[f.index]) >= 2)
    sec, frac = f"{frame.stamp:.9f}".split(".")
    gone = dets[frame.index][0].tag_id

    def edit(doc: dict) -> None:
        doc["squash"] = [
            {"time": f"{sec}.{frac}", "tags": [gone]},
            {"camera": "cam0", "tags": [99]},
        ]

    src = _setup_like_test_1(tmp_path, edit)
    setup = read_tagslam_setup(src, allow_unsupported=False)
    assert setup.findings == () and len(setup.squash) == 2
    seq2, _ = open_source(src, load_config("default"), SourceOptions())
    dets2 = seq2.detections or {}
    before = [d.tag_id for d in dets[frame.index]]
    after = [d.tag_id for d in dets2[frame.index]]
    assert after == [t for t in before if t != gone]
    assert sum(len(v) for v in dets.values()) - sum(len(v) for v in dets2.values()) == 1
    bad = _setup_like_test_1(tmp_path / "bad", lambda d: d.update(squash=[{"tags": [1]}]))
    with pytest.raises(SequenceError, match=r"squash\[0\]: needs a time or a camera"):
        read_tagslam_setup(bad)


def test_override_noise_and_known_board(tmp_path):
    def edit(doc: dict) -> None:
        perch = _body(doc, "perch")
        perch["override_tag_position_noise"] = 0.003
        perch["override_tag_rotation_noise"] = 0.004
        doc["bodies"].append(
            {
                "wall": {
                    "type": "board",
                    "is_static": True,
                    "pose": {
                        "position": {"x": 1.0, "y": 0.0, "z": 0.0},
                        "rotation": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "position_noise": {"x": 0.002, "y": 0.002, "z": 0.002},
                        "rotation_noise": {"x": 0.001, "y": 0.001, "z": 0.001},
                    },
                    "board": {
                        "tag_start_id": 100,
                        "tag_size": 0.1,
                        "tag_spacing": 0.5,
                        "tag_rows": 2,
                        "tag_columns": 3,
                        "tag_rotation_noise": 0.01,
                        "tag_position_noise": 0.02,
                        "pose": {
                            "position": {"x": 0.15, "y": 0.0, "z": 0.0},
                            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0},
                        },
                    },
                }
            }
        )

    setup = read_tagslam_setup(_setup_like_test_1(tmp_path, edit), allow_unsupported=False)
    known = {k["id"]: k for k in setup.config["tags"]["known"]}
    assert known[0]["sigma_trans"] == pytest.approx(np.hypot(1e-4, 0.003))
    assert known[0]["sigma_rot"] == pytest.approx(np.hypot(1e-5, 0.004))
    assert sorted(known) == [0, 100, 101, 102, 103, 104, 105]
    # pitch 0.15; the body origin is at board (0.15, 0): tag 100 at body x -0.15, world 0.85
    assert known[100]["position"] == pytest.approx([0.85, 0.0, 0.0])
    assert known[105]["position"] == pytest.approx([1.15, 0.15, 0.0])
    assert known[104]["sigma_trans"] == pytest.approx(np.hypot(0.002, 0.02))
    assert setup.config["tags"]["sizes"][103] == 0.1


def test_board_layouts_are_tagslams():
    spec = {"tag_start_id": 0, "tag_size": 0.05, "tag_spacing": 1.0, "tag_rows": 7}
    stag = board_layout("staggered_board", {**spec, "tag_columns": 5}, "b", Path("x"))
    assert len(stag) == 18 and [i for i, _ in stag] == list(range(18))
    centres = {i: T[:3, 3] for i, T in stag}
    assert centres[3] == pytest.approx([0.1, -0.1, 0.0]) and centres[4][0] == pytest.approx(0.3)
    # TagSLAM's test_24 distance measurement: tag 0 corner 0 to tag 17 corner 0 is 0.72111 m
    assert np.linalg.norm(centres[17] - centres[0]) == pytest.approx(0.72111, abs=1e-5)
    grid = board_layout("board", {**spec, "tag_rows": 2, "tag_columns": 3}, "b", Path("x"))
    assert [tuple(T[:2, 3].round(3)) for _, T in grid] == [
        (0.0, 0.0),
        (0.1, 0.0),
        (0.2, 0.0),
        (0.0, 0.1),
        (0.1, 0.1),
        (0.2, 0.1),
    ]


def test_board_pose_direction_matches_tagslams_result():
    # test_23: board.pose (0.0735, 0.0735, 0) is T_board_body, so tag 0 is at body (-p, -p)
    src = shared_data("tagslam_more", "test_23")
    doc = yaml.safe_load((src / TAGSLAM_YAML).read_text())
    spec = _body(doc, "tag_board")["board"]
    layout = dict(board_layout("board", spec, "b", Path("x")))
    last = {}
    for _, parent, child, T in read_transforms(decompressed(src / "reference.bag.bz2")):
        if parent == "tag_board":
            last[int(child[4:])] = T
    T_board_body = np.eye(4)
    T_board_body[:3, 3] = [spec["pose"]["position"][a] for a in "xyz"]
    for tid, T_board_tag in layout.items():
        expected = np.linalg.inv(T_board_body) @ T_board_tag
        assert np.linalg.norm(last[tid][:3, 3] - expected[:3, 3]) < 2e-3, tid


def test_moving_rig_with_tags_stops_and_is_ignored_when_allowed(tmp_path):
    def edit(doc: dict) -> None:
        _body(doc, "rig")["tags"] = [{"id": 3, "size": 0.1}]

    path = _setup_like_test_1(tmp_path, edit)
    with pytest.raises(SequenceError, match=r"bodies\.rig \(a moving rig with tags\)") as e:
        read_tagslam_setup(path, allow_unsupported=False)
    assert "\n" not in str(e.value) and str(e.value).startswith(f"{path}/tagslam.yaml: ")
    setup = read_tagslam_setup(path, allow_unsupported=True)
    assert 3 in setup.config["tags"]["ignore"]


def test_inspect_lists_every_setting_with_its_status(capsys):
    src = shared_data("tagslam_test", "test_2")
    assert main(["inspect", str(src)]) == 0
    out = capsys.readouterr().out
    assert "  tagslam.yaml:" in out and "  cameras.yaml:" in out and "  camera_poses.yaml:" in out
    assert "tagslam_parameters.pixel_noise = 1.0  [honoured] observation.pixel_sigma" in out
    assert "tagslam_parameters.optimizer_mode = fast  [no_effect]" in out
    assert "cam1.wiggle_rotation = 0.01  [honoured] rad (default 1e-5)" in out
    assert "cam1.intrinsics = " in out and "bodies.perch.tags[0].pose.position = {x: 0" in out
    assert "tagslam would use" in out and "rerun with --allow-unsupported" not in out


def test_inspect_names_what_is_not_implemented(capsys, tmp_path):
    src = _setup_like_test_1(tmp_path, _rig_with_tags)
    assert main(["inspect", str(src)]) == 0
    out = capsys.readouterr().out
    assert "bodies.rig.tags[0].id = 99  [not_implemented]" in out
    assert "rerun with --allow-unsupported" in out
    assert main(["inspect", str(src), "--allow-unsupported"]) == 0
    assert "with --allow-unsupported tagslam runs without them" in capsys.readouterr().out


def test_static_bodies_without_a_pose_become_boards(tmp_path, capsys):
    # a staggered board and a simple body with posed tags, neither with a pose: tags.boards
    # (backends/graph_boards.py estimates their poses), not a finding
    def edit(doc: dict) -> None:
        spec = {"tag_start_id": 200, "tag_size": 0.05, "tag_spacing": 1.0, "tag_rows": 3}
        spec |= {"tag_columns": 3, "tag_rotation_noise": 0.002, "tag_position_noise": 0.003}
        pose = {"position": {"x": 0.5, "y": 0, "z": 0}, "rotation": {"x": 0, "y": 0, "z": 0}}
        pose |= {"position_noise": {"x": 1e-3, "y": 1e-3, "z": 1e-3}}
        pose |= {"rotation_noise": {"x": 2e-3, "y": 2e-3, "z": 2e-3}}
        doc["bodies"] += [
            {"stag": {"is_static": True, "type": "staggered_board", "staggered_board": spec}},
            {"box": {"is_static": True, "tags": [{"id": 300, "size": 0.1, "pose": pose}]}},
        ]
        doc["bodies"][0]["perch"]["ignore_tags"] = [202]
        doc["tagslam_parameters"]["minimum_tag_area"] = 2000

    path = _setup_like_test_1(tmp_path, edit)
    setup = read_tagslam_setup(path, allow_unsupported=False)
    assert setup.findings == ()
    stag, box = setup.config["tags"]["boards"]
    assert stag["name"] == "stag" and [t["id"] for t in stag["tags"]] == [200, 201, 203, 204]
    assert stag["tags"][2]["position"] == pytest.approx([0.0, -0.2, 0.0])  # row 2, column 0
    assert stag["tags"][0]["sigma_rot"] == 0.002 and stag["tags"][0]["sigma_trans"] == 0.003
    assert box["tags"][0]["position"] == pytest.approx([0.5, 0.0, 0.0])
    assert box["tags"][0]["sigma_trans"] == 1e-3 and box["tags"][0]["sigma_rot"] == 2e-3
    # TagSLAM's tag "area" is the shoelace sum without its 1/2 (tagslam.cpp find_size_of_tag)
    assert setup.config["observation"]["min_tag_area_px"] == 1000.0
    load_config("default", extra=setup.config)  # a valid tagslam config
    assert main(["inspect", str(path)]) == 0
    assert "boards, pose estimated: stag (4 tags), box (1 tag)" in capsys.readouterr().out
