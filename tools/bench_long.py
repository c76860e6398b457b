#!/usr/bin/env python
"""Long-sequence benchmark (issue 8): peak memory and per-frame cost over a long `synth room --loop` run.

Runs the whole pipeline (dynslam.pipeline.Pipeline, default config unless --config/--set) on a long
looping room sequence and records, in the same process:
  - every frame's end-to-end time (between consecutive frame completions, i.e. including any wait
    for the reader/detector thread) and the pipeline's own `frame_total` per frame;
  - the resident set size (RSS, /proc/self/status VmRSS) sampled every --sample-s seconds in a
    thread, with the number of frames done at that moment, and ru_maxrss at the end;
  - the load average (os.getloadavg) with every sample: the machine is shared, timings are pessimistic.
It prints a markdown table (peak RSS vs the 2 GB target, mean ms of the first and last --window
frames and their ratio vs the 1.2 target), writes the per-frame CSV and the samples, and a PNG of
memory and per-frame time over the run.

Rendering 640x480 room frames costs ~1.7 s each on the loaded 2-core machine (10,000 frames would
take ~5 h), so --render N renders an N-frame loop once and --frames plays it forward and backward
(0..N-1, N-2..0, ...): a continuous camera path with ground truth, revisiting the same places
like a real loop, with the same per-frame work. Use --render equal to --frames for a fully unique
sequence.

Examples (the BENCHMARKS.md figures):
    OMP_NUM_THREADS=1 python tools/bench_long.py --render 900 --frames 10000 --work /tmp/bench_long
    OMP_NUM_THREADS=1 python tools/bench_long.py --render 60 --frames 200 --window 50   # quick check
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import sys
import threading
import time

import numpy as np

GB = 1024.0 ** 3


# ---- the long sequence ------------------------------------------------------------------------

def pingpong_index(k: int, n: int) -> int:
    """Source frame of output frame k when an n-frame sequence is played forward, back, forward..."""
    if n < 2:
        return 0
    period = 2 * (n - 1)
    j = k % period
    return j if j < n else period - j


def make_pingpong_sequence(src: str, dst: str, frames: int) -> str:
    """A ``frames``-long TUM folder that plays ``src`` forward and backward, sharing its images.

    The images are not copied: rgb/, depth/ and masks/ are symlinks to ``src``'s folders and the
    list files name the same file many times under new, evenly spaced timestamps (the source's
    frame period). groundtruth.txt gives each output frame its source frame's pose, so the
    camera path is continuous (it reverses at the ends). Returns ``dst``.
    """
    from dynslam.errors import InputError
    from dynslam.io.files import atomic_open
    from dynslam.io.tum import TumSequence, write_trajectory
    from dynslam.types import Trajectory

    seq = TumSequence(src)
    at = seq.groundtruth_at()
    if at is None or not np.all(at[1]):
        raise InputError(os.path.join(src, "groundtruth.txt"), "missing or without a pose for every frame "
                                                               "(the long sequence needs ground truth)")
    n = len(seq)
    ts = np.asarray(seq.timestamps, float)
    dt = float(np.median(np.diff(ts))) if n > 1 else 1.0 / 30.0
    os.makedirs(dst, exist_ok=True)
    for sub in ("rgb", "depth", "masks"):
        link, target = os.path.join(dst, sub), os.path.join(os.path.abspath(src), sub)
        if os.path.isdir(target) and not os.path.lexists(link):
            os.symlink(target, link)
    if os.path.isfile(os.path.join(src, "camera.yaml")):
        with open(os.path.join(src, "camera.yaml"), encoding="utf-8") as fh, \
                atomic_open(os.path.join(dst, "camera.yaml")) as out:
            out.write(fh.read())
    idx = np.array([pingpong_index(k, n) for k in range(frames)])
    # Rounded as the list files print them, so every frame finds its ground-truth row exactly.
    new_ts = np.round(ts[0] + dt * np.arange(frames), 6)
    recs = seq.records
    # No associations.txt: colour and depth share each frame's timestamp, so they pair exactly by
    # time, and one file under several timestamps is what an associations.txt check takes for a
    # stale file (dynslam.io.tum, 3389109).
    if os.path.isfile(os.path.join(dst, "associations.txt")):
        os.remove(os.path.join(dst, "associations.txt"))
    with atomic_open(os.path.join(dst, "rgb.txt")) as fr, atomic_open(os.path.join(dst, "depth.txt")) as fd:
        fr.write(f"# color images: {src} played forward and backward, {frames} frames\n")
        fd.write(f"# depth images: {src} played forward and backward, {frames} frames\n")
        for t, j in zip(new_ts, idx):
            rgb, depth = _relative(recs[j].rgb_file, seq.folder), _relative(recs[j].depth_file, seq.folder)
            fr.write(f"{t:.6f} {rgb}\n")
            fd.write(f"{t:.6f} {depth}\n")
    write_trajectory(os.path.join(dst, "groundtruth.txt"), Trajectory(new_ts, at[0][idx], "groundtruth"),
                     f"ground truth of {src} played forward and backward (source frame per row)")
    return dst


def _relative(path: str, folder: str) -> str:
    """A list-file entry (relative to the sequence folder, or absolute) as a path relative to it."""
    return os.path.relpath(path, folder) if os.path.isabs(path) else path


# ---- measuring a run --------------------------------------------------------------------------

def rss_bytes() -> int:
    """Current resident set size of this process (Linux /proc), 0 where unavailable."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class ResourceSampler(threading.Thread):
    """Samples (seconds, frames done, RSS bytes, 1-min load) every ``period`` s until stopped."""

    def __init__(self, frames_done, period: float = 0.5, on_tick=None, tick_every: int = 120):
        super().__init__(daemon=True, name="bench-sampler")
        self.frames_done, self.period = frames_done, period
        self.on_tick, self.tick_every = on_tick, tick_every
        self.samples: list[tuple[float, int, int, float]] = []
        self._stop_event = threading.Event()
        self.t0 = time.perf_counter()

    def sample(self) -> None:
        self.samples.append((time.perf_counter() - self.t0, int(self.frames_done()), rss_bytes(), os.getloadavg()[0]))

    def run(self) -> None:
        while not self._stop_event.is_set():
            self.sample()
            if self.on_tick is not None and len(self.samples) % self.tick_every == 0:
                self.on_tick(self)
            self._stop_event.wait(self.period)

    def stop(self) -> None:
        self._stop_event.set()
        self.join()
        self.sample()


