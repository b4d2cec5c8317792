"""Where every benchmark's results go: a clean commit's results, stamped, digested, written whole.

Every script of ``benchmarks/`` writes its results through this module::

    run = provenance.start(__file__, argv, args.scratch)  # refuses a dirty tree, before the work
    ...                                                  # the benchmark
    provenance.write(run, "paper", data, markdown)        # paper.json and paper.md

- :func:`start` refuses (one line, exit status 2) when the git tree has changes: tracked files
  modified, added or deleted, or untracked files that git does not ignore; ``benchmarks/results/``
  does not count (the results of one script must not stop the next). ``--scratch DIR`` allows a
  run from any tree; its results then go to DIR, never to ``benchmarks/results/``.
- :func:`write` checks the tree again (a commit or an edit during the run would make the results
  no commit's: they go to ``benchmarks/data/rejected-results/`` instead, with ``clean: false``),
  adds ``provenance`` (commit, clean, machine, UTC start and end, wall time, command, the
  script, the sha256 of the figures written beside) and ``digest`` (sha256 of the canonical JSON
  of everything else: an edited figure no longer matches), and writes ``<stem>.json`` and
  ``<stem>.md`` (the script's pure ``markdown(data)``) atomically.
- :func:`cache_key` names cached inputs (simulated sequences) by what made them, the source of
  the simulator included (:data:`SIMULATOR_SOURCES`), so a changed simulator is not read from an
  old cache.

``tests/test_results.py`` checks the committed results with :func:`verify` and the scripts'
``markdown`` functions.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, NoReturn

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
# Results of a run whose tree changed while it ran: kept (hours of work), but not as results.
REJECTED_DIR = ROOT / "benchmarks" / "data" / "rejected-results"
# The paths of `git status` that do not make the tree dirty, relative to ROOT.
IGNORED_CHANGES = ("benchmarks/results/",)

# What writes a simulated sequence: the simulator and the io modules that write its files.
# what a simulated sequence's bytes depend on: the simulator, what it imports to build and render
# the world, and the writers of the sequence folder
SIMULATOR_SOURCES: tuple[Path, ...] = (
    *sorted((ROOT / "tagslam" / "sim").glob("*.py")),
    *(
        ROOT / "tagslam" / m
        for m in (
            "core/camera.py",
            "core/geometry.py",
            "core/records.py",
            "core/families.py",
            "core/resources.py",
            "detection/aruco.py",
            "io/sequence.py",
            "io/laser.py",
            "io/formats.py",
        )
    ),
)

COMMIT_RE = re.compile(r"^[0-9a-f]{40}$")


class GitError(RuntimeError):
    """git could not tell the commit or the tree's state."""


def refuse(message: str) -> NoReturn:
    """Stop the script with a one-line message on stderr and exit status 2."""
    print(f"benchmarks: {message}", file=sys.stderr)
    raise SystemExit(2)


# --- the command line ----------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--scratch DIR`` and ``--tables-only``, the same in every script."""
    parser.add_argument(
        "--scratch",
        type=Path,
        metavar="DIR",
        help="a scratch run: allowed from a tree with uncommitted changes, results written to "
        "DIR instead of benchmarks/results/",
    )
    parser.add_argument(
        "--tables-only",
        action="store_true",
        help="rewrite the .md from the .json (of benchmarks/results/ or the --scratch DIR), "
        "run nothing",
    )


def command_line(script_file: str | Path, argv: list[str] | None) -> str:
    """The command as typed from the repository root: ``python benchmarks/x.py ARGS``."""
    args = sys.argv[1:] if argv is None else argv
    return shlex.join(["python", script_path(script_file), *args])


def script_path(script_file: str | Path) -> str:
    """The script's path relative to the repository root, e.g. ``benchmarks/run.py``."""
    p = Path(script_file).resolve()
    return p.relative_to(ROOT).as_posix() if p.is_relative_to(ROOT) else str(p)


# --- git -----------------------------------------------------------------------------------------


def _git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise GitError(f"git {' '.join(args)} failed in {ROOT} ({exc})") from exc


def head_commit() -> str:
    """The full sha of HEAD."""
    return _git("rev-parse", "HEAD").strip()


def tree_changes() -> list[str]:
    """The paths that make the tree dirty (``git status``: tracked changes, untracked files
    git does not ignore), without those under :data:`IGNORED_CHANGES`."""
    out = _git("status", "--porcelain", "-z", "--untracked-files=all")
    entries = out.split("\0")
    paths: list[str] = []
    i = 0
    while i < len(entries):
        entry = entries[i]
        i += 1
        if not entry:
            continue
        status, path = entry[:2], entry[3:]
        if status[0] in "RC":  # a rename or copy: its source path follows
            i += 1
        if not path.startswith(IGNORED_CHANGES):
            paths.append(path)
    return paths


# --- the machine ---------------------------------------------------------------------------------


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else what ``platform`` knows)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """CPU model, cores, OS, Python and the versions of the libraries the numbers depend on."""
    try:
        import cv2

        opencv: str | None = cv2.__version__
    except ImportError:
        opencv = None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": _version("numpy"),
        "gtsam": _version("gtsam"),
        "opencv": opencv,
    }


