"""An AMCL-style Monte Carlo localizer, the laser baseline: ``tagslam baseline mcl SEQUENCE``.

The paper compares tag-based localization with the robot's AMCL particle filter. This is that
filter, following ROS AMCL's documented behaviour and defaults (http://wiki.ros.org/amcl) and
its implementation (``amcl_node.cpp``, ``pf/pf.c``, ``sensors/amcl_odom.cpp``,
``sensors/amcl_laser.cpp``), in numpy over all particles at once, seeded.

Per scan (``laser/scans.csv``, with ``T_odom_robot`` of ``odometry.csv`` at its stamp):

* the filter updates only once the odometry has moved ``update_min_d`` in x or y (odom frame,
  as AMCL tests ``|dx|``, ``|dy|``) or turned ``update_min_a`` since the last update; the first
  scan always updates (without motion);
* motion: ``sample_motion_model_odometry`` (Probabilistic Robotics table 5.6), AMCL "diff":
  ``sd_rot1 = sqrt(a1 rot1^2 + a2 trans^2)``, ``sd_trans = sqrt(a3 trans^2 + a4 (rot1^2 +
  rot2^2))``, ``sd_rot2 = sqrt(a1 rot2^2 + a2 trans^2)`` (rotations folded to the nearer of
  forward and backward, ``rot1 = 0`` under 1 cm of travel);
* sensor: AMCL's likelihood field. Of the scan's beams every ``(N-1) // (laser_max_beams-1)``-th
  is used; readings at or beyond ``range_max`` (NaN and inf are read as ``range_max``) and at or
  below ``range_min`` are skipped. A beam's end point at distance ``z`` from the nearest
  occupied cell (:func:`cv2.distanceTransform` of the map once, capped at
  ``laser_likelihood_max_dist``; off the map ``z`` is that cap) gives ``pz = z_hit exp(-z^2 /
  2 sigma_hit^2) + z_rand / range_max``, and a particle's weight is multiplied by ``1 + sum
  pz^3`` (AMCL's "ad-hoc weighting scheme", not the product of Probabilistic Robotics);
* every ``resample_interval``-th update resamples: KLD-adaptive (Fox 2003, AMCL's
  ``pf_resample_limit`` with its histogram of 0.5 m x 0.5 m x 10 deg and ``kld_z`` used as the
  normal quantile, as AMCL does) and low-variance (systematic). AMCL draws multinomially because
  the count is only known as it draws; here the count is found on a shuffled systematic draw of
  ``max_particles``, then that many are drawn systematically;
* recovery (Augmented MCL, Probabilistic Robotics table 8.3): ``w_slow``, ``w_fast`` follow
  the scan's average likelihood with ``recovery_alpha_slow``, ``recovery_alpha_fast``; a
  resample replaces each particle with probability ``max(0, 1 - w_fast / w_slow)`` by a random
  pose in the map's free space, then resets both (as AMCL). AMCL's defaults are 0 (disabled);
  we enable them with the values its documentation suggests (0.001, 0.1) because a baseline
  that cannot recover from a lost track would be compared unfairly, and say so in the report.
  The average likelihood is the prior-weighted mean of the particles' factors, where AMCL also
  divides by the particle count, which would tie recovery to KLD's count changes;
* collapse: a total weight of zero or not finite, or an effective sample size under
  ``collapse_ess_fraction`` of the particles, resets the weights to uniform, resamples at once
  and injects at least ``collapse_inject_fraction`` random particles (recorded as a recovery);
* the pose estimate, after each resample and at the first update, is AMCL's: the weighted mean
  of the heaviest cluster of the histogram (bins connected through their 26 neighbours), yaw as
  the angle of the mean unit vector. It fixes ``T_map_odom``; between updates the pose follows
  the odometry, ``T_world_robot = T_map_odom T_odom_robot`` (what AMCL's tf gives).

The map frame is the world frame of the map (``map/map.yaml``), i.e. the ground truth's:
results are evaluated without alignment (``map_frame: given_map``).

Initial pose: ``initial_pose`` [x, y, yaw] (m, m, rad) or, by default, the ground truth's pose
at the first scan ("known start", flagged in the report), with AMCL's initial covariance
(``initial_cov_xx``, ``yy``, ``aa``) and ``max_particles`` particles.

Output folder (read by ``tagslam evaluate`` and ``tagslam compare`` like optimize's)::

    trajectory.tum        T_world_robot at every camera frame stamp (frames.csv)
    tags.yaml             empty (no tags)
    report.json           method/backend mcl, sequence, map, initial pose, counts, recoveries,
                          timings, settings (and the ground-truth metrics with ground truth)
    config.resolved.yaml  backend.name: mcl, mcl: every setting, seed, map
    mcl_updates.csv       one row per filter update: frame, stamp, particles, ess, w_avg,
                          w_slow, w_fast, resampled, injected, x, y, yaw, sigma_x, sigma_y,
                          sigma_yaw_deg (heaviest cluster), update_ms
    evaluation.json + PNG plots, with ground truth
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from tagslam.core.config import dataclass_from_dict
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import wrap_angle, yaw_of
from tagslam.io.laser import LaserInfo, OccupancyMap

log = logging.getLogger(__name__)

METHOD = "mcl"
MAP_FRAME = "given_map"
UPDATES_FILE = "mcl_updates.csv"
_HOW_TO = "make the sequence with `tagslam simulate SCENARIO --out DIR --with-laser`"
_KEY_OFFSET, _KEY_BITS = 1 << 19, 20  # histogram bin codes: 20 bits per axis in an int64


@dataclass
class MclConfig:
    """The filter's settings: AMCL's parameter names and defaults unless stated.

    ``laser_min_range`` / ``laser_max_range`` <= 0 take the laser's own (as AMCL's -1).
    ``initial_pose`` None: the ground truth's pose at the first scan.
    """

    min_particles: int = 100
    max_particles: int = 5000
    kld_err: float = 0.01
    kld_z: float = 0.99
    update_min_d: float = 0.2  # m
    update_min_a: float = math.pi / 6.0  # rad
    resample_interval: int = 2
    # AMCL's defaults are 0.0 (disabled); its documentation's suggested values, enabled (see above).
    recovery_alpha_slow: float = 0.001
    recovery_alpha_fast: float = 0.1
    initial_pose: list[float] | None = None  # [x, y, yaw] m, m, rad
    initial_cov_xx: float = 0.5 * 0.5  # m^2
    initial_cov_yy: float = 0.5 * 0.5  # m^2
    initial_cov_aa: float = (math.pi / 12.0) ** 2  # rad^2
    odom_model_type: str = "diff"
    odom_alpha1: float = 0.2
    odom_alpha2: float = 0.2
    odom_alpha3: float = 0.2
    odom_alpha4: float = 0.2
    laser_model_type: str = "likelihood_field"
    laser_min_range: float = -1.0
    laser_max_range: float = -1.0
    laser_max_beams: int = 30
    laser_z_hit: float = 0.95
    laser_z_rand: float = 0.05
    laser_sigma_hit: float = 0.2  # m
    laser_likelihood_max_dist: float = 2.0  # m
    bin_size_xy: float = 0.5  # m, AMCL's pf_kdtree (fixed there)
    bin_size_deg: float = 10.0
    # Not AMCL's: the response to a degenerate weight set (see the module docstring).
    collapse_ess_fraction: float = 0.001
    collapse_inject_fraction: float = 0.1

    def check(self) -> None:
        """ConfigError naming the key unless these settings can be used."""

        def need(ok: bool, key: str, what: str) -> None:
            if not ok:
                raise ConfigError(f"mcl.{key}: {what}, got {getattr(self, key)!r}")

        need(self.min_particles >= 1, "min_particles", "must be at least 1")
        need(
            self.max_particles >= self.min_particles,
            "max_particles",
            "must be at least min_particles",
        )
        need(self.kld_err > 0, "kld_err", "must be positive")
        need(self.kld_z > 0, "kld_z", "must be positive")
        need(self.update_min_d >= 0, "update_min_d", "must be non-negative (m)")
        need(self.update_min_a >= 0, "update_min_a", "must be non-negative (rad)")
        need(self.resample_interval >= 1, "resample_interval", "must be at least 1")
        need(0 <= self.recovery_alpha_slow <= 1, "recovery_alpha_slow", "must be in [0, 1]")
        need(0 <= self.recovery_alpha_fast <= 1, "recovery_alpha_fast", "must be in [0, 1]")
        if self.initial_pose is not None:
            need(len(self.initial_pose) == 3, "initial_pose", "needs [x, y, yaw] (m, m, rad)")
        for k in ("initial_cov_xx", "initial_cov_yy", "initial_cov_aa"):
            need(getattr(self, k) >= 0, k, "must be non-negative")
        need(self.odom_model_type == "diff", "odom_model_type", "only 'diff' is implemented")
        for k in ("odom_alpha1", "odom_alpha2", "odom_alpha3", "odom_alpha4"):
            need(getattr(self, k) >= 0, k, "must be non-negative")
        need(
            self.laser_model_type == "likelihood_field",
            "laser_model_type",
            "only 'likelihood_field' is implemented",
        )
        need(self.laser_max_beams >= 2, "laser_max_beams", "must be at least 2")
        need(self.laser_z_hit >= 0, "laser_z_hit", "must be non-negative")
        need(self.laser_z_rand >= 0, "laser_z_rand", "must be non-negative")
        need(
            self.laser_z_hit + self.laser_z_rand > 0,
            "laser_z_hit",
            "z_hit + z_rand must be positive",
        )
        need(self.laser_sigma_hit > 0, "laser_sigma_hit", "must be positive (m)")
        need(
            self.laser_likelihood_max_dist > 0, "laser_likelihood_max_dist", "must be positive (m)"
        )
        need(self.bin_size_xy > 0, "bin_size_xy", "must be positive (m)")
        need(self.bin_size_deg > 0, "bin_size_deg", "must be positive (deg)")
        need(0 <= self.collapse_ess_fraction < 1, "collapse_ess_fraction", "must be in [0, 1)")
        need(
            0 <= self.collapse_inject_fraction <= 1, "collapse_inject_fraction", "must be in [0, 1]"
        )


def mcl_config(
    overrides: dict[str, Any] | None = None, initial_pose: str | list[float] | None = None
) -> MclConfig:
    """The defaults with ``overrides`` (``{key: value}``, as ``--set key=value`` gives; an
    ``mcl:`` level is accepted) and ``initial_pose`` (``"x,y,yaw"`` or a list); unknown keys
    and bad values are a ConfigError naming the key."""

    data = dict(overrides or {})
    if set(data) == {"mcl"} and isinstance(data["mcl"], dict):
        data = dict(data["mcl"])
    if initial_pose is not None:
        data["initial_pose"] = (
            parse_initial_pose(initial_pose)
            if isinstance(initial_pose, str)
            else list(initial_pose)
        )
    cfg = dataclass_from_dict(MclConfig, data, path="mcl")
    cfg.check()
    return cfg


def parse_initial_pose(text: str) -> list[float]:
    """``"x,y,yaw"`` (m, m, rad) -> [x, y, yaw]."""
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"--initial-pose: expected x,y,yaw (m, m, rad), got {text!r}")
    return vals


# --- the likelihood field -----------------------------------------------------------------------


@dataclass(frozen=True)
class LikelihoodField:
    """The map's per-cell beam factor ``pz^3`` (flattened row-major (H*W,), plus one entry for
    off the map), and the centres (K, 2) of its free cells (random poses are drawn there)."""

    grid: OccupancyMap
    pz3: np.ndarray
    free_xy: np.ndarray


def likelihood_field(grid: OccupancyMap, cfg: MclConfig, range_max: float) -> LikelihoodField:
    """AMCL's ``map_update_cspace`` + the likelihood-field beam factor, computed once."""

    src = np.where(grid.occupied, 0, 255).astype(np.uint8)
    dist = (
        cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64)
        * grid.resolution
    )
    dmax = cfg.laser_likelihood_max_dist
    dist = np.minimum(dist, dmax)
    if not grid.occupied.any():
        dist[:] = dmax
    denom = 2.0 * cfg.laser_sigma_hit**2
    rand = cfg.laser_z_rand / range_max
    pz = cfg.laser_z_hit * np.exp(-(dist**2) / denom) + rand
    off = cfg.laser_z_hit * math.exp(-(dmax**2) / denom) + rand
    pz3 = np.concatenate([(pz**3).ravel(), [off**3]])
    j, i = np.nonzero(grid.free)
    return LikelihoodField(grid=grid, pz3=pz3, free_xy=grid.cell_centres(i, j))


