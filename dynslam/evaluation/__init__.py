"""Trajectory evaluation: association, alignment, ATE, RPE (numerics) and comparison plots.

Numerics (association.py, metrics.py) read no files and draw nothing; plots.py and compare.py
turn results into figures and tables. The numbers reproduce evo 1.38.1 (see metrics.py).

Library use (the pipeline's run report calls these)::

    from dynslam.evaluation import ate, rpe, plot_trajectories, plot_errors
    res = ate(gt, est, align="se3", max_diff=0.02)      # Trajectory objects or TUM file paths
    res.rmse, res.pairs, res.to_dict()                  # to_dict(): the `dynslam eval ate --json` keys
    r = rpe(gt, est, delta=1, delta_unit="frames")      # r.trans_rmse (m), r.rot_rmse_deg, r.to_dict()
    plot_trajectories(gt, [est1, est2], "paths.png")    # top-down paths over ground truth
    plot_errors(res, "ate_error.png")                   # ATE error over time

    gt, rows = compare(gt, [est1, est2], align="se3")  # ATE + RPE per estimate
    write_comparison("out/", gt, rows)                  # table.md, table.csv, paths/xyz/ate_error.png

Plotting and comparison functions are imported lazily (matplotlib loads only when one is used).
"""

from dynslam.evaluation.association import (  # noqa: F401
    DEFAULT_MAX_DIFF,
    Association,
    associate_trajectories,
    matching_time_indices,
)
from dynslam.evaluation.metrics import (  # noqa: F401
    ALIGN_CHOICES,
    DELTA_UNITS,
    AteResult,
    ErrorStatistics,
    RpeResult,
    alignment,
    ate,
    delta_pairs,
    rpe,
)

_LAZY = {
    "plot_trajectories": "dynslam.evaluation.plots",
    "plot_xyz": "dynslam.evaluation.plots",
    "plot_errors": "dynslam.evaluation.plots",
    "compare": "dynslam.evaluation.comparison",
    "write_comparison": "dynslam.evaluation.comparison",
    "format_markdown": "dynslam.evaluation.comparison",
    "format_csv": "dynslam.evaluation.comparison",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dynslam.evaluation' has no attribute {name!r}")
