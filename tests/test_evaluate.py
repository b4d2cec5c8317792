"""Evaluation and comparison of result folders: the commands, their files, their errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import one_line_error, run_cli
from tagslam.cli.main import main
from tagslam.eval.evaluate import evaluate, load_groundtruth, load_result
from tagslam.eval.plots import PLOT_FILES
from tagslam.io.formats import read_tags_yaml


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A short detections-only corridor and its isam2, chain and odometry results."""
    from tagslam.sim.simulate import simulate

    root = tmp_path_factory.mktemp("eval")
    seq = simulate("corridor", root / "corridor", seed=2, frames=220, detections_only=True)
    out = {"seq": seq}
    for backend in ("isam2", "chain", "odometry"):
        out[backend] = root / f"corridor-{backend}"
        assert (
            main(
                [
                    "optimize",
                    str(seq),
                    "--backend",
                    backend,
                    "--out",
                    str(out[backend]),
                    "--no-progress",
                    "-q",
                ]
            )
            == 0
        )
    return out


def assert_pngs(folder: Path) -> None:
    for name in PLOT_FILES:
        img = cv2.imread(str(folder / name))
        assert img is not None and img.ndim == 3 and min(img.shape[:2]) > 100, name


def test_optimize_writes_the_evaluation_and_plots(runs):
    ev = json.loads((runs["isam2"] / "evaluation.json").read_text())
    assert ev["alignment"] == "se3_tag_corners" and ev["ate"]["coverage"] > 0.9
    assert ev["drift"]["cm_per_m"] < 3.0 and ev["rpe"]["per_m"]["pairs"] > 3
    assert_pngs(runs["isam2"])


def test_evaluate_command_matches_the_report(runs, tmp_path, capsys):
    res = tmp_path / "r"
    shutil.copytree(runs["isam2"], res)
    for name in ("evaluation.json", *PLOT_FILES):
        (res / name).unlink()
    assert run_cli("evaluate", res, "--groundtruth", runs["seq"]) == 0
    assert "| isam2 |" in capsys.readouterr().out
    report = json.loads((res / "report.json").read_text())["groundtruth"]
    ev = json.loads((res / "evaluation.json").read_text())
    assert abs(ev["tag_map"]["position_rmse_m"] - report["tag_map"]["position_rmse_m"]) < 1e-4
    assert abs(ev["drift"]["cm_per_m"] - report["drift"]["cm_per_m"]) < 1e-3
    assert_pngs(res)
    # without --groundtruth, the result's own sequence is used
    assert run_cli("evaluate", res, "--no-plots") == 0


