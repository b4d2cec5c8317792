"""Moving bodies with tags, and a static rig: the body graph (``bodies`` of the config).

TagSLAM's model (:mod:`tagslam.core.bodies`): a dynamic body has a pose ``T_world_body`` per
frame it is seen in, each of its tags one ``T_body_tag``, and an observation ties the camera's
body, the camera, the tag's body and the tag (:mod:`~.body_factors`). The isam2 and batch
backends solve the map and the rig (:mod:`tagslam.backends.graph`); the observations of moving
bodies' tags never enter that graph (a tag moving with its body is no moved map tag and no second
tag of its id). They are solved here, after it, with the rig's poses and the cameras' extrinsics
as the backend left them: a body without a motion model has a free pose per frame, so its
observations tell the rig's pose of that frame nothing beyond what the body's shared tag poses
carry over from other frames. A static rig (cameras on a static body) has one pose with its
prior; its cameras are constants, or (``calibration.cameras`` with a prior) variables.

Variables: ``r`` the static rig, ``c`` a calibrated camera's ``T_world_cam`` (its prior on
``T_rig_cam`` a between factor from ``r``, so no observation ties more than three variables),
``b`` a body's pose of a frame (index ``body * BODY_STRIDE + frame``), ``t`` a tag on its body.
With TagSLAM's ``amnesia`` (its ``copyPosesAndReset``: every frame starts again from the initial
graph, the priors) the static ones are copies per frame, each with its prior: every frame is
solved alone, frame after frame as TagSLAM does, each body's pose tied to its last one's
solution by the fake odometry where it has one; with a moving rig, its pose of the frame
(``q``, from the backend's) and a copy of each map tag with a prior it sees (``m``) join that
frame's solve (``solve_bodies(..., amnesia_map=...)``). Initialised as TagSLAM does (priors first,
then a frame's best observation of a tag already placed; a tag with a prior from the IPPE
solution nearer it); solved by Levenberg-Marquardt
(:func:`tagslam.backends.reprojection.levenberg_marquardt`) over the priors and every
observation's residual, vectorised: its corners (``backend.factor_model: corners``, TagSLAM's
factor) or its pose. tests/test_graph_bodies.py.
"""

from __future__ import annotations

import bisect
import functools
import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import gtsam
import numpy as np

from tagslam.backends.body_factors import chain_batch, corner_residuals, pose_residuals
from tagslam.backends.factors import covariance_of, noise_from_covariance, noise_from_sigmas, pose3
from tagslam.backends.graph_joint import JointMap, JointResult, solve_joint
from tagslam.backends.odometry_noise import OdometryNoise
from tagslam.backends.reprojection import levenberg_marquardt, robust_weights
from tagslam.core.bodies import MovingBodyConfig
from tagslam.core.camera import CameraModel
from tagslam.core.config import Config, OdometryConfig
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import T_from_pos_quat, inv_T, rotation_angle
from tagslam.core.records import Observation

log = logging.getLogger(__name__)

BODY_STRIDE = 10_000_000  # frames per body in the b keys
_TAG_STRIDE = 1 << 20  # tag ids per copy in the t keys
_CAM_STRIDE = 1 << 8  # cameras per copy in the c keys
PINNED = 1e-3  # m and rad: TagSLAM's prior on a body's last pose under amnesia
TIGHT_TAG_PRIOR = 0.01  # m and rad: a tag prior up to this is the tag's initial pose on its body


def B(body: int, frame: int) -> int:
    """A body's pose of a frame: ``o`` keys (``b`` is a board's, and the joint solve holds both)."""
    return int(gtsam.symbol("o", body * BODY_STRIDE + frame))


@dataclass
class BodyTrack:
    """A moving body's estimate: ``T_world_body`` per frame, ``T_body_tag`` per tag (with
    amnesia, each tag's pose of the last frame it was seen in), observations solved."""

    name: str
    T_world_body: dict[int, np.ndarray] = field(default_factory=dict)
    T_body_tag: dict[int, np.ndarray] = field(default_factory=dict)
    observations: int = 0
    covariance: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> 6x6, see below


@dataclass
class BodiesSolution:
    """What the body graph made: the moving bodies, the static rig's pose (None: the rig moves)
    and the extrinsics it estimated; ``info`` for the report. With ``solve_bodies(...,
    marginals=True)`` (no amnesia) the marginal covariances at the solution, GTSAM's right
    tangent [omega; v]: ``BodyTrack.covariance`` of each ``T_world_body``, ``T_rig_cam_covariance``
    of each calibrated extrinsic (tests/test_bodies_sim.py checks their NEES)."""

    bodies: dict[str, BodyTrack]
    T_world_rig: np.ndarray | None = None
    T_rig_cam: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    T_rig_cam_covariance: dict[str, np.ndarray] = field(default_factory=dict)
    used: set[tuple[int, str, int]] = field(default_factory=set)  # (frame, camera, tag) solved
    # amnesia with the map (solve_bodies' amnesia_map): the moving rig's pose of each frame
    # solved here, and each map tag's copy of the last frame that saw it
    T_world_rig_frames: dict[int, np.ndarray] = field(default_factory=dict)
    map_tags: dict[int, np.ndarray] = field(default_factory=dict)
    joint: JointResult | None = None  # bodies.joint: what it moved of the map's, the marginals


