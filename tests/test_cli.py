"""The command line: help is instant, every preset runs, each bad input gets the project's error."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import one_line_error, run_cli
from tagslam.core.config import preset_names

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short_seq(tmp_path_factory) -> Path:
    """A short rendered corridor, shared by the tests of this module (they copy it to modify it)."""
    from tagslam.sim.simulate import simulate

    return simulate("corridor", tmp_path_factory.mktemp("seq") / "corridor", seed=3, frames=40)


@pytest.fixture(scope="module")
def short_det_seq(tmp_path_factory) -> Path:
    from tagslam.sim.simulate import simulate

    return simulate(
        "corridor",
        tmp_path_factory.mktemp("seqd") / "corridor",
        seed=3,
        frames=60,
        detections_only=True,
    )


def test_help_is_instant_and_imports_nothing_heavy():
    code = (
        "import sys; from tagslam.cli.main import build_parser; build_parser().format_help(); "
        "heavy = [m for m in ('gtsam', 'cv2', 'rerun', 'evo', 'matplotlib') if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    r = subprocess.run([sys.executable, "-m", "tagslam", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "optimize" in r.stdout and "simulate" in r.stdout


# aprilgrid is for Kalibr's 2-bit-border targets (tests/test_detect.py); the corridor has
# 1-bit tags.
@pytest.mark.parametrize("preset", [p for p in preset_names() if p != "aprilgrid"])
def test_every_preset_runs(preset, short_seq, tmp_path, capsys):
    for backend in ("isam2", "chain"):
        out = tmp_path / f"{preset}-{backend}"
        assert (
            run_cli(
                "optimize",
                short_seq,
                "--config",
                preset,
                "--backend",
                backend,
                "--out",
                out,
                "--no-progress",
                "--no-plots",
            )
            == 0
        )
        report = json.loads((out / "report.json").read_text())
        assert report["backend"] == backend and report["counts"]["tags"] >= 3
        for name in ("tags.yaml", "trajectory.tum", "config.resolved.yaml"):
            assert (out / name).is_file()
    assert "tag map error" in capsys.readouterr().out


def test_resolved_config_repeats_the_run(short_det_seq, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert (
        run_cli(
            "optimize",
            short_det_seq,
            "--set",
            "backend.robust_kernel=cauchy",
            "--out",
            a,
            "--no-progress",
        )
        == 0
    )
    assert (
        run_cli(
            "optimize",
            short_det_seq,
            "--config",
            a / "config.resolved.yaml",
            "--out",
            b,
            "--no-progress",
        )
        == 0
    )
    assert (a / "tags.yaml").read_text() == (b / "tags.yaml").read_text()
    assert (a / "trajectory.tum").read_text() == (b / "trajectory.tum").read_text()


def test_missing_sequence_yaml(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert run_cli("optimize", tmp_path / "empty", "--out", tmp_path / "o") == 2
    assert "no sequence.yaml, tagslam.yaml or bag here" in one_line_error(capsys)
    assert not (tmp_path / "o").exists()


def test_malformed_sequence_yaml(short_det_seq, tmp_path, capsys):
    seq = shutil.copytree(short_det_seq, tmp_path / "s")
    (seq / "sequence.yaml").write_text("camera: {intrinsics: [1, 2]\n")
    assert run_cli("optimize", seq, "--out", tmp_path / "o") == 2
    assert "sequence.yaml" in one_line_error(capsys)


def test_tag_size_zero(short_det_seq, tmp_path, capsys):
    seq = shutil.copytree(short_det_seq, tmp_path / "s")
    text = (seq / "sequence.yaml").read_text()
    import yaml

    meta = yaml.safe_load(text)
    meta["tags"]["size"] = 0.0
    (seq / "sequence.yaml").write_text(yaml.safe_dump(meta))
    assert run_cli("optimize", seq, "--out", tmp_path / "o") == 2
    assert "tags.size must be positive" in one_line_error(capsys)


def test_unknown_config_key(short_det_seq, tmp_path, capsys):
    assert (
        run_cli(
            "optimize",
            short_det_seq,
            "--set",
            "backend.robustkernel=huber",
            "--out",
            tmp_path / "o",
        )
        == 2
    )
    assert "backend.robustkernel: unknown key" in one_line_error(capsys)


def test_out_is_not_a_result(short_det_seq, tmp_path, capsys):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "precious.txt").write_text("keep me")
    assert run_cli("optimize", short_det_seq, "--out", tmp_path / "o") == 2
    assert "not a tagslam result" in one_line_error(capsys)
    assert (tmp_path / "o" / "precious.txt").read_text() == "keep me"


def test_unreadable_image_and_frame_without_tags_go_on(short_seq, tmp_path, capsys, caplog):
    seq = shutil.copytree(
        short_seq, tmp_path / "s", ignore=shutil.ignore_patterns(".tagslam_cache")
    )
    images = sorted((seq / "images").iterdir())
    images[5].write_bytes(b"not an image")
    import cv2
    import numpy as np

    cv2.imwrite(str(images[7]), np.full((480, 640), 128, np.uint8))  # a frame with no tags
    assert run_cli("optimize", seq, "--out", tmp_path / "o", "--no-progress") == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["counts"]["unreadable_frames"] == 1
    assert report["counts"]["frames_without_tags"] >= 2
    assert images[5].name in caplog.text


def test_nan_corners_and_single_sighting_and_disconnected_tags(short_det_seq, tmp_path, caplog):
    seq = shutil.copytree(short_det_seq, tmp_path / "s")
    det = seq / "detections.csv"
    lines = det.read_text().splitlines()
    frames = sorted({int(line.split(",")[0]) for line in lines[1:]})
    last = frames[-1]
    extra = [
        f"{frames[3]},42,nan,100,150,100,150,150,100,150",  # NaN corners
        # seen in one frame only, with known tags
        f"{frames[4]},43,300,200,362,196,362,264,300,260",
        f"{frames[5]},44,420,200,480,200,480,260,420,260",  # frontal square: ambiguous, once, new
    ]
    # A frame that sees two tags no other frame sees: a disconnected component.
    (seq / "frames.csv").write_text((seq / "frames.csv").read_text() + f"{last + 1},{999.0},\n")
    extra += [
        f"{last + 1},50,100,100,160,100,160,160,100,160",
        f"{last + 1},51,300,100,360,100,360,160,300,160",
    ]
    det.write_text("\n".join(lines + extra) + "\n")
    assert (
        run_cli(
            "optimize",
            seq,
            "--backend",
            "isam2",
            "--set",
            "odometry.use=false",
            "--set",
            "observation.ambiguity_ratio=0.3",
            "--out",
            tmp_path / "o",
            "--no-progress",
        )
        == 0
    )
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    # 43 and 44 are seen once, from one frame. A tag joins the map live only once two sightings
    # agree on its pose (backend.new_tag_sightings); one seen from one frame only joins at the
    # end, from that frame, unless the sighting is ambiguous (44 or 43, small near-frontal
    # squares whose two IPPE solutions fit about equally well): that one is left out, counted.
    c = report["counts"]
    left = set(c["left_out_tags"])
    ambiguous_once = left - {50, 51}
    assert {50, 51} <= left and len(ambiguous_once) == 1 and ambiguous_once <= {43, 44}
    assert c["unconfirmed_tags"] == sorted(ambiguous_once)
    assert report["ambiguity"]["unresolved"] == c["rejected"]["ambiguous_unresolved"] == 1
    assert "tag 42: detection has NaN" in caplog.text
    placed_once = ({43, 44} - ambiguous_once).pop()
    assert f"tag(s) {placed_once} seen in one frame only" in caplog.text
    assert "50, 51 never co-visible" in caplog.text


def test_simulate_refuses_nonempty_out(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "f").write_text("")
    assert run_cli("simulate", "corridor", "--out", tmp_path / "x", "--frames", "5") == 2
    one_line_error(capsys)


def test_simulate_unknown_scenario(tmp_path, capsys):
    assert run_cli("simulate", "no-such-scenario", "--out", tmp_path / "x") == 2
    assert "no-such-scenario" in one_line_error(capsys)


def test_unwritable_out_fails_before_processing(short_det_seq, capsys):
    assert run_cli("optimize", short_det_seq, "--out", "/proc/tagslam-result") == 2
    assert "cannot write here" in one_line_error(capsys)


def test_simulate_unwritable_out(capsys):
    assert run_cli("simulate", "corridor", "--out", "/proc/tagslam-seq", "--frames", "3") == 2
    assert "cannot write the sequence here" in one_line_error(capsys)


def test_ignored_tags_and_config_sizes(short_det_seq, tmp_path):
    out = tmp_path / "ign"
    assert (
        run_cli(
            "optimize",
            short_det_seq,
            "--out",
            out,
            "--no-progress",
            "--no-plots",
            "--set",
            "tags.ignore=[0, 1]",
            "--set",
            "tags.sizes={2: 0.32}",
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["rejected"]["ignored_tag"] > 0
    from tagslam.io.formats import read_tags_yaml

    tags = read_tags_yaml(out / "tags.yaml")
    assert 0 not in tags and 1 not in tags and tags[2].size == 0.32
    assert report["covisibility_groups"][0]["in_map"]


def test_the_package_functions_stay_functions_after_their_modules_load():
    # tagslam.simulate and tagslam.localize share their names with submodules: the second
    # access must not find the module (the README's Python example calls simulate twice)
    import subprocess
    import sys

    code = (
        "import tagslam\n"
        "import tagslam.sim.simulate as sim\n"
        "assert callable(sim.simulate) and hasattr(sim, 'load_scenario')"
        "  # the module stays a module\n"
        "for name in ('simulate', 'localize', 'optimize', 'merge_maps', 'run_mcl'):\n"
        "    a = getattr(tagslam, name); b = getattr(tagslam, name)\n"
        "    assert callable(a) and callable(b), name\n"
        "tagslam.simulate('corridor', __import__('pathlib').Path(__import__('tempfile').mkdtemp())"
        " / 's', frames=2, detections_only=True)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_version_is_the_installed_distributions(capsys):
    from importlib.metadata import version

    import tagslam

    with pytest.raises(SystemExit) as exc:
        run_cli("--version")
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"tagslam {version('tagslam')}"
    assert tagslam.__version__ == version("tagslam")
