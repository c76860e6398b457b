"""Benchmark of the back end (dynslam.backend) and loop closure (dynslam.loops).

Parts (--part, default all):
  graph   simulated drifting odometry over a ground-truth trajectory that revisits itself:
          ATE of odometry only / with true loops / with true loops + injected false loops,
          for several seeds; compares the robust back end with one without a kernel.
  speed   back-end update time per keyframe and loop query time at --keyframes keyframes
          (synthetic keyframe descriptors drawn from a fixed pool of "scene" words, so that
          retrieval faces a realistic number of shared words), vs. a brute-force matcher.
  synth   rendered `dynslam synth room --loop` sequences, loop detection on the images but
          simulated drifting odometry between keyframes (isolates the back end and loops).
  run     the whole pipeline (`dynslam run`, map off) on rendered sequences with loops on and
          off: ATE ratio, loops accepted, false loops (> 0.2 m or 10 deg from the ground-truth
          relative pose), loops/backend stage cost, and the floor: the ATE with every keyframe at
          its ground-truth pose (frames follow their keyframe), which no back end or loop can beat
          (a ratio target below floor / off is out of reach of loop closure); loops accepted at the end of
          the run (LoopDetector.finish) are counted apart. Each run is a subprocess of this python, so
          PYTHONPATH may point at a snapshot of the code (e.g. `git archive HEAD`).

Prints markdown tables. Timings on the shared 2-core machine are pessimistic.

  OMP_NUM_THREADS=1 python tools/bench_backend.py --part graph --seeds 0 1 2
  OMP_NUM_THREADS=1 python tools/bench_backend.py --part run --sequences /tmp/backend/loop_s0 /tmp/backend/rep_s0
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dynslam.geometry import inverse, se3_exp, se3_log  # noqa: E402
from dynslam.types import LoopConstraint  # noqa: E402


# ---- simulated pose graphs ---------------------------------------------------------------------

def revisiting_trajectory(n: int, laps: float = 2.0, radius: float = 2.0) -> np.ndarray:
    """(n, 4, 4) T_world_cam of a camera circling a room ``laps`` times, looking inwards-ish.

    The camera bobs in height and yaws around the direction of travel, so all six degrees of
    freedom move; positions of lap 2 pass within centimetres of lap 1's, which is what loop
    closure needs.
    """
    poses = np.empty((n, 4, 4))
    for k in range(n):
        a = 2.0 * np.pi * laps * k / max(n - 1, 1)
        p = np.array([radius * np.cos(a), radius * np.sin(a), 1.5 + 0.1 * np.sin(3 * a)])
        # Camera z axis (optical) looks towards the room centre, slightly turned with 0.2 rad.
        yaw = a + np.pi + 0.2 * np.sin(2 * a)
        z = np.array([np.cos(yaw), np.sin(yaw), -0.1])
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = p
        poses[k] = T
    return poses


def simulate_odometry(gt: np.ndarray, rng, rot_sigma: float = 0.002, trans_sigma: float = 0.004,
                      rot_bias: float = 0.0015):
    """Relative measurements T_prev_cur = gt_rel @ exp(noise) with a constant yaw bias (drift).

    Returns (measurements list of 4x4, information 6x6 matching the random part of the noise).
    """
    meas = []
    bias = np.array([0.0, rot_bias, 0.0, 0.0, 0.0, 0.0])  # about the camera's y (down) axis: yaw drift
    for k in range(1, len(gt)):
        rel = inverse(gt[k - 1]) @ gt[k]
        noise = np.concatenate([rng.normal(0, rot_sigma, 3), rng.normal(0, trans_sigma, 3)]) + bias
        meas.append(rel @ se3_exp(noise))
    info = np.diag([1 / rot_sigma**2] * 3 + [1 / trans_sigma**2] * 3)
    return meas, info


def simulate_loops(gt: np.ndarray, rng, min_gap: int = 40, max_dist: float = 0.25, every: int = 3,
                   rot_sigma: float = 0.003, trans_sigma: float = 0.01) -> list[LoopConstraint]:
    """True loops: keyframe j to the nearest older keyframe i (>= min_gap back) within max_dist."""
    loops = []
    pos = gt[:, :3, 3]
    info = np.diag([1 / rot_sigma**2] * 3 + [1 / trans_sigma**2] * 3)
    for j in range(min_gap, len(gt), every):
        d = np.linalg.norm(pos[: j - min_gap + 1] - pos[j], axis=1)
        i = int(np.argmin(d))
        if d[i] > max_dist:
            continue
        noise = np.concatenate([rng.normal(0, rot_sigma, 3), rng.normal(0, trans_sigma, 3)])
        loops.append(LoopConstraint(i, j, inverse(gt[i]) @ gt[j] @ se3_exp(noise), info, 100))
    return loops


def simulate_local(gt: np.ndarray, rng, count: int = 3, rot_sigma: float = 0.002,
                   trans_sigma: float = 0.004) -> list[LoopConstraint]:
    """Local constraints as the pipeline adds them (keyframes.local_constraints): keyframe j
    aligned densely to keyframes j-2 .. j-1-count, measured with odometry-like noise."""
    out = []
    info = np.diag([1 / rot_sigma**2] * 3 + [1 / trans_sigma**2] * 3)
    for j in range(2, len(gt)):
        for i in range(max(0, j - 1 - count), j - 1):
            noise = np.concatenate([rng.normal(0, rot_sigma, 3), rng.normal(0, trans_sigma, 3)])
            out.append(LoopConstraint(i, j, inverse(gt[i]) @ gt[j] @ se3_exp(noise), info, 0))
    return out


def false_loops(gt: np.ndarray, rng, count: int = 1, min_error: float = 1.0) -> list[LoopConstraint]:
    """Wrong loops: j claims to be at keyframe i's place (identity-ish relative pose) though it is
    at least ``min_error`` metres away, as a repeated-texture match would."""
    out = []
    n = len(gt)
    pos = gt[:, :3, 3]
    info = np.diag([1 / 0.003**2] * 3 + [1 / 0.01**2] * 3)
    while len(out) < count:
        j = int(rng.integers(n // 2, n))
        i = int(rng.integers(0, j - 20))
        if np.linalg.norm(pos[i] - pos[j]) < min_error:
            continue
        T = se3_exp(np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.05, 3)]))
        out.append(LoopConstraint(i, j, T, info, 80))
    return out


def build_graph(cfg, gt: np.ndarray, meas, info, loops=(), update_every: int = 1, times=None, cpu_times=None,
                kinds=None):
    """Feed a simulated run into a PoseGraph keyframe by keyframe, loops as soon as both ends exist.

    Returns (graph, final poses (N, 4, 4)). ``times`` / ``cpu_times`` (lists) collect the wall /
    process CPU seconds of each update (CPU time is less distorted by other processes' load);
    ``kinds`` (list) gets, per update, (whether a loop with inliers > 0 came in, variables iSAM2
    relinearised, variables it re-eliminated).
    """
    from dynslam.backend import PoseGraph

    graph = PoseGraph(cfg)
    by_j: dict[int, list] = {}
    for loop in loops:
        by_j.setdefault(loop.j, []).append(loop)
    T = gt[0].copy()
    graph.add_keyframe(0, T)
    graph.update()
    for k in range(1, len(gt)):
        T = T @ meas[k - 1]
        graph.add_keyframe(k, T, prev_id=k - 1, T_prev_cur=meas[k - 1], information=info)
        looped = False
        for loop in by_j.get(k, []):
            graph.add_loop(loop)
            looped = looped or loop.inliers > 0
        if k % update_every == 0 or k == len(gt) - 1:
            t0, c0 = time.perf_counter(), time.process_time()
            est = graph.update()
            if times is not None:
                times.append(time.perf_counter() - t0)
            if cpu_times is not None:
                cpu_times.append(time.process_time() - c0)
            if kinds is not None:
                kinds.append((looped, graph.last_update.get("relinearized", 0), graph.last_update.get("reeliminated", 0)))
    est = graph.finish()  # as the pipeline should at the end of a run
    return graph, np.array([est[k] for k in range(len(gt))])


def position_ate(gt: np.ndarray, est: np.ndarray) -> float:
    """ATE RMSE (m) after SE(3) alignment of the positions (dynslam.evaluation.metrics)."""
    from dynslam.evaluation.metrics import ate
    from dynslam.types import Trajectory

    t = np.arange(len(gt), dtype=np.float64)
    return ate(Trajectory(t, gt), Trajectory(t, est), align="se3").rmse


# ---- parts -------------------------------------------------------------------------------------

def part_graph(args) -> None:
    """ATE on simulated drift: odometry only, + true loops, + true and injected false loops."""
    from dynslam.config import BackendConfig

    variants = [
        ("robust (default: gate + warm start + Cauchy + outlier removal)", BackendConfig()),
        ("Cauchy only (no gate, no warm start, no removal)",
         BackendConfig(loop_gate_chi2=0.0, loop_warm_start=False, loop_outlier_chi2=0.0)),
        ("no kernel (plain least squares)", BackendConfig(robust_kernel="none", odometry_kernel="none",
                                                          loop_gate_chi2=0.0, loop_outlier_chi2=0.0)),
    ]
    print(f"\nSimulated pose graphs: {args.keyframes_graph} keyframes, 2 laps, yaw-biased odometry, "
          f"{args.false_loops} false loops injected\n")
    print("| seed | back end | ATE odometry (m) | ATE + loops (m) | ATE + loops + false (m) | false / loops |"
          " mean / max update (ms) |")
    print("|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        for name, cfg in variants:
            rng = np.random.default_rng(seed)
            gt = revisiting_trajectory(args.keyframes_graph)
            meas, info = simulate_odometry(gt, rng)
            loops = simulate_loops(gt, rng)
            wrong = false_loops(gt, rng, args.false_loops)
            _, odo = build_graph(cfg, gt, meas, info, [])
            _, closed = build_graph(cfg, gt, meas, info, loops)
            times: list[float] = []
            _, bad = build_graph(cfg, gt, meas, info, loops + wrong, times=times)
            a0, a1, a2 = position_ate(gt, odo), position_ate(gt, closed), position_ate(gt, bad)
            print(f"| {seed} | {name} | {a0:.3f} | {a1:.3f} | {a2:.3f} | {a2 / a1:.2f} | "
                  f"{1e3 * np.mean(times):.2f} / {1e3 * np.max(times):.1f} |")


def synthetic_place_features(n_keyframes: int, rng, per_keyframe: int = 800, laps: float = 3.0):
    """Features of keyframes on a multi-lap path: each keyframe sees the landmarks near its place.

    Landmarks (3D point + a 256-bit descriptor) are laid on a ring; a keyframe observes the
    ``per_keyframe`` landmarks nearest its heading, with descriptors corrupted by ~10 % bit
    flips (as viewpoint changes do to ORB), so revisits share descriptors and words.
    """
    from dynslam.loops import _Features

    poses = revisiting_trajectory(n_keyframes, laps=laps)
    n_land = 20000
    ang = rng.uniform(0, 2 * np.pi, n_land)
    land = np.stack([3.5 * np.cos(ang), 3.5 * np.sin(ang), rng.uniform(0.0, 3.0, n_land)], axis=1)
    land_desc = rng.integers(0, 2**64, size=(n_land, 4), dtype=np.uint64, endpoint=False)
    out = []
    for T in poses:
        pc = (land - T[:3, 3]) @ T[:3, :3]
        vis = np.nonzero((pc[:, 2] > 0.5) & (np.abs(pc[:, 0]) < pc[:, 2] * 0.6) & (np.abs(pc[:, 1]) < pc[:, 2] * 0.45))[0]
        vis = vis[np.argsort(pc[vis, 2])[:per_keyframe]]
        d = land_desc[vis].copy()
        flips = rng.random((vis.shape[0], 256)) < 0.1
        d ^= np.packbits(flips, axis=1).view(np.uint64)
        pts = pc[vis] + rng.normal(0, 0.005, (vis.shape[0], 3))
        out.append(_Features(d, pts, np.zeros((vis.shape[0], 2), np.float32)))
    return poses, out


def part_speed(args) -> None:
    """Back-end update and loop query cost at args.keyframes keyframes, vs a brute-force matcher."""
    import cv2

    from dynslam.config import BackendConfig, LoopConfig
    from dynslam.types import CameraIntrinsics

    n = args.keyframes
    rng = np.random.default_rng(0)
    gt = revisiting_trajectory(n, laps=3.0)
    meas, info = simulate_odometry(gt, rng)
    loops = simulate_loops(gt, rng, every=5)
    local = simulate_local(gt, rng, args.local)
    print(f"\nBack end at {n} keyframes (3 laps, {len(loops)} loops, + {len(local)} local constraints in the "
          f"second column: {args.local} per keyframe, as keyframes.local_constraints adds them): per-keyframe "
          "update()\n")
    cfg = BackendConfig(**dict(args.backend_set))
    # The compiled residual pass is made (or loaded from numba's cache) at its first call: once per
    # process, not a cost of any update, so a small graph with loops goes first.
    build_graph(cfg, gt[:60], meas[:59], info, simulate_loops(gt[:60], np.random.default_rng(1), min_gap=20)
                + simulate_local(gt[:60], np.random.default_rng(1)))
    cols = []
    for extra in ([], local):
        times: list[float] = []
        cpu: list[float] = []
        kinds: list[tuple] = []
        graph, final = build_graph(cfg, gt, meas, info, loops + extra, times=times, cpu_times=cpu, kinds=kinds)
        # Peer: a batch Levenberg-Marquardt solve of the same graph (what re-solving per keyframe
        # would cost at the end; started from the iSAM2 estimate, it converges to the optimum that
        # iSAM2's relinearisation threshold approximates).
        t0, c0 = time.perf_counter(), time.process_time()
        batch = graph.batch_solve()
        cols.append({"wall": np.array(times), "cpu": np.array(cpu), "kinds": kinds,
                     "batch_wall": (time.perf_counter() - t0) * 1e3, "batch_cpu": (time.process_time() - c0) * 1e3,
                     "ate": position_ate(gt, final), "ate_batch": position_ate(gt, np.array([batch[k] for k in range(n)])),
                     "diff": max(float(np.abs(final[k][:3, 3] - batch[k][:3, 3]).max()) for k in range(n))})
    if args.backend_set:
        print("backend config: " + ", ".join(f"{k}={v}" for k, v in args.backend_set) + "\n")
    print("| measure | loops only: wall ms | CPU ms | loops + local constraints: wall ms | CPU ms |")
    print("|---|---|---|---|---|")
    rows = [("mean over all keyframes", lambda a: np.mean(a)), ("mean over the last 100 keyframes", lambda a: np.mean(a[-100:])),
            ("median", np.median), ("95th percentile", lambda a: np.percentile(a, 95)),
            ("95th percentile, last 100", lambda a: np.percentile(a[-100:], 95)), ("max", np.max)]
    for name, fn in rows:
        print(f"| {name} | " + " | ".join(f"{1e3 * fn(c['wall']):.2f} | {1e3 * fn(c['cpu']):.2f}" for c in cols) + " |")
    print("| peer: one batch LM solve of the final graph | " + " | ".join(
        f"{c['batch_wall']:.1f} | {c['batch_cpu']:.1f}" for c in cols) + " |")
    print("| ATE (m) of iSAM2 after finish() / of the batch solve; largest position difference | " + " | ".join(
        f"{c['ate']:.5f} / {c['ate_batch']:.5f} | {1e3 * c['diff']:.3f} mm" for c in cols) + " |")
    print("\n| kind of update: count (in the last 100), mean CPU ms (last 100), variables iSAM2 re-eliminated /"
          " relinearised per update | loops only | loops + local constraints |")
    print("|---|---|---|")
    # What the updates are: those with a loop re-eliminate the path to the loop's older end;
    # every relinearize_skip-th relinearises what moved beyond relinearize_threshold.
    for label, pick in (("updates with a loop", lambda lp, rl: lp), ("updates without a loop, not relinearising",
                         lambda lp, rl: not lp and rl == 0), ("updates that relinearise", lambda lp, rl: rl > 0)):
        cells = []
        for c in cols:
            sel = np.array([pick(lp, rl) for lp, rl, _ in c["kinds"]])
            last = sel[-100:]
            re = np.array([r for _, _, r in c["kinds"]])
            rl = np.array([r for _, r, _ in c["kinds"]])
            cells.append(f"{sel.sum()} ({last.sum()}), {1e3 * c['cpu'][sel].mean():.2f} "
                         f"({1e3 * c['cpu'][-100:][last].mean() if last.any() else float('nan'):.2f}), "
                         f"{re[sel].mean():.0f} / {rl[sel].mean():.0f}")
        print(f"| {label} | " + " | ".join(cells) + " |")

    poses, feats = synthetic_place_features(n, rng)
    cam = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    # Peer in the same run: the detector as it was before best-first verification and closed-place
    # skipping (every candidate verified, no place ever skipped).
    variants = [("default", LoopConfig()),
                ("peer: verify every candidate", LoopConfig(max_verified=1000, closed_place_keyframes=0))]
    stats = [_query_costs(cfg, poses, feats, cam) for _, cfg in variants]
    det = stats[0]["detector"]
    # Peer: linear scan, matching the query's descriptors against every keyframe's (what the
    # index avoids).
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    q = feats[-1].desc.view(np.uint8)
    t0 = time.perf_counter()
    for f in feats[:-det.cfg.skip_recent]:
        matcher.knnMatch(q, f.desc.view(np.uint8), k=2)
    brute = (time.perf_counter() - t0) * 1e3
    n_cand = det.cfg.candidates + det.cfg.proximity_candidates
    print(f"\nLoop query at {n} keyframes (synthetic descriptors, {feats[-1].desc.shape[0]} per keyframe, "
          f"vocabulary {det.vocabulary.size} words; up to {n_cand} candidates per keyframe)\n")
    print("| measure (mean of the last 100 keyframes) | " + " | ".join(f"{name} wall ms | {name} CPU ms"
                                                                      for name, _ in variants) + " |")
    print("|---|" + "---|---|" * len(variants))
    rows = [("words + index insert", "bow"), ("retrieval (inverted-index scores + proximity, candidates)", "retrieval"),
            ("verification (match + RANSAC)", "verification"), ("query total", "total")]
    for label, key in rows:
        print(f"| {label} | " + " | ".join(f"{st['wall'][key]:.2f} | {st['cpu'][key]:.2f}" for st in stats) + " |")
    print("| candidates verified per keyframe | " + " | ".join(f"{st['verified']:.2f} | " for st in stats) + " |")
    print("| candidates skipped (place already closed) per keyframe | "
          + " | ".join(f"{st['skipped']:.2f} | " for st in stats) + " |")
    print("| loops accepted over the run | " + " | ".join(f"{st['accepted']} | " for st in stats) + " |")
    total = stats[0]["wall"]["total"]
    print(f"\npeer: brute-force kNN matching of one query against every keyframe: {brute:.1f} ms wall "
          f"({brute / total:.0f}x the default query total)")


def _query_costs(cfg, poses, feats, cam) -> dict:
    """Feed the synthetic keyframes to a LoopDetector(cfg); mean costs of the last 100 keyframes."""
    from dynslam.loops import LoopDetector

    det = LoopDetector(cfg, cam)
    wall = {"bow": [], "retrieval": [], "verification": []}
    cpu = {"bow": [], "retrieval": [], "verification": [], "total": []}
    verified, skipped, accepted = [], [], 0
    for k, (T, f) in enumerate(zip(poses, feats)):
        c0 = time.process_time()
        r = det.add_features(k, f, T, float(k))
        cq = (time.process_time() - c0) * 1e3
        accepted += len(r.accepted)
        if det.last_timing:
            cpu["total"].append(cq)
            cpu["bow"].append(det.bow_cpu_ms)
            cpu["retrieval"].append(det.last_timing["retrieval_cpu_ms"])
            cpu["verification"].append(det.last_timing["verification_cpu_ms"])
            wall["bow"].append(det.bow_ms)
            wall["retrieval"].append(det.last_timing["retrieval_ms"])
            wall["verification"].append(det.last_timing["verification_ms"])
            verified.append(det.last_timing["verified_candidates"])
            skipped.append(sum("already closed" in why for _, why in r.rejected))
    w = {k: float(np.mean(v[-100:])) for k, v in wall.items()}
    w["total"] = w["bow"] + w["retrieval"] + w["verification"]
    return {"detector": det, "wall": w, "cpu": {k: float(np.mean(v[-100:])) for k, v in cpu.items()},
            "verified": float(np.mean(verified[-100:])), "skipped": float(np.mean(skipped[-100:])),
            "accepted": accepted}


def run_with_detector(seq, idx, gtk, meas, info, backend_cfg, loop_cfg, use_loops: bool, masks: bool = True,
                      inject: LoopConstraint | None = None):
    """The pipeline's keyframe loop with simulated odometry: graph, loop detector on the images.

    The detector sees each keyframe at its current estimate (the optimised previous keyframe
    composed with the odometry) and gets the optimised poses back after each update, as the
    pipeline does. ``inject``: a (false) loop given to the graph as if the detector had accepted
    it. Returns (poses (N, 4, 4), accepted loops, rejected count, add_keyframe ms).
    """
    import os

    from dynslam.backend import PoseGraph
    from dynslam.io.tum import read_mask
    from dynslam.loops import LoopDetector
    from dynslam.types import Keyframe

    graph = PoseGraph(backend_cfg)
    det = LoopDetector(loop_cfg, seq.intrinsics) if use_loops else None
    accepted, rejected, ms = [], 0, []
    est = {}
    for n, fi in enumerate(idx):
        if n == 0:
            T = gtk[0].copy()
            graph.add_keyframe(0, T)
        else:
            T = est[n - 1] @ meas[n - 1]
            graph.add_keyframe(n, T, prev_id=n - 1, T_prev_cur=meas[n - 1], information=info)
        if det is not None:
            f = seq[fi]
            mask_path = os.path.join(seq.folder, "masks", os.path.basename(f.rgb_path))
            mask = read_mask(mask_path, f.depth.shape) if masks and os.path.isfile(mask_path) else None
            t0 = time.perf_counter()
            r = det.add_keyframe(Keyframe(n, fi, f.timestamp, f, T, mask))
            ms.append((time.perf_counter() - t0) * 1e3)
            rejected += len(r.rejected)
            for loop in r.accepted:
                graph.add_loop(loop)
                accepted.append(loop)
        if inject is not None and inject.j == n:
            graph.add_loop(inject)
        est = graph.update()
        if det is not None:
            det.update_poses(est)
    est = graph.finish()
    return np.array([est[k] for k in range(len(idx))]), accepted, rejected, ms


def part_synth(args) -> None:
    """Loop detection on rendered `synth room` images; odometry between keyframes simulated
    (ground-truth relative pose with noise and a yaw bias), so ATE isolates the back end + loops."""
    import os

    from dynslam.config import BackendConfig, LoopConfig
    from dynslam.geometry import rotation_angle
    from dynslam.io.tum import TumSequence

    print(f"\nRendered sequences, keyframe every {args.every} frames (loop detection on the images; "
          "simulated drifting odometry)\n")
    print("| sequence | odometry seed | keyframes | ATE loops off (m) | ATE loops on (m) | on / off | accepted loops |"
          " false accepted | rejected candidates | ATE + injected false loop (its error) | injected / on |"
          " mean add_keyframe (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for folder in args.sequences:
        seq = TumSequence(folder)
        gt, valid = seq.groundtruth_at()
        idx = [k for k in range(0, len(seq), args.every) if valid[k]]
        gtk = gt[idx]
        for oseed in args.seeds:
            rng = np.random.default_rng(oseed)
            meas, info = simulate_odometry(gtk, rng, rot_sigma=0.002, trans_sigma=0.004, rot_bias=args.bias)
            off, _, _, _ = run_with_detector(seq, idx, gtk, meas, info, BackendConfig(), LoopConfig(), False)
            on, loops, rejected, ms = run_with_detector(seq, idx, gtk, meas, info, BackendConfig(), LoopConfig(), True)
            false = 0
            for loop in loops:
                e = inverse(inverse(gtk[loop.i]) @ gtk[loop.j]) @ loop.T_i_j
                false += int(np.linalg.norm(e[:3, 3]) > 0.2 or np.degrees(rotation_angle(e[:3, :3])) > 10)
            # A false loop on purpose: keyframe 2N/3 "is back at" keyframe N/3 (metres away).
            n = len(idx)
            wrong = LoopConstraint(n // 3, 2 * n // 3, np.eye(4), np.diag([1 / 0.003**2] * 3 + [1 / 0.01**2] * 3), 60)
            bad, _, _, _ = run_with_detector(seq, idx, gtk, meas, info, BackendConfig(), LoopConfig(), True,
                                             inject=wrong)
            a0, a1, a2 = position_ate(gtk, off), position_ate(gtk, on), position_ate(gtk, bad)
            gap = np.linalg.norm(gtk[n // 3][:3, 3] - gtk[2 * n // 3][:3, 3])
            print(f"| {os.path.basename(os.path.normpath(folder))} | {oseed} | {len(idx)} | {a0:.3f} | {a1:.3f} | "
                  f"{a1 / a0:.2f} | {len(loops)} | {false} | {rejected} | {a2:.3f} ({gap:.1f} m) | {a2 / a1:.2f} | "
                  f"{np.mean(ms):.1f} |", flush=True)


def _run_pipeline(seq: str, out: str, sets: list[str]) -> dict:
    """`dynslam run SEQ --out OUT --quiet --overwrite --set mapping.enabled=false --set ...` in a
    subprocess; returns the run's metrics, loops.json and timings.json."""
    import json
    import subprocess

    cmd = [sys.executable, "-c", "import sys; from dynslam.cli import main; sys.exit(main(sys.argv[1:]))", "run", seq,
           "--out", out, "--quiet", "--overwrite", "--set", "mapping.enabled=false"]
    for x in sets:
        cmd += ["--set", x]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"dynslam run {seq} failed: {r.stderr.strip().splitlines()[-1:]}")
    out_d = _read_run(out)
    out_d["wall_s"] = time.perf_counter() - t0
    return out_d


