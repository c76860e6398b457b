#!/usr/bin/env python
"""Benchmark dynslam.evaluation against evo 1.38.1: every listed reference value, pair counts, timing.

Prints Markdown tables (for BENCHMARKS.md, section "Evaluation (issue 2)"):
1. every reference value listed in the shared data's SOURCE.md files: the listed (rounded)
   value, evo computed now, dynslam, and the relative difference dynslam vs evo;
2. pair counts of every estimate at max_diff 0.01 s and 0.02 s, dynslam vs evo;
3. time of ATE on fr2_desk (2893 estimated vs 20957 ground-truth poses), dynslam vs evo in
   the same run (file reading, and association + alignment + ATE), median of --repeat runs.

evo is the test extra (pip install -e '.[test]'). Example:
    OMP_NUM_THREADS=1 python tools/bench_evaluation.py --repeat 7
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy: two shared cores

REPO = Path(__file__).resolve().parent.parent
DEFAULT_DATA = Path(os.environ.get("DYNSLAM_SHARED_DATA", REPO.parent / "shared" / "data"))
EVO = "evo_tum_trajectories"
BONN = "bonn_dynamic_amos_slam_trajectories"

# The values listed in SOURCE.md (evo 1.38.1 defaults, t_max_diff 0.01 unless noted), as
# (folder, gt, est, metric, align, delta, max_diff, {key: listed value}); "pairs" included.
REFERENCE = [
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "ate", "none", 1, 0.01,
     {"pairs": 785, "rmse": 0.020079, "mean": 0.018063, "median": 0.016518, "max": 0.043289}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "ate", "se3", 1, 0.01,
     {"pairs": 785, "rmse": 0.013470, "mean": 0.012024, "median": 0.011183, "max": 0.034760}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift.txt", "ate", "se3", 1, 0.01,
     {"pairs": 785, "rmse": 0.013470, "mean": 0.012025}),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "ate", "se3", 1, 0.01,
     {"pairs": 2174, "rmse": 0.008119, "mean": 0.007492, "median": 0.007415, "max": 0.024300}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "ate", "sim3", 1, 0.01,
     {"pairs": 32, "rmse": 0.009755, "mean": 0.008219, "median": 0.007909, "max": 0.027924}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "rpe_t", "none", 1, 0.01,
     {"pairs": 784, "rmse": 0.005764, "mean": 0.004816, "median": 0.004139, "max": 0.020866}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "rpe_r", "none", 1, 0.01,
     {"pairs": 784, "rmse": 0.353613, "mean": 0.300307, "median": 0.262139, "max": 1.633296}),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "rpe_t", "se3", 30, 0.01, {"pairs": 72, "rmse": 0.007844}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", "ate", "se3", 1, 0.01,
     {"pairs": 210, "rmse": 0.007083, "mean": 0.006015, "median": 0.005404, "max": 0.028437}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", "ate", "se3", 1, 0.02, {"pairs": 357, "rmse": 0.008198}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", "rpe_t", "none", 1, 0.01, {"rmse": 0.007408, "mean": 0.005925}),
]

ESTIMATES = [
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift.txt"),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift_short.txt"),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt"),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt"),
    (BONN, "groundtruth.txt", "KeyFrameTrajectory.txt"),
]


def evo_value(gt_path, est_path, metric, align, delta, max_diff):
    """(stats dict incl. 'pairs') computed by evo's own functions, as evo_ape / evo_rpe do."""
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff)
    kw = {"align": align != "none", "correct_scale": align == "sim3"}
    if metric == "ate":
        res = main_ape.ape(ref, est, metrics.PoseRelation.translation_part, **kw)
    else:
        relation = metrics.PoseRelation.translation_part if metric == "rpe_t" else metrics.PoseRelation.rotation_angle_deg
        res = main_rpe.rpe(ref, est, relation, delta=delta, delta_unit=metrics.Unit.frames, **kw)
    out = dict(res.stats)
    out["pairs"] = int(res.np_arrays["error_array"].size)
    return out


def our_value(gt_path, est_path, metric, align, delta, max_diff):
    from dynslam.evaluation import ate, rpe

    if metric == "ate":
        r = ate(str(gt_path), str(est_path), align=align, max_diff=max_diff)
        return {"pairs": r.pairs, "rmse": r.rmse, "mean": r.mean, "median": r.median, "std": r.std, "max": r.max}
    r = rpe(str(gt_path), str(est_path), delta=delta, align=align, max_diff=max_diff)
    p = "trans_" if metric == "rpe_t" else "rot_"
    s = "" if metric == "rpe_t" else "_deg"
    return {"pairs": r.pairs, **{k: getattr(r, f"{p}{k}{s}") for k in ("rmse", "mean", "median", "std", "max")}}


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b) if b else abs(a - b)


def reference_table(data: Path) -> tuple[list[str], float]:
    names = {"ate": "ATE (m)", "rpe_t": "RPE trans (m)", "rpe_r": "RPE rot (deg)"}
    lines = ["| estimate | metric | align | delta | max_diff | value | listed (SOURCE.md) | evo 1.38.1 now | dynslam "
             "| rel. diff dynslam vs evo |",
             "|---|---|---|---:|---:|---|---:|---:|---:|---:|"]
    worst = 0.0
    for folder, gt, est, metric, align, delta, max_diff, listed in REFERENCE:
        g, e = data / folder / gt, data / folder / est
        ev = evo_value(g, e, metric, align, delta, max_diff)
        ours = our_value(g, e, metric, align, delta, max_diff)
        for key, value in listed.items():
            if key == "pairs":
                lines.append(f"| {est} | {names[metric]} | {align} | {delta} | {max_diff} | pairs | {value} | "
                             f"{ev['pairs']} | {ours['pairs']} | {'equal' if ev['pairs'] == ours['pairs'] else 'DIFFERENT'} |")
                if ev["pairs"] != ours["pairs"]:
                    worst = float("inf")
                continue
            rel = _rel(ours[key], ev[key])
            worst = max(worst, rel)
            lines.append(f"| {est} | {names[metric]} | {align} | {delta} | {max_diff} | {key} | {value:.6f} | "
                         f"{ev[key]:.9f} | {ours[key]:.9f} | {rel:.1e} |")
    return lines, worst


