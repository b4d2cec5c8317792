"""Consistency checks of observations before they enter the graph (numpy only).

Every quantity is a pose with a 6x6 covariance in its right tangent, [rot; trans] (GTSAM's).

* A tag of the map seen from a frame gives a **robot-pose hypothesis**
  ``T_world_robot = T_world_tag M^-1`` (``M = T_robot_tag``, the measurement); odometry gives
  one more, the last robot pose moved by the odometry step.
* :func:`consensus` picks the largest set of mutually consistent hypotheses (squared
  Mahalanobis distance of their difference below the chi-square threshold, 6 dof); the
  observations outside it are rejected by the chi-square gate.
* A tag not in the map yet gives a **tag-pose hypothesis** ``T_world_tag = T_world_robot M``
  per solution of each sighting; :func:`agreeing_sightings` finds sightings that agree, and
  :func:`placing_sightings` says when they may place the tag, so that one bad first sighting (a
  wrong id, a flipped pose) cannot.

Covariances carried (first order; ``Ad`` is :func:`tagslam.core.geometry.adjoint`):

* ``M Exp(d)``, ``T_world_tag Exp(e)``: ``T_world_robot`` moves by ``Exp(-Ad_M d)`` and
  ``Exp(Ad_M e)``, so its covariance is ``Ad_M (C_tag + C_obs) Ad_M^T``;
* ``T_world_robot Exp(e)``: ``T_world_tag`` moves by ``Exp(Ad_{M^-1} e)``, so a sighting's tag
  pose has ``Ad_{M^-1} C_robot Ad_{M^-1}^T + C_obs``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tagslam.backends.gate_mutual import mutual_support
from tagslam.core.geometry import (
    adjoint,
    inv_T,
    inv_T_batch,
    rotation_angle,
    se3_log,
    se3_log_batch,
)

if TYPE_CHECKING:
    from tagslam.core.records import Observation


@dataclass(frozen=True)
class Hypothesis:
    """A robot pose one source implies: solution ``solution`` (0: the best-fitting IPPE pose,
    1: the other) of the frame's observation ``index`` of tag ``tag_id``, or odometry
    (``tag_id`` None, ``index`` -1). ``misfit``: how much worse this solution fits the detected
    corners than the observation's other one (the excess of its summed squared corner errors
    over ``pixel_sigma^2``, a chi-square; 0 for the better one; None: not known)."""

    T_world_robot: np.ndarray
    covariance: np.ndarray
    tag_id: int | None
    index: int = -1
    solution: int = 0
    misfit: float | None = None


def mahalanobis2(T_a: np.ndarray, C_a: np.ndarray, T_b: np.ndarray, C_b: np.ndarray) -> float:
    """Squared Mahalanobis distance of ``Log(T_a^-1 T_b)`` under ``C_a + C_b`` (inf if singular)."""
    xi = se3_log(inv_T(T_a) @ T_b)
    try:
        return float(xi @ np.linalg.solve(C_a + C_b, xi))
    except np.linalg.LinAlgError:
        return float("inf")


def pairwise_mahalanobis2(T: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(n,n) :func:`mahalanobis2` of every pair of (n,4,4) poses with (n,6,6) covariances."""
    n = len(T)
    D = np.zeros((n, n))
    if n < 2:
        return D
    i, j = np.triu_indices(n, 1)
    xi = se3_log_batch(inv_T_batch(T[i]) @ T[j])
    S = C[i] + C[j]
    try:
        d = np.einsum("mi,mi->m", xi, np.linalg.solve(S, xi[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:
        d = np.array([mahalanobis2(T[a], C[a], T[b], C[b]) for a, b in zip(i, j)])
    D[i, j] = D[j, i] = d
    return D


def robot_from_tag(
    T_world_tag: np.ndarray, C_tag: np.ndarray, T_robot_tag: np.ndarray, C_obs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The robot pose a map tag and its observation imply, with its covariance."""
    Ad = adjoint(T_robot_tag)
    return T_world_tag @ inv_T(T_robot_tag), Ad @ (C_tag + C_obs) @ Ad.T


def tag_from_robot(
    T_world_robot: np.ndarray, C_robot: np.ndarray, T_robot_tag: np.ndarray, C_obs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The tag pose a robot pose and an observation imply, with its covariance."""
    Ad = adjoint(inv_T(T_robot_tag))
    return T_world_robot @ T_robot_tag, Ad @ C_robot @ Ad.T + C_obs


def within_slip(T_a: np.ndarray, T_b: np.ndarray, max_m: float, max_deg: float) -> bool:
    """Whether two robot poses differ by no more than an odometry slip."""
    d = inv_T(T_a) @ T_b
    return (
        float(np.linalg.norm(d[:3, 3])) <= max_m
        and np.degrees(rotation_angle(d[:3, :3])) <= max_deg
    )


@dataclass(frozen=True)
class Consensus:
    """The hypothesis the frame is placed from, and the sources that agree with it: the
    solution taken of each agreeing observation, and whether odometry agrees."""

    best: int  # index into the hypotheses
    solutions: dict[int, int]  # observation index -> solution (0 or 1) of those that agree
    odometry: bool
    conflict: bool  # some source disagreed


def consensus(
    hyps: list[Hypothesis],
    chi2: float,
    max_slip_m: float,
    max_slip_deg: float,
    prefer_best: bool = True,
    mutual: bool = False,
) -> Consensus | None:
    """The largest set of mutually consistent sources (observations, each with one of its
    solutions, and odometry), or None when two sets of tags of equal size disagree and nothing
    tells which is right.

    Ties: a set of tags against odometry alone wins when the two differ by no more than an
    odometry slip (wheels slip; tags stay), and loses otherwise (a jump of metres is a wrong or
    duplicated id, not a slip); the two solutions of one observation alone: the best-fitting
    one if ``prefer_best``, else None. The best-constrained tag of the winning set places the
    robot (the smallest translation covariance), odometry only when no tag agrees.
    """
    n = len(hyps)
    if n == 0:
        return None
    D = pairwise_mahalanobis2(
        np.array([h.T_world_robot for h in hyps]), np.array([h.covariance for h in hyps])
    )
    trace = np.array([float(np.trace(h.covariance[3:, 3:])) for h in hyps])
    common = _common_frame(hyps, D, trace, chi2, prefer_best)
    if common is not None:
        return common
    sup = [_support(hyps, D, chi2, i, mutual) for i in range(n)]
    size = np.array([len(s) + int(o) for s, o in sup])
    reps = _largest_sets(sup, size, trace)
    if len(reps) > 1:
        w = _break_tie(hyps, D, sup, reps, max_slip_m, max_slip_deg, prefer_best)
        if w is None:
            return None
    else:
        w = reps[0]
    members = [
        j
        for j in range(n)
        if (hyps[j].tag_id is not None and sup[w][0].get(hyps[j].index) == hyps[j].solution)
    ]
    best = min(members, key=lambda j: trace[j]) if members else w
    sources = len({h.index for h in hyps if h.tag_id is not None}) + int(
        any(h.tag_id is None for h in hyps)
    )
    return Consensus(best=best, solutions=sup[w][0], odometry=sup[w][1], conflict=size[w] < sources)


# What agrees with one hypothesis: observation index -> the solution of it that agrees, and
# whether odometry does.
Support = tuple[dict[int, int], bool]


def _common_frame(
    hyps: list[Hypothesis], D: np.ndarray, trace: np.ndarray, chi2: float, prefer_best: bool
) -> Consensus | None:
    """The consensus when every best-fitting solution and odometry agree (the other solutions
    could only tie with them, and best-fitting ones win ties), else None. Without
    ``prefer_best``, an other solution agreeing too makes it a tie: None; with it, an other
    solution agreeing with odometry too does (odometry tells the nearer, :func:`_least_cost`)."""
    n = len(hyps)
    first = np.array([h.solution == 0 for h in hyps])
    if not D[np.ix_(first, first)].max(initial=0.0) < chi2:
        return None
    tags = [j for j in range(n) if first[j] and hyps[j].tag_id is not None]
    odos = [j for j in range(n) if hyps[j].tag_id is None]
    odo = bool(odos)
    others = [k for k in range(n) if not first[k]]
    if not tags or not (prefer_best or not any(D[j, k] < chi2 for j in tags for k in others)):
        return None
    # an other solution that odometry accepts but the best-fitting one of its observation
    # rejects (a mirror metres away that loose odometry cannot rule out): odometry tells the
    # nearer (:func:`_least_cost`); where the two solutions agree, the best-fitting stays (the
    # loop of 10,000 frames, tag map 0.48 cm; taking the nearer to odometry there: 0.68 cm)
    sol0 = {hyps[j].index: j for j in range(n) if first[j] and hyps[j].tag_id is not None}
    if any(
        D[j, k] < chi2 and D[sol0[hyps[k].index], k] >= chi2
        for j in odos
        for k in others
        if hyps[k].index in sol0
    ):
        return None
    best = min(tags, key=lambda j: trace[j])
    return Consensus(
        best=best, solutions={hyps[j].index: 0 for j in tags}, odometry=odo, conflict=False
    )


def _support(
    hyps: list[Hypothesis], D: np.ndarray, chi2: float, i: int, mutual: bool = False
) -> Support:
    """Per source, the hypothesis of it that agrees best with ``i`` (its own for ``i``); with
    ``mutual`` (``backend.gate_mutual``) those that disagree with another left out
    (:func:`~tagslam.backends.gate_mutual.mutual_support`)."""
    sol: dict[int, tuple[float, int]] = {}
    odo = hyps[i].tag_id is None
    for j, h in enumerate(hyps):
        if j != i and D[i, j] >= chi2:
            continue
        if h.tag_id is None:
            odo = True
        elif h.index == hyps[i].index and hyps[i].tag_id is not None:
            sol[h.index] = (-1.0, hyps[i].solution)
        elif h.index not in sol or D[i, j] < sol[h.index][0]:
            sol[h.index] = (D[i, j], h.solution)
    sup = ({k: v[1] for k, v in sol.items()}, odo)
    return mutual_support(hyps, D, chi2, i, sup) if mutual else sup


def _largest_sets(sup: list[Support], size: np.ndarray, trace: np.ndarray) -> list[int]:
    """The distinct agreeing sets among the largest, each by its best member (more tags, then
    the tighter hypothesis)."""
    groups: dict[tuple[tuple[tuple[int, int], ...], bool], int] = {}
    for i in (i for i in range(len(sup)) if size[i] == size.max()):
        key = (tuple(sorted(sup[i][0].items())), sup[i][1])
        if key not in groups or (len(sup[i][0]), -trace[i]) > (
            len(sup[groups[key]][0]),
            -trace[groups[key]],
        ):
            groups[key] = i
    return list(groups.values())


def _break_tie(
    hyps: list[Hypothesis],
    D: np.ndarray,
    sup: list[Support],
    reps: list[int],
    max_slip_m: float,
    max_slip_deg: float,
    prefer_best: bool,
) -> int | None:
    """The winner of equally large agreeing sets ``reps``, or None when nothing tells."""
    odo_sets = [i for i in reps if sup[i][1]]
    tag_sets = [i for i in reps if not sup[i][1]]
    observed = {frozenset(sup[i][0]) for i in tag_sets}
    if (
        len(odo_sets) == 1
        and len(observed) == 1
        and not next(iter(observed)) & set(sup[odo_sets[0]][0])
    ):
        # the same tags (one set, or its observations solved two ways) against odometry
        o = odo_sets[0]
        near = [
            t
            for t in tag_sets
            if within_slip(hyps[t].T_world_robot, hyps[o].T_world_robot, max_slip_m, max_slip_deg)
        ]
        if not near:
            return o
        # more best-fitting solutions (if prefer_best), then the nearer
        return min(near, key=lambda t: (-_best_fitting(sup[t], prefer_best), float(D[t, o])))
    if len(odo_sets) == len(reps) and len({frozenset(sup[i][0]) for i in reps}) == 1:
        w = _least_cost(hyps, D, sup, reps)
        if w is not None:
            return w
    return _better_fitting_set(hyps, D, sup, reps, prefer_best)


def _least_cost(
    hyps: list[Hypothesis], D: np.ndarray, sup: list[Support], reps: list[int]
) -> int | None:
    """Of the same observations solved two ways, each way agreeing with odometry: the way of
    least total cost, its solutions' ``misfit`` plus the squared Mahalanobis distances between
    its members (odometry's to the tags' among them), both chi-squares; None when a misfit is
    not known or the two least tie. Odometry agreeing with both still tells which is nearer: a
    far tag seen alone (weak perspective) fits its mirror as well as the truth, metres away
    (``tests/test_gate.py::test_odometry_that_agrees_with_both_solutions_picks_the_nearer``;
    TagSLAM's test_14, frame 206, where the best-fitting one by 0.001 px jumps 4.6 m)."""
    misfit = {(h.index, h.solution): h.misfit for h in hyps if h.tag_id is not None}
    costs = []
    for i in reps:
        m = [misfit.get((k, v)) for k, v in sup[i][0].items()]
        if any(x is None for x in m):
            return None
        costs.append((sum(m) + _spread(hyps, D, sup, i), i))  # type: ignore[arg-type]
    costs.sort()
    if costs[1][0] - costs[0][0] < 1e-9:
        return None
    return costs[0][1]


def _spread(hyps: list[Hypothesis], D: np.ndarray, sup: list[Support], i: int) -> float:
    """The summed squared Mahalanobis distance between the members of ``i``'s agreeing set."""
    members = [
        j
        for j, h in enumerate(hyps)
        if (h.tag_id is None and sup[i][1])
        or (h.tag_id is not None and sup[i][0].get(h.index) == h.solution)
    ]
    return float(sum(D[a, b] for a in members for b in members if a < b))


def _best_fitting(s: Support, prefer_best: bool) -> int:
    """How many of a set's observations agree by their best-fitting solution (0 without
    ``prefer_best``: then it does not rank sets)."""
    return sum(1 for v in s[0].values() if v == 0) if prefer_best else 0


def _better_fitting_set(
    hyps: list[Hypothesis], D: np.ndarray, sup: list[Support], reps: list[int], prefer_best: bool
) -> int | None:
    """Of as many sources one way as another (often the same tags, solved two ways): the set
    with more best-fitting solutions (if ``prefer_best``), then the more coherent (least summed
    distance between its members); None when the first two tie on both (one tag against
    another, or an ambiguous tag alone: nothing tells)."""

    def spread(i: int) -> float:
        return _spread(hyps, D, sup, i)

    ranked = sorted(reps, key=lambda i: (-_best_fitting(sup[i], prefer_best), spread(i)))
    a, b = ranked[0], ranked[1]
    if (
        _best_fitting(sup[a], prefer_best) == _best_fitting(sup[b], prefer_best)
        and spread(b) - spread(a) < 1e-9
    ):
        return None
    return a


@dataclass(frozen=True)
class Sighting:
    """A tag not in the map yet, seen from a placed frame: its candidate tag poses, one per
    IPPE solution the observation has (the best-fitting first), and how much worse each fits
    the detected corners than the best (``misfit``: the excess sum of squared corner errors,
    px^2; 0 for the best). ``ambiguous``: the observation was flagged so
    (``observation.ambiguity_ratio``)."""

    frame: int
    candidates: tuple[tuple[np.ndarray, np.ndarray], ...]  # (T_world_tag, covariance) per solution
    ambiguous: bool
    misfit: tuple[float, ...] = ()


def sighting_of(
    o: Observation, frame: int, T_world_robot: np.ndarray, C_robot: np.ndarray, both: bool = True
) -> Sighting:
    """The :class:`Sighting` of a tag not in the map that ``o`` makes from a placed robot pose:
    its measured solution's tag pose and, with ``both`` (and where it has one), the other's."""
    cands = [tag_from_robot(T_world_robot, C_robot, o.T_robot_tag, o.covariance)]
    misfit = [0.0]
    if both and o.T_robot_tag_alt is not None and o.covariance_alt is not None:
        cands.append(tag_from_robot(T_world_robot, C_robot, o.T_robot_tag_alt, o.covariance_alt))
        misfit.append(4.0 * (o.reprojection_error_alt_px**2 - o.reprojection_error_px**2))
    return Sighting(frame, tuple(cands), o.ambiguous, tuple(misfit))


def agreeing_sightings(sightings: list[Sighting], chi2: float) -> list[tuple[int, int]] | None:
    """The sightings that agree on one tag pose, as ``[(sighting, solution), ...]`` with the
    reference first, or None while no two do (two cameras of one frame are two sightings).

    Every solution of every sighting is tried as the reference. The wrong solutions of nearby
    views agree with each other too (the mirror pose moves little between them), so of the
    largest agreeing sets the one whose chosen solutions fit their corners best wins (least
    summed ``misfit``).
    """
    sets = _agreeing_sets(sightings, chi2)
    return max(sets, key=lambda s: s[0])[1] if sets else None  # the first of equal keys


def placing_sightings(
    sightings: list[Sighting], chi2: float, need: int, misfit_tol: float = 0.0
) -> list[tuple[int, int]] | None:
    """The agreeing set (:func:`agreeing_sightings`) that may place a new tag, or None while
    none may yet. It must hold ``need`` sightings (two if one is flagged ambiguous) that agree
    *decisively* (:func:`decides`): the other solutions may join a set, not make one. A flipped
    sighting and a clean one agree on the mirror as well as on the truth (the clean view's other
    solution is the mirror), and only another view tells which.
    """
    members = agreeing_sightings(sightings, chi2)
    if members is None:
        return None
    n = sum(1 for k, b in members if decides(sightings[k], b, misfit_tol))
    if n < max(need, 2 if any(sightings[k].ambiguous for k, _ in members) else 1):
        return None
    return members


def decides(s: Sighting, solution: int, misfit_tol: float) -> bool:
    """Whether ``s`` agreeing by ``solution`` is evidence for that pose: its best-fitting
    solution, a flagged ambiguous sighting, or one whose two solutions fit its corners alike
    (``misfit`` within ``misfit_tol``, px^2: the excess of the other is within the noise)."""
    return solution == 0 or s.ambiguous or _misfit(s, solution) <= misfit_tol


def _agreeing_sets(
    sightings: list[Sighting], chi2: float
) -> list[tuple[tuple[int, float, float], list[tuple[int, int]]]]:
    """For each solution of each sighting as the reference that gathers two or more sightings:
    (rank key: size, then least summed misfit, then the tighter reference; the members)."""
    out = []
    for i, si in enumerate(sightings):
        for a, (T_a, C_a) in enumerate(si.candidates):
            members = [(i, a)]
            for j, sj in enumerate(sightings):
                if j == i:
                    continue
                d = [mahalanobis2(T_a, C_a, T_b, C_b) for T_b, C_b in sj.candidates]
                k = int(np.argmin(d))
                if d[k] < chi2:
                    members.append((j, k))
            if len(members) < 2:
                continue
            misfit = sum(_misfit(sightings[m], b) for m, b in members)
            out.append(((len(members), -misfit, -float(np.trace(C_a[3:, 3:]))), members))
    return out


def _misfit(s: Sighting, solution: int) -> float:
    if solution < len(s.misfit):
        return s.misfit[solution]
    return 0.0 if solution == 0 else 1.0  # unknown: the other solution counts as fitting worse
