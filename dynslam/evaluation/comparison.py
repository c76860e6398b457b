"""Comparing several estimates against one ground truth: a table (Markdown, CSV) and the plots.

``compare`` does the numbers (ATE and RPE per estimate, metrics.py); ``format_markdown`` and
``format_csv`` render them; ``write_comparison`` writes table.md, table.csv and the three PNGs
(plots.py) into a folder, every file atomically.
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass

from dynslam.errors import DynSlamError
from dynslam.evaluation.metrics import AteResult, RpeResult, as_trajectory, ate, rpe
from dynslam.evaluation.options import DEFAULT_MAX_DIFF
from dynslam.io.files import write_text
from dynslam.types import Trajectory

#: Files write_comparison produces, by role.
OUTPUT_FILES = {"markdown": "table.md", "csv": "table.csv", "paths": "paths.png", "xyz": "xyz.png",
                "ate_error": "ate_error.png"}


@dataclass(frozen=True)
class ComparisonRow:
    """ATE and RPE of one estimate. name: legend/table name; source: file path or trajectory name."""

    name: str
    source: str
    ate: AteResult
    rpe: RpeResult


def legend_names(labels: Sequence[str]) -> list[str]:
    """Short unique names for estimates: file stems, with parent folders added where stems repeat.

    ['a/run1/traj.txt', 'a/run2/traj.txt'] -> ['run1/traj', 'run2/traj']; ['x/orb.txt'] -> ['orb'];
    the same file twice -> ['orb #1', 'orb #2'].
    """
    parts = [os.path.normpath(os.path.splitext(str(label))[0]).split(os.sep) for label in labels]
    depth = [1] * len(parts)
    while True:
        names = ["/".join(p[-d:]) for p, d in zip(parts, depth)]
        # Grow a name only while another estimate with the same name comes from a different file.
        grow = [k for k, n in enumerate(names) if depth[k] < len(parts[k])
                and any(m == n and parts[o] != parts[k] for o, m in enumerate(names))]
        if not grow:
            break
        for k in grow:
            depth[k] += 1
    # Still equal (the same file given twice): number them.
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if names.count(n) == 1 else f"{n} #{seen[n]}")
    return out


@dataclass(frozen=True)
class ComparisonFailure:
    """An estimate that could not be evaluated: its table name, source and the error (names its file)."""

    name: str
    source: str
    error: DynSlamError


def compare(gt, estimates: Sequence, *, align: str = "se3", max_diff: float = DEFAULT_MAX_DIFF,
            offset: float = 0.0, delta: float = 1, delta_unit: str = "frames",
            names: Sequence[str] | None = None,
            failures: list | None = None) -> tuple[Trajectory, list[ComparisonRow]]:
    """ATE and RPE of each estimate against ``gt`` (Trajectory objects or TUM file paths).

    RPE uses the same alignment as ATE (which only matters for sim3: it rescales the estimate).
    Returns (ground truth as read, rows in the order given). An estimate that cannot be evaluated
    raises (EvaluationError / InputError naming its file), unless ``failures`` is a list: then it
    is appended there (ComparisonFailure) and the others are still compared. A bad ground truth
    always raises.
    """
    gt_traj, gt_label = as_trajectory(gt, "ground truth")
    loaded = []
    for k, e in enumerate(estimates):
        try:
            loaded.append(as_trajectory(e, f"estimate {k + 1}"))
        except DynSlamError as exc:
            if failures is None:
                raise
            loaded.append((exc, os.fspath(e) if isinstance(e, (str, os.PathLike)) else f"estimate {k + 1}"))
    if names is None:
        names = legend_names([label for _, label in loaded])
    rows = []
    for (traj, label), name in zip(loaded, names):
        try:
            if isinstance(traj, DynSlamError):
                raise traj
            traj = traj.with_name(name)
            a = ate(gt_traj, traj, align=align, max_diff=max_diff, offset=offset, labels=(gt_label, label))
            r = rpe(gt_traj, traj, delta=delta, delta_unit=delta_unit, align=align, max_diff=max_diff,
                    offset=offset, labels=(gt_label, label))
        except DynSlamError as exc:
            if failures is None:
                raise
            failures.append(ComparisonFailure(name, label, exc))
            continue
        rows.append(ComparisonRow(name, label, a, r))
    return gt_traj, rows


_COLUMNS = [
    # (csv key, markdown header, getter, markdown format)
    ("name", "estimate", lambda r: r.name, "{}"),
    ("ate_pairs", "pairs", lambda r: r.ate.pairs, "{}"),
    ("ate_rmse", "ATE rmse (m)", lambda r: r.ate.rmse, "{:.6f}"),
    ("ate_mean", "ATE mean", lambda r: r.ate.mean, "{:.6f}"),
    ("ate_median", "ATE median", lambda r: r.ate.median, "{:.6f}"),
    ("ate_std", "ATE std", lambda r: r.ate.std, "{:.6f}"),
    ("ate_min", "ATE min", lambda r: r.ate.min, "{:.6f}"),
    ("ate_max", "ATE max", lambda r: r.ate.max, "{:.6f}"),
    ("scale", "scale", lambda r: r.ate.scale, "{:.4f}"),
    ("rpe_pairs", "RPE pairs", lambda r: r.rpe.pairs, "{}"),
    ("rpe_trans_rmse", "RPE rmse (m)", lambda r: r.rpe.trans_rmse, "{:.6f}"),
    ("rpe_trans_mean", "RPE mean (m)", lambda r: r.rpe.trans_mean, "{:.6f}"),
    ("rpe_trans_median", "RPE median (m)", lambda r: r.rpe.trans_median, "{:.6f}"),
    ("rpe_trans_max", "RPE max (m)", lambda r: r.rpe.trans_max, "{:.6f}"),
    ("rpe_rot_rmse_deg", "RPE rmse (deg)", lambda r: r.rpe.rot_rmse_deg, "{:.4f}"),
    ("rpe_rot_mean_deg", "RPE mean (deg)", lambda r: r.rpe.rot_mean_deg, "{:.4f}"),
    ("rpe_rot_median_deg", "RPE median (deg)", lambda r: r.rpe.rot_median_deg, "{:.4f}"),
    ("rpe_rot_max_deg", "RPE max (deg)", lambda r: r.rpe.rot_max_deg, "{:.4f}"),
    ("file", "file", lambda r: r.source, "`{}`"),
]


def _settings(rows: Sequence[ComparisonRow], max_diff: float) -> str:
    if not rows:
        return ""
    a, r = rows[0].ate, rows[0].rpe
    unit = "frames" if r.delta_unit == "frames" else "s"
    delta = f"{int(r.delta)}" if r.delta_unit == "frames" else f"{r.delta:g}"
    return f"alignment {a.align}, association max_diff {max_diff:g} s, RPE delta {delta} {unit} (consecutive pairs)"


def format_markdown(rows: Sequence[ComparisonRow], gt_name: str = "", max_diff: float = DEFAULT_MAX_DIFF,
                    failures: Sequence[ComparisonFailure] = ()) -> str:
    """A Markdown table of ATE/RPE per estimate with a line saying the settings; estimates that
    could not be evaluated are listed under it with the reason."""
    lines = []
    if gt_name:
        lines.append(f"Ground truth: `{gt_name}`; {_settings(rows, max_diff)}.")
    else:
        lines.append(_settings(rows, max_diff) + ".")
    lines.append("")
    columns = [c for c in _COLUMNS if c[0] != "file"]  # sources are listed under the table
    lines.append("| " + " | ".join(h for _, h, _, _ in columns) + " |")
    lines.append("|" + "|".join("---" if k == "name" else "---:" for k, _, _, _ in columns) + "|")
    for row in rows:
        lines.append("| " + " | ".join(fmt.format(get(row)) for _, _, get, fmt in columns) + " |")
    lines.append("")
    lines.extend(f"- {row.name}: `{row.source}`" for row in rows)
    if failures:
        lines.append("")
        lines.append(f"Not evaluated ({len(failures)} of {len(rows) + len(failures)} estimates):")
        lines.extend(f"- {f.name}: {f.error}" for f in failures)
    return "\n".join(lines) + "\n"


def format_csv(rows: Sequence[ComparisonRow], failures: Sequence[ComparisonFailure] = ()) -> str:
    """CSV with one row per estimate, full precision (repr of the floats). Estimates that could not
    be evaluated get a row with empty numbers and the reason in the last column, ``error``."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([k for k, _, _, _ in _COLUMNS] + ["error"])
    for row in rows:
        writer.writerow([get(row) for _, _, get, _ in _COLUMNS] + [""])
    for f in failures:
        writer.writerow([f.name] + [""] * (len(_COLUMNS) - 2) + [f.source, str(f.error)])
    return buf.getvalue()


def write_comparison(out_dir, gt: Trajectory, rows: Sequence[ComparisonRow], *, max_diff: float = DEFAULT_MAX_DIFF,
                     gt_name: str = "", plane: str = "xy",
                     failures: Sequence[ComparisonFailure] = ()) -> dict[str, str]:
    """Write table.md, table.csv, paths.png, xyz.png and ate_error.png into ``out_dir``.

    Returns {role: path} (roles as in OUTPUT_FILES). The plots draw the aligned estimates.
    """
    from dynslam.evaluation.plots import plot_errors, plot_trajectories, plot_xyz

    out_dir = os.fspath(out_dir)
    from dynslam.io.files import check_not_broken_link

    check_not_broken_link(out_dir)
    paths = {role: os.path.join(out_dir, name) for role, name in OUTPUT_FILES.items()}
    write_text(paths["markdown"], format_markdown(rows, gt_name or gt.name, max_diff, failures))
    write_text(paths["csv"], format_csv(rows, failures))
    results = [r.ate for r in rows]
    names = [r.name for r in rows]
    plot_trajectories(gt, results, paths["paths"], names=names, plane=plane)
    plot_xyz(gt, results, paths["xyz"], names=names)
    plot_errors(results, paths["ate_error"], names=names)
    return paths
