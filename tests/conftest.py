"""Shared fixtures: a noise-free synthetic world built directly from records (no simulator)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

# Nothing in the tests may reach the internet or prompt: rerun's CLI asks about analytics.
os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("TAGSLAM_NO_PROGRESS", "1")
# Detection caches of recordings go under $XDG_CACHE_HOME: keep the tests' out of the user's.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="tagslam-tests-cache-")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(
            f"real data not available: {p} is absent (it lives in ../shared/data beside the repo)"
        )
    return p


@pytest.fixture(scope="session")
def rendered_corridor(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The corridor, seed 1, its first 160 frames rendered to images (the detector runs)."""
    from tagslam.sim.simulate import simulate

    return simulate("corridor", tmp_path_factory.mktemp("rc") / "corridor", seed=1, frames=160)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def run_cli(*args: object) -> int:
    """``tagslam ARGS`` in this process; returns the exit code."""
    from tagslam.cli.main import main

    return main([*map(str, args)])


def one_line_error(capsys) -> str:
    """The one ``tagslam: error:`` line the last command printed (and no traceback)."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("tagslam: error:")]
    assert len(errors) == 1, err
    assert "Traceback" not in "\n".join(err)
    return errors[0]