# --- the particle filter ------------------------------------------------------------------------


def systematic_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices drawn by low-variance (systematic) resampling (Probabilistic Robotics
    table 4.4): one uniform offset, ``n`` equally spaced pointers into the cumulative weights."""
    if n <= 0:
        return np.zeros(0, np.int64)
    c = np.cumsum(weights)
    c /= c[-1]
    u = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(c, u, side="right"), len(weights) - 1)


def kld_limit(k: np.ndarray, cfg: MclConfig) -> np.ndarray:
    """AMCL's ``pf_resample_limit``: particles needed for ``k`` occupied bins (Fox 2003,
    Wilson-Hilferty), clipped to [min, max]; ``k <= 1`` gives ``max_particles`` as AMCL's does."""
    k = np.asarray(k, float)
    km1 = np.maximum(k - 1.0, 1.0)
    b = 2.0 / (9.0 * km1)
    x = 1.0 - b + np.sqrt(b) * cfg.kld_z
    n = np.ceil(km1 / (2.0 * cfg.kld_err) * x**3)
    n = np.clip(n, cfg.min_particles, cfg.max_particles)
    return np.where(k <= 1, cfg.max_particles, n).astype(np.int64)


def bin_codes(poses: np.ndarray, cfg: MclConfig) -> np.ndarray:
    """(N,) int64 code of each pose's histogram bin (x, y, yaw as AMCL's kd-tree: yaw unwrapped)."""
    s = np.array([cfg.bin_size_xy, cfg.bin_size_xy, math.radians(cfg.bin_size_deg)])
    k = np.floor(poses / s).astype(np.int64) + _KEY_OFFSET
    k = np.clip(k, 0, (1 << _KEY_BITS) - 1)
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