@dataclass
class Chain:
    """An observation's chain: per link (rig, camera, body, tag) its key or -1 and, for a
    constant, its pose."""

    o: Observation
    keys: tuple[int, int, int, int]
    const: tuple[np.ndarray | None, np.ndarray | None]
    on_map: bool = False  # a map tag's (amnesia: the rig's frame and the tag's copy, no body)


class BodyGraph:
    """The body graph of one run (see the module docstring). ``T_rig_cam``: every camera's
    extrinsic as the run holds it; ``T_world_rig``: the moving rig's pose per frame (ignored
    with ``bodies.static_rig``); ``map_priors``: with amnesia and a moving rig, the map's tags
    with a prior, ``T_world_tag`` and its sigmas (rad, m), whose observations
    (:meth:`map_chain`) join each frame's solve (see :func:`solve_bodies`)."""

    def __init__(
        self,
        cfg: Config,
        T_rig_cam: dict[str, np.ndarray],
        T_world_rig: dict[int, np.ndarray],
        map_priors: dict[int, tuple[np.ndarray, float, float]] | None = None,
        odometry: dict[str, dict[int, np.ndarray]] | None = None,
        stamps: dict[int, float] | None = None,
    ) -> None:
        self.cfg, self.T_rig_cam, self.T_world_rig = cfg, dict(T_rig_cam), T_world_rig
        self.map_priors = map_priors or {}
        self.rig_frames: set[int] = set()  # amnesia: frames whose rig pose is solved here
        self.joint: JointResult | None = None  # what the joint solve moved of the map's
        b = cfg.bodies
        self.static, self.amnesia = b.static_rig, b.amnesia
        self.body_index = {m.name: i for i, m in enumerate(b.moving)}
        # body index -> frame -> T_odom_body (the body's odometry at the frame's stamp)
        self.odometry = {
            self.body_index[n]: T for n, T in (odometry or {}).items() if n in self.body_index
        }
        # body index -> frame -> the variances (rad^2, m^2) of the odometry's steps summed from
        # its first frame to this one: a chain a -> b's is the difference (O(1) a step)
        self.cum_var: dict[int, dict[int, tuple[float, float]]] = {}
        for i, T in self.odometry.items():
            var, r, t = step_variances(b.moving[i], T, stamps), 0.0, 0.0
            self.cum_var[i] = {}
            for f in sorted(T):
                r, t = r + var.get(f, (0.0, 0.0))[0], t + var.get(f, (0.0, 0.0))[1]
                self.cum_var[i][f] = (r, t)
        self.map_tags: set[int] = set()
        self.values = gtsam.Values()
        self.priors = gtsam.NonlinearFactorGraph()  # and zero-motion factors
        self.prior_of: dict[int, list[gtsam.NonlinearFactor]] = {}  # by the key they are for
        self.prior_keys: set[int] = set()
        self.tag_priors = {
            int(t.id): (
                T_from_pos_quat(np.array(t.position), np.array(t.orientation)),
                noise_from_sigmas(t.sigma_rot, t.sigma_trans),
                max(t.sigma_rot, t.sigma_trans) <= TIGHT_TAG_PRIOR,
            )
            for m in b.moving
            for t in m.tags
            if t.position is not None and t.id is not None
        }
        self.calibrated = self._camera_priors()
        self.T_world_rig_prior = T_from_pos_quat(
            np.array(b.rig_position), np.array(b.rig_orientation)
        )

    def _camera_priors(self) -> dict[str, tuple[int, np.ndarray, gtsam.noiseModel.Base]]:
        """A static rig's cameras of ``calibration.cameras``: index, prior ``T_rig_cam`` and its
        noise; one without a prior is not implemented (nothing would initialise it)."""
        out: dict[str, tuple[int, np.ndarray, gtsam.noiseModel.Base]] = {}
        if not self.static:
            return out
        for i, c in enumerate(self.cfg.calibration.cameras):
            if c.position is None:
                raise ConfigError(
                    f"calibration.cameras[{i}] ({c.name}): a camera on a static rig without a "
                    "prior on its pose is not implemented"
                )
            T_rc = T_from_pos_quat(np.array(c.position), np.array(c.orientation))
            noise = (
                noise_from_covariance(np.asarray(c.covariance, dtype=np.float64).reshape(6, 6))
                if c.covariance is not None
                else noise_from_sigmas(c.sigma_rot, c.sigma_trans)
            )
            out[c.name] = (i, T_rc, noise)
        return out

    # --- keys, created with their priors on first use -----------------------------------------

    def _prior(self, key: int, f: gtsam.NonlinearFactor) -> None:
        self.priors.add(f)
        self.prior_of.setdefault(key, []).append(f)

    def priors_within(self, keys: set[int]) -> gtsam.NonlinearFactorGraph:
        """The priors on ``keys`` whose variables are all among them."""
        g = gtsam.NonlinearFactorGraph()
        for k in keys:
            for f in self.prior_of.get(k, []):
                if set(f.keys()) <= keys:
                    g.add(f)
        return g

    def _copy(self, frame: int) -> int:
        return frame + 1 if self.amnesia else 0

    def rig_key(self, frame: int) -> int:
        key = int(gtsam.symbol("r", self._copy(frame)))
        if not self.values.exists(key):
            b = self.cfg.bodies
            T = self.T_world_rig_prior
            self.values.insert(key, pose3(T))
            noise = noise_from_sigmas(b.rig_sigma_rot, b.rig_sigma_trans)
            self._prior(key, gtsam.PriorFactorPose3(key, pose3(T), noise))
        return key

    def moving_rig_key(self, frame: int) -> int:
        """Amnesia: the moving rig's pose of ``frame``, a variable of that frame's solve from
        the backend's pose (no prior: TagSLAM's reset leaves the rig only its views)."""
        key = int(gtsam.symbol("q", frame))
        if not self.values.exists(key):
            self.values.insert(key, pose3(self.T_world_rig[frame]))
        return key

    def map_tag_key(self, tag: int, frame: int) -> int:
        """Amnesia: a map tag's copy of ``frame``, from its prior, with its prior."""
        key = int(gtsam.symbol("m", self._copy(frame) * _TAG_STRIDE + tag))
        if not self.values.exists(key):
            T, sigma_rot, sigma_trans = self.map_priors[tag]
            self.values.insert(key, pose3(T))
            noise = noise_from_sigmas(sigma_rot, sigma_trans)
            self._prior(key, gtsam.PriorFactorPose3(key, pose3(T), noise))
        return key

    def map_chain(self, o: Observation) -> Chain | None:
        """Amnesia, a moving rig: a map tag's observation in its frame's solve (TagSLAM's reset
        restarts the static tags from their priors every frame); None for a tag without a
        prior, a frame without the rig's pose or a camera without an extrinsic."""
        f = o.frame
        if o.tag_id not in self.map_priors or f not in self.T_world_rig:
            return None
        if o.camera not in self.T_rig_cam:
            return None
        self.rig_frames.add(f)
        keys = (self.moving_rig_key(f), -1, -1, self.map_tag_key(o.tag_id, f))
        return Chain(o, keys, (None, self.T_rig_cam[o.camera]), on_map=True)

    def camera_key(self, name: str, frame: int) -> int:
        i, T_rc, noise = self.calibrated[name]
        key = int(gtsam.symbol("c", self._copy(frame) * _CAM_STRIDE + i))
        if not self.values.exists(key):
            r = self.rig_key(frame)
            self.values.insert(key, pose3(self.values.atPose3(r).matrix() @ T_rc))
            self._prior(key, gtsam.BetweenFactorPose3(r, key, pose3(T_rc), noise))
        return key

    def tag_key(self, tag: int, frame: int) -> int:
        """A tag's key; a prior on it the first time. A tight prior (sigmas up to
        :data:`TIGHT_TAG_PRIOR`) is its initial value too; a loose one (TagSLAM's setups write
        1 m and 1 rad for a rough guess) leaves it to the first frame placed that sees it."""
        key = int(gtsam.symbol("t", self._copy(frame) * _TAG_STRIDE + tag))
        if key not in self.prior_keys and tag in self.tag_priors:
            T, noise, tight = self.tag_priors[tag]
            self.prior_keys.add(key)
            if tight:
                self.values.insert(key, pose3(T))
            self._prior(key, gtsam.PriorFactorPose3(key, pose3(T), noise))
        return key

    def chain(self, o: Observation, body: str) -> Chain | None:
        """The chain of an observation; None when its frame has no rig pose, its camera no
        extrinsic, or (with amnesia) its tag no prior on its body."""
        f = o.frame
        if self.amnesia and o.tag_id not in self.tag_priors:
            return None  # its pose of this frame alone would only absorb its own observation
        if o.camera in self.calibrated:
            rig, cam = self.camera_key(o.camera, f), -1
            const: tuple[np.ndarray | None, np.ndarray | None] = (None, np.eye(4))
        elif o.camera not in self.T_rig_cam:
            return None
        elif self.static:
            rig, cam, const = self.rig_key(f), -1, (None, self.T_rig_cam[o.camera])
        elif f in self.rig_frames:  # amnesia: solved with the map's tags of this frame
            rig, cam, const = self.moving_rig_key(f), -1, (None, self.T_rig_cam[o.camera])
        elif f in self.T_world_rig:
            rig, cam, const = -1, -1, (self.T_world_rig[f], self.T_rig_cam[o.camera])
        else:
            return None
        keys = (rig, cam, B(self.body_index[body], f), self.tag_key(o.tag_id, f))
        return Chain(o, keys, const)

    def T_world_cam(self, c: Chain) -> np.ndarray:
        P1 = self.values.atPose3(c.keys[0]).matrix() if c.keys[0] >= 0 else c.const[0]
        assert P1 is not None and c.const[1] is not None
        return P1 @ c.const[1]

    # --- initial values -------------------------------------------------------------------------

    def initialise(self, by_frame: dict[int, list[Chain]]) -> None:
        """Each frame's body poses from its best observation of a tag placed on its body, and
        each tag's pose on its body from the first placed frame that sees it best, in frame
        order, until a pass places nothing more; only then may a tag's loose prior place a
        body (TagSLAM initialises from priors first), and so on until nothing is placed."""
        loose = False
        while True:
            changed = False
            for frame in sorted(by_frame):
                changed |= self._initialise_frame(by_frame[frame], loose)
            if not changed and loose:
                return
            loose = not changed

    def _initialise_frame(self, chains: list[Chain], loose: bool) -> bool:
        changed = False
        v = self.values
        order = sorted(
            chains,
            key=lambda c: (not v.exists(c.keys[3]), bool(c.o.ambiguous), c.o.reprojection_error_px),
        )
        order = [c for c in order if not c.on_map]  # the map's are placed already
        for c in order:  # body poses from placed tags (or a loose prior)
            kb, kt = c.keys[2], c.keys[3]
            if v.exists(kb):
                continue
            if v.exists(kt):
                T_bt = v.atPose3(kt).matrix()
            elif loose and c.o.tag_id in self.tag_priors:
                T_bt = self.tag_priors[c.o.tag_id][0]
                v.insert(kt, pose3(T_bt))
            else:
                continue
            v.insert(kb, pose3(self.T_world_cam(c) @ c.o.T_cam_tag @ inv_T(T_bt)))
            changed = True
        for c in order:  # tags from placed body poses
            kb, kt = c.keys[2], c.keys[3]
            if v.exists(kb) and not v.exists(kt):
                v.insert(kt, pose3(self._tag_on_body(c, v.atPose3(kb).matrix())))
                changed = True
        return changed

    def _tag_on_body(self, c: Chain, T_world_body: np.ndarray) -> np.ndarray:
        prior = self.tag_priors.get(c.o.tag_id)
        T_body_cam = inv_T(T_world_body) @ self.T_world_cam(c)
        return tag_on_body(T_body_cam, c.o, None if prior is None else prior[0])

    def kept(self) -> gtsam.NonlinearFactorGraph:
        """The priors (and motion factors) on placed variables only."""
        g = gtsam.NonlinearFactorGraph()
        for i in range(self.priors.size()):
            f = self.priors.at(i)
            if all(self.values.exists(k) for k in f.keys()):
                g.add(f)
        return g

    def has_motion(self) -> bool:
        return any(
            (m.motion_sigma_rot > 0 and m.motion_sigma_trans > 0) or m.has_odometry()
            for m in self.cfg.bodies.moving
        )

    def odometry_step(
        self, body: int, a: int, b: int, pinned: float = 0.0
    ) -> tuple[np.ndarray, float, float] | None:
        """The body's odometry step ``T_body(a)_body(b)`` from frame ``a`` to ``b`` and its
        sigmas (rad, m): the steps of the odometry's frames between chained as TagSLAM chains
        them, their variances summed (:func:`step_variances`), with ``pinned`` added in
        quadrature per frame (amnesia's pin of every frame's pose); None where either frame
        has no odometry."""
        T = self.odometry.get(body, {})
        if a not in T or b not in T:
            return None
        cum = self.cum_var[body]
        v_rot = cum[b][0] - cum[a][0] + pinned**2 * max(b - a, 1)
        v_trans = cum[b][1] - cum[a][1] + pinned**2 * max(b - a, 1)
        return inv_T(T[a]) @ T[b], float(np.sqrt(v_rot)), float(np.sqrt(v_trans))

    def carried(self, frames: dict[int, list[int]]) -> dict[int, list[int]]:
        """Per body with odometry and a placed frame that has it, ``frames`` (body index ->
        its placed frames) and every other frame of its odometry, each initialised from the
        nearest placed frame with odometry (the earlier of two as near) through the odometry's
        step (TagSLAM gives a body with odometry a pose at every frame). With amnesia only from
        an earlier frame, as TagSLAM's frame-by-frame solve carries it: no pose before the
        first (tests/test_body_odometry.py)."""
        out = {i: list(fs) for i, fs in frames.items()}
        for i, T in self.odometry.items():
            anchors = sorted(f for f in frames.get(i, []) if f in T)
            if not anchors:
                continue
            for f in sorted(set(T) - set(frames[i])):
                k = bisect.bisect(anchors, f)
                if self.amnesia and k == 0:
                    continue
                near = anchors[k - 1 : k] if self.amnesia else anchors[max(k - 1, 0) : k + 1]
                a = min(near, key=lambda g: (abs(g - f), g))
                T_world_a = self.values.atPose3(B(i, a)).matrix()
                self.values.insert(B(i, f), pose3(T_world_a @ inv_T(T[a]) @ T[f]))
                out[i].append(f)
        return out

    def motion_factors(self, frames: dict[int, list[int]]) -> None:
        """Between a body's consecutive placed poses (``frames``: body index -> its frames) its
        odometry step (:meth:`odometry_step`) where both frames have one, else TagSLAM's fake
        odometry, a zero-motion factor, where both its sigmas are > 0 (with amnesia,
        :func:`_solve_frame_by_frame`)."""
        for i, m in enumerate(self.cfg.bodies.moving):
            fake = m.motion_sigma_rot > 0 and m.motion_sigma_trans > 0
            noise = noise_from_sigmas(m.motion_sigma_rot, m.motion_sigma_trans) if fake else None
            for a, b in itertools.pairwise(sorted(frames.get(i, []))):
                step = self.odometry_step(i, a, b)
                if step is not None:
                    odo = noise_from_sigmas(step[1], step[2])
                    self.priors.add(gtsam.BetweenFactorPose3(B(i, a), B(i, b), pose3(step[0]), odo))
                elif noise is not None:
                    self.priors.add(
                        gtsam.BetweenFactorPose3(B(i, a), B(i, b), gtsam.Pose3(), noise)
                    )


