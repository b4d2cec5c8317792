"""File formats other tools read: TUM trajectories, tags.yaml maps, CSV tables, YAML/JSON.

* TUM: one pose a line, ``stamp x y z qx qy qz qw`` (evo, the TUM RGB-D tools). Lines starting
  with ``#`` are comments.
* ``tags.yaml`` (schema ``tagslam-tags/1``)::

      format: tagslam-tags/1
      frame: world
      tags:
        - id: 3
          family: tag36h11
          size: 0.16                      # m, edge of the black square
          position: [x, y, z]             # m, T_world_tag translation
          orientation: [qx, qy, qz, qw]   # T_world_tag rotation
          covariance: [[...6...], ...]    # 6x6, GTSAM [rot; trans], tag frame; or null
          observations: 42

Writers go through :func:`atomic_write_text` so that nothing is ever left half-written.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tagslam.core.errors import ResultError, SequenceError
from tagslam.core.geometry import T_from_pos_quat, T_to_pos_quat
from tagslam.core.records import TagEstimate

TAGS_FORMAT = "tagslam-tags/1"


def check_output_dir(
    out: Path, marker: str = "report.json", what: str = "a tagslam result"
) -> None:
    """Refuse a folder that holds something other than ``what`` (recognised by ``marker``), or
    that cannot be written; before any work, so that a bad ``--out`` costs nothing."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ResultError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file():
        raise ResultError(f"{out}: not empty and not {what}; choose another --out")
    probe_writable(out, lambda why: ResultError(f"{out}: cannot write here ({why})"))


def probe_writable(path: Path, error: Callable[[str], Exception]) -> None:
    """Create a file where ``path`` will go (in its parent, or in the nearest folder above it that
    exists: nothing is created that the run would leave behind if it failed), then remove it;
    ``error(why)`` if that fails. Tried, rather than trusting os.access (root passes it
    everywhere, /proc included)."""
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        if not folder.is_dir():
            raise NotADirectoryError(20, "Not a directory")
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise error(str(exc.strerror or exc)) from None


