"""A TagSLAM setup's bad values are one line naming tagslam.yaml and the key, and write nothing.

A ``tag_id_remap`` window that ends before it starts, or names a camera cameras.yaml lacks,
would never match; a board of zero rows would hand its tags to the default body; an id that is
not an integer, or a size or noise that is not a number, was a traceback. Each copies a shared
setup and breaks one value.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from conftest import one_line_error, run_cli, shared_data

REMAP = """
tag_id_remap:
  - id: {id}
    remaps:
      - remap_id: 420
        camera: {camera}
        start_time: {start}
        end_time: 1533224459.5
"""


def _copy(tmp_path: Path, *setup: str) -> Path:
    out = Path(shutil.copytree(shared_data(*setup), tmp_path / "setup"))
    for p in out.iterdir():
        p.chmod(0o644)
    return out


def _optimize(setup: Path, tmp_path: Path) -> int:
    return run_cli("optimize", setup, "--out", tmp_path / "o", "--no-progress", "--no-plots")


@pytest.mark.parametrize(
    ("values", "error"),
    [
        (
            {"id": 0, "camera": "cam0", "start": 1540000000.0},
            "tag_id_remap[0].remaps[0]: end_time 1533224459.5 is before start_time 1540000000.0",
        ),
        (
            {"id": 0, "camera": "cam9", "start": 0},
            "tag_id_remap[0].remaps[0].camera: no camera 'cam9' in cameras.yaml",
        ),
        (
            {"id": "twenty", "camera": "cam0", "start": 0},
            "tag_id_remap[0].id: expected a tag id (an integer), got 'twenty'",
        ),
    ],
)
def test_bad_tag_id_remap_is_one_line_naming_the_entry(tmp_path, capsys, values, error):
    setup = _copy(tmp_path, "tagslam_test", "test_1")
    with (setup / "tagslam.yaml").open("a") as f:
        f.write(REMAP.format(**values))
    assert _optimize(setup, tmp_path) == 2
    assert f"{setup / 'tagslam.yaml'}: {error}" in one_line_error(capsys)
    assert not (tmp_path / "o").exists()


def test_a_board_of_zero_rows_is_one_line_naming_the_body(tmp_path, capsys):
    setup = _copy(tmp_path, "tagslam_more", "test_23")
    ts = setup / "tagslam.yaml"
    assert "tag_rows: 3" in ts.read_text()
    ts.write_text(ts.read_text().replace("tag_rows: 3", "tag_rows: 0"))
    assert _optimize(setup, tmp_path) == 2
    line = one_line_error(capsys)
    assert f"{ts}: bodies.tag_board.board: tag_rows 0 and tag_columns 3 must be at least 1" in line
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("old", "new", "error"),
    [
        ("default_tag_size: 0.225", "default_tag_size: big", "bodies.perch.default_tag_size"),
        ("         size: 0.225", "         size: big", "bodies.perch.tags[id 0].size"),
        ("pixel_noise: 1.0", "pixel_noise: big", "tagslam_parameters.pixel_noise"),
        ("       - id: 0", "       - id: big", "bodies.perch.tags"),
    ],
)
def test_a_value_that_is_no_number_is_one_line_naming_the_key(tmp_path, capsys, old, new, error):
    """These were ValueError tracebacks (exit 1)."""
    setup = _copy(tmp_path, "tagslam_test", "test_1")
    ts = setup / "tagslam.yaml"
    assert old in ts.read_text()
    ts.write_text(ts.read_text().replace(old, new, 1))
    assert _optimize(setup, tmp_path) == 2
    line = one_line_error(capsys)
    assert f"{ts}: {error}: expected a " in line and line.endswith("got 'big'")
    assert not (tmp_path / "o").exists()


def test_a_missing_odometry_topic_of_a_compressed_bag_names_the_users_file(tmp_path, capsys):
    """The error named the decompressed copy in the cache, and not whose topic it was."""
    setup = _copy(tmp_path, "tagslam_more", "test_15")
    ts = setup / "tagslam.yaml"
    fake = "     fake_odom_translation_noise: 0.2\n"
    assert fake in ts.read_text()
    odom = "     odom_topic: /no/odom\n     odom_translation_noise: 0.01\n"
    ts.write_text(ts.read_text().replace(fake, odom + "     odom_rotation_noise: 0.01\n" + fake))
    assert _optimize(setup, tmp_path) == 2
    line = one_line_error(capsys)
    assert f"error: {setup / 'tag_detections.bag.bz2'}: no topic '/no/odom'" in line
    assert line.endswith("(body cube's odometry_topic)")
    assert not (tmp_path / "o").exists()


def test_camera_option_on_a_folder_with_its_own_cameras_is_refused(tmp_path, capsys):
    """--camera beside a setup's cameras.yaml was ignored without a word, even unreadable."""
    setup = _copy(tmp_path, "tagslam_test", "test_1")
    calib = tmp_path / "mine.yaml"
    calib.write_text("cam0: {intrinsics: [1, 2\n")
    args = ("--camera", calib, "--out", tmp_path / "o", "--no-progress")
    assert run_cli("optimize", setup, *args) == 2
    assert one_line_error(capsys).endswith(
        f"{setup}: its cameras are in its cameras.yaml; --camera {calib} is for recordings only "
        "(a bag, a video, images)"
    )
    assert not (tmp_path / "o").exists()


def test_a_bad_value_of_the_setups_config_names_its_tagslam_yaml(tmp_path, capsys):
    """The config a setup amounts to is checked as tagslam's; its error named only the key."""
    setup = _copy(tmp_path, "tagslam_test", "test_1")
    ts = setup / "tagslam.yaml"
    with ts.open("a") as f:
        f.write("distance_measurements:\n  - d1: {tag1: 0, tag2: 1, corner1: 0, corner2: 1, ")
        f.write("distance: -0.2, noise: 0.01}\n")
    assert _optimize(setup, tmp_path) == 2
    assert one_line_error(capsys).endswith(
        f"{ts}, as tagslam config (with the options): measurements.distances[0] (d1).distance: "
        "must be 0 or more, got -0.2"
    )
    assert not (tmp_path / "o").exists()
