#!/usr/bin/env python
"""Benchmark the odometry / tracking front end: accuracy (ATE, RPE) and speed per frame.

Runs, on the same preloaded frames in the same process, the dvo frame-to-keyframe Tracker and
Open3D's tensor RGB-D odometry (both chained frame to frame, as the reference figures in the
issue, and inside the same Tracker), and prints a markdown table. Speed is the wall time of
odometry (prepare + track) per frame; speed ratios are against Open3D measured in this run.

Example (the BENCHMARKS.md figures):
    OMP_NUM_THREADS=1 python tools/bench_odometry.py
    python tools/bench_odometry.py --methods dvo --set odometry.finest_level=1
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
                   help="tracker = frame-to-keyframe Tracker; f2f = chained frame to frame (no keyframes)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--config", default=None, help="YAML config file")
    p.add_argument("--threads", type=int, default=1, help="OMP / OpenCV threads (default 1, as in tests)")
    return p.parse_args(argv)


def _run(method: str, mode: str, cfg, frames, intrinsics):
    """Poses (N, 4, 4), odometry ms per frame (excluding the first), keyframes, lost frames."""
    import copy

    import numpy as np

    from dynslam.odometry import make_odometry
    from dynslam.tracking import Tracker

    cfg = copy.deepcopy(cfg)
    cfg.odometry.method = method
    poses, times, nkf, nlost = [], [], 0, 0
    if mode == "tracker":
        tracker = Tracker(cfg, intrinsics)
        for f in frames:
            t0 = time.perf_counter()
            step = tracker.commit(f, None, tracker.estimate(f, None))
            times.append(time.perf_counter() - t0)
            poses.append(step.T_world_cam)
            nkf += step.new_keyframe is not None
            nlost += step.lost
    else:
        odo = make_odometry(cfg.odometry, intrinsics, (cfg.input.min_depth, cfg.input.max_depth))
        prev, T, vel = None, np.eye(4), np.eye(4)
        for f in frames:
            t0 = time.perf_counter()
            cur = odo.prepare(f, None)
            if prev is not None:
                est = odo.track(prev, cur, vel if method == "dvo" else None)
                nlost += not est.ok
                vel = est.T_ref_cur
                T = T @ est.T_ref_cur
            times.append(time.perf_counter() - t0)
            poses.append(T.copy())
            prev = cur
    ms = 1e3 * float(np.mean(times[1:])) if len(times) > 1 else float("nan")
    return np.array(poses), ms, nkf, nlost


def main(argv=None) -> int:
    args = _parse(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import cv2
    import numpy as np

    cv2.setNumThreads(args.threads)
    from dynslam.config import load_config
    from dynslam.evaluation import ate, rpe
    from dynslam.io.tum import TumSequence, read_trajectory
    from dynslam.types import Trajectory

    cfg = load_config(args.config, args.set)
    seq = TumSequence(args.sequence)
    n = len(seq) if args.max_frames <= 0 else min(args.max_frames, len(seq))
    frames = [seq.frame(i) for i in range(n)]
    gt = read_trajectory(os.path.join(args.sequence, "groundtruth.txt"))
    stamps = seq.timestamps[:n]
    # Warm-up: load the compiled dvo kernel (numba cache) outside the timed runs.
    _run("dvo", "f2f", cfg, frames[:2], seq.intrinsics)

    rows = []
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
            poses, ms, nkf, nlost = _run(method, mode, cfg, frames, seq.intrinsics)
            est = Trajectory(stamps, poses, f"{method}-{mode}")
            a = ate(gt, est, align="se3")
            r = rpe(gt, est, delta=1, delta_unit="frames")
            rows.append((method, mode, a.rmse, r.trans_rmse, r.rot_rmse_deg, ms, nkf, nlost))
            print(f"# {method:17s} {mode:7s} ATE {a.rmse:.4f} m  RPE {r.trans_rmse:.4f} m  {ms:.1f} ms/frame",
                  file=sys.stderr, flush=True)

    o3d_ms = [r[5] for r in rows if r[0].startswith("open3d")]
    ref_ms = float(np.median(o3d_ms)) if o3d_ms else float("nan")
    print(f"Sequence `{os.path.basename(os.path.normpath(args.sequence))}`, {n} frames, "
          f"OMP/OpenCV threads {args.threads}; overrides: {' '.join(args.set) or 'none'}")
    print()
    print("| method | mode | ATE RMSE (m) | RPE 1-frame (m) | RPE (deg) | odometry ms/frame | x Open3D speed | "
          "keyframes | lost |")
    print("|---|---|---|---|---|---|---|---|---|")
    for method, mode, a, r, rd, ms, nkf, nlost in rows:
        ratio = ref_ms / ms if ms == ms and ref_ms == ref_ms else float("nan")
        print(f"| {method} | {mode} | {a:.4f} | {r:.4f} | {rd:.3f} | {ms:.1f} | {ratio:.2f} | "
              f"{nkf if mode == 'tracker' else '-'} | {nlost} |")
    print()
    print(f"x Open3D speed = median Open3D ms/frame in this run ({ref_ms:.1f} ms) / this row's ms/frame "
          "(> 1 is faster). The machine is shared: absolute timings are pessimistic.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