def _read_run(out: str) -> dict:
    """metrics, loops and timings (.json) of a finished run folder."""
    import json

    out_d = {}
    for name in ("metrics", "loops", "timings"):
        with open(os.path.join(out, name + ".json"), encoding="utf-8") as fh:
            out_d[name] = json.load(fh)
    return out_d


def _complete(out: str) -> bool:
    import json

    try:
        with open(os.path.join(out, "run.json"), encoding="utf-8") as fh:
            return json.load(fh).get("status") == "complete"
    except (OSError, ValueError):
        return False


def _loop_errors(seq_path: str, loops: list[dict]) -> np.ndarray:
    """(N, 2) error (m, deg) of each accepted loop against the ground-truth relative pose."""
    from dynslam.geometry import quat_xyzw_to_matrix, rotation_angle
    from dynslam.io.tum import TumSequence

    seq = TumSequence(seq_path)
    gt, _ = seq.groundtruth_at()
    ts = np.asarray(seq.timestamps, float)
    out = []
    for a in loops:
        i, j = int(np.argmin(np.abs(ts - a["timestamp_i"]))), int(np.argmin(np.abs(ts - a["timestamp_j"])))
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(np.array(a["q_i_j_xyzw"]))
        T[:3, 3] = a["t_i_j"]
        e = inverse(inverse(gt[i]) @ gt[j]) @ T
        out.append((float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e[:3, :3])))))
    return np.array(out).reshape(-1, 2)


