"""The committed benchmark results, their tables and every figure quoted from them agree.

No benchmark runs here: these read ``benchmarks/results/*.json`` and check that

- each results file has its provenance (a clean tree, a full commit sha) and a digest that
  matches its content (a figure changed by hand in the JSON fails);
- its ``.md`` is what its script's ``markdown()`` makes of the JSON (a table edited by hand fails);
- the generated blocks of ``README.md`` and ``docs/*.md`` are what ``benchmarks/figures.py``
  makes of the results (a README figure edited by hand, or results changed without it, fail);
- ``README.md`` outside those blocks quotes no measured figure.

The rest checks the checks: on made-up results, an edit is caught, a dirty tree refused.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
RESULTS = BENCH / "results"

sys.path.insert(0, str(BENCH))  # the scripts import their siblings (provenance, run)
import figures  # noqa: E402 - benchmarks/ is not a package: its folder goes on the path first
import provenance  # noqa: E402
from tagslam.eval.metrics import resampled_interval  # noqa: E402

RESULT_FILES = sorted(RESULTS.glob("*.json"))
PREDATES = "results predate provenance: rerun the benchmarks"

# Results written before provenance existed whose .md has a paragraph added by hand after the
# run (not in the JSON): the tables before it must still be the JSON's. A rerun drops it; a
# results file with provenance gets no such allowance.
LEGACY_TRAILING_NOTES = {"reprojection": "Notes. "}

# A number with a unit of measurement: what a measured figure looks like in prose.
MEASURED_RE = re.compile(
    r"(?<![\w.])\d+(?:[.,]\d+)*\s?(?:cm/m|cm|mm|px|ms|%|frames/s|fps)(?![\w/])"
)
# Figures that may stand in the README's prose, each with the reason.
README_ALLOWED = {
    "20.3 cm/m": "the paper's published figure for its tag chain (a citation, not our measurement)",
    "26.5 cm/m": "the paper's published figure for AMCL (a citation, not our measurement)",
}


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text(encoding="utf-8"))


def _diff(want: str, got: str, n: int = 30) -> str:
    lines = difflib.unified_diff(
        want.splitlines(keepends=True), got.splitlines(keepends=True), "committed", "generated"
    )
    return "".join(list(lines)[:n])


def outside_generated_blocks(text: str) -> str:
    """``text`` with every generated block (markers included) taken out."""
    return figures.BLOCK_RE.sub("", text)


def measured_figures(text: str) -> list[str]:
    """Every measured-looking figure of ``text`` that :data:`README_ALLOWED` does not list."""
    found = [re.sub(r"\s+", " ", m.group(0)) for m in MEASURED_RE.finditer(text)]
    return [f for f in found if f not in README_ALLOWED]


# --- the committed results ---------------------------------------------------------------------


def test_there_are_results() -> None:
    assert {p.stem for p in RESULT_FILES} >= set(figures.RESULTS_STEMS)


@pytest.mark.parametrize("path", RESULT_FILES, ids=lambda p: p.stem)
def test_results_come_from_a_clean_commit_and_match_their_digest(path: Path) -> None:
    data = _load(path)
    if "provenance" not in data:
        pytest.skip(PREDATES)
    assert provenance.verify(data) == []
    for name, sha in data["provenance"]["artifacts"].items():
        figure = path.parent / name
        assert figure.is_file(), f"{figure} (named in {path.name}'s provenance) is missing"
        assert hashlib.sha256(figure.read_bytes()).hexdigest() == sha, (
            f"{figure} is not the figure {path.name} was written with"
        )


@pytest.mark.parametrize("path", RESULT_FILES, ids=lambda p: p.stem)
def test_each_table_is_its_scripts_markdown_of_its_results(path: Path) -> None:
    data = _load(path)
    script = figures.load_script(figures.script_for(path.stem, data))
    got = script.markdown(data)
    md = path.with_suffix(".md").read_text(encoding="utf-8")
    notes = LEGACY_TRAILING_NOTES.get(path.stem)
    if notes is not None and "provenance" not in data and md != got:
        assert md.startswith(got), _diff(md[: len(got)], got)
        assert md[len(got) :].startswith(notes), _diff(md, got)
        return
    assert md == got, f"{path.with_suffix('.md').name} is not markdown({path.name}):\n" + _diff(
        md, got
    )


def test_the_generated_blocks_are_the_results() -> None:
    assert figures.check() == [], "run python benchmarks/figures.py"


def test_every_block_has_a_generator_and_every_generator_a_block() -> None:
    names = [
        m.group("name")
        for doc in figures.documents()
        for m in figures.BLOCK_RE.finditer(doc.read_text(encoding="utf-8"))
    ]
    assert sorted(names) == sorted(figures.GENERATORS)


def test_the_readme_quotes_no_measured_figure_outside_its_generated_blocks() -> None:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    assert measured_figures(outside_generated_blocks(text)) == []


# --- the checks catch what they are for --------------------------------------------------------


def _made_up_results() -> dict[str, Any]:
    data: dict[str, Any] = {
        "rows": [{"scenario": "corridor", "tag_map_rmse_m": 0.0021}],
        "provenance": {"clean": True, "commit": "0123456789abcdef" * 2 + "01234567"},
    }
    data["digest"] = provenance.digest(data)
    return data


def test_a_figure_changed_in_the_json_breaks_its_digest() -> None:
    data = _made_up_results()
    assert provenance.verify(data) == []
    data["rows"][0]["tag_map_rmse_m"] = 0.0022
    assert any("digest" in p for p in provenance.verify(data))


def test_results_of_a_scratch_run_or_without_a_commit_fail() -> None:
    data = _made_up_results()
    data["provenance"] = {**data["provenance"], "clean": False, "commit": "abc1234"}
    data["digest"] = provenance.digest(data)
    problems = provenance.verify(data)
    assert any("clean" in p for p in problems) and any("sha" in p for p in problems)


def test_a_readme_figure_edited_by_hand_is_named() -> None:
    readme = REPO / "README.md"
    text = readme.read_text(encoding="utf-8")
    block = next(m for m in figures.BLOCK_RE.finditer(text) if "|" in m.group("body"))
    body = block.group("body")
    cell = re.search(r"\| (\d+)\.(\d\d) \|", body)
    assert cell is not None
    edited_body = body.replace(cell.group(0), f"| {int(cell.group(1)) + 1}.{cell.group(2)} |", 1)
    edited = text[: block.start("body")] + edited_body + text[block.end("body") :]
    _, changed = figures.render(edited, figures.Results())
    assert changed == [block.group("name")]


def test_a_block_without_an_end_or_generator_is_an_error() -> None:
    with pytest.raises(figures.BlockError, match="no end marker"):
        figures.render("<!-- generated:key-results-real -->\n| x |\n", figures.Results())
    with pytest.raises(figures.BlockError, match="unknown block"):
        figures.render("<!-- generated:nope -->\n<!-- /generated:nope -->\n", figures.Results())


def test_the_readme_check_sees_a_measured_figure_and_allows_the_papers() -> None:
    assert measured_figures("isam2 drifts 0.38 cm/m, at 245 frames/s and 5 % more") == [
        "0.38 cm/m",
        "245 frames/s",
        "5 %",
    ]
    assert measured_figures("the paper's 20.3 cm/m; Python 3.11; test_22; 640x480") == []


def test_a_dirty_tree_is_refused_unless_scratch(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(provenance, "tree_changes", lambda: ["tagslam/core/geometry.py"])
    monkeypatch.setattr(provenance, "head_commit", lambda: "f" * 40)
    with pytest.raises(SystemExit) as exc:
        provenance.start(BENCH / "nees.py", [], None)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "uncommitted changes" in err[0] and "--scratch" in err[0]
    with pytest.raises(SystemExit):
        provenance.start(BENCH / "nees.py", [], RESULTS)  # scratch is never results/
    run = provenance.start(BENCH / "nees.py", ["--seeds", "1"], tmp_path)
    assert run.results_dir == tmp_path
    path, _ = provenance.write(run, "x", {"rows": []}, lambda d: "# x\n")
    data = _load(path)
    assert data["provenance"]["clean"] is False
    assert data["provenance"]["command"] == "python benchmarks/nees.py --seeds 1"
    assert data["digest"] == provenance.digest(data)


def test_written_results_verify_and_their_table_is_markdown_of_the_file(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(provenance, "tree_changes", lambda: [])
    monkeypatch.setattr(provenance, "head_commit", lambda: "e" * 40)
    monkeypatch.setattr(provenance, "RESULTS_DIR", tmp_path)
    nees = figures.load_script("benchmarks/nees.py")
    data = _load(RESULTS / "nees.json")
    run = provenance.start(BENCH / "nees.py", [], None)
    path, md = provenance.write(run, "nees", data, nees.markdown)
    written = _load(path)
    assert path.parent == tmp_path and provenance.verify(written) == []
    assert md == nees.markdown(written) == path.with_suffix(".md").read_text(encoding="utf-8")
    assert "Provenance: commit `" + "e" * 40 in md
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))


def test_a_cache_key_changes_with_the_source(tmp_path: Path) -> None:
    src = tmp_path / "sim.py"
    src.write_text("A = 1\n")
    key = provenance.cache_key("corridor", 1, sources=[src])
    assert key == provenance.cache_key("corridor", 1, sources=[src])
    assert key != provenance.cache_key("corridor", 2, sources=[src])
    src.write_text("A = 2\n")
    assert key != provenance.cache_key("corridor", 1, sources=[src])
    sources = {p.relative_to(REPO).as_posix() for p in provenance.SIMULATOR_SOURCES}
    assert {"tagslam/sim/simulate.py", "tagslam/io/sequence.py", "tagslam/io/laser.py"} <= sources


def test_results_of_a_tree_changed_during_the_run_are_kept_apart(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(provenance, "RESULTS_DIR", tmp_path / "results")
    monkeypatch.setattr(provenance, "REJECTED_DIR", tmp_path / "rejected")
    monkeypatch.setattr(provenance, "head_commit", lambda: "d" * 40)
    monkeypatch.setattr(provenance, "tree_changes", lambda: [])
    run = provenance.start(BENCH / "nees.py", [], None)
    monkeypatch.setattr(provenance, "tree_changes", lambda: ["tagslam/sim/world.py"])
    with pytest.raises(SystemExit) as exc:
        provenance.write(run, "nees", {"rows": []}, lambda d: "# x\n")
    assert exc.value.code == 2
    assert not (tmp_path / "results").exists()
    data = _load(tmp_path / "rejected" / "nees.json")
    assert data["provenance"]["clean"] is False
    assert data["provenance"]["changes"] == ["tagslam/sim/world.py"]


def test_compare_puts_two_results_side_by_side() -> None:
    compare = figures.load_script("benchmarks/compare.py")
    std = _load(RESULTS / "standard.json")
    text = compare.standard(std, std, 0.05)
    assert "Runs worse by more than 5 % and 0.01 (the unit shown): 0." in text
    worse = json.loads(json.dumps(std))
    row = next(r for r in worse["rows"] if r.get("block") == "accuracy")
    row["tag_map_rmse_m"] *= 2
    assert "tag map (cm)" in compare.standard(std, worse, 0.05).split("Runs worse")[1]
    suite = _load(RESULTS / "tagslam_suite.json")
    assert "| test_1 |" in compare.tagslam_suite(suite, suite, 0.05)


def test_the_resampled_interval_holds_zero_for_equal_fits_and_not_for_a_clear_gap() -> None:
    rng = np.random.default_rng(1)
    ss = list(rng.uniform(0.5, 2.0, 40))
    assert resampled_interval(ss, ss) == (0.0, 0.0)
    lo, hi = resampled_interval([s * 1.5 for s in ss], ss)  # type: ignore[misc]
    assert 0.0 < lo < hi
    assert resampled_interval(ss, ss[:-1]) is None
    # in px of the corner distances' RMS: every corner 2 px off against every corner 1 px off
    assert resampled_interval([16.0] * 10, [4.0] * 10) == pytest.approx((1.0, 1.0))