def tag_on_body(
    T_body_cam: np.ndarray, o: Observation, T_body_tag_prior: np.ndarray | None
) -> np.ndarray:
    """A tag's ``T_body_tag`` from its observation ``o`` through a camera at ``T_body_cam``: of
    the two IPPE solutions, the one whose rotation is nearer its (loose) prior where it has one
    (a small tag through a long lens fits both alike, and a mirrored tag would turn its body
    with it), else the better-fitting one. The body graph's and the online graph's rule."""
    T = T_body_cam @ o.T_cam_tag
    if T_body_tag_prior is None or o.T_cam_tag_alt is None:
        return T
    alt = T_body_cam @ o.T_cam_tag_alt
    P = T_body_tag_prior[:3, :3].T
    return alt if rotation_angle(P @ alt[:3, :3]) < rotation_angle(P @ T[:3, :3]) else T


def body_odometry_config(m: MovingBodyConfig) -> OdometryConfig:
    """The rig's odometry config of TagSLAM's adaptive noise with a moving body's bounds."""
    return OdometryConfig(
        adaptive=True,
        acceleration_min=m.odom_acceleration_min,
        acceleration_max=m.odom_acceleration_max,
        angular_acceleration_min=m.odom_angular_acceleration_min,
        angular_acceleration_max=m.odom_angular_acceleration_max,
        planar=False,
    )


