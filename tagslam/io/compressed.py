"""Compressed recordings (``*.bag.bz2``), read through a decompressed copy in the user's cache.

tagslam never writes beside a user's recording: the copy goes to
``$XDG_CACHE_HOME/tagslam/decompressed/`` (``~/.cache``), keyed by the compressed file's path,
size and modification time, and is written under a temporary name and renamed into place, so an
interrupted decompression leaves nothing that looks finished (``tests/test_tagslam_data.py``).
"""

from __future__ import annotations

import bz2
import hashlib
import logging
import os
import shutil
import uuid
from pathlib import Path

from tagslam.core.errors import SequenceError

log = logging.getLogger(__name__)

COMPRESSED_SUFFIXES = (".bz2",)
_CHUNK = 1 << 20
# decompressed copy -> the file the user gave, for error messages (:func:`as_given`)
_GIVEN: dict[str, str] = {}


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tagslam" / "decompressed"


def is_compressed(path: Path) -> bool:
    return Path(path).suffix in COMPRESSED_SUFFIXES


def decompressed(path: Path) -> Path:
    """``path`` itself, or for a ``.bz2`` file its decompressed copy in the cache (made once)."""
    path = Path(path)
    if not is_compressed(path):
        return path
    try:
        st = path.stat()
    except OSError as exc:
        raise SequenceError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    key = hashlib.sha1(f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()
    out = cache_root() / key[:16] / path.with_suffix("").name
    _GIVEN[str(out)] = str(path)
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    part = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.part")
    log.info("%s: decompressing into %s", path, out)
    try:
        with bz2.open(path, "rb") as src, part.open("wb") as dst:
            shutil.copyfileobj(src, dst, _CHUNK)
        os.replace(part, out)
    except (OSError, EOFError, ValueError) as exc:
        part.unlink(missing_ok=True)
        raise SequenceError(f"{path}: not a readable bz2 file ({exc})") from None
    return out


def as_given(message: str) -> str:
    """``message`` with each decompressed copy's path replaced by the file the user gave: an
    error names the ``.bz2`` file, not a copy in the cache (the CLI's error gate;
    ``tests/test_tagslam_setup_errors.py``)."""
    for copy, given in _GIVEN.items():
        message = message.replace(copy, given)
    return message
