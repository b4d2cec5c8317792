"""Why a factor graph is singular: the variables it leaves undetermined, and what holds them.

The map frame is fixed by the priors alone (the anchor's, or the known tags'): every other factor
is relative, so nothing else tells where the map is. :func:`check_map_frame` refuses priors that
together leave the map's rotation undetermined (one known tag with a loose rotation sigma, say)
before any frame is solved.

iSAM2's Cholesky reports an "indeterminate" system both when a variable is truly
under-constrained and when a well-posed graph is merely poorly conditioned (its check compares
the magnitudes of neighbouring pivots). The graph re-solved by QR tells them apart: there, a
variable whose marginal rotation sigma passes ``SINGULAR_SIGMA_ROT_RAD`` (or that has no
marginal) is not fixed by the graph, and the run ends with a
:class:`~tagslam.core.errors.GraphError` that names such variables and the evidence on them
(observations, frames, cameras, priors); otherwise the QR solution is good and the run goes on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import gtsam
import numpy as np

from tagslam.backends.factors import L, observation_factor_keys
from tagslam.backends.graph_state import BuilderState
from tagslam.core.config import Config
from tagslam.core.errors import GraphError
from tagslam.core.geometry import adjoint, inv_T, skew

# The map frame's rotation left this uncertain by the priors (rad, 1 sigma; about 29 degrees) is
# not determined: the map may be turned by tens of degrees (TagSLAM's test_20 has 1 rad, which
# its README says makes the optimiser go singular on purpose; 0.1 rad solves).
UNDETERMINED_SIGMA_ROT_RAD = 0.5
# A variable whose rotation sigma (rad) passes a half turn has no information on it at all.
SINGULAR_SIGMA_ROT_RAD = float(np.pi)
NAMED_MAX = 5  # variables named in the error; the rest are counted


@dataclass(frozen=True)
class Undetermined:
    """A variable of the graph (``gtsam`` key) and its marginal sigmas (rad, m; None: QR could
    not give its marginal either)."""

    key: int
    sigma_rot_rad: float | None
    sigma_trans_m: float | None


def undetermined(
    marginal: Callable[[int], np.ndarray],
    keys: Iterable[int],
    limit_rad: float = SINGULAR_SIGMA_ROT_RAD,
) -> list[Undetermined]:
    """Those of ``keys`` whose marginal covariance (``marginal(key)``, 6x6 [rot; trans]) has a
    rotation sigma above ``limit_rad``, is not finite, or cannot be computed."""
    out = []
    for key in keys:
        try:
            var = np.diag(np.asarray(marginal(key)))
        except RuntimeError:
            out.append(Undetermined(key, None, None))
            continue
        s_rot = float(np.sqrt(max(float(var[:3].max()), 0.0)))
        s_trans = float(np.sqrt(max(float(var[3:].max()), 0.0)))
        if not (np.all(np.isfinite(var)) and s_rot <= limit_rad):
            out.append(Undetermined(key, s_rot, s_trans))
    return out


def map_frame_sigma_rot(cfg: Config) -> float:
    """The largest rotation sigma (rad) of the map frame that all the priors together leave: the
    inverse of the information the known tags' priors (or the anchor's) give on a rigid motion
    of the whole map (each prior's ``Ad(T_world_tag^-1)^T Sigma^-1 Ad(T_world_tag^-1)``), over
    the motions the coordinate measurements leave free (:func:`unmeasured_motions`)."""
    if not cfg.tags.known:
        return float(cfg.anchor.sigma_rot)
    J = np.zeros((6, 6))
    for tag_id, T_world_tag in cfg.known_tag_poses().items():
        k = next(k for k in cfg.tags.known if k.id is not None and int(k.id) == tag_id)
        info = np.diag([k.sigma_rot**-2] * 3 + [k.sigma_trans**-2] * 3)
        Ad = adjoint(inv_T(T_world_tag))
        J += Ad.T @ info @ Ad
    N = unmeasured_motions(cfg)
    if N.shape[1] == 0 or not np.any(N[:3]):
        return 0.0  # the coordinate measurements alone fix the map's rotation
    try:
        C = N @ np.linalg.inv(N.T @ J @ N) @ N.T
    except np.linalg.LinAlgError:
        return float("inf")
    return float(np.sqrt(max(float(np.linalg.eigvalsh(C[:3, :3]).max()), 0.0)))


def unmeasured_motions(cfg: Config) -> np.ndarray:
    """A basis (6 x k) of the rigid motions of the whole map, ``[omega; v]`` in the world, that
    no placement of the measured corners lets the coordinate measurements see (the identity
    without them). A measurement ``d . X = length`` changes by ``d . (omega x X + v)``, which is
    0 wherever ``X`` is only for turns about axes parallel to ``d`` and moves perpendicular to
    it: with every ``d`` vertical (TagSLAM's planes), the turn about the vertical and the
    horizontal moves are left to the priors. The rest is fixed at best (a few measurements may
    fix less; the solve then says so). Distances fix no motion of the map."""
    dirs = np.array([c.direction for c in cfg.measurements.coordinates], dtype=float)
    if dirs.size == 0:
        return np.eye(6)
    # omega parallel to every d: the null space of [d]x stacked; v perpendicular to every d
    rot = _null_space(np.vstack([skew(d) for d in dirs]))
    trans = _null_space(dirs)
    N = np.zeros((6, rot.shape[1] + trans.shape[1]))
    N[:3, : rot.shape[1]] = rot
    N[3:, rot.shape[1] :] = trans
    return N


def _null_space(A: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    _, s, Vt = np.linalg.svd(A)
    rank = int(np.sum(s > tol))
    return Vt[rank:].T


def check_map_frame(cfg: Config) -> None:
    """GraphError when the priors cannot fix the map's rotation to ``UNDETERMINED_SIGMA_ROT_RAD``:
    the graph is then singular in it whatever is observed (Cholesky fails on it, QR returns a
    map turned by as much as the prior allows)."""
    s = map_frame_sigma_rot(cfg)
    if s <= UNDETERMINED_SIGMA_ROT_RAD:
        return
    if cfg.tags.known:
        held = ", ".join(
            f"tag {k.id} (sigma_rot {k.sigma_rot:.3g} rad, sigma_trans {k.sigma_trans:.3g} m)"
            for k in cfg.tags.known
        )
        fix = (
            "tighten their sigma_rot (TagSLAM's rotation_noise) or give more known tags, not "
            "all on one line"
        )
        if cfg.measurements.coordinates:
            held += (
                f" and {len(cfg.measurements.coordinates)} coordinate measurement(s) (blind to "
                "turns about their directions)"
            )
    else:
        held = f"the anchor (anchor.sigma_rot {cfg.anchor.sigma_rot:.3g} rad)"
        fix = "tighten anchor.sigma_rot"
    raise GraphError(
        f"the factor graph is singular: its map frame is fixed only by the priors of {held}, "
        f"which leave the map's rotation undetermined (sigma {s:.2g} rad, above "
        f"{UNDETERMINED_SIGMA_ROT_RAD} rad); {fix}"
    )


def variable_name(key: int) -> str:
    """``tag 12`` or ``frame 83`` for the keys ``l12`` and ``x83``."""
    sym = gtsam.Symbol(key)
    return f"{'tag' if chr(sym.chr()) == 'l' else 'frame'} {sym.index()}"


def prior_text(builder: BuilderState, tag_id: int) -> str:
    """The prior on a tag, as ``prior sigma_rot ... rad, sigma_trans ... m`` or ``no prior``."""
    if tag_id in builder._known_sigmas:
        s_rot, s_trans = builder._known_sigmas[tag_id]
    elif tag_id == builder.anchor_tag:
        s_rot, s_trans = builder.cfg.anchor.sigma_rot, builder.cfg.anchor.sigma_trans
    else:
        return "no prior"
    return f"prior sigma_rot {s_rot:.3g} rad, sigma_trans {s_trans:.3g} m"


def evidence(builder: BuilderState, graph: gtsam.NonlinearFactorGraph, key: int) -> str:
    """What constrains the variable ``key`` of ``graph``: a tag's observations, frames, cameras
    and prior; a robot pose's observations and odometry steps."""
    sym = gtsam.Symbol(key)
    index = int(sym.index())
    if chr(sym.chr()) == "l":
        obs = [o for o in builder.used_observations if o.tag_id == index]
        frames = {o.frame for o in obs}
        cameras = sorted({o.camera or "the camera" for o in obs})
        return (
            f"{_count(len(obs), 'observation')} in {_count(len(frames), 'frame')} from "
            f"{', '.join(cameras) if cameras else 'no camera'}, {prior_text(builder, index)}"
        )
    n_obs = n_odo = 0
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None or key not in f.keys():
            continue
        if observation_factor_keys(f) is not None:
            n_obs += 1
        elif isinstance(f, gtsam.BetweenFactorPose3):
            n_odo += 1
    return f"{_count(n_obs, 'tag observation')}, {_count(n_odo, 'odometry step')}"


def singular_error(
    builder: BuilderState, graph: gtsam.NonlinearFactorGraph, found: list[Undetermined], frame: int
) -> GraphError:
    """The one-line error for the undetermined variables ``found`` of ``graph`` at ``frame``
    (-1: the end of the run): each named with its sigmas and what constrains it."""
    where = f"at frame {frame}" if frame >= 0 else "at the end of the run"
    named = [
        f"{variable_name(u.key)} ({_sigma_text(u)}; {evidence(builder, graph, u.key)})"
        for u in found[:NAMED_MAX]
    ]
    more = f" and {len(found) - NAMED_MAX} more" if len(found) > NAMED_MAX else ""
    return GraphError(
        f"the factor graph is singular {where}: {'; '.join(named)}{more} "
        f"{'is' if len(found) == 1 else 'are'} not fixed by its observations and priors"
    )


def map_frame_text(builder: BuilderState) -> str:
    """The priors the map frame rests on so far, for a warning that it is not fixed yet."""
    priors = sorted(t for t in builder.tags_in_graph if prior_text(builder, t) != "no prior")
    return "; ".join(f"tag {t}: {prior_text(builder, t)}" for t in priors) or "no prior"


def tag_keys(builder: BuilderState) -> list[int]:
    """The keys of the tags in the map, by id."""
    return [L(t) for t in sorted(builder.tags_in_graph)]


def _sigma_text(u: Undetermined) -> str:
    if u.sigma_rot_rad is None:
        return "no marginal even by QR"
    return f"rotation sigma {u.sigma_rot_rad:.2g} rad, position sigma {u.sigma_trans_m:.2g} m"


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"
