"""Cameras whose extrinsic is estimated (``calibration.cameras``): ``T_robot_cam`` as a variable.

Each such camera is a variable ``c<i>`` (``T_robot_cam``, i its place in
``calibration.cameras``) of the isam2 and batch graphs; its observations are factors between the
robot pose, the camera and the tag (:func:`camera_factor`) instead of the robot-tag
``BetweenFactorPose3``: ``e = Log(T_cam_tag_measured^-1 T_robot_cam^-1 T_world_robot^-1
T_world_tag)``, the same residual in the same tangent (the measurement's right tangent), with
the observation's own covariance, so a calibrated camera's factor is the fixed one's with
``T_robot_cam`` free (``tests/test_camera_calibration.py::test_camera_factor_jacobians``).

Here: the keys, the factor, and :class:`Extrinsics`, what the graph builder knows of those
cameras over a run (their current estimate and covariance, the candidate extrinsics that
initialise them, the observations held until then). How a camera joins the graph is
:mod:`tagslam.backends.graph_cameras`'.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from tagslam.core.config import Config
from tagslam.core.geometry import T_from_pos_quat, adjoint, inv_T, mean_pose, rotation_angle
from tagslam.core.records import Observation

# Candidate extrinsics (robot pose and tag of the map, seen by the camera) from this many frames
# initialise a camera without a prior; those within INLIER_M / INLIER_DEG of their medoid are
# averaged (a misread or flipped sighting is far off).
MIN_FRAMES = 3
INLIER_M = 0.1
INLIER_DEG = 10.0
# The spread of an initial extrinsic the gate allows for until the graph's marginal replaces it
# (rad, m): a few frames' average is good to centimetres.
INIT_SIGMA_ROT = np.radians(2.0)
INIT_SIGMA_TRANS = 0.03
# A camera variable joins the graph with this weak prior at its initial value (rad, m), so that
# it is determined even when none of its first observations is kept; its information is 1e-8 of a
# single observation's.
WEAK_SIGMA_ROT = 3.0
WEAK_SIGMA_TRANS = 10.0
_FIELDS = dataclasses.fields(Observation)


def C(index: int) -> int:
    """The key of calibrated camera ``index`` (its place in ``calibration.cameras``)."""
    return gtsam.symbol("c", index)


def _chars(f: Any) -> tuple[str, ...]:
    return tuple(chr(gtsam.Symbol(k).chr()) for k in f.keys())


def camera_factor_keys(f: Any) -> tuple[int, int, int] | None:
    """(x, c, l) keys of an observation factor of a calibrated camera, else None."""
    if isinstance(f, gtsam.BetweenFactorPose3) or f is None or len(f.keys()) != 3:
        return None
    if _chars(f) != ("x", "c", "l"):
        return None
    x, c, lk = f.keys()
    return int(x), int(c), int(lk)


def camera_factor(
    x_key: int, c_key: int, l_key: int, T_cam_tag: np.ndarray, noise: gtsam.noiseModel.Base
) -> gtsam.CustomFactor:
    """``Log(M^-1 C^-1 X^-1 L)``, M the measured ``T_cam_tag``, with its Jacobians for right
    perturbations of X, C and L: with ``P = C^-1 X^-1 L`` and ``J = Jr^-1(e)``,
    ``H_x = -J Ad(L^-1 X)``, ``H_c = -J Ad(P^-1)``, ``H_l = J``."""
    M_inv = gtsam.Pose3(inv_T(np.asarray(T_cam_tag, dtype=np.float64)))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        X = values.atPose3(x_key)
        Cm = values.atPose3(c_key)
        Lm = values.atPose3(l_key)
        B = X.between(Lm)  # X^-1 L
        P = Cm.between(B)  # C^-1 X^-1 L
        e = gtsam.Pose3.Logmap(M_inv.compose(P))
        if H is not None:
            J = gtsam.Pose3.LogmapDerivative(e)
            H[0] = -J @ B.inverse().AdjointMap()
            H[1] = -J @ P.inverse().AdjointMap()
            H[2] = J
        return e

    return gtsam.CustomFactor(noise, [x_key, c_key, l_key], error)


def _allclose(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.allclose(a, b)`` of finite arrays (its tolerances), without its per-call cost."""
    return bool((np.abs(a - b) <= 1e-8 + 1e-5 * np.abs(b)).all())


