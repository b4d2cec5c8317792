"""The AprilTag 3 library as a detection engine (``detector.engine: apriltag3``).

The library is optional: it comes with the ``pupil-apriltags`` package (``pip install
'tagslam[apriltag3]'``) and is imported when a detector is made, never at import time.

AprilTag 3 writes its corners counter-clockwise in the image from the top-right one, with the
origin at the top-left pixel's *corner*; :func:`tagslam.core.corner_orders.to_opencv` with the
``apriltag3`` order (checked against the simulator's exact corners in
``tests/test_corner_orders.py``) turns them into tagslam's: OpenCV's order (TL, TR, BR, BL) on
the pixel-centre grid. Only the AprilTag families that both it and OpenCV know are offered
(OpenCV is still needed to draw and to identify them elsewhere): ``tag36h11``, ``tag25h9``,
``tag16h5``; AprilTag 3's ``tagStandard41h12`` has no OpenCV dictionary.
"""

from __future__ import annotations

import logging
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from tagslam.core.config import DetectorConfig
from tagslam.core.corner_orders import to_opencv
from tagslam.core.errors import ConfigError

log = logging.getLogger(__name__)

ORDER = "apriltag3"  # tagslam.core.corner_orders' name of this library's corner order


def _module() -> Any:
    try:
        import pupil_apriltags
    except ImportError:
        raise ConfigError(
            "detector.engine: apriltag3 needs the pupil-apriltags package: install it with "
            "pip install 'tagslam[apriltag3]', or set detector.engine: opencv"
        ) from None
    return pupil_apriltags


def library_version() -> str:
    """pupil-apriltags' version (part of the detection cache key), or "absent"."""

    try:
        return version("pupil-apriltags")
    except PackageNotFoundError:
        return "absent"


class AprilTag3Detector:
    """One AprilTag 3 detector (not thread-safe: one per worker thread).

    :meth:`detect` gives ``(tag id, 4x2 corners)`` per tag, corners in tagslam's order and pixel
    convention, unrefined by tagslam (``detector.refine_edges`` is the library's own edge
    refinement).
    """

    def __init__(self, cfg: DetectorConfig, family: str) -> None:
        cfg.check(family)  # the family, refinement and border bits apriltag3 can take
        self.family = family
        lib = _module()
        # One thread inside the library: tagslam's worker threads fill the cores (ctypes lets
        # go of the GIL during the call).
        self._detector = lib.Detector(
            families=self.family,
            nthreads=1,
            quad_decimate=float(cfg.quad_decimate),
            quad_sigma=float(cfg.quad_sigma),
            refine_edges=int(bool(cfg.refine_edges)),
            decode_sharpening=float(cfg.decode_sharpening),
        )

    def close(self) -> None:
        """Free the library's detector, then its family: pupil-apriltags 1.0.4's own ``__del__``
        frees the family first, and the detector's destructor then reads the freed family
        (``quick_decode_uninit``), an intermittent segfault when a detector is dropped or the
        interpreter exits (measured here: 1 run in 3; duckietown/lib-dt-apriltags#26 fixed the
        same code there). Ours runs first and leaves theirs nothing to do."""
        det = getattr(self, "_detector", None)
        lib = getattr(det, "libc", None)
        ptr = getattr(det, "tag_detector_ptr", None)
        families = getattr(det, "tag_families", None)
        if det is None or lib is None or ptr is None or not isinstance(families, dict):
            return  # a binding without these internals destroys itself
        lib.apriltag_detector_destroy.restype = None
        lib.apriltag_detector_destroy(ptr)
        for name, fam in families.items():
            destroy = getattr(lib, f"{name}_destroy")
            destroy.restype = None
            destroy(fam)
        det.tag_detector_ptr = None
        det.tag_families = {}

    def __del__(self) -> None:
        self.close()

    def detect(self, image_gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """``(id, 4x2 corners)`` of every tag in a greyscale ``uint8`` image (tagslam's order)."""
        image = np.ascontiguousarray(image_gray, dtype=np.uint8)
        return [
            (int(d.tag_id), to_opencv(np.asarray(d.corners, dtype=np.float64), ORDER))
            for d in self._detector.detect(image)
        ]