_NEIGHBOURS = np.array(
    [
        (dx << (2 * _KEY_BITS)) + (dy << _KEY_BITS) + da
        for dx, dy, da in itertools.product((-1, 0, 1), repeat=3)
        if (dx, dy, da) != (0, 0, 0)
    ],
    np.int64,
)


def cluster_labels(codes: np.ndarray) -> np.ndarray:
    """(N,) cluster of each particle: bins joined through their 26 neighbours (AMCL's
    ``pf_kdtree_cluster``), by label propagation with pointer jumping."""
    U, inv = np.unique(codes, return_inverse=True)
    K = len(U)
    ei, ej = [], []
    for off in _NEIGHBOURS:
        nb = U + off
        pos = np.minimum(np.searchsorted(U, nb), K - 1)
        m = U[pos] == nb
        ei.append(np.nonzero(m)[0])
        ej.append(pos[m])
    a, b = np.concatenate(ei), np.concatenate(ej)
    labels = np.arange(K)
    while True:
        new = labels.copy()
        np.minimum.at(new, a, labels[b])
        new = new[new]
        if np.array_equal(new, labels):
            break
        labels = new
    _, dense = np.unique(labels, return_inverse=True)
    return dense[inv]


@dataclass
class Hypothesis:
    """The heaviest cluster: pose (x, y, yaw), weight share, spread (sigma x, y m; yaw rad)."""

    pose: np.ndarray
    weight: float
    sigma_xy: np.ndarray
    sigma_yaw: float
    clusters: int