def observation_keys(f: Any) -> tuple[int, int] | None:
    """(x, l) of any observation factor: a robot-tag ``BetweenFactorPose3`` or a calibrated
    camera's three-key factor."""
    if isinstance(f, gtsam.BetweenFactorPose3):
        k1, k2 = f.keys()
        c1, c2 = chr(gtsam.Symbol(k1).chr()), chr(gtsam.Symbol(k2).chr())
        if (c1, c2) == ("x", "l"):
            return int(k1), int(k2)
        if (c1, c2) == ("l", "x"):
            return int(k2), int(k1)
        return None
    xcl = camera_factor_keys(f)
    return (xcl[0], xcl[2]) if xcl is not None else None


@dataclass
class CameraState:
    """One camera being calibrated over a run."""

    index: int
    name: str
    prior: tuple[np.ndarray, np.ndarray] | None  # (T_robot_cam, 6x6 covariance [rot; trans])
    T: np.ndarray | None = None  # the current estimate (None: not initialised yet)
    cov: np.ndarray | None = None  # its covariance as the gate uses it
    cov_frames: int = -1  # frames in the graph when cov was last refreshed
    in_graph: bool = False  # its variable is in the backend's values
    inserted: bool = False  # its variable was handed to the backend (in_graph from the next frame)
    init_frame: int | None = None
    candidates: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (frame, T_robot_cam)
    held: list[tuple[float, Observation]] = field(default_factory=list)  # (stamp, obs) until then

    @property
    def key(self) -> int:
        return C(self.index)


def _prior(c: Any) -> tuple[np.ndarray, np.ndarray] | None:
    if c.position is None:
        return None
    T = T_from_pos_quat(np.array(c.position, dtype=float), np.array(c.orientation, dtype=float))
    if c.covariance is not None:
        cov = np.array(c.covariance, dtype=float).reshape(6, 6)
        cov = 0.5 * (cov + cov.T)
    else:
        cov = np.diag([c.sigma_rot**2] * 3 + [c.sigma_trans**2] * 3)
    return T, cov