def _false_loops(seq_path: str, loops: list[dict], max_t: float = 0.2, max_r_deg: float = 10.0) -> int:
    """Accepted loops farther than max_t / max_r_deg from the ground-truth relative pose."""
    e = _loop_errors(seq_path, loops)
    return int(np.sum((e[:, 0] > max_t) | (e[:, 1] > max_r_deg)))


def _edge_chi2(run_dir: str, seq_path: str) -> dict:
    """Squared Mahalanobis error of the run's pose-graph constraints against the ground truth.

    Reads pose_graph.g2o (the covariances the back end used: scaled information plus floors) and
    keyframes.txt (keyframe timestamps in id order), and returns the mean and median chi2 of the
    odometry edges and of the local constraints (loop edges with 0 inliers). A covariance that
    describes the real error gives chi2 ~ 6 (6 degrees of freedom) on average.
    """
    from dynslam.geometry import quat_xyzw_to_matrix
    from dynslam.io.tum import TumSequence, read_trajectory

    seq = TumSequence(seq_path)
    gt, _ = seq.groundtruth_at()
    ts = np.asarray(seq.timestamps, float)
    kf_ts = read_trajectory(os.path.join(run_dir, "keyframes.txt")).timestamps
    frame_of = [int(np.argmin(np.abs(ts - t))) for t in kf_ts]
    P = np.r_[3:6, 0:3]  # g2o information is translation first
    chi2 = {"odometry": [], "local": []}
    kind = "odometry"
    with open(os.path.join(run_dir, "pose_graph.g2o"), encoding="utf-8") as fh:
        for line in fh:
            parts = line.split()
            if line.startswith("# dynslam loop"):
                kind = "local" if "inliers=0" in line else "loop"
                continue
            if not parts or parts[0] != "EDGE_SE3:QUAT":
                continue
            i, j = int(parts[1]), int(parts[2])
            vals = np.array(parts[3:], float)
            T = np.eye(4)
            T[:3, 3], T[:3, :3] = vals[:3], quat_xyzw_to_matrix(vals[3:7])
            upper = vals[7:]
            info_t = np.zeros((6, 6))
            info_t[np.triu_indices(6)] = upper
            info_t = info_t + np.triu(info_t, 1).T
            info = np.empty((6, 6))
            info[np.ix_(P, P)] = info_t
            e = se3_log(inverse(inverse(gt[frame_of[i]]) @ gt[frame_of[j]]) @ T)
            if kind in chi2:
                chi2[kind].append(float(e @ info @ e))
            kind = "odometry"
    return {k: (float(np.mean(v)) if v else float("nan"), float(np.median(v)) if v else float("nan"))
            for k, v in chi2.items()}


