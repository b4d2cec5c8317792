"""The PNG plots of an evaluation: one or several methods against one ground truth.

Three follow the paper's figures (Goo et al., "Visual Localization through Fiduciary Markers
and Particle Filter Drift Calculation"), on the checkpoints of
:func:`tagslam.eval.metrics.paper_drift`:

* ``localization.png`` (Figure 7, "Overall localization values"): the robot position at each
  checkpoint k along the travelled axis (the principal axis of the true checkpoints), truth and
  methods; a path that is not line-like (a loop) gets two panels, x and y.
* ``step_residual.png`` (Figure 8, "Individual residual error"): ``e_k`` per step, cm.
* ``cumulative_error.png`` (Figure 9, "Cumulative error"): ``sum e_k``, cm, with each method's cm/m.

and two of our own:

* ``map_topdown.png``: true and aligned trajectories and tag maps seen from above; a tag is a
  segment along its plane and an arrow along its normal, with its 3-sigma position ellipse
  (exaggerated by a stated factor, being mm-sized on a map of metres).
* ``error_vs_distance.png``: the position error of every associated pose against the distance
  travelled.

Checkpoint k is an index into the union of all methods' checkpoint stamps, so a stop that one
method skipped (no pose there) does not shift the others. Figures are ``matplotlib.figure.Figure``
on an Agg canvas, under matplotlib's default style: pyplot is never used.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tagslam.core.records import Evaluation, GroundTruth

if TYPE_CHECKING:
    from collections.abc import Callable

    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger(__name__)

PLOT_FILES = (
    "localization.png",
    "step_residual.png",
    "cumulative_error.png",
    "map_topdown.png",
    "error_vs_distance.png",
)
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
DPI = 110
LINE_LIKE = 0.2  # second singular value of the true checkpoints' xy below this share of the first
ELLIPSE_SIGMA = 3.0
ELLIPSE_SHARE = 0.02  # the largest ellipse's semi-axis is drawn at this share of the map extent


def colour(i: int) -> str:
    """The colour of the i-th method, the same in every plot."""
    return PALETTE[i % len(PALETTE)]


def write_plots(
    out: Path, gt: GroundTruth, evaluations: list[Evaluation], prefix: str = ""
) -> list[Path]:
    """Write the five PNGs into `out` (which exists) and return their paths."""
    import matplotlib.style

    out = Path(out)
    makers = (_localization, _step_residual, _cumulative_error, _map_topdown, _error_vs_distance)
    paths = []
    with matplotlib.style.context("default"):
        for name, make in zip(PLOT_FILES, makers):
            path = out / f"{prefix}{name}"
            _save(make(gt, evaluations), path)
            paths.append(path)
    log.debug("wrote %d plots into %s", len(paths), out)
    return paths


# --- helpers ------------------------------------------------------------------------------------


def _figure(size: tuple[float, float] = (8.0, 5.0)) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    """Render to a temporary PNG beside ``path``, then rename: never a half-written plot."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=DPI)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        fig.clear()


def _finish(ax: Axes, xlabel: str, ylabel: str, has_data: bool, legend: bool = True) -> None:
    from matplotlib.ticker import MaxNLocator

    if xlabel.startswith("checkpoint"):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.4)
    if not has_data:
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="0.4")
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small")


def _xyz(a: Any) -> np.ndarray:
    return np.asarray(a, float).reshape(-1, 3)


def _checkpoint_index(evaluations: list[Evaluation]) -> list[np.ndarray]:
    """Per method, the index k of each of its checkpoints in the union of all checkpoint stamps."""
    stamps = [
        np.round(np.asarray(ev.track.checkpoint_stamps, float).ravel(), 6) for ev in evaluations
    ]
    union = np.unique(np.concatenate(stamps)) if stamps else np.zeros(0)
    return [np.searchsorted(union, s) for s in stamps]