def test_compare_two_results(runs, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert (
        run_cli(
            "compare",
            runs["isam2"],
            runs["chain"],
            runs["odometry"],
            "--groundtruth",
            runs["seq"],
            "--out",
            out,
        )
        == 0
    )
    md = (out / "compare.md").read_text()
    assert "| isam2 |" in md and "| chain |" in md and "| odometry |" in md
    doc = json.loads((out / "compare.json").read_text())
    assert [m["method"] for m in doc["methods"]] == ["isam2", "chain", "odometry"]
    by = {m["method"]: m for m in doc["methods"]}
    assert by["isam2"]["tag_map"]["position_rmse_m"] < by["chain"]["tag_map"]["position_rmse_m"]
    assert by["isam2"]["tag_map"]["position_rmse_m"] < by["odometry"]["tag_map"]["position_rmse_m"]
    assert_pngs(out)
    capsys.readouterr()


def test_same_backend_twice_is_told_apart_by_folder(runs, tmp_path):
    other = tmp_path / "corridor-isam2-again"
    shutil.copytree(runs["isam2"], other)
    assert run_cli("compare", runs["isam2"], other, "--out", tmp_path / "cmp") == 0
    names = [
        m["method"] for m in json.loads((tmp_path / "cmp" / "compare.json").read_text())["methods"]
    ]
    assert names == ["isam2 (corridor-isam2)", "isam2 (corridor-isam2-again)"]


def test_anchored_map_is_evaluated_without_alignment(runs, tmp_path):
    """Anchor a tag at its true pose: the map is then in the truth's frame and ATE needs no fit.
    A middle tag: the whole map's heading hangs on the anchor's, and from an end tag 1 degree is
    already 10 cm at the far end."""
    true = read_tags_yaml(runs["seq"] / "groundtruth" / "tags.yaml")
    tid = sorted(true)[len(true) // 3]
    T = true[tid].T_world_tag
    from tagslam.core.geometry import T_to_pos_quat

    p, q = T_to_pos_quat(T)
    out = tmp_path / "anchored"
    sets = [
        f"anchor.tag_id={tid}",
        f"anchor.position=[{p[0]},{p[1]},{p[2]}]",
        f"anchor.orientation=[{q[0]},{q[1]},{q[2]},{q[3]}]",
    ]
    args = ["optimize", runs["seq"], "--out", out, "--no-progress", "-q", "--no-plots"]
    for s in sets:
        args += ["--set", s]
    assert run_cli(*args) == 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["alignment"] == "none"
    assert ev["ate"]["rmse_m"] < 0.10  # unaligned, yet close: the anchor put it in the world frame
    se3 = evaluate(load_result(out), load_groundtruth(runs["seq"]), align="se3").metrics
    assert (
        se3["alignment"] == "se3_tag_corners" and se3["ate"]["rmse_m"] <= ev["ate"]["rmse_m"] + 1e-9
    )


# --- bad input ----------------------------------------------------------------------------------


def test_groundtruth_without_overlapping_stamps(runs, tmp_path, capsys):
    gt = tmp_path / "gt"
    gt.mkdir()
    lines = (runs["seq"] / "groundtruth" / "trajectory.tum").read_text().splitlines()
    shifted = [
        ln
        if ln.startswith("#")
        else " ".join([f"{float(ln.split()[0]) + 1000:.6f}", *ln.split()[1:]])
        for ln in lines
    ]
    (gt / "trajectory.tum").write_text("\n".join(shifted) + "\n")
    assert run_cli("evaluate", runs["isam2"], "--groundtruth", gt) == 2
    assert "no pose within 1 ms of a ground-truth stamp" in one_line_error(capsys)


def test_malformed_tum_row_names_the_line(runs, tmp_path, capsys):
    res = tmp_path / "bad"
    shutil.copytree(runs["isam2"], res)
    lines = (res / "trajectory.tum").read_text().splitlines()
    lines[3] = "12.0 1.0 2.0 oops 0 0 0 1"
    (res / "trajectory.tum").write_text("\n".join(lines) + "\n")
    before = (res / "evaluation.json").read_bytes()
    assert run_cli("evaluate", res, "--groundtruth", runs["seq"]) == 2
    assert "trajectory.tum:4: not a number" in one_line_error(capsys)
    assert (res / "evaluation.json").read_bytes() == before  # nothing rewritten


@pytest.mark.parametrize("missing", ["tags.yaml", "trajectory.tum"])
def test_result_missing_a_file(runs, tmp_path, capsys, missing):
    res = tmp_path / "partial"
    shutil.copytree(runs["isam2"], res)
    (res / missing).unlink()
    assert run_cli("evaluate", res, "--groundtruth", runs["seq"]) == 2
    assert f"{missing} is missing" in one_line_error(capsys)


def test_compare_refuses_results_of_different_sequences(runs, tmp_path, capsys):
    from tagslam.sim.simulate import simulate

    other = simulate("corridor", tmp_path / "other", seed=5, frames=120, detections_only=True)
    res = tmp_path / "other-chain"
    assert (
        run_cli(
            "optimize",
            other,
            "--backend",
            "chain",
            "--out",
            res,
            "--no-progress",
            "-q",
            "--no-plots",
        )
        == 0
    )
    out = tmp_path / "cmp"
    assert run_cli("compare", runs["isam2"], res, "--groundtruth", runs["seq"], "--out", out) == 2
    assert "a result of another sequence" in one_line_error(capsys)
    assert not out.exists()


def test_compare_needs_two_and_a_real_groundtruth(runs, tmp_path, capsys):
    assert run_cli("compare", runs["isam2"]) == 2
    assert "at least two" in one_line_error(capsys)
    assert (
        run_cli("compare", runs["isam2"], runs["chain"], "--groundtruth", tmp_path / "nowhere") == 2
    )
    assert "ground truth not found" in one_line_error(capsys)


def test_odometry_backend_needs_odometry(tmp_path, capsys):
    from tagslam.sim.simulate import simulate

    seq = simulate("room", tmp_path / "room", seed=1, frames=30, detections_only=True)
    assert (
        run_cli("optimize", seq, "--backend", "odometry", "--out", tmp_path / "r", "--no-progress")
        == 2
    )
    assert "backend 'odometry' needs odometry" in one_line_error(capsys)
    assert not (tmp_path / "r").exists()


def test_odometry_baseline_is_dead_reckoning(runs):
    """Its trajectory is the odometry, moved rigidly into the map frame: relative motion equal."""
    from tagslam.io.formats import read_tum
    from tagslam.io.sequence import read_odometry_csv

    st, T = read_tum(runs["odometry"] / "trajectory.tum")
    odo = read_odometry_csv(runs["seq"] / "odometry.csv")
    i = np.searchsorted(odo.stamps, st[[0, -1]])
    rel_est = np.linalg.inv(T[0]) @ T[-1]
    rel_odo = np.linalg.inv(odo.T_odom_robot[i[0]]) @ odo.T_odom_robot[i[1]]
    assert np.allclose(rel_est, rel_odo, atol=1e-6)