def _floor_ate(run_dir: str, seq_path: str) -> float:
    """ATE (m) of the run's frames with every keyframe moved to its ground-truth pose and each frame
    following its keyframe (T_w_f = K_gt K^-1 T_w_f, as the pipeline's trajectory is made): the
    best any back end or loop can do with this tracker. trajectory_raw.txt (before an end-of-run
    smoothing) is used where the run wrote it."""
    import csv

    from dynslam.evaluation.metrics import ate
    from dynslam.io.tum import TumSequence, read_trajectory
    from dynslam.types import Trajectory

    seq = TumSequence(seq_path)
    gt, _ = seq.groundtruth_at()
    ts = np.asarray(seq.timestamps, float)
    kf = read_trajectory(os.path.join(run_dir, "keyframes.txt"))
    gt_kf = gt[[int(np.argmin(np.abs(ts - t))) for t in kf.timestamps]]
    raw = os.path.join(run_dir, "trajectory_raw.txt")
    traj = read_trajectory(raw if os.path.exists(raw) else os.path.join(run_dir, "trajectory.txt"))
    with open(os.path.join(run_dir, "frames.csv"), encoding="utf-8") as fh:
        kid = {round(float(r["timestamp"]), 6): int(r["keyframe_id"]) for r in csv.DictReader(fh)}
    ids = sorted(kid[k] for k in set(kid) if kid[k] >= 0)
    row = {k: r for r, k in enumerate(sorted(set(ids)))}  # keyframes.txt lists them in id order
    P = np.array([gt_kf[row[kid[round(float(t), 6)]]] @ inverse(kf.poses[row[kid[round(float(t), 6)]]]) @ T
                  for t, T in zip(traj.timestamps, traj.poses)])
    return ate(seq.groundtruth, Trajectory(traj.timestamps, P, "floor")).rmse