def _travel_axes(points_xy: np.ndarray) -> list[tuple[np.ndarray, str]]:
    """Unit directions to plot positions along: the principal axis of a line-like path (oriented
    from its start to its end), else world x and y."""
    xy = np.asarray(points_xy, float).reshape(-1, 2)
    if len(xy) >= 2:
        _, s, vt = np.linalg.svd(xy - xy.mean(axis=0), full_matrices=False)
        if s[0] > 0 and (len(s) < 2 or s[1] <= LINE_LIKE * s[0]):
            u = vt[0] if (xy[-1] - xy[0]) @ vt[0] >= 0 else -vt[0]
            return [(u, f"along travelled axis ({u[0]:+.2f}, {u[1]:+.2f})")]
    return [(np.array([1.0, 0.0]), "x"), (np.array([0.0, 1.0]), "y")]


# --- the plots ----------------------------------------------------------------------------------


def _localization(gt: GroundTruth, evaluations: list[Evaluation]) -> Figure:
    ks = _checkpoint_index(evaluations)
    ref = next((i for i, ev in enumerate(evaluations) if len(ev.track.checkpoint_true)), None)
    g = _xyz(evaluations[ref].track.checkpoint_true) if ref is not None else np.zeros((0, 3))
    axes_dirs = _travel_axes(g[:, :2] if len(g) >= 2 else np.asarray(gt.T_world_robot)[:, :2, 3])
    origin = g[0, :2] if len(axes_dirs) == 1 and len(g) else np.zeros(2)
    fig = _figure((8.0, 5.0) if len(axes_dirs) == 1 else (8.0, 7.0))
    panels = fig.subplots(len(axes_dirs), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (u, name) in zip(panels, axes_dirs):
        if ref is not None:
            n = min(len(ks[ref]), len(g))
            ax.plot(ks[ref][:n], (g[:n, :2] - origin) @ u, "k-o", ms=4, label="truth")
        for i, ev in enumerate(evaluations):
            p = _xyz(ev.track.checkpoint_est)
            n = min(len(ks[i]), len(p))
            ax.plot(
                ks[i][:n], (p[:n, :2] - origin) @ u, "-s", ms=3, color=colour(i), label=ev.method
            )
        _finish(ax, "checkpoint k", f"position {name} (m)", ref is not None, legend=ax is panels[0])
    for ax in panels[:-1]:
        ax.set_xlabel("")
    panels[0].set_title("Overall localization values (paper Fig. 7)")
    return fig


def _step_series(
    evaluations: list[Evaluation],
    attr: str,
    title: str,
    ylabel: str,
    legend: Callable[[Evaluation], str],
) -> Figure:
    fig = _figure()
    ax = fig.subplots()
    ks, has = _checkpoint_index(evaluations), False
    for i, ev in enumerate(evaluations):
        e = np.asarray(getattr(ev.track, attr), float).ravel()
        k = ks[i][1 : 1 + len(e)] if len(ks[i]) > len(e) else np.arange(1, len(e) + 1)
        ax.plot(k, 100.0 * e, "-o", ms=4, color=colour(i), label=legend(ev))
        has |= len(e) > 0
    _finish(ax, "checkpoint k (end of step)", ylabel, has)
    ax.set_title(title)
    return fig


def _step_residual(gt: GroundTruth, evaluations: list[Evaluation]) -> Figure:
    return _step_series(
        evaluations,
        "step_residual_m",
        "Individual residual error (paper Fig. 8)",
        "step residual e_k (cm)",
        lambda ev: ev.method,
    )


def _cumulative_error(gt: GroundTruth, evaluations: list[Evaluation]) -> Figure:
    def label(ev: Evaluation) -> str:
        v = (ev.metrics.get("drift") or {}).get("cm_per_m")
        return f"{ev.method} ({'-' if v is None else f'{v:.1f}'} cm/m)"

    return _step_series(
        evaluations,
        "cumulative_error_m",
        "Cumulative error (paper Fig. 9)",
        "cumulative error sum e_k (cm)",
        label,
    )


def _ellipse_axes(cov: np.ndarray) -> tuple[float, float, float]:
    """3-sigma semi-axes (m) and angle (deg) of the xy block of a 3x3 position covariance."""
    w, v = np.linalg.eigh(np.asarray(cov, float)[:2, :2])
    w = np.clip(w, 0.0, None)
    return (
        ELLIPSE_SIGMA * math.sqrt(w[1]),
        ELLIPSE_SIGMA * math.sqrt(w[0]),
        math.degrees(math.atan2(v[1, 1], v[0, 1])),
    )


def _nice_factor(x: float) -> float:
    """The largest of 1, 2, 5 x 10^n not above ``x``; at least 1 (an ellipse is never shrunk)."""
    if not x > 1.0:
        return 1.0
    e = 10.0 ** math.floor(math.log10(x))
    return max(m * e for m in (1.0, 2.0, 5.0) if m * e <= x)


def _map_points(gt: GroundTruth) -> tuple[np.ndarray, np.ndarray]:
    """The true robot positions (n x 3, world, m) and the true tag positions (m x 3)."""
    traj = np.asarray(gt.T_world_robot, float).reshape(-1, 4, 4)[:, :3, 3]
    true_tags = np.array([np.asarray(T)[:3, 3] for T in gt.T_world_tag.values()]).reshape(-1, 3)
    return traj, true_tags


def _all_xy(traj: np.ndarray, true_tags: np.ndarray, evaluations: list[Evaluation]) -> np.ndarray:
    """Every xy (world, m) the map shows: truth, the methods' trajectories and tags; k x 2."""
    pts = [traj, true_tags] + [_xyz(ev.track.p_est) for ev in evaluations]
    pts += [
        _xyz([np.asarray(T)[:3, 3] for T in ev.track.T_world_tag.values()]) for ev in evaluations
    ]
    return np.concatenate(pts)[:, :2]


Ellipses = list[tuple[np.ndarray, tuple[float, float, float]]]  # (tag xy, (a, b, angle deg))


def _tag_ellipses(evaluations: list[Evaluation]) -> list[Ellipses]:
    """Per method, the 3-sigma xy ellipse of every mapped tag with a finite covariance."""
    return [
        [
            (np.asarray(ev.track.T_world_tag[t])[:2, 3], _ellipse_axes(c))
            for t, c in ev.track.tag_cov_xyz.items()
            if t in ev.track.T_world_tag and np.all(np.isfinite(c))
        ]
        for ev in evaluations
    ]


def _draw_truth(ax: Axes, traj: np.ndarray, true_tags: np.ndarray) -> None:
    ax.plot(traj[:, 0], traj[:, 1], "k-", lw=1.5, label="truth")
    if len(true_tags):
        ax.scatter(
            true_tags[:, 0],
            true_tags[:, 1],
            s=40,
            marker="s",
            facecolors="none",
            edgecolors="k",
            linewidths=1.0,
            zorder=3,
        )


def _draw_tags(ax: Axes, T_world_tags: list[np.ndarray], c: str, L: float) -> None:
    """Each tag as a segment of width ``L`` (m) along its plane and an arrow along its normal,
    both projected onto the xy plane of the world."""
    from matplotlib.collections import LineCollection

    ctr = np.array([T[:2, 3] for T in T_world_tags])
    half = 0.5 * L * np.array([T[:2, 0] for T in T_world_tags])  # in-plane x axis, projected
    normal = 0.6 * L * np.array([T[:2, 2] for T in T_world_tags])  # tag z axis, projected
    segments = list(np.stack([ctr - half, ctr + half], axis=1))
    ax.add_collection(LineCollection(segments, colors=c, lw=2.0, zorder=4))
    ax.quiver(
        ctr[:, 0],
        ctr[:, 1],
        normal[:, 0],
        normal[:, 1],
        color=c,
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.003,
        headwidth=4,
        zorder=4,
    )


def _draw_ellipses(ax: Axes, ellipses: Ellipses, c: str, factor: float) -> None:
    from matplotlib.patches import Ellipse

    for xy, (a, b, ang) in ellipses:
        ax.add_patch(
            Ellipse(
                tuple(xy),
                2 * a * factor,
                2 * b * factor,
                angle=ang,
                fill=False,
                edgecolor=c,
                lw=0.8,
                zorder=5,
            )
        )


def _draw_method(
    ax: Axes, i: int, ev: Evaluation, L: float, ellipses: Ellipses, factor: float
) -> str:
    """Method ``i``'s trajectory, tags and ellipses; returns its title part (tag map RMSE)."""
    c, p = colour(i), _xyz(ev.track.p_est)
    ax.plot(p[:, 0], p[:, 1], "-", lw=1.0, color=c, alpha=0.9, label=ev.method)
    Ts = [np.asarray(T, float) for T in ev.track.T_world_tag.values()]
    if Ts:
        _draw_tags(ax, Ts, c, L)
    _draw_ellipses(ax, ellipses, c, factor)
    rmse = (ev.metrics.get("tag_map") or {}).get("position_rmse_m")
    return f"{ev.method} {'-' if rmse is None else f'{100 * rmse:.1f} cm'}"


def _map_legend(ax: Axes, has_true_tags: bool, has_tags: bool, factor: float | None) -> list[Any]:
    """The plotted lines' handles, then proxies for the true tags, the tags' glyphs and the
    ellipses (``factor``: their exaggeration, None when there are none) when they are drawn."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles, _labels = ax.get_legend_handles_labels()
    if has_true_tags:
        handles.append(Line2D([], [], ls="", marker="s", mfc="none", mec="k", label="true tag"))
    if has_tags:
        handles.append(Line2D([], [], color="0.3", lw=2.0, label="tag: plane + normal"))
    if factor is not None:
        handles.append(Patch(fill=False, edgecolor="0.3", label=f"ellipses 3σ ×{factor:g}"))
    return handles


def _map_topdown(gt: GroundTruth, evaluations: list[Evaluation]) -> Figure:
    traj, true_tags = _map_points(gt)
    allxy = _all_xy(traj, true_tags, evaluations)
    extent = float(np.ptp(allxy, axis=0).max()) if len(allxy) else 0.0
    extent = max(extent, 1.0)
    aspect = float(np.ptp(allxy[:, 1]) / extent) if len(allxy) else 1.0
    fig = _figure((8.0, float(np.clip(1.5 + 5.5 * aspect, 4.0, 7.0))))  # a corridor is wide and low
    ax = fig.subplots()
    L = max(float(gt.tag_size), 0.02 * extent)  # drawn tag width: the true one, or visible

    ell = _tag_ellipses(evaluations)
    largest = max((a for e in ell for _, (a, _, _) in e), default=0.0)
    factor = _nice_factor(ELLIPSE_SHARE * extent / largest) if largest > 0 else 1.0

    _draw_truth(ax, traj, true_tags)
    titles = [_draw_method(ax, i, ev, L, ell[i], factor) for i, ev in enumerate(evaluations)]
    has_tags = any(ev.track.T_world_tag for ev in evaluations)
    handles = _map_legend(ax, bool(len(true_tags)), has_tags, factor if largest > 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.4)
    if not len(allxy):
        ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="0.4")
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    head = "Top-down map" + (f" (ellipses 3σ ×{factor:g})" if largest > 0 else "")
    ax.set_title(
        head + ("\ntag map RMSE: " + ", ".join(titles) if titles else ""), fontsize="medium"
    )
    return fig


def _error_vs_distance(gt: GroundTruth, evaluations: list[Evaluation]) -> Figure:
    fig = _figure()
    ax = fig.subplots()
    has = False
    for i, ev in enumerate(evaluations):
        d = np.asarray(ev.track.distance_m, float).ravel()
        e = np.asarray(ev.track.position_error_m, float).ravel()
        n = min(len(d), len(e))
        ax.plot(d[:n], 100.0 * e[:n], "-", lw=1.2, color=colour(i), label=ev.method)
        has |= n > 0
    _finish(ax, "distance travelled (m)", "position error (cm)", has)
    ax.set_title("Position error against distance travelled")
    return fig