class Extrinsics:
    """The cameras of ``calibration.cameras`` over a run (see the module docstring)."""

    def __init__(self, cfg: Config) -> None:
        self.cameras = {
            c.name: CameraState(i, c.name, _prior(c)) for i, c in enumerate(cfg.calibration.cameras)
        }
        # the observations as the detection made them, by (frame, tag, camera): the factor's
        # measurement and covariance (the builder's copy carries the extrinsic's spread too)
        self._raw: dict[tuple[int, int, str], Observation] = {}
        self.revisit = False  # a camera joined: the frames kept for later may be placed now

    def take_revisit(self) -> bool:
        """Whether a camera joined since the last call (the backend then revisits kept frames)."""
        out, self.revisit = self.revisit, False
        return out

    def __bool__(self) -> bool:
        return bool(self.cameras)

    def get(self, name: str) -> CameraState | None:
        return self.cameras.get(name)

    def variable(self, name: str) -> CameraState | None:
        """The camera's state when its observations are factors on its variable, else None."""
        cam = self.cameras.get(name)
        return cam if cam is not None and cam.T is not None else None

    def current(self, cam: CameraState, estimate: Callable[[int], np.ndarray]) -> np.ndarray:
        """``T_robot_cam`` now: the graph's estimate once its variable is in it."""
        assert cam.T is not None
        if cam.in_graph:
            with contextlib.suppress(RuntimeError):
                cam.T = estimate(cam.key)
        return cam.T

    def in_robot(self, o: Observation, cam: CameraState, T_robot_cam: np.ndarray) -> Observation:
        """``o`` through the camera's extrinsic now: ``T_robot_tag = T_robot_cam T_cam_tag``,
        its covariance widened by the extrinsic's (carried into the tag's right tangent), so the
        gate allows for it. The detection's own is kept for the factor."""
        return dataclasses.replace(o, **self._in_robot_fields(o, cam, T_robot_cam))

    def in_robot_many(
        self, obs: list[Observation], cam: CameraState, T_robot_cam: np.ndarray
    ) -> list[Observation]:
        """:meth:`in_robot` of each of ``obs``, checked as one batch (``Observation.many``: the
        same numbers and checks, numpy's per-call cost shared)."""
        rows = [
            {f.name: getattr(o, f.name) for f in _FIELDS}
            | self._in_robot_fields(o, cam, T_robot_cam)
            for o in obs
        ]
        return Observation.many(rows)

    def _in_robot_fields(
        self, o: Observation, cam: CameraState, T_robot_cam: np.ndarray
    ) -> dict[str, Any]:
        """The fields :meth:`in_robot` replaces (and ``o`` kept as the raw measurement)."""
        self._raw[(o.frame, o.tag_id, o.camera)] = o
        C_ext = cam.cov if cam.cov is not None else np.zeros((6, 6))

        def widened(T_cam_tag: np.ndarray, cov: np.ndarray) -> np.ndarray:
            Ad = adjoint(inv_T(T_cam_tag))
            out = cov + Ad @ C_ext @ Ad.T
            return 0.5 * (out + out.T)

        alt = None
        if o.T_cam_tag_alt is not None and o.covariance_alt is not None:
            alt = widened(o.T_cam_tag_alt, o.covariance_alt)
        return {
            "T_robot_tag": T_robot_cam @ o.T_cam_tag,
            "covariance": widened(o.T_cam_tag, o.covariance),
            "covariance_alt": alt,
        }

    def measurement_covariance(self, o: Observation) -> np.ndarray:
        """The detection's own covariance of ``o``'s measured solution (``o`` may be flipped)."""
        raw = self._raw.get((o.frame, o.tag_id, o.camera))
        if raw is None:
            return o.covariance
        if _allclose(raw.T_cam_tag, o.T_cam_tag) or raw.covariance_alt is None:
            return raw.covariance
        return raw.covariance_alt

    def candidate(
        self,
        cam: CameraState,
        frame: int,
        T_world_robot: np.ndarray,
        o: Observation,
        T_world_tag: np.ndarray,
    ) -> None:
        """The extrinsic one sighting gives: ``T_robot_cam = T_world_robot^-1 T_world_tag
        T_cam_tag^-1``."""
        cam.candidates.append((frame, inv_T(T_world_robot) @ T_world_tag @ inv_T(o.T_cam_tag)))

    def initial(self, cam: CameraState) -> np.ndarray | None:
        """The initial extrinsic from the candidates once ``MIN_FRAMES`` frames gave some: the
        mean of those near their medoid (None: not yet, or too few agree)."""
        if len({f for f, _ in cam.candidates}) < MIN_FRAMES:
            return None
        Ts = [T for _, T in cam.candidates]
        P = np.array([T[:3, 3] for T in Ts])
        dist = np.linalg.norm(P[:, None] - P[None], axis=2)
        medoid = Ts[int(np.argmin(np.median(dist, axis=1)))]
        near = [
            T
            for T in Ts
            if np.linalg.norm(T[:3, 3] - medoid[:3, 3]) < INLIER_M
            and np.degrees(rotation_angle(medoid[:3, :3].T @ T[:3, :3])) < INLIER_DEG
        ]
        frames = {f for f, T in cam.candidates if any(T is n for n in near)}
        if len(frames) < MIN_FRAMES:
            return None
        return mean_pose(near)

    def keys(self) -> dict[int, str]:
        """c key -> camera name, of the cameras whose variable is in the graph."""
        return {c.key: c.name for c in self.cameras.values() if c.inserted}

    def results(
        self,
        values: gtsam.Values,
        marginal: Callable[[int, str], np.ndarray | None],
        used: list[Observation],
    ) -> dict[str, dict[str, Any]]:
        """Per camera: the estimated ``T_robot_cam``, its 6x6 marginal ([rot; trans], right
        tangent; None where there is none), the observations it entered with; a camera never
        initialised has ``T_robot_cam`` None and ``observations_held``."""
        out: dict[str, dict[str, Any]] = {}
        for name, cam in self.cameras.items():
            n = sum(1 for o in used if o.camera == name)
            if cam.inserted and values.exists(cam.key):
                out[name] = {
                    "T_robot_cam": values.atPose3(cam.key).matrix(),
                    "covariance": marginal(cam.key, f"camera {name}'s extrinsic"),
                    "observations": n,
                    "initialised_at_frame": cam.init_frame,
                    "prior": cam.prior is not None,
                }
            else:
                out[name] = {
                    "T_robot_cam": None,
                    "covariance": None,
                    "observations": 0,
                    "observations_held": len(cam.held),
                    "prior": cam.prior is not None,
                }
        return out