def step_variances(
    m: MovingBodyConfig, T_odom_body: dict[int, np.ndarray], stamps: dict[int, float] | None
) -> dict[int, tuple[float, float]]:
    """Per frame ``b`` of a body's odometry but its first, the variances (rad^2, m^2) of the
    step into it from the odometry's frame ``a`` before it: TagSLAM's fixed ``odom_sigma_*``
    per frame, ``b - a`` of them; with ``odom_adaptive`` the rig's adaptive noise of the step
    (:class:`~tagslam.backends.odometry_noise.OdometryNoise`, over the frames' ``stamps``, in
    frame order; tests/test_body_odometry.py checks they are the rig's)."""
    frames = sorted(T_odom_body)
    out: dict[int, tuple[float, float]] = {}
    if not m.odom_adaptive:
        for a, b in itertools.pairwise(frames):
            out[b] = (m.odom_sigma_rot**2 * (b - a), m.odom_sigma_trans**2 * (b - a))
        return out
    if stamps is None or any(f not in stamps for f in frames):
        raise ConfigError(f"bodies.moving ({m.name}): adaptive odometry needs the frames' stamps")
    noise = OdometryNoise(body_odometry_config(m))
    for a, b in itertools.pairwise(frames):
        step = inv_T(T_odom_body[a]) @ T_odom_body[b]
        C = covariance_of(noise(step, stamps[a], stamps[b]))
        out[b] = (float(C[0, 0]), float(C[3, 3]))
    return out


