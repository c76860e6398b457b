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


def write_report(pipeline, summary: dict, metrics: dict | None, plots: "PlotJob | None" = None) -> None:
    """Write DIR/report.md (and the plots it shows) for a finished run. ``plots``: the plots
    being drawn by start_plots (waited for here; drawn here if it failed or is None)."""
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
            # The child's plots, else drawn here (the same figures; an error is then reported below).
            pictures = _PICTURES if plots is not None and plots.wait() else _plots(pipeline, out)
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


_PICTURES = [("Trajectory over ground truth (SE(3)-aligned)", "trajectory.png"), ("ATE over time", "errors.png")]


def _plots(pipeline, out: str) -> list[tuple[str, str]]:
    from dynslam.evaluation.plots import plot_errors, plot_trajectories

    result = pipeline.ate_result
    plot_trajectories(pipeline.seq.groundtruth, [result.aligned], os.path.join(out, "trajectory.png"))
    plot_errors(result, os.path.join(out, "errors.png"))
    return list(_PICTURES)


class PlotJob:
    """The report's plots being drawn by a forked child process (start_plots)."""

    def __init__(self, pid: int):
        self.pid = pid
        self._ok: bool | None = None

    # Two plots take ~1 s; a child still drawing after this long is stuck (e.g. on a lock a
    # thread of a library held at the fork): it is killed and the plots are drawn inline.
    TIMEOUT_S = 120.0

    def wait(self) -> bool:
        """Wait for the child; True when it drew and wrote every plot."""
        if self._ok is None:
            import time

            deadline = time.monotonic() + self.TIMEOUT_S
            try:
                while True:
                    pid, status = os.waitpid(self.pid, os.WNOHANG)
                    if pid:
                        self._ok = os.waitstatus_to_exitcode(status) == 0
                        break
                    if time.monotonic() > deadline:
                        self.cancel()
                        break
                    time.sleep(0.005)
            except ChildProcessError:
                self._ok = False
        return self._ok

    def cancel(self) -> None:
        """Stop the child if it still runs (the finish failed or was interrupted) and reap it."""
        if self._ok is None:
            import signal

            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            try:
                os.waitpid(self.pid, 0)
            except ChildProcessError:
                pass
            self._ok = False


def start_plots(pipeline) -> PlotJob | None:
    """Start drawing the report's plots (trajectory.png, errors.png) in a child process, so that
    they take the other core while the parent writes the map: matplotlib and Open3D both hold
    the GIL, threads would take turns. The child writes the files atomically, as _plots does,
    and ends at once (os._exit: nothing of the parent's is flushed or torn down twice).

    None (the plots are drawn inline by write_report) without ground truth, where fork is not
    the way processes start (not Linux), or when another Python thread is running: a fork copies
    only the calling thread, and locks the others hold would stay locked in the child.
    """
    import sys
    import threading

    if pipeline.ate_result is None or not sys.platform.startswith("linux") or threading.active_count() > 1:
        return None
    try:
        pid = os.fork()
    except OSError:
        return None
    if pid == 0:  # the child
        code = 1
        try:
            import signal

            signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            _plots(pipeline, pipeline.out)
            code = 0
        except BaseException:  # noqa: BLE001 - the parent draws them again and reports the error
            pass
        finally:
            os._exit(code)
    return PlotJob(pid)
