"""Plots of trajectories and their errors (PNG, matplotlib's Agg canvas, written atomically).

The figures are built on ``matplotlib.figure.Figure`` with an Agg canvas instead of pyplot, so
no global backend or figure state changes in a program that imports dynslam (a notebook, the
pipeline), and nothing needs a display.

Estimates may be given as Trajectory objects (drawn as they are) or as AteResult objects (the
estimate aligned to the ground truth is drawn, which is what makes the paths comparable: an
estimate lives in its own world frame, usually starting at identity).
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence

import numpy as np

from dynslam.errors import EvaluationError
from dynslam.evaluation.metrics import AteResult
from dynslam.evaluation.options import PLANES
from dynslam.io.files import write_bytes
from dynslam.types import Trajectory

_AXIS = "xyz"
# Ground truth is a wide light-grey band under the estimates (tab10 colours), so an estimate
# that follows it closely stays visible and the band shows where it does not.
_GT_STYLE = {"color": "0.55", "linewidth": 3.5, "alpha": 0.55, "solid_capstyle": "round"}
# A time gap longer than this many median sample intervals (and at least GAP_MIN_S) breaks the
# line: lost tracking or missing ground truth is shown as a gap, not as a straight jump.
GAP_FACTOR = 5.0
GAP_MIN_S = 1.0


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_bytes(path, buf.getvalue())
    return os.fspath(path)


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(k % 10) for k in range(n)]


def _break_gaps(t: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Insert NaN rows where consecutive timestamps are far apart (see GAP_FACTOR)."""
    t = np.asarray(t, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if t.shape[0] < 3:
        return t, values
    dt = np.diff(t)
    limit = max(GAP_MIN_S, GAP_FACTOR * float(np.median(dt)))
    cut = np.nonzero(dt > limit)[0] + 1
    if cut.size == 0:
        return t, values
    nan_row = np.full((1,) + values.shape[1:], np.nan)
    t_parts, v_parts = np.split(t, cut), np.split(values, cut)
    t_out = np.concatenate([np.append(tp, np.nan) for tp in t_parts])[:-1]
    v_out = np.concatenate([np.concatenate([vp, nan_row]) for vp in v_parts])[:-1]
    return t_out, v_out


def _unpack(estimates) -> list[tuple[Trajectory, str]]:
    """[(trajectory to draw, legend name)] for Trajectory or AteResult items."""
    if isinstance(estimates, (Trajectory, AteResult)):
        estimates = [estimates]
    out = []
    for k, e in enumerate(estimates):
        traj = e.aligned if isinstance(e, AteResult) else e
        if not isinstance(traj, Trajectory):
            raise TypeError(f"estimate {k}: expected a Trajectory or an AteResult, got {type(e).__name__}")
        out.append((traj, traj.name or f"estimate {k + 1}"))
    return out


def _names(items: list[tuple[Trajectory, str]], names: Sequence[str] | None) -> list[str]:
    if names is None:
        return [n for _, n in items]
    if len(names) != len(items):
        raise EvaluationError(f"{len(names)} names for {len(items)} estimates")
    return list(names)


def plot_trajectories(gt: Trajectory | None, estimates, path, *, names: Sequence[str] | None = None,
                      plane: str = "xy", title: str | None = None) -> str:
    """Top-down view of the estimated camera paths over the ground truth; writes a PNG, returns its path.

    gt: ground truth (None to draw estimates only). estimates: Trajectory or AteResult items (an
    AteResult draws its aligned estimate). plane: "xy" (top-down for TUM/Bonn ground truth,
    whose world z points up), "xz" or "yz". Start of each path is marked with a circle.
    """
    if plane not in PLANES:
        raise EvaluationError(f"plane must be one of {', '.join(PLANES)}, got {plane!r}")
    a, b = PLANES[plane]
    items = _unpack(estimates)
    labels = _names(items, names)
    fig = _figure(7.0, 6.0)
    ax = fig.add_subplot()
    if gt is not None and len(gt):
        _, p = _break_gaps(gt.timestamps, gt.positions)
        ax.plot(p[:, a], p[:, b], label=f"ground truth ({gt.name})" if gt.name else "ground truth", **_GT_STYLE)
        ax.plot(p[0, a], p[0, b], "o", color="0.35", markersize=6)
    for (traj, _), label, color in zip(items, labels, _colors(len(items))):
        _, p = _break_gaps(traj.timestamps, traj.positions)
        ax.plot(p[:, a], p[:, b], color=color, linewidth=1.2, label=label)
        ax.plot(p[0, a], p[0, b], "o", color=color, markersize=5)
    ax.set_xlabel(f"{_AXIS[a]} (m)")
    ax.set_ylabel(f"{_AXIS[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"camera paths, top-down ({plane} plane); o = start, breaks = time gaps")
    return _save(fig, path)


def _time_origin(gt: Trajectory | None, items) -> float:
    starts = [t.timestamps[0] for t, _ in items if len(t)]
    if gt is not None and len(gt):
        starts.append(gt.timestamps[0])
    return float(min(starts)) if starts else 0.0


def plot_xyz(gt: Trajectory | None, estimates, path, *, names: Sequence[str] | None = None,
             title: str | None = None) -> str:
    """x, y and z of the camera position over time (one panel each), estimates over ground truth.

    Time is in seconds from the earliest first timestamp. Same inputs as plot_trajectories.
    """
    items = _unpack(estimates)
    labels = _names(items, names)
    t0 = _time_origin(gt, items)
    fig = _figure(8.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    for k, ax in enumerate(axes):
        if gt is not None and len(gt):
            t, v = _break_gaps(gt.timestamps, gt.positions[:, k])
            ax.plot(t - t0, v, label="ground truth", **_GT_STYLE)
        for (traj, _), label, color in zip(items, labels, _colors(len(items))):
            t, v = _break_gaps(traj.timestamps, traj.positions[:, k])
            ax.plot(t - t0, v, color=color, linewidth=1.1, label=label)
        ax.set_ylabel(f"{_AXIS[k]} (m)")
        ax.grid(True, linewidth=0.4, alpha=0.6)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(title or "camera position over time")
    return _save(fig, path)


def plot_errors(ate_results, path, *, names: Sequence[str] | None = None, title: str | None = None) -> str:
    """ATE translational error of each matched pose over time; the legend gives each RMSE.

    ate_results: one AteResult or a list of them (one line each). Time is seconds from the
    earliest matched timestamp. Writes a PNG and returns its path.
    """
    results = [ate_results] if isinstance(ate_results, AteResult) else list(ate_results)
    for k, r in enumerate(results):
        if not isinstance(r, AteResult):
            raise TypeError(f"item {k}: expected an AteResult, got {type(r).__name__}")
    labels = _names([(r.aligned, r.aligned.name or f"estimate {k + 1}") for k, r in enumerate(results)], names)
    t0 = min(float(r.timestamps[0]) for r in results) if results else 0.0
    fig = _figure(8.0, 4.0)
    ax = fig.add_subplot()
    for r, label, color in zip(results, labels, _colors(len(results))):
        t, e = _break_gaps(r.timestamps, r.errors)
        ax.plot(t - t0, e, color=color, linewidth=1.0,
                label=f"{label} (RMSE {r.rmse:.4f} m, {r.pairs} poses)")
        ax.axhline(r.rmse, color=color, linestyle=":", linewidth=1.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ATE (m)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, linewidth=0.4, alpha=0.6)
    ax.legend(loc="best", fontsize=8)
    aligns = sorted({r.align for r in results})
    ax.set_title(title or f"absolute trajectory error over time (alignment {', '.join(aligns)}; dotted = RMSE)")
    return _save(fig, path)

