"""The factor graph's vocabulary, shared by the graph builder and every GTSAM backend.

Variables: ``x<frame>`` is ``T_world_robot`` of a frame, ``l<id>`` is ``T_world_tag`` of a tag.
Factors:

* one ``BetweenFactorPose3(x_f, l_id, T_robot_tag)`` per observation, with the observation's
  6x6 covariance (right tangent of the measurement, [rot; trans]: the space GTSAM's
  between-factor error ``Log(measured^-1 * x^-1 * l)`` lives in) and a robust kernel;
* one ``PriorFactorPose3`` on the anchor tag (the gauge), or one on each known tag
  (``tags.known``: their poses fix the map frame, and each group of tags seen together that
  holds a known tag is placed by it);
* one ``BetweenFactorPose3(x_prev, x_f, T_odom_prev^-1 T_odom_f)`` per odometry step, with the
  odometry motion model's sigmas;
* one ``CustomFactor`` per distance or coordinate measurement of tag corners
  (:mod:`tagslam.backends.measurements`).

Here: the keys, the noise models and robust kernels, the odometry motion model, the frame's
new factors (:class:`FrameFactors`) and GTSAM's errors turned into sentences.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from tagslam.core.config import BackendConfig, OdometryConfig
from tagslam.core.errors import GraphError
from tagslam.core.geometry import rotation_angle, sigmas_rot_trans

log = logging.getLogger(__name__)


def X(frame: int) -> int:
    return gtsam.symbol("x", frame)


def L(tag_id: int) -> int:
    return gtsam.symbol("l", tag_id)


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def noise_from_sigmas(
    sigma_rot_rad: np.ndarray | float, sigma_trans_m: np.ndarray | float
) -> gtsam.noiseModel.Diagonal:
    """Diagonal Pose3 noise from named rotation and translation sigmas ([rot; trans] inside)."""
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas_rot_trans(sigma_rot_rad, sigma_trans_m))


def noise_from_covariance(cov_rot_trans: np.ndarray) -> gtsam.noiseModel.Gaussian:
    """Gaussian Pose3 noise from a 6x6 covariance already in GTSAM's [rot; trans] order."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_rot_trans, dtype=np.float64))


def robust(noise: gtsam.noiseModel.Base, kernel: str, param: float) -> gtsam.noiseModel.Base:
    """Wrap a noise model in an M-estimator ('none' returns it unchanged)."""
    m = gtsam.noiseModel.mEstimator
    makers: dict[str, Callable[[float], gtsam.noiseModel.mEstimator.Base]] = {
        "huber": m.Huber.Create,
        "cauchy": m.Cauchy.Create,
        "tukey": m.Tukey.Create,
        "geman_mcclure": m.GemanMcClure.Create,
    }
    if kernel == "none":
        return noise
    return gtsam.noiseModel.Robust.Create(makers[kernel](param), noise)


# Kernels whose weight falls to zero past their threshold. Such a kernel cannot be used while the
# graph is built: a factor is linearised where its frame or tag was first placed, and a
# whitened residual that is large there (tiny pose covariances make it so) gets no weight, so a
# tag whose factors all start out large is left unconstrained (seen: the clean corridor fails
# with Tukey at c = 4.685 and at c = 20). The incremental pass uses Huber instead, and the final
# Levenberg-Marquardt solve, which starts from that converged estimate, the kernel asked for.
REDESCENDING = ("tukey",)


def building_kernel(kernel: str, param: float) -> tuple[str, float]:
    """The kernel and parameter to build the graph with (see :data:`REDESCENDING`)."""
    return ("huber", 1.345) if kernel in REDESCENDING else (kernel, param)


def with_final_kernels(
    graph: gtsam.NonlinearFactorGraph, b: BackendConfig
) -> gtsam.NonlinearFactorGraph:
    """``graph`` with the observation and odometry factors re-wrapped in the kernels asked for,
    where those are redescending (built with Huber, see :data:`REDESCENDING`); else ``graph``."""
    obs_k, odo_k = b.robust_kernel in REDESCENDING, b.odometry_kernel in REDESCENDING
    if not (obs_k or odo_k):
        return graph
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        if isinstance(f, gtsam.BetweenFactorPose3):
            is_obs = observation_factor_keys(f) is not None
            kernel, param = (
                (b.robust_kernel, b.robust_param)
                if is_obs
                else (b.odometry_kernel, b.odometry_kernel_param)
            )
            if kernel in REDESCENDING:
                noise = f.noiseModel()
                base = noise.noise() if isinstance(noise, gtsam.noiseModel.Robust) else noise
                k1, k2 = f.keys()
                out.add(gtsam.BetweenFactorPose3(k1, k2, f.measured(), robust(base, kernel, param)))
                continue
        out.add(f)
    return out


