"""Absolute accuracy on seeded scenes: a change that makes any backend's map or trajectory worse
fails here, not only one that makes the graph worse than the chain.

Each bound is about 2.5x what the backend achieves on that scene (the measured value is in
BOUNDS' comment), so seed-level noise never trips it and a real loss does: a 1 % error in the tag
size, corners biased by 0.5 px or the detector's edge refinement dropped each fail one or more
of these. The covariances' honesty (NEES over seeds) is checked in the second half.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tagslam.core.config import load_config
from tagslam.io.sequence import read_sequence
from tagslam.pipeline.optimize import optimize
from tagslam.sim.simulate import simulate

# (scene, backend) -> upper bounds: tag map position RMSE (m), ATE RMSE (m), drift (cm/m)
BOUNDS: dict[tuple[str, str], dict[str, float]] = {
    # rendered corridor, 160 frames: measured isam2 0.23 cm / 0.46 cm / 0.33 cm/m
    ("corridor", "isam2"): {"tag": 0.006, "ate": 0.012, "drift": 0.8},
    ("corridor", "batch"): {"tag": 0.006, "ate": 0.012, "drift": 0.8},
    # measured chain 2.65 cm / 4.4 cm / 3.6 cm/m; odometry 3.1 cm / 3.1 cm / 1.8 cm/m
    ("corridor", "chain"): {"tag": 0.065, "ate": 0.11, "drift": 9.0},
    ("corridor", "odometry"): {"tag": 0.075, "ate": 0.075, "drift": 4.5},
    # loop, one lap of detections at 0.3 px: measured isam2 1.69 cm / 2.04 cm / 1.20 cm/m
    ("loop", "isam2"): {"tag": 0.042, "ate": 0.051, "drift": 3.0},
    # measured chain 193 cm / 203 cm / 70 cm/m (the paper's method on a loop it cannot close)
    ("loop", "chain"): {"tag": 4.8, "ate": 5.1, "drift": 175.0},
    # measured odometry 41 cm / 74 cm / 9.3 cm/m
    ("loop", "odometry"): {"tag": 1.0, "ate": 1.85, "drift": 23.0},
    # hand-held room, 200 frames of detections: measured isam2 0.60 cm / 1.06 cm / 2.0 cm/m
    ("room", "isam2"): {"tag": 0.015, "ate": 0.026, "drift": 5.0},
    # measured chain 84 cm / 192 cm / 219 cm/m
    ("room", "chain"): {"tag": 2.1, "ate": 4.8, "drift": 550.0},
}

SCENES: dict[str, dict[str, Any]] = {
    "loop": {"seed": 1, "frames": None, "preset": "loop"},
    "room": {"seed": 1, "frames": 200, "preset": "room"},
}


def _metrics(report: dict[str, Any]) -> dict[str, float]:
    gt = report["groundtruth"]
    return {
        "tag": gt["tag_map"]["position_rmse_m"],
        "ate": gt["ate"]["rmse_m"],
        "drift": gt["drift"]["cm_per_m"],
    }


@pytest.fixture(scope="module")
def measured(rendered_corridor: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out: dict[tuple[str, str], dict[str, float]] = {}
    sequences = {"corridor": (read_sequence(rendered_corridor), "default")}
    root = tmp_path_factory.mktemp("accuracy")
    for name, s in SCENES.items():
        path = simulate(name, root / name, seed=s["seed"], frames=s["frames"], detections_only=True)
        sequences[name] = (read_sequence(path), s["preset"])
    for scene, backend in BOUNDS:
        seq, preset = sequences[scene]
        cfg = load_config(preset, extra={"backend": {"name": backend}})
        out[(scene, backend)] = _metrics(optimize(seq, cfg, plots=False).report)
    return out


@pytest.mark.parametrize("scene, backend", list(BOUNDS), ids=[f"{s}-{b}" for s, b in BOUNDS])
def test_each_backend_stays_within_its_bounds(measured, scene, backend):
    got, bound = measured[(scene, backend)], BOUNDS[(scene, backend)]
    worse = {k: (got[k], bound[k]) for k in bound if got[k] is None or got[k] > bound[k]}
    assert not worse, f"{scene} {backend}: measured (bound) {worse}"


# --- covariances: NEES over seeds --------------------------------------------------------------

NEES_SEEDS = (1, 2, 3, 4, 5)
NEES_SCENES = {"corridor": 300, "room": 300}  # frames of detections per seed


@pytest.fixture(scope="module")
def nees(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, list[float]]]:
    out: dict[str, dict[str, list[float]]] = {}
    root = tmp_path_factory.mktemp("nees")
    for scene, frames in NEES_SCENES.items():
        out[scene] = {"tags": [], "robot": []}
        for seed in NEES_SEEDS:
            path = simulate(
                scene, root / f"{scene}{seed}", seed=seed, frames=frames, detections_only=True
            )
            gt = optimize(read_sequence(path), load_config("default"), plots=False).report[
                "groundtruth"
            ]
            assert gt["tag_nees"]["poses"] > 10 and gt["robot_nees"]["poses"] > 20
            out[scene]["tags"].append(gt["tag_nees"]["mean"])
            out[scene]["robot"].append(gt["robot_nees"]["mean"])
    return out


@pytest.mark.parametrize("scene", list(NEES_SCENES))
@pytest.mark.parametrize("what", ["tags", "robot"])
def test_covariances_are_honest_over_seeds(nees, scene, what):
    """The mean NEES over five seeds is 6 (6-dof poses) within three of its standard errors, and
    the seeds agree to a standard error under 2: one run's tags share their errors, so a single
    seed strays (measured tags: corridor 3.9-9.9, mean 7.1 +- 1.2; room 7.1 +- 0.9). The pose
    factors alone, without the corner refinement, fall outside (measured tags: corridor
    9.3 +- 1.0, room 16.8 +- 7.7)."""
    values = np.array(nees[scene][what])
    mean, se = float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values)))
    assert se < 2.0, (scene, what, values)
    assert abs(mean - 6.0) < 3.0 * max(se, 0.5), (scene, what, mean, se, values)