def _stamping_timer(base_cls, stamps: list, cpu_stamps: list):
    """A StageTimer that also records the wall clock and the calling (main) thread's CPU time
    when each frame's 'frame_total' is added (the pipeline adds it once per frame, skipped frames
    included: the frame's completion). Thread CPU time is far less sensitive to the other jobs
    on the machine than wall time, so it shows growth of the per-frame work itself."""

    class StampingTimer(base_cls):
        def add(self, stage: str, ms: float, cpu_ms: float | None = None) -> None:
            super().add(stage, ms, cpu_ms)
            if stage == "frame_total":
                stamps.append(time.perf_counter())
                cpu_stamps.append(time.thread_time())

    return StampingTimer()


def run_measured(seq_path: str, out_dir: str, cfg, max_frames: int | None = None, sample_s: float = 0.5,
                 progress: bool = False, partial_path: str | None = None) -> dict:
    """Run the pipeline on ``seq_path`` into ``out_dir`` and measure it (see the module doc).

    partial_path: every ~60 s the measurements so far are written there (JSON), so that a run
    too long for the time available still leaves its curves.

    Returns dict: summary (the pipeline's), frame_ms (end-to-end ms per frame), frame_cpu_ms (main
    thread CPU ms per frame), cpu_ms_per_frame (whole process, all threads, run only: the stages are
    built before it starts), frame_total_ms (the pipeline's per-frame processing time), samples (N x 4: s, frames, rss bytes, load),
    peak_rss_bytes (max of sampled RSS and ru_maxrss), wall_s (run only: the loop and the finish),
    startup_s / startup_cpu_s (opening the sequence and building the stages: models, Open3D import),
    stages (timings.json stages), threads (the pipeline's per-thread clocks over the loop, as in
    timings.json: wall_s, cpu_s, runqueue_s, blocked_s per thread, and the process's cpu_s).
    """
    from dynslam.pipeline import Pipeline, StageTimer, open_sequence

    t_build, c_build = time.perf_counter(), _process_cpu_s()
    seq = open_sequence(seq_path, cfg)
    pipeline = Pipeline(cfg, seq, out_dir, progress=progress)
    startup = (time.perf_counter() - t_build, _process_cpu_s() - c_build)  # stages built, models loaded
    stamps: list[float] = []
    cpu_stamps: list[float] = []
    pipeline.timer = _stamping_timer(StageTimer, stamps, cpu_stamps)
    t_start, cpu_start, proc_start = time.perf_counter(), time.thread_time(), _process_cpu_s()

    def dump(smp) -> None:
        from dynslam.io.files import write_json

        k = len(stamps)
        write_json(partial_path, {"frames_done": k, "frame_end_s": [x - t_start for x in stamps[:k]],
                                  "frame_cpu_s": [x - cpu_start for x in cpu_stamps[:k]],
                                  "samples": [list(x) for x in smp.samples]})

    sampler = ResourceSampler(lambda: pipeline.next_index, sample_s, dump if partial_path else None,
                              max(1, int(round(60.0 / sample_s))))
    sampler.start()
    try:
        summary = pipeline.run(max_frames=max_frames)
    finally:
        sampler.stop()
    wall = time.perf_counter() - t_start
    proc_cpu = _process_cpu_s() - proc_start
    t = np.array([t_start] + stamps)
    samples = np.array(sampler.samples, float).reshape(-1, 4)
    ru_max = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux
    with open(os.path.join(out_dir, "timings.json"), encoding="utf-8") as fh:
        stages = json.load(fh)["stages"]
    # The keyframe image stores (dynslam.cache.SpillStore) at the end of the run, as the pipeline
    # recorded them before releasing the loop detector for the finish.
    stores = dict(getattr(pipeline, "store_stats", {}))
    return {"summary": summary, "frame_ms": np.diff(t) * 1000.0,
            "frame_cpu_ms": np.diff(np.array([cpu_start] + cpu_stamps)) * 1000.0,
            "cpu_ms_per_frame": proc_cpu * 1000.0 / max(summary["frames"], 1),
            "frame_total_ms": np.asarray(pipeline.timer.samples.get("frame_total", []), float),
            "samples": samples, "peak_rss_bytes": int(max(samples[:, 2].max(initial=0), ru_max)),
            "peak_rss_sampled_bytes": int(samples[:, 2].max(initial=0)), "wall_s": wall, "stages": stages,
            "stores": stores, "startup_s": startup[0], "startup_cpu_s": startup[1],
            "threads": dict(getattr(pipeline, "thread_times", {}))}