@contextmanager
def staging_folder(out: Path) -> Iterator[Path]:
    """A fresh folder next to ``out`` to write into; its files are moved into ``out`` only when
    the block finishes without an error, so an interrupted write leaves ``out`` as it was. A
    folder written into the stage replaces the one of that name in ``out`` as a whole."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
        out.mkdir(parents=True, exist_ok=True)
        for p in sorted(stage.iterdir()):
            old = out / p.name
            if p.is_dir() and old.is_dir():  # os.replace cannot replace a folder with files
                old = old.rename(stage / f".old.{p.name}")
                os.replace(p, out / p.name)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(p, out / p.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (all or nothing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_yaml(path: Path, data: Any) -> None:
    atomic_write_text(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def read_yaml(path: Path, error: type[Exception] = SequenceError) -> Any:
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8") as f:
            return yaml.safe_load(f)
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise error(f"{path}:{where}: malformed YAML ({problem})") from None


def read_format_yaml(
    path: Path, fmt: str, error: type[Exception] = SequenceError
) -> dict[str, Any]:
    """A YAML file that must be a mapping of format ``fmt`` (its ``format`` key, if it has one)."""
    data = read_yaml(path, error)
    if not isinstance(data, dict):
        raise error(f"{path}: expected a mapping ({fmt})")
    found = data.get("format", fmt)
    if found != fmt:
        raise error(f"{path}: format '{found}' is not {fmt}")
    return data


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(
        path, json.dumps(data, indent=2, allow_nan=False, default=_json_default) + "\n"
    )


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN: missing or non-finite numbers are written as null."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# --- TUM trajectories -------------------------------------------------------------------------


def format_tum(stamps: Iterable[float], poses: Iterable[np.ndarray]) -> str:
    lines = ["# timestamp x y z qx qy qz qw"]
    for t, T in zip(stamps, poses):
        p, q = T_to_pos_quat(T)
        lines.append(
            f"{t:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
        )
    return "\n".join(lines) + "\n"


def write_tum(path: Path, stamps: Iterable[float], poses: Iterable[np.ndarray]) -> None:
    atomic_write_text(path, format_tum(stamps, poses))


def read_tum(path: Path, error: type[Exception] = SequenceError) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps N, T Nx4x4)`` from a TUM file; a malformed row is an error naming its line."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    try:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, start=1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                stamp, T = _tum_row(s, path, lineno, error)
                stamps.append(stamp)
                poses.append(T)
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


def _tum_row(s: str, path: Path, lineno: int, error: type[Exception]) -> tuple[float, np.ndarray]:
    """(stamp, T 4x4) of the TUM row ``s``, line ``lineno`` of ``path``."""
    parts = s.replace(",", " ").split()
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        raise error(f"{path}:{lineno}: not a number in TUM row '{s[:60]}'") from None
    if len(vals) != 8:
        raise error(
            f"{path}:{lineno}: TUM row needs 8 values (t x y z qx qy qz qw), got {len(vals)}"
        )
    if not all(math.isfinite(v) for v in vals):
        raise error(f"{path}:{lineno}: TUM row has NaN or infinite values")
    try:
        T = T_from_pos_quat(np.array(vals[1:4]), np.array(vals[4:8]))
    except ValueError as exc:
        raise error(f"{path}:{lineno}: {exc}") from None
    return vals[0], T


# --- tags.yaml ----------------------------------------------------------------------------------


def tags_to_yaml_dict(tags: Iterable[TagEstimate], frame: str = "world") -> dict[str, Any]:
    out = []
    for tag in sorted(tags, key=lambda t: t.tag_id):
        p, q = T_to_pos_quat(tag.T_world_tag)
        out.append(
            {
                "id": int(tag.tag_id),
                "family": tag.family,
                "size": float(tag.size),
                "position": [round(float(x), 9) for x in p],
                "orientation": [round(float(x), 9) for x in q],
                "covariance": None
                if tag.covariance is None
                else [[float(f"{v:.6e}") for v in row] for row in np.asarray(tag.covariance)],
                "observations": int(tag.observations),
            }
        )
    return {"format": TAGS_FORMAT, "frame": frame, "tags": out}


def write_tags_yaml(path: Path, tags: Iterable[TagEstimate], frame: str = "world") -> None:
    write_yaml(path, tags_to_yaml_dict(tags, frame))


def read_tags_yaml(path: Path, error: type[Exception] = ResultError) -> dict[int, TagEstimate]:
    """Tags of a ``tags.yaml``; a malformed entry is an error naming the file and the tag."""
    data = read_yaml(path, error)
    if not isinstance(data, dict) or not isinstance(data.get("tags"), list):
        raise error(f"{path}: expected a mapping with a 'tags' list ({TAGS_FORMAT})")
    tags: dict[int, TagEstimate] = {}
    for i, entry in enumerate(data["tags"]):
        where = f"{path}: tag entry {i}"
        if not isinstance(entry, dict) or "id" not in entry:
            raise error(f"{where}: needs at least id, position and orientation")
        where = f"{path}: tag {entry['id']}"
        try:
            tag_id = int(entry["id"])
            p = np.array(entry["position"], dtype=np.float64)
            q = np.array(entry["orientation"], dtype=np.float64)
            if p.shape != (3,) or q.shape != (4,):
                raise ValueError("position needs 3 numbers and orientation 4 (qx, qy, qz, qw)")
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
                raise ValueError("position or orientation is not finite")
            T = T_from_pos_quat(p, q)
            cov = entry.get("covariance")
            cov = None if cov is None else np.array(cov, dtype=np.float64).reshape(6, 6)
            size = float(entry.get("size", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise error(f"{where}: malformed entry ({exc})") from None
        if tag_id in tags:
            raise error(f"{where}: listed twice")
        tags[tag_id] = TagEstimate(
            tag_id=tag_id,
            family=str(entry.get("family", "")),
            size=size,
            T_world_tag=T,
            covariance=cov,
            observations=int(entry.get("observations", 0)),
        )
    return tags


# --- CSV tables ---------------------------------------------------------------------------------


def write_csv(path: Path, header: list[str], rows: Iterable[Iterable[Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow(row)
    atomic_write_text(path, buf.getvalue())


def read_csv(
    path: Path, required: list[str], error: type[Exception] = SequenceError
) -> list[dict[str, str]]:
    """Rows of a CSV with a header; missing required columns are an error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    try:
        with open(path, encoding="utf-8", newline="") as f:
            reader = csv.DictReader(f)
            header = reader.fieldnames or []
            missing = [c for c in required if c not in header]
            if missing:
                raise error(
                    f"{path}: missing column(s) {', '.join(missing)} (header is {','.join(header)})"
                )
            return list(reader)
    except UnicodeDecodeError:
        raise error(f"{path}: not UTF-8 text") from None


def parse_float(
    value: str | None, path: Path, lineno: int, column: str, error: type[Exception] = SequenceError
) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise error(f"{path}:{lineno}: column '{column}' is not a number: {value!r}") from None
    if not math.isfinite(v):
        raise error(f"{path}:{lineno}: column '{column}' is NaN or infinite")
    return v
