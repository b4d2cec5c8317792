"""The project's exception hierarchy.

Every error a user can cause derives from :class:`TagslamError`; the CLI catches that class
alone, prints its one-line message and exits non-zero. Anything else is a bug and keeps its
traceback. Messages name the file, frame or tag concerned and, where possible, the fix.
"""

from __future__ import annotations


class TagslamError(Exception):
    """Base of every error caused by input, configuration or data."""


class ConfigError(TagslamError):
    """A configuration file or ``--set`` override is malformed (names the key's path)."""


class SequenceError(TagslamError):
    """A sequence folder or one of its files is missing or malformed (names the file)."""


class CalibrationError(SequenceError):
    """Camera intrinsics, distortion or extrinsics are unusable."""


class DetectionError(TagslamError):
    """An image cannot be read or a detection is malformed (names the frame)."""


class ObservationError(TagslamError):
    """A detection cannot be turned into a pose observation (names the frame and tag)."""


class GraphError(TagslamError):
    """The factor graph cannot be solved (names the unconstrained tag or frame)."""


class ResultError(TagslamError):
    """A result directory or file is missing or malformed."""


class ViewerError(TagslamError):
    """The rerun viewer cannot be reached (no listener at the URL, no display to open it on)."""