def _process_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def flatness(frame_ms: np.ndarray, window: int) -> tuple[float, float, float]:
    """(mean of the first ``window`` frames, mean of the last ``window``, last / first).

    The first frame (model loading, JIT compilation) is left out of the first window."""
    x = np.asarray(frame_ms, float)
    if x.size < 2:
        return float("nan"), float("nan"), float("nan")
    w = max(1, min(window, (x.size - 1) // 2))
    first, last = float(x[1:1 + w].mean()), float(x[-w:].mean())
    return first, last, last / first if first > 0 else float("nan")


def rolling_mean(x: np.ndarray, w: int) -> np.ndarray:
    """Mean of each run of ``w`` consecutive values (length len(x) - w + 1; x itself if w <= 1)."""
    x = np.asarray(x, float)
    if w <= 1 or x.size < w:
        return x.copy()
    c = np.cumsum(np.concatenate([[0.0], x]))
    return (c[w:] - c[:-w]) / w


def plot_run(path: str, result: dict, window: int, title: str) -> None:
    """Two panels: RSS over frames done, and per-frame time (raw and rolling mean) over frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dynslam.io.files import atomic_open

    s = result["samples"]
    ms = result["frame_ms"]
    fig, (ax1, ax2, ax4) = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax1.plot(s[:, 1], s[:, 2] / 2 ** 20, lw=1, color="tab:blue", label="RSS (sampled)")
    ax1.axhline(2048, color="tab:red", ls="--", lw=1, label="2 GB target")
    ax1.set_ylabel("RSS (MiB)")
    ax1.legend(loc="lower right", fontsize=8)
    ax1.set_title(title, fontsize=9)
    frames = np.arange(1, ms.size + 1)
    ax2.plot(frames, ms, lw=0.3, color="0.7", label="per frame")
    rw = max(1, min(100, ms.size // 10))
    roll = rolling_mean(ms, rw)
    ax2.plot(frames[rw - 1:], roll, lw=1.2, color="tab:green", label=f"wall, rolling mean ({rw} frames)")
    first, last, ratio = flatness(ms, window)
    ax2.set_ylabel("end-to-end ms / frame")
    cpu = result["frame_cpu_ms"]
    c_first, c_last, c_ratio = flatness(cpu, window)
    ax4.plot(frames[:cpu.size], cpu, lw=0.3, color="0.7", label="per frame")
    ax4.plot(frames[rw - 1:cpu.size], rolling_mean(cpu, rw), lw=1.2, color="tab:purple",
             label=f"rolling mean ({rw} frames)")
    ax4.set_ylim(0, np.percentile(cpu, 99.5) * 1.1 if cpu.size else 1)
    ax4.set_ylabel("main-thread CPU ms / frame")
    ax4.set_xlabel("frame")
    ax4.legend(loc="upper right", fontsize=8)
    ax4.text(0.01, 0.95, f"first {window}: {c_first:.1f} ms, last {window}: {c_last:.1f} ms, ratio {c_ratio:.2f}",
             transform=ax4.transAxes, fontsize=8, va="top")
    ax2.set_ylim(0, np.percentile(ms, 99.5) * 1.1 if ms.size else 1)
    ax2.legend(loc="upper right", fontsize=8)
    ax2.text(0.01, 0.95, f"first {window}: {first:.0f} ms, last {window}: {last:.0f} ms, ratio {ratio:.2f}",
             transform=ax2.transAxes, fontsize=8, va="top")
    ax3 = ax2.twinx()
    ax3.plot(s[:, 1], s[:, 3], lw=0.8, color="tab:orange", alpha=0.6)
    ax3.set_ylabel("load average (1 min)", color="tab:orange", fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb", encoding=None) as fh:
        fig.savefig(fh, format="png", dpi=80)
    plt.close(fig)


def write_frames_csv(path: str, result: dict) -> None:
    from dynslam.io.files import atomic_open

    with atomic_open(path) as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "end_to_end_ms", "main_thread_cpu_ms", "pipeline_frame_total_ms"])
        ft, cpu = result["frame_total_ms"], result["frame_cpu_ms"]
        for i, v in enumerate(result["frame_ms"]):
            w.writerow([i, f"{v:.3f}", f"{cpu[i]:.3f}", f"{ft[i]:.3f}" if i < ft.size else ""])


def markdown(result: dict, window: int, args) -> str:
    s = result["summary"]
    first, last, ratio = flatness(result["frame_ms"], window)
    f_first, f_last, f_ratio = flatness(result["frame_total_ms"], window)
    c_first, c_last, c_ratio = flatness(result["frame_cpu_ms"], window)
    load = result["samples"][:, 3]
    peak_gb = result["peak_rss_bytes"] / GB
    rows = [
        ("frames (processed / lost / skipped)", f"{s['frames']} ({s['processed']} / {s['lost']} / {s['skipped']})", ""),
        ("keyframes / loops / keyframe reuses", f"{s['keyframes']} / {s['loops'] if s['loops'] >= 0 else 'n/a'} / "
         f"{s.get('keyframe_reuses', 'n/a')}", ""),
        ("wall time (s), frames/s", f"{result['wall_s']:.0f}, {s['frames'] / result['wall_s']:.2f}", ""),
        ("peak RSS (GiB; sampled / ru_maxrss; bytes)",
         f"{result['peak_rss_sampled_bytes'] / GB:.2f} / {peak_gb:.2f}; {result['peak_rss_bytes']:.3g}",
         f"<= 2 GB (2e9 bytes): {'yes' if result['peak_rss_bytes'] <= 2e9 else 'NO'}"),
        ("RSS after the first window -> end (GB)", _rss_growth(result, window), ""),
        (f"end-to-end ms/frame, first {window} -> last {window}", f"{first:.1f} -> {last:.1f} (x{ratio:.2f})",
         f"<= 1.2x: {'yes' if ratio <= 1.2 else 'NO'}"),
        (f"pipeline frame_total ms, first {window} -> last {window}", f"{f_first:.1f} -> {f_last:.1f} (x{f_ratio:.2f})",
         ""),
        (f"main-thread CPU ms/frame, first {window} -> last {window}",
         f"{c_first:.1f} -> {c_last:.1f} (x{c_ratio:.2f})", "load-insensitive"),
    ]
    period = 2 * (args.render - 1) if args.frames != args.render and args.render > 1 else 0
    if period:
        # The played-back path repeats every 2 (render - 1) frames and the per-frame work follows
        # the scene; windows of whole periods compare like with like.
        pw = max(period, int(round(window / period)) * period)
        pf, pl, pr = flatness(result["frame_cpu_ms"], pw)
        wf, wl, wr = flatness(result["frame_ms"], pw)
        rows += [(f"same, windows of {pw} frames (whole path periods): wall / main-thread CPU",
                  f"x{wr:.2f} / x{pr:.2f} ({pf:.1f} -> {pl:.1f} ms CPU)", "")]
    rows += [
        ("RSS at frames " + " / ".join(str(f) for f in _rss_marks(result)), _rss_at(result), ""),
        (f"end-to-end wall ms/frame per {window}-frame window", _per_window(result["frame_ms"], window), ""),
        (f"main-thread CPU ms/frame per {window}-frame window", _per_window(result["frame_cpu_ms"], window), ""),
    ]
    for name, (mem, disk, n_mem, n_disk) in result.get("stores", {}).items():
        rows.append((f"{name} keyframe images at the end: memory / disk (MB, keyframes)",
                     f"{mem / 2**20:.0f} ({n_mem}) / {disk / 2**20:.0f} ({n_disk})", ""))
    rows += [
        ("load average 1 min, first / last window", _load_windows(result, window), ""),
        ("ATE rmse (m, SE(3)-aligned)", f"{s.get('ate_rmse', float('nan')):.4f}", ""),
        ("load average 1 min (min / median / max)", f"{load.min():.1f} / {np.median(load):.1f} / {load.max():.1f}",
         "2 cores, shared"),
    ]
    out = ["| quantity | value | target |", "|---|---:|---|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    out += ["", "| stage | mean ms (wall) | CPU mean ms | median ms | max ms | count |", "|---|---:|---:|---:|---:|---:|"]
    for name, st in sorted(result["stages"].items(), key=lambda kv: -kv[1]["mean_ms"] * kv[1]["count"]):
        cpu = f"{st['cpu_mean_ms']:.1f}" if "cpu_mean_ms" in st else "-"
        out.append(f"| {name} | {st['mean_ms']:.1f} | {cpu} | {st['median_ms']:.1f} | {st['max_ms']:.1f} | {st['count']} |")
    return "\n".join(out)


def _load_windows(result: dict, window: int) -> str:
    s = result["samples"]
    n = s[-1, 1]
    first = s[s[:, 1] <= min(window, n), 3]
    last = s[s[:, 1] >= n - window, 3]
    return f"{first.mean():.1f} / {last.mean():.1f}" if first.size and last.size else "n/a"


def _rss_marks(result: dict) -> list[int]:
    n = int(result["samples"][-1, 1]) if result["samples"].size else 0
    return [f for f in (1000, 2000, 4000, 6000, 8000, 10000) if f <= n] or [n]


def _rss_at(result: dict) -> str:
    """RSS (GB) at the first sample with at least that many frames done."""
    s = result["samples"]
    out = []
    for f in _rss_marks(result):
        at = s[s[:, 1] >= f]
        out.append(f"{at[0, 2] / GB:.2f}" if at.size else "n/a")
    return " / ".join(out)


def _per_window(ms: np.ndarray, window: int) -> str:
    ms = np.asarray(ms, float)
    return ", ".join(f"{ms[a:a + window].mean():.0f}" for a in range(0, ms.size, window) if ms[a:a + window].size)


def _rss_growth(result: dict, window: int) -> str:
    s = result["samples"]
    after = s[s[:, 1] >= min(window, s[-1, 1])]
    if after.size == 0:
        return "n/a"
    return f"{after[0, 2] / GB:.2f} -> {s[-1, 2] / GB:.2f}"


def result_from_partial(partial_path: str, run_dir: str, seq_path: str) -> dict:
    """The measurements of an unfinished run: partial.json (written every minute by run_measured)
    plus the run folder's last checkpoint files (frames.csv, trajectory.txt).

    Same keys as run_measured's result; frame_total_ms comes from frames.csv's ms column,
    loops are unknown (-1: loops.json is written at the end), the ATE is of the checkpointed
    trajectory, stages is empty (timings.json is written at the end).
    """
    from dynslam.evaluation import ate
    from dynslam.io.tum import TumSequence, read_trajectory

    with open(partial_path, encoding="utf-8") as fh:
        part = json.load(fh)
    ends = np.asarray(part["frame_end_s"], float)
    cpu = np.asarray(part["frame_cpu_s"], float)
    samples = np.asarray(part["samples"], float).reshape(-1, 4)
    with open(os.path.join(run_dir, "frames.csv"), newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    status = [r["status"] for r in rows]
    traj = read_trajectory(os.path.join(run_dir, "trajectory.txt"))
    summary = {"frames": len(ends), "processed": sum(s != "skipped" for s in status[:len(ends)]),
               "lost": status.count("lost"), "skipped": status.count("skipped"), "keyframes": status.count("keyframe"),
               "loops": -1, "ate_rmse": ate(TumSequence(seq_path).groundtruth, traj, align="se3").rmse,
               "checkpointed_frames": len(rows)}
    peak = int(samples[:, 2].max(initial=0))
    return {"summary": summary, "frame_ms": np.diff(np.concatenate([[0.0], ends])) * 1000.0,
            "frame_cpu_ms": np.diff(np.concatenate([[0.0], cpu])) * 1000.0,
            "frame_total_ms": np.array([float(r["ms"]) for r in rows if r.get("ms")], float),
            "cpu_ms_per_frame": float("nan"), "samples": samples, "peak_rss_bytes": peak,
            "peak_rss_sampled_bytes": peak, "wall_s": float(ends[-1]) if ends.size else 0.0, "stages": {}}


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--work", default="/tmp/bench_long", help="folder for the sequences and the run (default %(default)s)")
    p.add_argument("--render", type=int, default=900, help="frames of the rendered loop (default 900, one lap ~780)")
    p.add_argument("--frames", type=int, default=10000, help="frames of the run (default 10000)")
    p.add_argument("--seed", type=int, default=7, help="synth room seed")
    p.add_argument("--movers", type=int, default=2, help="moving objects in the room (default 2)")
    p.add_argument("--window", type=int, default=1000, help="frames compared at the start and the end (default 1000)")
    p.add_argument("--sample-s", type=float, default=0.5, help="RSS sampling period in seconds")
    p.add_argument("--config", default=None, help="YAML config overrides")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--plot", default=None, help="PNG to write (default WORK/long.png)")
    p.add_argument("--progress", action="store_true", help="show the pipeline's progress bar")
    p.add_argument("--from-partial", action="store_true",
                   help="do not run: report an unfinished (killed) run from WORK/partial.json and its run folder")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    from dynslam.config import load_config
    from dynslam.errors import DynSlamError
    from dynslam.io.files import write_json
    from dynslam.synth import generate_room

    try:
        cfg = load_config(args.config, args.set)
        base = os.path.join(args.work, f"room_loop{args.render}_m{args.movers}_s{args.seed}")
        if not os.path.isfile(os.path.join(base, "groundtruth.txt")):
            print(f"rendering {args.render} frames into {base} ...", file=sys.stderr, flush=True)
            generate_room(base, frames=args.render, loop=True, movers=args.movers, seed=args.seed, overwrite=True)
        seq = base
        if args.frames != args.render:
            seq = make_pingpong_sequence(base, os.path.join(args.work, f"long{args.frames}_from{args.render}"),
                                         args.frames)
        run_dir = os.path.join(args.work, f"run{args.frames}")
        from dynslam.io.run_folder import prepare_run_folder

        if args.from_partial:
            result = result_from_partial(os.path.join(args.work, "partial.json"), run_dir, seq)
            return _report(args, seq, run_dir, result)
        prepare_run_folder(run_dir, overwrite=True, resume=False)
        result = run_measured(seq, run_dir, cfg, max_frames=args.frames, sample_s=args.sample_s,
                              progress=args.progress, partial_path=os.path.join(args.work, "partial.json"))
    except DynSlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return _report(args, seq, run_dir, result)


def _report(args, seq: str, run_dir: str, result: dict) -> int:
    from dynslam.io.files import write_json

    write_frames_csv(os.path.join(args.work, f"frames{args.frames}.csv"), result)
    write_json(os.path.join(args.work, f"samples{args.frames}.json"),
               {"columns": ["s", "frames_done", "rss_bytes", "load1"], "samples": result["samples"].tolist()})
    plot = args.plot or os.path.join(args.work, "long.png")
    plot_run(plot, result, args.window, f"dynslam, {args.frames} frames of a synth room --loop "
                                        f"({args.render} rendered, played forward/back), 640x480")
    print(f"sequence: {seq}\nrun: {run_dir}\nplot: {plot}\n")
    print(markdown(result, args.window, args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
