"""The ETH AprilTags detector (Kalibr's) as a detection engine (``detector.engine: eth``).

``apriltags2-ethz`` packages the C++ detector Kalibr calibrates with (Kaess's AprilTags with
ETH's changes): tag36h11 with a 2-bit black border, the tags of a Kalibr AprilGrid, and only
those (its binding offers no other family or border). It is imported when a detector is made.

Its corners run counter-clockwise in the image from the top-right one, on the pixel-centre grid:
the ``eth`` order of :mod:`tagslam.core.corner_orders`, checked against a rendered AprilGrid's
exact corners in ``tests/test_corner_orders.py``.

``quad_decimate`` > 1 detects on an image that many times smaller and maps the corners back,
for the edge refinement (required then) to fit on the full image: on the shared 3072x4080 phone
photos decimating by 2 finds the same tags in ~4x less time with corners within 0.02 px.
``quad_decimate: 0`` (the ``aprilgrid`` preset's) decimates by image size,
:func:`search_decimation`, when the corners are edge-refined (else not at all).
The binding holds the GIL while it runs: one worker thread detects (more only contend).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import Any

import cv2
import numpy as np

from tagslam.core.config import DetectorConfig
from tagslam.core.corner_orders import to_opencv
from tagslam.core.errors import ConfigError

ORDER = "eth"  # tagslam.core.corner_orders' name of this detector's corner order
PACKAGE = "apriltags2-ethz"


def _module() -> Any:
    try:
        import apriltags_eth
    except ImportError:
        raise ConfigError(
            f"detector.engine: eth needs the {PACKAGE} package: install it with pip install "
            f"{PACKAGE}, or set detector.engine: opencv"
        ) from None
    return apriltags_eth


def available() -> bool:
    """Whether the package is installed (``engine: auto`` falls back to OpenCV without it)."""
    return library_version() != "absent"


def library_version() -> str:
    """apriltags2-ethz's version (part of the detection cache key), or "absent"."""
    try:
        return version(PACKAGE)
    except PackageNotFoundError:
        return "absent"


# The fewest pixels (2 MP: a 1920x1080 frame) the decimated image of quad_decimate 0 keeps.
SEARCH_MIN_PIXELS = 2.0e6


def search_decimation(width: int, height: int) -> int:
    """``quad_decimate: 0``'s factor for a ``width`` x ``height`` image: the largest whole one
    that leaves the searched image at least :data:`SEARCH_MIN_PIXELS` (1: every image up to
    1920x1080; 2 from 8 MP, e.g. 3840x2160, 3072x4080; 3 from 18 MP).

    The detector's time grows with the pixels (measured one thread: 49 ms at 640x480, 93 ms at
    960x720, 2.4 s at 3072x4080) and a target's tags grow with the image: searched at 2 MP or
    more, the 12.5 MP phone photos keep every tag (3.1 MP, ~4x faster), where the 752x480 and
    1024x1024 views searched at half size (0.09-0.26 MP) lose 1-10 of their 36
    (docs/configuration.md;
    ``tests/test_detect_engines.py::test_quad_decimate_0_decimates_by_image_size``)."""
    return max(1, int(np.sqrt(width * height / SEARCH_MIN_PIXELS)))


class EthDetector:
    """One ETH AprilTags detector for tag36h11 with a 2-bit border.

    :meth:`detect` gives ``(tag id, 4x2 corners)`` per tag, in tagslam's order and pixel
    convention, unrefined by tagslam.
    """

    family = "tag36h11"

    def __init__(self, cfg: DetectorConfig, family: str) -> None:
        cfg.check(family, engine="eth")
        # 0: by image size, when the corners are refitted on the full image
        self.decimate = float(cfg.quad_decimate)
        self.by_size = self.decimate == 0.0 and cfg.corner_refinement == "edges"
        self._detector = _module().make_default_detector()

    def detect(self, image_gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """``(id, 4x2 corners)`` of every tag in a greyscale ``uint8`` image (tagslam's order)."""
        image: np.ndarray = np.ascontiguousarray(image_gray, dtype=np.uint8)
        scale = np.ones(2)
        h, w = image.shape
        decimate = float(search_decimation(w, h)) if self.by_size else self.decimate
        if decimate > 1.0:
            size = (max(1, round(w / decimate)), max(1, round(h / decimate)))
            scale = np.array([w / size[0], h / size[1]])
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        out = []
        for d in self._detector.extract_tags(image):
            c = to_opencv(np.asarray(d.corners, dtype=np.float64), ORDER)
            # pixel centres: x_full + 0.5 = scale (x_small + 0.5)
            out.append((int(d.id), (c + 0.5) * scale - 0.5))
        return out
