#!/usr/bin/env python
"""Benchmark the odometry / tracking front end: accuracy (ATE, RPE) and speed per frame.

Runs, on the same preloaded frames in the same process, the dvo frame-to-keyframe Tracker and
Open3D's tensor RGB-D odometry (both chained frame to frame, as the reference figures in the
issue, and inside the same Tracker), and prints a markdown table. Speed is the wall time of
odometry (prepare + track) per frame; speed ratios are against Open3D measured in this run.

Example (the BENCHMARKS.md figures):
    OMP_NUM_THREADS=1 python tools/bench_odometry.py
    python tools/bench_odometry.py --methods dvo --set odometry.finest_level=1

--pipeline OUT runs the whole `dynslam run` pipeline instead (config and overrides as given) and
reports, per call of Tracker.estimate, the first (semantic mask) and the second estimate of a frame
(after the motion check grew the mask): CPU ms of the call and of its preparation, Gauss-Newton
iterations, and the run's ATE. It only wraps the tracker's public methods, so it also measures an
older checkout (run from outside the checkout with PYTHONPATH=SNAPSHOT):
    OMP_NUM_THREADS=1 python tools/bench_odometry.py --pipeline /tmp/x --sequence SEQ \
        --config configs/semantic.yaml --set masking.detect_every=1 [--set odometry.warm_start=false]
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _parse(argv):
    here = os.path.dirname(os.path.abspath(__file__))
    default_seq = os.path.join(os.path.dirname(os.path.dirname(here)), "shared", "data", "rgbd_dataset_freiburg1_rpy")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--sequence", default=os.environ.get("DYNSLAM_BENCH_SEQUENCE", default_seq),
                   help="TUM-layout sequence with groundtruth.txt (default: shared fr1_rpy)")
    p.add_argument("--max-frames", type=int, default=0, help="use only the first N frames (0 = all)")
    p.add_argument("--methods", default="dvo,open3d-p2plane,open3d-intensity,open3d-hybrid",
                   help="comma-separated odometry methods")
    p.add_argument("--modes", default="tracker,f2f",
                   help="tracker = frame-to-keyframe Tracker; tracker+smooth = the same, then the end-of-run "
                        "smoother (dynslam.smoothing, config smoothing.*, no back end); f2f = chained frame to frame "
                        "(no keyframes)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--config", default=None, help="YAML config file")
    p.add_argument("--threads", type=int, default=1, help="OMP / OpenCV threads (default 1, as in tests)")
    p.add_argument("--pipeline", default=None, metavar="OUT",
                   help="run the whole pipeline into OUT and report the first and second estimate per frame")
    return p.parse_args(argv)


def _run(method: str, mode: str, cfg, frames, intrinsics):
    """Poses (N, 4, 4), odometry wall and CPU ms per frame (excluding the first), keyframes, lost
    frames, iterations per frame. CPU = this thread's CPU time (time.thread_time), which other
    jobs on the shared cores inflate far less than the wall time."""
    import copy

    import numpy as np

    from dynslam.odometry import make_odometry
    from dynslam.tracking import Tracker

    cfg = copy.deepcopy(cfg)
    cfg.odometry.method = method
    poses, times, cpu, nkf, nlost, iters = [], [], [], 0, 0, 0
    smooth_cpu_ms = float("nan")
    if mode in ("tracker", "tracker+smooth"):
        tracker = Tracker(cfg, intrinsics)
        for f in frames:
            t0, c0 = time.perf_counter(), time.thread_time()
            est = tracker.estimate(f, None)
            step = tracker.commit(f, None, est)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            iters += est.iterations
            poses.append(step.T_world_cam)
            nkf += step.new_keyframe is not None
            nlost += step.lost
        if mode == "tracker+smooth":
            from dynslam.smoothing import smooth_run
            from dynslam.types import Trajectory

            c0 = time.thread_time()
            raw = Trajectory(np.array([f.timestamp for f in frames]), np.array(poses), "tracker")
            smoothed, _ = smooth_run(raw, [f.index for f in frames], tracker.keyframe_poses(),
                                     tracker.keyframe_frames(), tracker.measurements(), cfg.smoothing)
            smooth_cpu_ms = 1e3 * (time.thread_time() - c0)
            poses = list(smoothed.poses)
    else:
        odo = make_odometry(cfg.odometry, intrinsics, (cfg.input.min_depth, cfg.input.max_depth))
        prev, T, vel = None, np.eye(4), np.eye(4)
        for f in frames:
            t0, c0 = time.perf_counter(), time.thread_time()
            cur = odo.prepare(f, None)
            if prev is not None:
                est = odo.track(prev, cur, vel if method == "dvo" else None)
                nlost += not est.ok
                iters += est.iterations
                vel = est.T_ref_cur
                T = T @ est.T_ref_cur
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            poses.append(T.copy())
            prev = cur
    ms = 1e3 * float(np.mean(times[1:])) if len(times) > 1 else float("nan")
    cpu_ms = 1e3 * float(np.mean(cpu[1:])) if len(cpu) > 1 else float("nan")
    return np.array(poses), ms, cpu_ms, nkf, nlost, iters / max(len(frames) - 1, 1), smooth_cpu_ms


def _pipeline(args, cfg) -> int:
    """The pipeline with Tracker.estimate and the odometry's prepare wrapped (thread CPU time)."""
    import json

    import numpy as np

    import dynslam
    from dynslam.pipeline import Pipeline, open_sequence

    pipe = Pipeline(cfg, open_sequence(args.sequence, cfg), args.pipeline)
    tracker, odo = pipe.tracker, pipe.tracker.odometry
    calls = []  # (frame index, n-th estimate of that frame, CPU s, prepare CPU s, iterations, ok)
    prep = [0.0]
    estimate, prepare = tracker.estimate, odo.prepare

    def timed_prepare(*a, **k):
        c0 = time.thread_time()
        try:
            return prepare(*a, **k)
        finally:
            prep[0] += time.thread_time() - c0

    def timed_estimate(frame, mask=None):
        prep[0] = 0.0
        c0 = time.thread_time()
        est = estimate(frame, mask)
        nth = 1 + sum(1 for c in calls[-3:] if c[0] == frame.index)
        calls.append((frame.index, nth, time.thread_time() - c0, prep[0], est.iterations, est.ok))
        return est

    tracker.estimate, odo.prepare = timed_estimate, timed_prepare
    pipe.run(args.max_frames or None)
    with open(os.path.join(args.pipeline, "metrics.json")) as fh:
        ate_rmse = json.load(fh)["ate"]["rmse"]
    print(f"dynslam from {os.path.dirname(dynslam.__file__)}; sequence {args.sequence}; overrides: "
          f"{' '.join(args.set) or 'none'}; load {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print("| estimate | calls | CPU ms/call | prepare CPU ms/call | iterations/call | not ok | ATE (m) |")
    print("|---|---|---|---|---|---|---|")
    for nth in (1, 2):
        # frame 0 (keyframe 0, nothing to track) and the first tracked frame (JIT load) are left out
        rows = [c for c in calls if c[1] == nth and c[0] > 1]
        if not rows:
            continue
        a = np.array([c[2:5] for c in rows], dtype=float)
        print(f"| {'first' if nth == 1 else 'second'} | {len(rows)} | {1e3 * a[:, 0].mean():.2f} | "
              f"{1e3 * a[:, 1].mean():.2f} | {a[:, 2].mean():.1f} | {sum(not c[5] for c in rows)} | {ate_rmse:.4f} |")
    return 0


def main(argv=None) -> int:
    args = _parse(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import cv2
    import numpy as np

    cv2.setNumThreads(args.threads)
    from dynslam.config import load_config
    if args.pipeline:
        return _pipeline(args, load_config(args.config, args.set))
    from dynslam.evaluation import ate, rpe
    from dynslam.io.tum import read_trajectory
    from dynslam.pipeline import open_sequence
    from dynslam.types import Trajectory

    cfg = load_config(args.config, args.set)
    seq = open_sequence(args.sequence, cfg)  # input.camera / depth_factor / max_difference as `dynslam run`
    n = len(seq) if args.max_frames <= 0 else min(args.max_frames, len(seq))
    frames = [seq.frame(i) for i in range(n)]
    gt = read_trajectory(os.path.join(args.sequence, "groundtruth.txt"))
    stamps = seq.timestamps[:n]
    # Warm-up: load the compiled dvo kernel (numba cache) outside the timed runs.
    _run("dvo", "f2f", cfg, frames[:2], seq.intrinsics)

    rows, smoothing_cpu = [], []
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
            poses, ms, cpu_ms, nkf, nlost, it, smooth_ms = _run(method, mode, cfg, frames, seq.intrinsics)
            if smooth_ms == smooth_ms:
                smoothing_cpu.append(f"{method} {mode}: {smooth_ms:.0f} ms")
            est = Trajectory(stamps, poses, f"{method}-{mode}")
            a = ate(gt, est, align="se3")
            r = rpe(gt, est, delta=1, delta_unit="frames")
            rows.append((method, mode, a.rmse, r.trans_rmse, r.rot_rmse_deg, ms, cpu_ms, nkf, nlost, it))
            print(f"# {method:17s} {mode:7s} ATE {a.rmse:.4f} m  RPE {r.trans_rmse:.4f} m {r.rot_rmse_deg:.3f} deg  "
                  f"{ms:.1f} ms/frame (CPU {cpu_ms:.1f})  kf {nkf}  iterations/frame {it:.1f}  "
                  f"load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)

    o3d_ms = [r[6] for r in rows if r[0].startswith("open3d")]
    ref_ms = float(np.median(o3d_ms)) if o3d_ms else float("nan")
    print(f"Sequence `{os.path.basename(os.path.normpath(args.sequence))}`, {n} frames, "
          f"OMP/OpenCV threads {args.threads}; overrides: {' '.join(args.set) or 'none'}")
    print()
    print("| method | mode | ATE RMSE (m) | RPE 1-frame (m) | RPE (deg) | odometry wall ms/frame | CPU ms/frame | "
          "x Open3D speed (CPU) | iterations/frame | keyframes | lost |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for method, mode, a, r, rd, ms, cpu_ms, nkf, nlost, it in rows:
        ratio = ref_ms / cpu_ms if cpu_ms == cpu_ms and ref_ms == ref_ms else float("nan")
        its = f"{it:.1f}" if method == "dvo" else "-"
        print(f"| {method} | {mode} | {a:.4f} | {r:.4f} | {rd:.3f} | {ms:.1f} | {cpu_ms:.1f} | {ratio:.2f} | {its} | "
              f"{nkf if mode.startswith('tracker') else '-'} | {nlost} |")
    print()
    print(f"x Open3D speed = median Open3D CPU ms/frame in this run ({ref_ms:.1f} ms) / this row's CPU ms/frame "
          f"(> 1 is faster). Load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} "
          "(2 shared cores: wall times are pessimistic).")
    if smoothing_cpu:
        print(f"End-of-run smoothing (once, not in the per-frame times), CPU: {'; '.join(smoothing_cpu)}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
