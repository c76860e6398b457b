"""report.md of a run: what was run, the key numbers, and the pictures."""

from __future__ import annotations

import dataclasses
import os
import time

from dynslam.config import DynSlamConfig, resolve_config
from dynslam.io.files import write_text


def _changed_keys(cfg: DynSlamConfig) -> list[str]:
    """The keys of a run's (resolved) config that differ from the defaults, where an automatic
    default counts as what it gives for this run (keyframes.reuse=auto follows loops.enabled)."""
    default = DynSlamConfig()
    default.loops.enabled = cfg.loops.enabled
    default = resolve_config(default)
    default.loops.enabled = DynSlamConfig().loops.enabled
    out = []
    for section in dataclasses.fields(cfg):
        mine, base = getattr(cfg, section.name), getattr(default, section.name)
        for f in dataclasses.fields(mine):
            if getattr(mine, f.name) != getattr(base, f.name):
                out.append(f"`{section.name}.{f.name}` = `{getattr(mine, f.name)!r}`")
    return out


def write_report(pipeline, summary: dict, metrics: dict | None) -> None:
    """Write DIR/report.md (and the plots it shows) for a finished run."""
    out = pipeline.out
    cfg = pipeline.cfg
    lines = [
        "# dynslam run report", "",
        f"- sequence: `{os.path.abspath(pipeline.seq.folder)}` ({len(pipeline.seq)} frames, camera "
        f"{pipeline.seq.intrinsics_source})",
        f"- finished: {time.strftime('%Y-%m-%d %H:%M:%S')}",
        f"- odometry `{cfg.odometry.method}`, masking `{cfg.masking.mode}`, loops "
        f"{'on' if cfg.loops.enabled else 'off'}, mapping {'on' if cfg.mapping.enabled else 'off'}",
        "- config changed from the defaults: " + (", ".join(_changed_keys(cfg)) or "none")
        + " (full config: config.yaml)", "",
        "## Key numbers", "",
        "| quantity | value |", "|---|---|",
        f"| frames processed | {summary['processed']} of {summary['frames']} |",
        f"| frames skipped (bad input) | {summary['skipped']} |",
        f"| frames lost (tracking failed) | {summary['lost']} |",
        f"| keyframes | {summary['keyframes']} |",
        f"| loops accepted | {summary['loops']} |",
        f"| speed | {summary['fps']:.1f} frames/s |",
    ]
    if metrics is not None:
        a, r = metrics["ate"], metrics["rpe"]
        lines += [
            f"| ATE RMSE (SE(3)-aligned) | {a['rmse']:.4f} m (mean {a['mean']:.4f}, max {a['max']:.4f}, "
            f"{a['pairs']} pairs) |",
            f"| RPE, 1 frame | {r['trans_rmse']:.4f} m, {r['rot_rmse_deg']:.3f} deg |",
        ]
    elif pipeline.seq.groundtruth is not None:
        # The sequence has ground truth, so a reader looks for the ATE: say why there is none.
        why = next((w[len("no metrics: "):] for w in pipeline.warnings if w.startswith("no metrics: ")),
                   "fewer than 3 frames have a pose")
        lines.append(f"| ATE, RPE | not computed: {why} |")
    if summary.get("map"):
        stats = summary["map"]
        lines.append("| map | " + ", ".join(f"{k} {v}" for k, v in stats.items()) + " |")
    stages = pipeline.timer.summary()
    if stages:
        lines += ["", "## Time per stage", "",
                  "Wall-clock ms, and the CPU ms of the thread that ran the stage (on a busy machine the "
                  "wall time also holds waiting for the cores).", "",
                  "| stage | mean ms | CPU mean ms | median ms | max ms | calls |", "|---|---|---|---|---|---|"]
        for stage, s in stages.items():
            cpu = f"{s['cpu_mean_ms']:.1f}" if "cpu_mean_ms" in s else "-"
            lines.append(f"| {stage} | {s['mean_ms']:.1f} | {cpu} | {s['median_ms']:.1f} | {s['max_ms']:.1f} | "
                         f"{s['count']} |")
    pictures = []
    if pipeline.ate_result is not None:
        try:
            pictures = _plots(pipeline, out)
        except Exception as exc:  # a plot must never lose the run's results
            lines += ["", f"(plots not drawn: {exc.__class__.__name__}: {exc})"]
    if os.path.isfile(os.path.join(out, "map.png")):
        pictures.append(("The static map", "map.png"))
    if pictures:
        lines += ["", "## Pictures", ""]
        for title, name in pictures:
            lines += [f"### {title}", "", f"![{title}]({name})", ""]
    if summary["warnings"]:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in summary["warnings"]]
    write_text(os.path.join(out, "report.md"), "\n".join(lines) + "\n")


def _plots(pipeline, out: str) -> list[tuple[str, str]]:
    from dynslam.evaluation.plots import plot_errors, plot_trajectories

    result = pipeline.ate_result
    plot_trajectories(pipeline.seq.groundtruth, [result.aligned], os.path.join(out, "trajectory.png"))
    plot_errors(result, os.path.join(out, "errors.png"))
    return [("Trajectory over ground truth (SE(3)-aligned)", "trajectory.png"), ("ATE over time", "errors.png")]