def pairs_table(data: Path) -> tuple[list[str], bool]:
    from dynslam.evaluation import associate_trajectories
    from dynslam.io.tum import read_trajectory
    from evo.core import sync
    from evo.tools import file_interface

    lines = ["| ground truth | estimate | poses | pairs evo @0.01 | dynslam @0.01 | pairs evo @0.02 | dynslam @0.02 |",
             "|---|---|---:|---:|---:|---:|---:|"]
    same = True
    for folder, gt, est in ESTIMATES:
        g, e = data / folder / gt, data / folder / est
        eg, ee = file_interface.read_tum_trajectory_file(str(g)), file_interface.read_tum_trajectory_file(str(e))
        og, oe = read_trajectory(str(g)), read_trajectory(str(e))
        cells = []
        for md in (0.01, 0.02):
            n_evo = sync.associate_trajectories(eg, ee, max_diff=md)[0].num_poses
            n_ours = len(associate_trajectories(og, oe, max_diff=md))
            same &= n_evo == n_ours
            cells += [str(n_evo), str(n_ours)]
        lines.append(f"| {gt} | {est} | {len(oe)} | " + " | ".join(cells) + " |")
    return lines, same


def _median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def timing_table(data: Path, repeat: int) -> list[str]:
    from dynslam.evaluation import ate, rpe
    from dynslam.io.tum import read_trajectory
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync
    from evo.tools import file_interface

    g, e = data / EVO / "fr2_desk_groundtruth.txt", data / EVO / "fr2_desk_ORB.txt"
    og, oe = read_trajectory(str(g)), read_trajectory(str(e))
    eg, ee = file_interface.read_tum_trajectory_file(str(g)), file_interface.read_tum_trajectory_file(str(e))
    eg.poses_se3, ee.poses_se3  # noqa: B018 - build evo's pose cache once, outside the timing

    def evo_read():
        a = file_interface.read_tum_trajectory_file(str(g))
        b = file_interface.read_tum_trajectory_file(str(e))
        a.poses_se3, b.poses_se3  # noqa: B018 - evo builds SE(3) matrices lazily; ATE needs them

    def evo_ate():
        r, s = sync.associate_trajectories(copy.deepcopy(eg), copy.deepcopy(ee), max_diff=0.02)
        main_ape.ape(r, s, metrics.PoseRelation.translation_part, align=True)

    def evo_rpe():
        r, s = sync.associate_trajectories(copy.deepcopy(eg), copy.deepcopy(ee), max_diff=0.02)
        for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
            main_rpe.rpe(copy.deepcopy(r), copy.deepcopy(s), relation, delta=1, delta_unit=metrics.Unit.frames)

    rows = [
        ("read both files", _median_time(lambda: (read_trajectory(str(g)), read_trajectory(str(e))), repeat),
         _median_time(evo_read, repeat)),
        ("associate + SE(3) align + ATE", _median_time(lambda: ate(og, oe, align="se3"), repeat),
         _median_time(evo_ate, repeat)),
        ("whole: files -> ATE", _median_time(lambda: ate(str(g), str(e), align="se3"), repeat),
         _median_time(lambda: (evo_read(), evo_ate()), repeat)),
        ("associate + RPE (delta 1 frame, translation and rotation; evo: two runs)",
         _median_time(lambda: rpe(og, oe, delta=1), repeat), _median_time(evo_rpe, repeat)),
    ]
    lines = ["| fr2_desk, 2893 vs 20957 poses (max_diff 0.02) | dynslam (ms) | evo 1.38.1 (ms) | evo / dynslam |",
             "|---|---:|---:|---:|"]
    for name, ours, theirs in rows:
        lines.append(f"| {name} | {1000 * ours:.1f} | {1000 * theirs:.1f} | {theirs / ours:.1f}x |")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Timings are medians of --repeat runs on a shared, loaded machine.")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help=f"shared data folder holding {EVO}/ and {BONN}/ (default: {DEFAULT_DATA})")
    parser.add_argument("--repeat", type=int, default=5, help="timing repetitions, median reported (default: 5)")
    parser.add_argument("--no-timing", action="store_true", help="only the value tables")
    args = parser.parse_args(argv)
    for folder in (EVO, BONN):
        if not (args.data / folder).is_dir():
            parser.error(f"{args.data / folder} not found (use --data)")
    try:
        import evo  # noqa: F401
    except ImportError:
        parser.error("evo is not installed: pip install -e '.[test]'")

    lines, worst = reference_table(args.data)
    print("Reference values (SOURCE.md lists evo's values rounded to 6 decimals):\n")
    print("\n".join(lines))
    print(f"\nLargest relative difference dynslam vs evo: {worst:.1e}\n")
    lines, same = pairs_table(args.data)
    print("Pair counts (nearest-timestamp association) at both tolerances:\n")
    print("\n".join(lines))
    print(f"\nAll pair counts equal: {'yes' if same else 'NO'}\n")
    if not args.no_timing:
        print(f"Timing (median of {args.repeat}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}):\n")
        print("\n".join(timing_table(args.data, args.repeat)))
    return 0 if same and worst < 1e-6 else 1


if __name__ == "__main__":
    sys.exit(main())
