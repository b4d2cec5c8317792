"""What ``tagslam detect`` prints and draws: a per-image table and the images with their tags."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import cv2
import numpy as np

from tagslam.core.errors import SequenceError
from tagslam.core.records import Detection, Sequence
from tagslam.detection.detect import DetectionResult
from tagslam.detection.overlay import draw_detections

log = logging.getLogger(__name__)


def id_ranges(ids: list[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2 5 7-8"``."""
    runs: list[list[int]] = []
    for i in sorted(set(ids)):
        if runs and runs[-1][1] == i - 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return " ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def _frame_name(seq: Sequence, frame: int) -> str:
    image = next((f.image for f in seq.frames if f.index == frame), None)
    return Path(image).name if image is not None else f"frame {frame}"


def detection_table(seq: Sequence, result: DetectionResult, engine: str) -> str:
    """One line per frame (image, tags found, their ids), then a total."""
    names = [_frame_name(seq, f.index) for f in seq.frames]
    width = max([len("image"), *(len(n) for n in names)])
    lines = [f"{'frame':>6}  {'image':<{width}}  {'tags':>4}  ids"]
    unreadable = set(result.unreadable_frames)
    for f, name in zip(seq.frames, names):
        dets = result.detections.get(f.index, [])
        ids = "(unreadable)" if f.index in unreadable else id_ranges([d.tag_id for d in dets])
        lines.append(f"{f.index:>6}  {name:<{width}}  {len(dets):>4}  {ids}")
    timing = f", {result.ms_per_frame:.1f} ms/image" if result.ms_per_frame is not None else ""
    source = "" if result.source == "images" else f", read from {result.source}"
    lines.append(
        f"{result.count} tags in {len(seq.frames)} images ({seq.tags.family}, engine "
        f"{engine}{timing}{source})"
    )
    return "\n".join(lines)


def off_target_dropped(
    result: DetectionResult, on_target: set[int], target: str
) -> DetectionResult:
    """``result`` without the detections of ids not on the target (``--target``), with one
    warning that counts them and names their ids."""
    off = [d.tag_id for ds in result.detections.values() for d in ds if d.tag_id not in on_target]
    if not off:
        return result
    log.warning(
        "%s: %d detection(s) of ids not on the target dropped (ids %s)",
        target,
        len(off),
        id_ranges(off),
    )
    kept = {f: [d for d in ds if d.tag_id in on_target] for f, ds in result.detections.items()}
    return dataclasses.replace(result, detections=kept)


def draw_all(seq: Sequence, result: DetectionResult, out_dir: Path) -> int:
    """Each image of ``seq`` with its detections drawn, into ``out_dir``: an image file under
    its own name, a stream's frame as ``frame_NNNNNN[_camera].png``. Returns how many."""
    if not seq.has_images and seq.image_stream is None:
        raise SequenceError(f"{seq.root}: --draw needs images, and this recording has none")
    out_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    if seq.image_stream is not None:
        for frame, camera, image, _ in seq.image_stream():
            if image is None:
                continue
            dets = [d for d in result.detections.get(frame, []) if d.camera == camera]
            name = f"frame_{frame:06d}{'_' + camera.strip('/').replace('/', '_') if camera else ''}"
            n += _write(out_dir / f"{name}.png", image, dets)
        return n
    for f in seq.frames:
        if f.image is None:
            continue
        image = cv2.imread(str(f.image), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("%s: cannot read it, not drawn", f.image)
            continue
        n += _write(out_dir / Path(f.image).name, image, result.detections.get(f.index, []))
    return n


def _write(path: Path, image: np.ndarray, dets: list[Detection]) -> int:
    if not cv2.imwrite(str(path), draw_detections(image, dets)):
        raise SequenceError(f"{path}: OpenCV cannot write this image")
    return 1