def machine_text(m: dict[str, Any]) -> str:
    """One line for a table's header: ``CPU, N cores, OS, Python X.Y.Z``."""
    return f"{m['cpu']}, {m['cores']} cores, {m['os']}, Python {m['python']}"


# --- a run ---------------------------------------------------------------------------------------


@dataclass
class Run:
    """One benchmark run, from :func:`start` to :func:`write`."""

    script: str  # relative to the repository root
    command: str
    scratch: Path | None
    commit: str | None  # None: not a git checkout (a scratch run only)
    changes: list[str]  # what made the tree dirty at the start (a scratch run only)
    started: datetime
    t0: float = field(default_factory=time.perf_counter)

    @property
    def results_dir(self) -> Path:
        """Where the results go: ``benchmarks/results/`` or the scratch folder."""
        return self.scratch if self.scratch is not None else RESULTS_DIR


def start(script_file: str | Path, argv: list[str] | None, scratch: Path | None) -> Run:
    """Begin a run of ``script_file``: refuse a dirty tree unless ``scratch`` is given."""
    if scratch is not None and scratch.resolve() == RESULTS_DIR.resolve():
        refuse("--scratch must name another folder than benchmarks/results/")
    try:
        commit, changes = head_commit(), tree_changes()
    except GitError as exc:
        if scratch is None:
            refuse(f"{exc}: results need a commit; pass --scratch DIR for a scratch run")
        commit, changes = None, ["(not a git checkout)"]
    if changes and scratch is None:
        refuse(
            f"the tree has uncommitted changes ({len(changes)}: {', '.join(changes[:3])}"
            f"{', ...' if len(changes) > 3 else ''}): commit them first, or pass "
            "--scratch DIR for a scratch run"
        )
    return Run(
        script=script_path(script_file),
        command=command_line(script_file, argv),
        scratch=scratch,
        commit=commit,
        changes=changes,
        started=datetime.now(UTC),
    )


def _utc(t: datetime) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%SZ")


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def digest(data: dict[str, Any]) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces) of ``data`` without ``digest``."""
    body = {k: v for k, v in data.items() if k != "digest"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def _json_default(o: Any) -> Any:
    """numpy scalars and arrays as their Python values, paths as strings, anything else as its
    str (a result must not be lost to an odd value at the end of a long run)."""
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def normalised(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` as it reads back from its JSON file (tuples as lists, keys as strings, ...)."""
    return json.loads(json.dumps(data, default=_json_default))


def stamp(
    run: Run,
    data: dict[str, Any],
    changes: list[str],
    commit_at_end: str | None,
    artifacts: Iterable[Path] = (),
) -> dict[str, Any]:
    """``data`` with its ``provenance`` and ``digest``, as its JSON file will read back.

    ``changes`` are the paths that made the tree dirty at the start or the end of the run,
    ``commit_at_end`` the commit at the end; the results are clean when there are none and the
    commit is the start's."""
    finished = datetime.now(UTC)
    clean = run.commit is not None and not changes and commit_at_end == run.commit
    prov: dict[str, Any] = {
        "script": run.script,
        "command": run.command,
        "commit": run.commit,
        "clean": clean,
        "scratch": run.scratch is not None,
        "machine": machine(),
        "started": _utc(run.started),
        "finished": _utc(finished),
        "wall_s": time.perf_counter() - run.t0,
        "artifacts": {p.name: sha256_file(p) for p in artifacts},
    }
    if changes:
        prov["changes"] = changes[:50]
    if commit_at_end != run.commit:
        prov["commit_at_end"] = commit_at_end
    body = {k: v for k, v in data.items() if k not in ("provenance", "digest")}
    out = normalised({**body, "provenance": prov})
    out["digest"] = digest(out)
    return out


def _state_at_end(run: Run) -> tuple[list[str], str | None]:
    """The tree's changes (start and end together) and the commit at the end of ``run``."""
    try:
        return sorted(set(run.changes) | set(tree_changes())), head_commit()
    except GitError as exc:
        return [*run.changes, f"({exc})"], None


def write(
    run: Run,
    stem: str,
    data: dict[str, Any],
    markdown: Callable[[dict[str, Any]], str],
    artifacts: Iterable[Path] = (),
) -> tuple[Path, str]:
    """Stamp ``data`` and write ``<stem>.json`` and ``<stem>.md`` (= ``markdown(data)``) into
    the run's results folder; returns the JSON's path and the Markdown.

    A run that started clean but whose tree changed since is written to :data:`REJECTED_DIR`
    and refused (exit status 2)."""
    artifacts = list(artifacts)
    changes, commit_at_end = _state_at_end(run)
    stamped = stamp(run, data, changes, commit_at_end, artifacts)
    clean = stamped["provenance"]["clean"]
    out_dir = run.results_dir if clean or run.scratch is not None else REJECTED_DIR
    md = markdown(stamped)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = out_dir / f"{stem}.json"
    atomic_write_text(out_dir / f"{stem}.md", md)
    atomic_write_text(json_path, json.dumps(stamped, indent=2) + "\n")
    if out_dir == REJECTED_DIR:
        for a in artifacts:  # the figures go with their results
            os.replace(a, REJECTED_DIR / a.name)
        refuse(
            f"the tree changed during the run (a commit or an edit): the results are not "
            f"{str(run.commit)[:10]}'s and were written to {json_path} instead"
            + (" (git checkout benchmarks/results restores the figures)" if artifacts else "")
        )
    return json_path, md