class ParticleFilter:
    """AMCL's ``pf_t`` over (N, 3) poses [x, y, yaw] in the map frame (yaw not wrapped, as AMCL
    adds the motion's rotations to it) with normalised weights (N,)."""

    def __init__(
        self, cfg: MclConfig, field: LikelihoodField, laser: LaserInfo, rng: np.random.Generator
    ) -> None:
        self.cfg, self.field, self.laser, self.rng = cfg, field, laser, rng
        self.poses = np.zeros((0, 3))
        self.weights = np.zeros(0)
        self.w_slow = self.w_fast = 0.0
        B = laser.beams
        step = max(1, (B - 1) // (cfg.laser_max_beams - 1))
        self.beam_index = np.arange(0, B, step)
        self.range_max = cfg.laser_max_range if cfg.laser_max_range > 0 else laser.range_max
        self.range_min = max(laser.range_min, cfg.laser_min_range)
        T = laser.T_robot_laser
        self.mount = np.array([T[0, 3], T[1, 3], yaw_of(T[:3, :3])])

    @property
    def count(self) -> int:
        return len(self.weights)

    def init_gaussian(self, mean: np.ndarray, cov_diag: np.ndarray) -> None:
        n = self.cfg.max_particles
        self.poses = (
            np.asarray(mean, float)[None]
            + self.rng.standard_normal((n, 3)) * np.sqrt(cov_diag)[None]
        )
        self.weights = np.full(n, 1.0 / n)
        self.w_slow = self.w_fast = 0.0

    def random_poses(self, n: int) -> np.ndarray:
        """AMCL's uniform pose generator: a free cell's centre, yaw uniform in [-pi, pi)."""
        free = self.field.free_xy
        k = self.rng.integers(0, len(free), n)
        yaw = self.rng.uniform(-math.pi, math.pi, n)
        return np.column_stack([free[k], yaw])

    def motion(self, old: np.ndarray, new: np.ndarray) -> None:
        """AMCL "diff" odometry model from odometry pose ``old`` to ``new`` (x, y, yaw)."""
        c = self.cfg
        dx, dy = new[0] - old[0], new[1] - old[1]
        trans = math.hypot(dx, dy)
        rot1 = 0.0 if trans < 0.01 else float(wrap_angle(math.atan2(dy, dx) - old[2]))
        rot2 = float(wrap_angle(wrap_angle(new[2] - old[2]) - rot1))
        # A step backwards is a small rotation and a negative translation, not a half turn.
        r1n = min(abs(rot1), abs(float(wrap_angle(rot1 - math.pi))))
        r2n = min(abs(rot2), abs(float(wrap_angle(rot2 - math.pi))))
        n = self.count
        e = self.rng.standard_normal((n, 3))
        rot1_hat = rot1 - e[:, 0] * math.sqrt(c.odom_alpha1 * r1n**2 + c.odom_alpha2 * trans**2)
        trans_hat = trans - e[:, 1] * math.sqrt(
            c.odom_alpha3 * trans**2 + c.odom_alpha4 * (r1n**2 + r2n**2)
        )
        rot2_hat = rot2 - e[:, 2] * math.sqrt(c.odom_alpha1 * r2n**2 + c.odom_alpha2 * trans**2)
        heading = self.poses[:, 2] + rot1_hat
        self.poses[:, 0] += trans_hat * np.cos(heading)
        self.poses[:, 1] += trans_hat * np.sin(heading)
        self.poses[:, 2] += rot1_hat + rot2_hat

    def beam_factors(self, ranges: np.ndarray) -> np.ndarray:
        """(N,) AMCL likelihood-field factor ``1 + sum pz^3`` of each particle for one scan."""
        r = ranges[self.beam_index]
        used = (r < self.range_max) & (r > self.range_min)
        r = r[used]
        if len(r) == 0:
            return np.ones(self.count)
        bearing = self.laser.angles[self.beam_index][used]
        rc, rs = r * np.cos(bearing), r * np.sin(bearing)
        x, y, th = self.poses[:, 0], self.poses[:, 1], self.poses[:, 2]
        mx, my, myaw = self.mount
        c, s = np.cos(th), np.sin(th)
        lx, ly = x + c * mx - s * my, y + s * mx + c * my
        cl, sl = np.cos(th + myaw), np.sin(th + myaw)
        hx = lx[:, None] + cl[:, None] * rc[None] - sl[:, None] * rs[None]
        hy = ly[:, None] + sl[:, None] * rc[None] + cl[:, None] * rs[None]
        g = self.field.grid
        H, W = g.cells.shape
        i = np.floor((hx - g.origin_xy[0]) / g.resolution).astype(np.int64)
        j = np.floor((hy - g.origin_xy[1]) / g.resolution).astype(np.int64)
        inside = (i >= 0) & (i < W) & (j >= 0) & (j < H)
        flat = np.where(inside, j * W + i, H * W)
        return 1.0 + self.field.pz3[flat].sum(axis=1)

    def sensor(self, ranges: np.ndarray) -> tuple[float, float, bool]:
        """Weigh the particles by one scan; returns (average likelihood, effective sample size,
        collapsed). Updates ``w_slow`` and ``w_fast`` as AMCL's ``pf_update_sensor``."""
        w = self.weights * self.beam_factors(ranges)
        total = float(w.sum())
        if not (total > 0 and math.isfinite(total)):
            self.weights = np.full(self.count, 1.0 / self.count)
            return 0.0, float(self.count), True
        # The prior weights sum to 1, so the total is the scan's average likelihood.
        w_avg = total
        a_s, a_f = self.cfg.recovery_alpha_slow, self.cfg.recovery_alpha_fast
        self.w_slow = w_avg if self.w_slow == 0.0 else self.w_slow + a_s * (w_avg - self.w_slow)
        self.w_fast = w_avg if self.w_fast == 0.0 else self.w_fast + a_f * (w_avg - self.w_fast)
        self.weights = w / total
        ess = float(1.0 / np.sum(self.weights**2))
        return w_avg, ess, ess < self.cfg.collapse_ess_fraction * self.count

    def resample(self, min_inject: float = 0.0) -> tuple[int, float]:
        """KLD-adaptive low-variance resampling with random injection; returns (injected
        particles, injection probability)."""
        cfg = self.cfg
        w_diff = 0.0
        if self.w_slow > 0 and cfg.recovery_alpha_slow > 0 and cfg.recovery_alpha_fast > 0:
            w_diff = max(0.0, 1.0 - self.w_fast / self.w_slow)
        w_diff = max(w_diff, min_inject)
        M = cfg.max_particles
        rand = self.rng.random(M) < w_diff
        cand = self.poses[systematic_indices(self.weights, M, self.rng)[self.rng.permutation(M)]]
        n_rand_all = int(rand.sum())
        if n_rand_all:
            cand[rand] = self.random_poses(n_rand_all)
        # AMCL's loop: draw until the count exceeds the KLD limit of the bins filled so far.
        _, first = np.unique(bin_codes(cand, cfg), return_index=True)
        flag = np.zeros(M, np.int64)
        flag[first] = 1
        leaves = np.cumsum(flag)
        stop = np.nonzero(np.arange(1, M + 1) > kld_limit(leaves, cfg))[0]
        n = int(stop[0]) + 1 if len(stop) else M
        n_rand = int(rand[:n].sum())
        drawn = self.poses[systematic_indices(self.weights, n - n_rand, self.rng)]
        self.poses = np.concatenate([drawn, cand[:n][rand[:n]]], axis=0)
        self.weights = np.full(n, 1.0 / n)
        if w_diff > 0:  # AMCL: "to avoid spiraling off into complete randomness"
            self.w_slow = self.w_fast = 0.0
        return n_rand, w_diff

    def hypothesis(self) -> Hypothesis:
        """AMCL's estimate: the weighted mean of the heaviest cluster."""
        labels = cluster_labels(bin_codes(self.poses, self.cfg))
        w = self.weights
        cw = np.bincount(labels, weights=w)
        best = int(np.argmax(cw))
        m = labels == best
        wm = w[m] / cw[best]
        p = self.poses[m]
        mean_xy = wm @ p[:, :2]
        cs = wm @ np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
        var_xy = np.maximum(wm @ (p[:, :2] - mean_xy) ** 2, 0.0)
        R = min(float(np.hypot(*cs)), 1.0)
        sigma_yaw = math.sqrt(max(-2.0 * math.log(R), 0.0)) if R > 0 else math.pi
        return Hypothesis(
            pose=np.array([mean_xy[0], mean_xy[1], math.atan2(cs[1], cs[0])]),
            weight=float(cw[best]),
            sigma_xy=np.sqrt(var_xy),
            sigma_yaw=sigma_yaw,
            clusters=len(cw),
        )


# --- running it on a sequence -------------------------------------------------------------------
