"""What a viewer may ask of the graph builder (:mod:`tagslam.viz.viewer`, through the isam2
and batch backends): read from the builder's state, changing nothing."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.factors import FrameFactors, L, X
from tagslam.backends.graph_state import BuilderState
from tagslam.core.records import Observation


def frame_decisions(
    builder: BuilderState, inp: FrameInput, ff: FrameFactors, n_used: int
) -> tuple[tuple[Observation, ...], tuple[tuple[Observation, str], ...]]:
    """The observations of ``inp`` that entered the graph (as they entered: flipped if so) and
    those that did not, with why: the frame's status when it was not placed; ``gate_chi2`` or
    ``ambiguous_unresolved`` for a tag of the map (as
    :meth:`~tagslam.backends.graph_robot.RobotPlacement._gate_observations` decides); for a
    new tag, ``new_tag_pending`` (kept on probation: it may join later),
    ``first_sighting_rejected`` (the tag joined from other sightings) or
    ``same_place_as_other_tag``. ``n_used`` is ``len(builder.used_observations)`` before the
    frame."""
    if ff.T_world_robot_init is None:
        return (), tuple((o, ff.status) for o in inp.observations)
    used = tuple(o for o in builder.used_observations[n_used:] if o.frame == inp.frame)
    got = {(o.tag_id, o.camera) for o in used}
    sighted = set(ff.new_tags) - {builder.anchor_tag} - set(builder._known)  # joined from sightings
    rejected = []
    for o in inp.observations:
        if (o.tag_id, o.camera) in got:
            continue
        if o.tag_id in builder.tags_in_graph and o.tag_id not in sighted:
            why = "ambiguous_unresolved" if o.ambiguous else "gate_chi2"
        elif any(p is o for p, _ in builder.probation.get(o.tag_id, ())):
            why = "new_tag_pending"
        elif o.tag_id in builder.tags_in_graph:
            why = "first_sighting_rejected"
        else:
            why = "same_place_as_other_tag"
        rejected.append((o, why))
    return used, tuple(rejected)


def live_tags(
    builder: BuilderState, estimate: Callable[[int], np.ndarray], ids: Iterable[int] | None
) -> dict[int, np.ndarray]:
    """``T_world_tag`` now of the tags of the map (or of those of ``ids`` in it)."""
    tags = builder.tags_in_graph if ids is None else [t for t in ids if t in builder.tags_in_graph]
    return {t: estimate(L(t)) for t in sorted(tags)}


def live_robot_poses(
    builder: BuilderState, estimate: Callable[[int], np.ndarray], frames: Iterable[int] | None
) -> dict[int, np.ndarray]:
    """``T_world_robot`` now of the frames in the graph (or of those of ``frames``, which must
    be in it)."""
    return {f: estimate(X(f)) for f in (builder.frames_in_graph if frames is None else frames)}


def cached_tag_covariances(builder: BuilderState) -> dict[int, np.ndarray]:
    """The tags' covariances the gate already holds (marginals refreshed every
    ``backend.marginal_refresh_frames``, or carried from where a tag was placed), without the
    gate's floor; the anchor's is zero."""
    out = dict(builder._C_tag_init.items())
    out.update({t: C - builder._floor for t, (_, C) in builder._tag_cov.items()})
    if builder.anchor_tag is not None and builder.anchor_tag not in builder._known:
        out[builder.anchor_tag] = np.zeros((6, 6))
    return out
