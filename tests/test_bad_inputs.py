"""Bad inputs end in one line naming the file and exit 2: text that is not UTF-8, no readable image.

Unreadable images in a sequence that has some readable ones are one warning, not one a frame;
likewise detections.csv rows skipped (NaN corners, a frame frames.csv lacks), and none usable
is an error.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from conftest import one_line_error, run_cli

FRAMES = 4
NOT_UTF8 = b"format: tagslam-sequence/1\nname: \xff\xfe\n"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A few rendered frames of the room (images, ground truth), copied by each test."""
    from tagslam.sim.simulate import simulate

    return simulate("room", tmp_path_factory.mktemp("seq") / "room", seed=3, frames=FRAMES)


def copy_of(seq: Path, tmp_path: Path) -> Path:
    return Path(
        shutil.copytree(seq, tmp_path / "s", ignore=shutil.ignore_patterns(".tagslam_cache"))
    )


def optimize(seq: Path, tmp_path: Path, *extra: str) -> int:
    return run_cli("optimize", seq, "--out", tmp_path / "o", "--no-progress", "--no-plots", *extra)


@pytest.mark.parametrize(
    "name", ["sequence.yaml", "frames.csv", "groundtruth/trajectory.tum", "groundtruth/tags.yaml"]
)
def test_a_sequence_file_that_is_not_utf8_is_one_line_naming_it(rendered, tmp_path, capsys, name):
    seq = copy_of(rendered, tmp_path)
    (seq / name).write_bytes(NOT_UTF8)
    assert optimize(seq, tmp_path) == 2
    line = one_line_error(capsys)
    assert line.endswith(f"{seq / name}: not UTF-8 text")


def test_a_config_file_that_is_not_utf8_is_one_line_naming_it(rendered, tmp_path, capsys):
    cfg = tmp_path / "mine.yaml"
    cfg.write_bytes(b"backend:\n  name: \xe9\n")
    assert optimize(rendered, tmp_path, "--config", str(cfg)) == 2
    assert one_line_error(capsys).endswith(f"{cfg}: not UTF-8 text")


def test_no_readable_image_is_one_line_naming_the_sequence(rendered, tmp_path, capsys, caplog):
    seq = copy_of(rendered, tmp_path)
    images = sorted((seq / "images").iterdir())
    assert len(images) == FRAMES
    for p in images:
        p.unlink()
    with caplog.at_level(logging.WARNING):
        assert optimize(seq, tmp_path) == 2
    line = one_line_error(capsys)
    assert f"{seq}: none of its {FRAMES} images could be read" in line
    assert f"(first: frame 0: images/{images[0].name}: file not found)" in line
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]  # no line per frame
    assert not (tmp_path / "o").exists()


def test_some_unreadable_images_are_one_warning(rendered, tmp_path, capsys, caplog):
    seq = copy_of(rendered, tmp_path)
    images = sorted((seq / "images").iterdir())
    images[1].unlink()
    images[2].write_bytes(b"not an image")
    with caplog.at_level(logging.WARNING, logger="tagslam.detection.detect"):
        assert optimize(seq, tmp_path) == 0
    warnings = [
        r.getMessage()
        for r in caplog.records
        if r.name == "tagslam.detection.detect" and r.levelno == logging.WARNING
    ]
    assert len(warnings) == 1, warnings
    (w,) = warnings
    assert f"2 of {FRAMES} images could not be read" in w
    assert f"frame 1: images/{images[1].name}: file not found" in w
    assert f"frame 2: images/{images[2].name}: not an image OpenCV can decode" in w
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["counts"]["unreadable_frames"] == 2


@pytest.fixture(scope="module")
def projected(tmp_path_factory) -> Path:
    """A few frames of the corridor, detections only (no images)."""
    from tagslam.sim.simulate import simulate

    out = tmp_path_factory.mktemp("det") / "corridor"
    return simulate("corridor", out, seed=3, frames=20, detections_only=True)


def test_detections_of_frames_frames_csv_lacks_are_one_warning(projected, tmp_path, caplog):
    """A frames.csv cut short: one warning with the count and the first row, not a line a row."""
    seq = copy_of(projected, tmp_path)
    frames = (seq / "frames.csv").read_text().splitlines()
    (seq / "frames.csv").write_text("\n".join(frames[:11]) + "\n")  # frames 0-9
    rows = (seq / "detections.csv").read_text().splitlines()[1:]
    beyond = [i + 2 for i, r in enumerate(rows) if int(r.split(",")[0]) >= 10]
    with caplog.at_level(logging.WARNING, logger="tagslam.io.sequence"):
        assert optimize(seq, tmp_path) == 0
    (w,) = [r.getMessage() for r in caplog.records if r.name == "tagslam.io.sequence"]
    assert f"{len(beyond)} detection(s) in frames frames.csv does not list, skipped" in w
    assert f"(first: line {beyond[0]}: tag " in w


def test_no_usable_detection_is_one_line_and_writes_nothing(projected, tmp_path, capsys):
    seq = copy_of(projected, tmp_path)
    det = seq / "detections.csv"
    header, *rows = det.read_text().splitlines()
    det.write_text("\n".join([header] + [r.rsplit(",", 1)[0] + ",nan" for r in rows]) + "\n")
    assert optimize(seq, tmp_path) == 2
    line = one_line_error(capsys)
    assert line.endswith(
        f"{det}: none of its {len(rows)} detections is usable (first: line 2: frame 0, tag "
        f"{rows[0].split(',')[1]}: detection has NaN or infinite corners)"
    )
    assert not (tmp_path / "o").exists()
