"""``benchmarks/tagslam_objective.py``: tagslam's objective at its own solution and at TagSLAM's.

On test_1 (one camera, 269 frames, a few seconds) tagslam's corner refinement ends at the
minimum of its objective to 1e-7 of its value: no higher than TagSLAM's solution there, and the
refinement re-solved from TagSLAM's ends at the same value (measured: 404.6871312 / 404.6871288 /
404.6871288; test_2's figures in docs/real-data.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))  # the scripts import their siblings
import figures  # noqa: E402 - benchmarks/ is not a package: its folder goes on the path first

objective = figures.load_script("benchmarks/tagslam_objective.py")
TEST_1 = BENCH.parent / ".." / "shared" / "data" / "tagslam_test" / "test_1"
RELATIVE = 1e-7  # the refinement stops at a relative decrease of 1e-5 (corners_relative_tolerance)


@pytest.mark.skipif(not TEST_1.is_dir(), reason="the shared TagSLAM data is absent")
def test_tagslam_ends_at_the_minimum_of_its_objective_on_test_1() -> None:
    run = objective.final_solve(TEST_1, [])
    theirs, missing = objective.reference_values(TEST_1, run)
    assert not missing  # TagSLAM places every frame and tag tagslam does
    ours = objective.terms(run, run.solution, set())
    ref = objective.terms(run, theirs, missing)
    again = objective.terms(run, objective.resolved(run, theirs), set())
    assert ours["total"] <= ref["total"] * (1 + RELATIVE)
    assert abs(again["total"] - ours["total"]) <= RELATIVE * ours["total"]
    assert abs(ours["rigid_rms_px"] - ref["rigid_rms_px"]) < 1e-4