def odometry_noise(T_prev_cur: np.ndarray, cfg: OdometryConfig) -> gtsam.noiseModel.Diagonal:
    """Sigmas of one odometry step from the odometry motion model (AMCL's alpha1..alpha4).

    The lateral sigma adds the heading error carried over the step (``dt * sigma_rot``).
    """
    dt = float(np.linalg.norm(T_prev_cur[:3, 3]))
    dr = rotation_angle(T_prev_cur[:3, :3])
    s_rot = max(np.sqrt(cfg.alpha1 * dr**2 + cfg.alpha2 * dt**2), cfg.min_sigma_rot)
    s_trans = max(np.sqrt(cfg.alpha3 * dt**2 + cfg.alpha4 * dr**2), cfg.min_sigma_trans)
    s_lat = float(np.hypot(s_trans, dt * s_rot))
    if cfg.planar:
        rp = cfg.planar_sigma_roll_pitch
        return noise_from_sigmas(
            np.array([rp, rp, s_rot]), np.array([s_trans, s_lat, cfg.planar_sigma_z])
        )
    return noise_from_sigmas(s_rot, np.array([s_trans, s_lat, s_lat]))


def covariance_of(noise: gtsam.noiseModel.Gaussian) -> np.ndarray:
    """The covariance of a Gaussian or diagonal noise model."""
    return np.asarray(noise.covariance())


def observation_factor_keys(f: object) -> tuple[int, int] | None:
    """(x key, l key) of a ``BetweenFactorPose3`` between a robot pose and a tag, else None."""
    if not isinstance(f, gtsam.BetweenFactorPose3):
        return None
    k1, k2 = f.keys()
    c1, c2 = chr(gtsam.Symbol(k1).chr()), chr(gtsam.Symbol(k2).chr())
    if (c1, c2) == ("x", "l"):
        return k1, k2
    if (c1, c2) == ("l", "x"):
        return k2, k1
    return None


SYMBOL_RE = re.compile(r"Symbol:\s*([a-z])(\d+)")


def explain_gtsam_error(exc: Exception) -> GraphError:
    """Turn GTSAM's 'Indeterminant linear system ... (Symbol: l7)' into a sentence."""
    msg = str(exc).strip()
    m = SYMBOL_RE.search(msg)
    # GTSAM 4.2 spells it "Indeterminant", 4.3 "Indeterminate".
    if "ndeterminant" in msg or "ndeterminate" in msg:
        if m and m.group(1) == "l":
            what = f"tag {m.group(2)}"
            why = (
                "it has too few observations to fix all 6 degrees of freedom, "
                "or its covariance is degenerate"
            )
        elif m and m.group(1) == "x":
            what = f"the robot pose of frame {m.group(2)}"
            why = (
                "nothing ties it to the map (no usable tag observation and no odometry), "
                "or the system is too poorly conditioned (try --set backend.factorization=qr)"
            )
        else:
            what, why = "a variable", "it is not constrained"
        return GraphError(f"the factor graph is underdetermined near {what}: {why}")
    return GraphError(f"GTSAM failed: {msg.splitlines()[0] if msg else type(exc).__name__}")


@dataclass
class FrameFactors:
    """New factors and initial values for one frame, plus what was decided about it."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    T_world_robot_init: np.ndarray | None
    new_tags: list[int] = field(default_factory=list)
    status: str = "ok"


def safe_marginal(fn: Callable[[int], np.ndarray], key: int, what: str) -> np.ndarray | None:
    """A marginal covariance, or None with a warning when GTSAM cannot compute it."""
    try:
        return np.asarray(fn(key))
    except RuntimeError as exc:
        log.warning("no marginal covariance for %s: %s", what, explain_gtsam_error(exc))
        return None