def part_run(args) -> None:
    """ATE of the whole pipeline with loops on / off on rendered sequences (see the module doc)."""
    import tempfile

    work = args.work or tempfile.mkdtemp(prefix="bench_backend_")
    print(f"\n`dynslam run` (map off) with loops on and off; runs in {work}; load average at start "
          f"{os.getloadavg()[0]:.1f}\n")
    print("| sequence | ATE loops on (m) | ATE loops off (m) | on / off | loops accepted | false loops | "
          "local constraints | loops ms per keyframe (wall) | backend ms per call (wall; ~2 calls per keyframe) | keyframes | "
          "chi2 vs ground truth: odometry edges mean / median | local constraints mean / median | "
          "floor: ATE with keyframes at ground truth (m) | floor / off | raw (before smoothing): on / off (m) | "
          "raw on / off | largest loop error (m / deg) | loops > 2 cm or 1 deg |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for seq in args.sequences:
        name = os.path.basename(os.path.normpath(seq))
        on = _run_pipeline(seq, os.path.join(work, name + "_on"), list(args.set))
        off_dir = os.path.join(work, name + "_off")
        if args.reuse_off and _complete(off_dir):
            off = _read_run(off_dir)  # loops off: loop-detector changes cannot change this run
        else:
            off = _run_pipeline(seq, off_dir, list(args.set) + ["loops.enabled=false"])
        a_on, a_off = on["metrics"]["ate"]["rmse"], off["metrics"]["ate"]["rmse"]
        acc = on["loops"]["accepted"]
        local = on["loops"].get("local", [])
        n_local = sum(1 for x in local if isinstance(x, dict) and x.get("accepted"))
        st = on["timings"]["stages"]
        kf = st.get("loops", {}).get("count", 0)
        c = _edge_chi2(os.path.join(work, name + "_off"), seq)
        floor = _floor_ate(os.path.join(work, name + "_off"), seq)
        # metrics.json holds the smoothed trajectory's ATE; the raw one (trajectory_raw.txt) beside it.
        r_on, r_off = (r["metrics"].get("smoothing", {}).get("raw_ate_rmse", r["metrics"]["ate"]["rmse"])
                       for r in (on, off))
        err = _loop_errors(seq, acc)
        worst = f"{err[:, 0].max():.4f} / {err[:, 1].max():.2f}" if err.size else "-"
        n_off = int(np.sum((err[:, 0] > 0.02) | (err[:, 1] > 1.0)))
        n_end = sum(1 for a in acc if a.get("end_of_run"))
        n_acc = f"{len(acc)} ({n_end} at the end of the run)" if n_end else str(len(acc))
        print(f"| {name} | {a_on:.4f} | {a_off:.4f} | {a_on / a_off:.2f} | {n_acc} | {_false_loops(seq, acc)} | "
              f"{n_local} | {st.get('loops', {}).get('mean_ms', float('nan')):.1f} | "
              f"{st.get('backend', {}).get('mean_ms', float('nan')):.1f} | {kf} | "
              f"{c['odometry'][0]:.3g} / {c['odometry'][1]:.3g} | {c['local'][0]:.3g} / {c['local'][1]:.3g} | "
              f"{floor:.4f} | {floor / a_off:.2f} | {r_on:.4f} / {r_off:.4f} | {r_on / r_off:.2f} | "
              f"{worst} | {n_off} |", flush=True)
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")


def _backend_key(text: str) -> tuple:
    """'key=value' for --backend-set, the value typed as the BackendConfig default is."""
    from dynslam.config import BackendConfig

    key, sep, value = text.partition("=")
    default = getattr(BackendConfig(), key, None) if sep else None
    if default is None:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with a BackendConfig key, got {text!r}")
    if isinstance(default, bool):
        return key, value.lower() in ("1", "true", "yes")
    return key, type(default)(value)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=("all", "graph", "speed", "synth", "run"), default="all")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--keyframes-graph", type=int, default=250, help="keyframes of the simulated graphs")
    parser.add_argument("--false-loops", type=int, default=3, help="false loops injected per run")
    parser.add_argument("--keyframes", type=int, default=1000, help="keyframes of the speed part")
    parser.add_argument("--local", type=int, default=3, help="speed part: local constraints per keyframe")
    parser.add_argument("--backend-set", action="append", default=[], metavar="KEY=VALUE", type=_backend_key,
                        help="speed part: a BackendConfig value (e.g. relinearize_skip=100)")
    parser.add_argument("--sequences", nargs="*", default=[], help="synth room folders for --part synth / run")
    parser.add_argument("--work", default=None, help="run part: folder for the run folders (default: a temp folder)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="run part: config override for both runs (repeatable)")
    parser.add_argument("--reuse-off", action="store_true",
                        help="run part: keep a complete loops-off run already in --work (the loop detector "
                             "does not take part in it)")
    parser.add_argument("--every", type=int, default=10, help="synth part: every Nth frame is a keyframe")
    parser.add_argument("--bias", type=float, default=0.003,
                        help="synth part: yaw bias of the simulated odometry per keyframe (rad)")
    args = parser.parse_args(argv)
    if args.part in ("all", "graph"):
        part_graph(args)
    if args.part in ("all", "speed"):
        part_speed(args)
    if args.part in ("all", "synth") and args.sequences:
        part_synth(args)
    if args.part == "run":
        part_run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
