"""benchmarks/compare.py: the paired comparison of result folders (``runs``) and the standard
suite's scenario-level verdict, on small made-up results (no benchmark runs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tagslam.core.records import TagEstimate
from tagslam.io.formats import write_tags_yaml, write_tum

REPO = Path(__file__).resolve().parents[1]


def _compare() -> Any:
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))
    import figures

    return figures.load_script("benchmarks/compare.py")


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, 0.0]
    return T


def _world(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """A sequence folder with its ground truth: two laps of a 3 m circle, 8 tags around it."""
    seq = tmp_path / "seq"
    a = np.linspace(0.0, 4 * np.pi, 400)
    stamps = 0.1 * np.arange(len(a))
    T = np.array([_pose(3 * np.cos(t), 3 * np.sin(t), t + np.pi / 2) for t in a])
    tags = {i: _pose(4 * np.cos(t), 4 * np.sin(t), t) for i, t in enumerate(np.arange(8) * 0.785)}
    write_tum(seq / "groundtruth" / "trajectory.tum", stamps, T)
    write_tags_yaml(
        seq / "groundtruth" / "tags.yaml",
        [TagEstimate(i, "tag36h11", 0.16, Tt) for i, Tt in tags.items()],
    )
    return seq, stamps, T, tags


def _result(
    out: Path, seq: Path, world: tuple[Any, ...], sigma_m: float, seed: int, digest: str = "d1"
) -> Path:
    """A result folder whose poses and tags are the truth's plus ``sigma_m`` of noise."""
    _, stamps, T, tags = world
    rng = np.random.default_rng(seed)
    est = T.copy()
    est[:, :3, 3] += sigma_m * rng.standard_normal((len(T), 3))
    est_tags = []
    for i, Tt in tags.items():
        Te = Tt.copy()
        Te[:3, 3] += sigma_m * rng.standard_normal(3)
        est_tags.append(TagEstimate(i, "tag36h11", 0.16, Te))
    write_tum(out / "trajectory.tum", stamps, est)
    write_tags_yaml(out / "tags.yaml", est_tags)
    report = {"sequence": "circle", "sequence_path": str(seq), "sequence_digest": digest}
    (out / "report.json").write_text(json.dumps({**report, "map_frame": "first_tag"}))
    return out


def test_block_indices_are_runs_of_consecutive_indices_cut_to_the_series_length() -> None:
    compare = _compare()
    rng = np.random.default_rng(0)
    idx = compare.block_indices(rng, 10, 3, 50)
    assert idx.shape == (50, 10)
    assert idx.min() >= 0 and idx.max() <= 9
    steps = np.diff(idx[:, :3], axis=1)  # the first block of each draw: 3 consecutive
    assert (steps == 1).all()
    assert compare.block_indices(rng, 4, 9, 2).tolist() == [[0, 1, 2, 3], [0, 1, 2, 3]]


def test_runs_gives_zero_for_a_result_against_itself_and_worse_for_a_noisier_one(
    tmp_path: Path,
) -> None:
    compare = _compare()
    world = _world(tmp_path)
    seq = world[0]
    a = _result(tmp_path / "a", seq, world, 0.01, 1)
    b = _result(tmp_path / "b", seq, world, 0.03, 2)
    same = compare.runs([compare.load_pair(a, a)], 0.05, (1.0, 3.0), 0)
    rows = [r for r in same.splitlines() if r.startswith("| a -> a |")]
    assert len(rows) == 3
    assert all("+0.0000 (+0.00 %) | +0.0000 .. +0.0000 |" in r for r in rows)
    assert all("not resolved; within 5 %" in r for r in rows)
    pairs = [compare.load_pair(a, b), compare.load_pair(a, b)]
    text = compare.runs(pairs, 0.05, (1.0, 3.0), 0)
    worse = [r for r in text.splitlines() if r.startswith("| a -> b |")]
    assert len(worse) == 6 and all("| worse; not within 5 % |" in r for r in worse)
    assert text.count("| pooled (2 pairs) |") == 3
    assert text.count("| pooled (2 pairs), t over the pairs |") == 3
    assert "- drift (cm/m): the pairs' B - A spread by 0.0000 (standard deviation)" in text
    assert compare.runs(pairs, 0.05, (1.0, 3.0), 0) == text  # seeded


def test_runs_leaves_out_a_figure_the_truth_cannot_give(tmp_path: Path) -> None:
    compare = _compare()
    world = _world(tmp_path)
    (world[0] / "groundtruth" / "tags.yaml").unlink()  # aligned by the trajectory, no tag map
    a = _result(tmp_path / "a", world[0], world, 0.01, 1)
    text = compare.runs([compare.load_pair(a, a)], 0.05, (1.0,), 0)
    assert "| all | tag map RMSE (cm) | - | - | - | - | - | not compared" in text
    assert "| a -> a | ATE RMSE (cm) |" in text


def test_runs_refuses_results_of_another_sequence(tmp_path: Path) -> None:
    compare = _compare()
    world = _world(tmp_path)
    a = _result(tmp_path / "a", world[0], world, 0.01, 1)
    b = _result(tmp_path / "b", world[0], world, 0.01, 2, digest="other")
    with pytest.raises(SystemExit, match="not the sequence of"):
        compare.load_pair(a, b)


def _standard(tag_map_cm: list[float]) -> dict[str, Any]:
    rows = [
        {
            "block": "accuracy",
            "scenario": "loop",
            "noise": "high",
            "spacing": "dense",
            "method": "isam2",
            "seed": seed,
            "tag_map_rmse_m": v / 100.0,
            "ate_rmse_m": 0.01,
            "drift_cm_per_m": 1.0,
        }
        for seed, v in enumerate(tag_map_cm, 1)
    ]
    return {"rows": rows, "provenance": {"commit": "c" * 40}}


def test_standard_lists_a_worse_run_apart_from_a_scenario_whose_mean_is_worse() -> None:
    compare = _compare()
    before = _standard([1.0, 1.0, 1.0])
    one_seed = compare.standard(before, _standard([1.0, 1.0, 1.05]), 0.02)
    assert "Runs worse by more than 2 % and 0.01 (the unit shown): 1:" in one_seed
    assert "mean over the seeds is worse by more than 2 % and 0.01 (the unit shown): 0." in one_seed
    every_seed = compare.standard(before, _standard([1.03, 1.03, 1.03]), 0.02)
    assert "- loop high dense isam2: tag map (cm) 1.000 -> 1.030 (3 seeds)" in every_seed
    assert "tag map (cm): +3.00 % (+3.00 .. +3.00 %); of 1 scenarios' means 1 higher" in every_seed