class BodyProblem:
    """The priors plus every observation's residual (corners or pose), for
    :func:`~tagslam.backends.reprojection.levenberg_marquardt` (``cost``, ``linearize``)."""

    def __init__(
        self,
        kept: gtsam.NonlinearFactorGraph,
        chains: list[Chain],
        cameras: dict[str, CameraModel],
        cfg: Config,
    ) -> None:
        self.kept, self.chains = kept, chains
        self.sigma = cfg.observation.pixel_sigma
        self.kernel, self.k = cfg.backend.robust_kernel, cfg.backend.robust_param
        use = cfg.backend.factor_model == "corners"
        self.names = sorted(cameras)
        self.cameras = [cameras[n] for n in self.names]
        self.is_corner = np.array(
            [use and c.o.corners_px is not None and c.o.camera in cameras for c in chains], bool
        )
        self.keys = np.array([c.keys for c in chains], dtype=np.int64).reshape(-1, 4)
        self.const = np.tile(np.eye(4), (len(chains), 4, 1, 1))
        for n, c in enumerate(chains):
            for i in (0, 1):
                T = c.const[i]
                if T is not None:
                    self.const[n, i] = T
        corner = [c for c, k in zip(chains, self.is_corner, strict=True) if k]
        self.cam_index = np.array([self.names.index(c.o.camera) for c in corner], dtype=np.int64)
        self.sizes = np.array([c.o.tag_size for c in corner])
        self.corners = np.array([c.o.corners_px for c in corner]).reshape(-1, 4, 2)
        pose = [c for c, k in zip(chains, self.is_corner, strict=True) if not k]
        self.M = np.array([c.o.T_cam_tag for c in pose]).reshape(-1, 4, 4)
        # whitening W with W^T W = covariance^-1 (W = L^-1, covariance = L L^T)
        self.W = np.array([np.linalg.inv(np.linalg.cholesky(c.o.covariance)) for c in pose])
        self.W = self.W.reshape(-1, 6, 6)
        self.unit: dict[int, gtsam.noiseModel.Diagonal] = {
            n: gtsam.noiseModel.Unit.Create(n) for n in (6, 8)
        }

    def _residuals(
        self, values: gtsam.Values
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """Whitened residuals and their Jacobians (per link), corners then poses, and whether
        every corner is in front of its camera."""
        P = self.const.copy()
        var = self.keys >= 0
        for n, i in zip(*np.nonzero(var), strict=True):
            P[n, i] = values.atPose3(int(self.keys[n, i])).matrix()
        Z, J = chain_batch(P)
        c, p = self.is_corner, ~self.is_corner
        e_c, H_c, e_p, H_p = np.zeros((0, 8)), np.zeros((0, 4, 8, 6)), np.zeros((0, 6)), None
        valid = np.ones(0, bool)
        if c.any():
            r_c, A_c, valid = corner_residuals(
                Z[c], self.cameras, self.cam_index, self.sizes, self.corners
            )
            e_c = r_c / self.sigma
            H_c = (A_c / self.sigma)[:, None] @ J[c]  # (Nc,4,8,6)
        if p.any():
            e_p = (self.W @ pose_residuals(Z[p], self.M)[..., None])[..., 0]
        H_p = self.W[:, None] @ J[p]  # (Np,4,6,6)
        return e_c, H_c, e_p, H_p, bool(valid.all())

    def cost(self, values: gtsam.Values) -> float:
        e_c, _, e_p, _, ok = self._residuals(values)
        if not ok:
            return float("inf")
        _, rho_c = robust_weights(e_c, self.kernel, self.k)
        _, rho_p = robust_weights(e_p, self.kernel, self.k)
        return float(self.kept.error(values)) + float(rho_c.sum() + rho_p.sum())

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """The priors linearised plus one reweighted JacobianFactor per observation."""
        lin = self.kept.linearize(values)
        e_c, H_c, e_p, H_p, _ = self._residuals(values)
        keys = np.concatenate([self.keys[self.is_corner], self.keys[~self.is_corner]])
        start = len(e_c)
        for e, H, offset in ((e_c, H_c, 0), (e_p, H_p, start)):
            w, _ = robust_weights(e, self.kernel, self.k)
            s = np.sqrt(w)
            A = H * s[:, None, :, None]
            b = -e * s
            for n in range(len(e)):
                ks = keys[offset + n]
                terms = [(int(ks[i]), A[n, i]) for i in range(4) if ks[i] >= 0]
                lin.push_back(_jacobian_factor(terms, b[n], self.unit[len(b[n])]))
        return lin


def _jacobian_factor(
    terms: list[tuple[int, np.ndarray]], b: np.ndarray, unit: gtsam.noiseModel.Diagonal
) -> gtsam.JacobianFactor:
    """A JacobianFactor of one to four (key, A) terms (four in the joint solve: rig, camera,
    body and tag; GTSAM's Python constructors stop at three, a CustomFactor linearises to it)."""
    if len(terms) == 4:
        A = [a for _, a in terms]

        def error(_: Any, __: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
            if H is not None:
                for i, a in enumerate(A):
                    H[i] = a
            return -b

        keys = gtsam.KeyVector([k for k, _ in terms])
        return gtsam.JacobianFactor(gtsam.CustomFactor(unit, keys, error).linearize(gtsam.Values()))
    if len(terms) == 1:
        return gtsam.JacobianFactor(terms[0][0], terms[0][1], b, unit)
    if len(terms) == 2:
        return gtsam.JacobianFactor(terms[0][0], terms[0][1], terms[1][0], terms[1][1], b, unit)
    (k1, A1), (k2, A2), (k3, A3) = terms
    return gtsam.JacobianFactor(k1, A1, k2, A2, k3, A3, b, unit)


def solve_bodies(
    cfg: Config,
    observations: dict[int, list[Observation]],
    cameras: dict[str, CameraModel],
    T_rig_cam: dict[str, np.ndarray],
    T_world_rig: dict[int, np.ndarray],
    body_of: Callable[[int], str | None] | None = None,
    late: dict[int, list[Observation]] | None = None,
    marginals: bool = False,
    amnesia_map: tuple[dict[int, list[Observation]], dict[int, tuple[np.ndarray, float, float]]]
    | None = None,
    odometry: dict[str, dict[int, np.ndarray]] | None = None,
    stamps: dict[int, float] | None = None,
    joint: JointMap | None = None,
) -> BodiesSolution:
    """The body graph of a run: ``observations`` (frame -> those of moving bodies' tags), the
    cameras, their extrinsics and the moving rig's poses as the backend left them;
    ``body_of``: the moving body of a tag id (default: ``cfg.bodies.body_of`` of no map tag);
    ``late``: observations that place nothing (``backend.corners_steep_views``) and join the
    solve where their frame has other chains and their body and tag are placed;
    ``marginals``: the covariances too (:class:`BodiesSolution`; none with amnesia);
    ``amnesia_map``: with amnesia and a moving rig, the map tags' observations the backend used
    and the priors of the map's tags: each frame's solve then holds the rig's pose of that
    frame and a copy of each map tag it sees, from its prior, as TagSLAM's reset does
    (:attr:`BodiesSolution.T_world_rig_frames`, :attr:`BodiesSolution.map_tags`;
    tests/test_graph_bodies.py); ``odometry``: per body, frame -> ``T_odom_body`` at the
    frame's stamp (:meth:`BodyGraph.odometry_step`; tests/test_body_odometry.py): such a
    body has a pose at every frame of its odometry (:meth:`BodyGraph.carried`); ``stamps``:
    frame -> stamp (s), for TagSLAM's adaptive odometry noise (``odom_adaptive``); ``joint``:
    the map's corner problem, for the joint solve (:mod:`~tagslam.backends.graph_joint`)."""
    t0 = time.perf_counter()
    use_map = amnesia_map is not None and cfg.bodies.amnesia and not cfg.bodies.static_rig
    map_obs, map_priors = amnesia_map if amnesia_map is not None and use_map else ({}, None)
    bg = BodyGraph(cfg, T_rig_cam, T_world_rig, map_priors, odometry, stamps)
    owner = body_of or (lambda t: cfg.bodies.body_of(t, set()))
    by_frame: dict[int, list[Chain]] = {}
    for obs in map_obs.values():
        for o in obs:  # first: the rig's pose of these frames is a variable of their solve
            if (c := bg.map_chain(o)) is not None:
                by_frame.setdefault(o.frame, []).append(c)
    skipped = 0
    for frame, obs in observations.items():
        for o in obs:
            body = owner(o.tag_id)
            c = bg.chain(o, body) if body is not None else None
            if c is None:
                skipped += 1
                continue
            by_frame.setdefault(frame, []).append(c)
    bg.initialise(by_frame)
    late_chains = [
        c
        for frame, obs in (late or {}).items()
        for o in (obs if frame in by_frame else ())
        if (body := owner(o.tag_id)) is not None and (c := bg.chain(o, body)) is not None
    ]
    placed = [
        c
        for c in [*(c for cs in by_frame.values() for c in cs), *late_chains]
        if all(k < 0 or bg.values.exists(k) for k in c.keys)
    ]
    frames: dict[int, list[int]] = {}
    for c in (c for c in placed if not c.on_map):
        i = bg.body_index[owner(c.o.tag_id) or ""]
        if c.o.frame not in frames.setdefault(i, []):
            frames[i].append(c.o.frame)
    on_map = sum(1 for c in placed if c.on_map)  # the backend's too: not counted as bodies'
    info: dict[str, Any] = {"observations": len(placed) - on_map, "left_out": skipped}
    info |= {"map_observations": on_map} if on_map else {}
    info["not_placed"] = sum(len(v) for v in by_frame.values()) + len(late_chains) - len(placed)
    if placed:
        frames = _solve(bg, placed, frames, cameras, owner, info, joint)
    info["seconds"] = time.perf_counter() - t0
    sol = _solution(bg, placed, frames, owner, info)
    sol.used = {(c.o.frame, c.o.camera, c.o.tag_id) for c in placed}
    if marginals and placed and not bg.amnesia:
        _add_marginals(sol, bg, placed, cameras)
    return sol


def _solve(
    bg: BodyGraph,
    placed: list[Chain],
    frames: dict[int, list[int]],
    cameras: dict[str, CameraModel],
    owner: Callable[[int], str | None],
    info: dict[str, Any],
    joint: JointMap | None = None,
) -> dict[int, list[int]]:
    """Solve the placed chains (frame by frame with amnesia, else together; then with
    ``joint`` the map's problem with them, :func:`~tagslam.backends.graph_joint.solve_joint`);
    per body its frames with a pose: ``frames``, and with odometry every frame of it
    (:meth:`BodyGraph.carried`)."""
    if bg.amnesia:  # frames apart: one damping per frame, not one for the run
        info["cost_after"] = _solve_frame_by_frame(bg, placed, cameras, owner, info)
        return bg.carried(frames)  # the frames unseen: the odometry from the last solved
    if bg.odometry:  # each frame settles on its own views before the odometry ties them
        _solve_together(bg, bg.kept(), placed, cameras, {})  # (tests/test_body_odometry.py)
        frames = bg.carried(frames)  # the frames unseen: variables tied by the odometry
    bg.motion_factors(frames)
    info["cost_after"] = _solve_together(bg, bg.kept(), placed, cameras, info)
    if joint is not None:
        problem = functools.partial(BodyProblem, cameras=cameras, cfg=bg.cfg)
        bg.joint = solve_joint(bg, placed, problem, joint, info)
    return frames


def _add_marginals(
    sol: BodiesSolution, bg: BodyGraph, chains: list[Chain], cameras: dict[str, CameraModel]
) -> None:
    """The marginals of the problem linearised at the solution (robust weights there): each
    body pose's, and each calibrated ``T_rig_cam``'s from the joint of the rig ``r`` and the
    camera ``c`` = ``T_world_cam``: ``T_rig_cam Exp(d) = Exp(-a) T_rig_cam Exp(b)`` gives
    ``d = b - Ad(T_rig_cam^-1) a``."""
    kept = bg.kept()
    prob = BodyProblem(kept, chains, cameras, bg.cfg)
    used = {int(k) for c in chains for k in c.keys if k >= 0}
    values = gtsam.Values()
    for k in sorted(used.union(*(kept.at(i).keys() for i in range(kept.size())))):
        values.insert(k, bg.values.atPose3(k))
    m = gtsam.Marginals(prob.linearize(values), values)
    for name, track in sol.bodies.items():
        i = bg.body_index[name]
        track.covariance = {f: m.marginalCovariance(B(i, f)) for f in track.T_world_body}
    r = int(gtsam.symbol("r", 0))
    for name, (i, _, _) in bg.calibrated.items():
        c = int(gtsam.symbol("c", i))
        if not (values.exists(c) and values.exists(r)):
            continue
        joint = m.jointMarginalCovariance(gtsam.KeyVector([r, c]))
        J = np.hstack([-pose3(inv_T(sol.T_rig_cam[name])).AdjointMap(), np.eye(6)])
        C = np.block([[joint.at(r, r), joint.at(r, c)], [joint.at(c, r), joint.at(c, c)]])
        sol.T_rig_cam_covariance[name] = J @ C @ J.T


def _solve_together(
    bg: BodyGraph,
    kept: gtsam.NonlinearFactorGraph,
    chains: list[Chain],
    cameras: dict[str, CameraModel],
    info: dict[str, Any],
) -> float:
    """Levenberg-Marquardt over ``kept`` and ``chains`` from ``bg.values``, whose variables
    of these factors it updates; the final cost."""
    used = {int(k) for c in chains for k in c.keys if k >= 0}
    keys = sorted(used.union(*(kept.at(i).keys() for i in range(kept.size()))))
    values = gtsam.Values()
    for k in keys:
        values.insert(k, bg.values.atPose3(k))
    prob = BodyProblem(kept, chains, cameras, bg.cfg)
    cost = prob.cost(values)
    info["cost_before"] = info.get("cost_before", 0.0) + cost
    lm = cast(Any, levenberg_marquardt)  # it needs only cost() and linearize()
    values, cost, _, _ = lm(prob, values, cost, keys, bg.cfg.backend, info)
    for k in keys:
        bg.values.update(k, values.atPose3(k))
    return float(cost)


def _solve_frame_by_frame(
    bg: BodyGraph,
    chains: list[Chain],
    cameras: dict[str, CameraModel],
    owner: Callable[[int], str | None],
    info: dict[str, Any],
) -> float:
    """Amnesia, as TagSLAM runs it: frame after frame, each alone from its priors, a body's
    pose tied to its last frame's solution, pinned (1 mm, 1 mrad), by its odometry's step
    from that frame where both have odometry (the pin added in quadrature per frame between,
    as TagSLAM pins every frame's), else by the fake odometry (sigmas added in quadrature)."""
    by_frame: dict[int, list[Chain]] = {}
    for c in chains:
        by_frame.setdefault(c.o.frame, []).append(c)
    last: dict[int, tuple[int, np.ndarray]] = {}  # body -> its last solved frame and pose
    total = 0.0
    for frame in sorted(by_frame):
        cs = by_frame[frame]
        keys = {int(k) for c in cs for k in c.keys if k >= 0}
        keys |= {bg.rig_key(frame)} if bg.static else set()  # a calibrated camera's prior
        kept = bg.priors_within(keys)
        bodies = {bg.body_index[owner(c.o.tag_id) or ""] for c in cs if not c.on_map}
        for i in bodies & set(last):
            m = bg.cfg.bodies.moving[i]
            f0, T0 = last[i]
            step = bg.odometry_step(i, f0, frame, PINNED)
            if step is not None:
                noise = noise_from_sigmas(step[1], step[2])
                kept.add(gtsam.PriorFactorPose3(B(i, frame), pose3(T0 @ step[0]), noise))
            elif m.motion_sigma_rot > 0 and m.motion_sigma_trans > 0:
                noise = noise_from_sigmas(
                    float(np.hypot(m.motion_sigma_rot, PINNED)),
                    float(np.hypot(m.motion_sigma_trans, PINNED)),
                )
                kept.add(gtsam.PriorFactorPose3(B(i, frame), pose3(T0), noise))
        total += _solve_together(bg, kept, cs, cameras, info)
        for i in bodies:
            last[i] = (frame, bg.values.atPose3(B(i, frame)).matrix())
    return total


def _solution(
    bg: BodyGraph,
    placed: list[Chain],
    frames: dict[int, list[int]],
    owner: Callable[[int], str | None],
    info: dict[str, Any],
) -> BodiesSolution:
    v = bg.values
    bodies = {m.name: BodyTrack(m.name) for m in bg.cfg.bodies.moving}
    sol_map: dict[int, np.ndarray] = {}
    rig: dict[int, np.ndarray] = {}
    for c in sorted(placed, key=lambda c: c.o.frame):
        if c.on_map:  # the rig's pose of its frame, and the map tag's copy (the last kept)
            sol_map[c.o.tag_id] = v.atPose3(c.keys[3]).matrix()
            rig[c.o.frame] = v.atPose3(c.keys[0]).matrix()
            continue
        track = bodies[owner(c.o.tag_id) or ""]
        track.observations += 1
        track.T_body_tag[c.o.tag_id] = v.atPose3(c.keys[3]).matrix()
    for m in bg.cfg.bodies.moving:
        i = bg.body_index[m.name]
        bodies[m.name].T_world_body = {
            f: v.atPose3(B(i, f)).matrix() for f in sorted(frames.get(i, []))
        }
    sol = BodiesSolution(bodies, info=info, T_world_rig_frames=rig, map_tags=sol_map)
    if bg.joint is not None:  # the map's variables the joint solve moved
        sol.T_world_rig_frames, sol.map_tags = bg.joint.T_world_rig, bg.joint.T_world_tag
        sol.T_rig_cam, sol.joint = dict(bg.joint.T_robot_cam), bg.joint
    if bg.static:
        last = max((c.o.frame for c in placed), default=0)
        r = int(gtsam.symbol("r", bg._copy(last)))
        sol.T_world_rig = v.atPose3(r).matrix() if v.exists(r) else bg.T_world_rig_prior
        for name, (i, T_rc, _) in bg.calibrated.items():
            k = int(gtsam.symbol("c", bg._copy(last) * _CAM_STRIDE + i))
            sol.T_rig_cam[name] = (
                inv_T(sol.T_world_rig) @ v.atPose3(k).matrix() if v.exists(k) else T_rc
            )
    for name, t in bodies.items():
        log.info(
            "body %s: %d frames, %d tags, %d observations (%.1f s)",
            name,
            len(t.T_world_body),
            len(t.T_body_tag),
            t.observations,
            info["seconds"],
        )
    return sol