def rewrite_markdown(
    results_dir: Path, stem: str, markdown: Callable[[dict[str, Any]], str]
) -> Path:
    """``<stem>.md`` again from ``<stem>.json`` (whose digest must match); returns its path."""
    json_path = results_dir / f"{stem}.json"
    data = json.loads(json_path.read_text(encoding="utf-8"))
    problems = [p for p in verify(data, require=False) if "digest" in p]
    if problems:
        refuse(f"{json_path}: {'; '.join(problems)}")
    md_path = json_path.with_suffix(".md")
    atomic_write_text(md_path, markdown(data))
    return md_path


def tables_only(scratch: Path | None, stem: str, markdown: Callable[[dict[str, Any]], str]) -> int:
    """``--tables-only``: rewrite the results' Markdown from their JSON; the exit status."""
    md_path = rewrite_markdown(scratch or RESULTS_DIR, stem, markdown)
    print(f"wrote {md_path}")
    return 0


def verify(data: dict[str, Any], require: bool = True) -> list[str]:
    """What is wrong with a results file's provenance and digest (empty: nothing).

    ``require=False`` accepts a file without provenance (written before it existed)."""
    prov = data.get("provenance")
    if prov is None:
        return ["no provenance"] if require else []
    problems = []
    if prov.get("clean") is not True:
        problems.append("provenance.clean is not true (a scratch run or a changed tree)")
    if not COMMIT_RE.match(str(prov.get("commit", ""))):
        problems.append(f"provenance.commit {prov.get('commit')!r} is not a full sha")
    if data.get("digest") != digest(data):
        problems.append("its digest does not match its content (edited after the run?)")
    return problems


# --- files ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; moved onto ``path`` when the block ends
    without an exception (readers never see half a file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# --- cache keys ----------------------------------------------------------------------------------


def cache_key(*values: Any, sources: Iterable[Path] = SIMULATOR_SOURCES, length: int = 8) -> str:
    """A short hex name for a cached input made from ``values`` (JSON-able: scenario text, seed,
    overrides, ...) by the code in ``sources`` (files; their paths and bytes are hashed)."""
    h = hashlib.sha256()
    h.update(json.dumps(values, sort_keys=True, default=str).encode("utf-8"))
    for src in sources:
        h.update(b"\0" + script_path(src).encode("utf-8") + b"\0")
        h.update(src.read_bytes())
    return h.hexdigest()[:length]


def scenario_text(scenario: str) -> str:
    """The scenario file's text (``datasets/<name>.yaml``), or the name when it is none."""
    path = ROOT / "datasets" / f"{scenario}.yaml"
    return path.read_text(encoding="utf-8") if path.is_file() else scenario


# --- in the tables -------------------------------------------------------------------------------


def machine_line(data: dict[str, Any], legacy: str | None = None) -> str:
    """The machine for a table's header: from the provenance, else (results written before
    provenance existed) the script's own ``legacy`` field."""
    prov = data.get("provenance")
    if prov:
        return machine_text(prov["machine"])
    return legacy if legacy is not None else "unknown machine"


def commit_line(data: dict[str, Any], legacy: str | None = None) -> str:
    """The short commit for a table's header (the provenance's, else ``legacy``)."""
    prov = data.get("provenance")
    if prov:
        return str(prov["commit"])[:10]
    return legacy if legacy is not None else "unknown"


def note(data: dict[str, Any]) -> str:
    """One line naming the commit, machine and date of the results, for under a table; how the
    results came when they predate provenance."""
    prov = data.get("provenance")
    if not prov:
        return "no commit recorded (the results predate provenance: rerun the benchmark)"
    m = prov["machine"]
    return (
        f"measured at commit `{str(prov['commit'])[:10]}` on {m['cpu']}, {m['cores']} cores, "
        f"{prov['finished'][:10]}"
    )


def markdown_footer(data: dict[str, Any]) -> str:
    """The provenance paragraph at the end of a script's Markdown ("" before provenance)."""
    prov = data.get("provenance")
    if not prov:
        return ""
    m = prov["machine"]
    libs = ", ".join(f"{k} {m[k]}" for k in ("numpy", "gtsam", "opencv") if m.get(k))
    return (
        f"\nProvenance: commit `{prov['commit']}`{'' if prov['clean'] else ' (not clean)'}; "
        f"{machine_text(m)}; {libs}; {prov['started']} to {prov['finished']} "
        f"({prov['wall_s'] / 60:.1f} min); `{prov['command']}`.\n"
    )
