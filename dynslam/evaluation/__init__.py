"""Trajectory evaluation: association, alignment, ATE, RPE (numerics) and comparison plots.

Numerics (association.py, metrics.py) draw nothing and read a file only when given its path; plots.py and comparison.py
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

Names are imported lazily: numpy loads with the numerics, matplotlib only with a plot.
"""

# Everything is imported on first use, so the CLI can read the options (options.py) for --help
# without loading numpy or matplotlib.
_LAZY = {
    **{name: "dynslam.evaluation.options" for name in ("DEFAULT_MAX_DIFF", "ALIGN_CHOICES", "DELTA_UNITS", "PLANES")},
    **{name: "dynslam.evaluation.association"
       for name in ("Association", "associate_trajectories", "matching_time_indices")},
    **{name: "dynslam.evaluation.metrics"
       for name in ("AteResult", "RpeResult", "ErrorStatistics", "alignment", "ate", "rpe", "delta_pairs")},
    **{name: "dynslam.evaluation.plots" for name in ("plot_trajectories", "plot_xyz", "plot_errors")},
    **{name: "dynslam.evaluation.comparison"
       for name in ("compare", "write_comparison", "format_markdown", "format_csv", "ComparisonRow",
                    "ComparisonFailure")},
}
__all__ = sorted(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dynslam.evaluation' has no attribute {name!r}")


def __dir__():
    return __all__
