"""Benchmark of the back end (dynslam.backend) and loop closure (dynslam.loops).

Parts (--part, default all):
  graph   simulated drifting odometry over a ground-truth trajectory that revisits itself:
          ATE of odometry only / with true loops / with true loops + injected false loops,
          for several seeds; compares the robust back end with one without a kernel.
  speed   back-end update time per keyframe and loop query time at --keyframes keyframes
          (synthetic keyframe descriptors drawn from a fixed pool of "scene" words, so that
          retrieval faces a realistic number of shared words), vs. a brute-force matcher.
  synth   `dynslam synth room --loop` sequences when the synth generator exists: ATE of
          `dynslam run` with and without loops, and accepted loops on `--texture repeated`.

Prints markdown tables. Timings on the shared 2-core machine are pessimistic.

  OMP_NUM_THREADS=1 python tools/bench_backend.py --part graph --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dynslam.geometry import inverse, se3_exp  # noqa: E402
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


def build_graph(cfg, gt: np.ndarray, meas, info, loops=(), update_every: int = 1, times=None):
    """Feed a simulated run into a PoseGraph keyframe by keyframe, loops as soon as both ends exist.

    Returns (graph, final poses (N, 4, 4)). ``times`` (list) collects the seconds of each update.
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
        for loop in by_j.get(k, []):
            graph.add_loop(loop)
        if k % update_every == 0 or k == len(gt) - 1:
            t0 = time.perf_counter()
            est = graph.update()
            if times is not None:
                times.append(time.perf_counter() - t0)
    return graph, np.array([est[k] for k in range(len(gt))])


def position_ate(gt: np.ndarray, est: np.ndarray) -> float:
    """ATE RMSE (m) after SE(3) alignment of the positions (dynslam.evaluation.metrics)."""
    from dynslam.evaluation.metrics import ate
    from dynslam.types import Trajectory

    t = np.arange(len(gt), dtype=np.float64)
    return ate(Trajectory(t, gt), Trajectory(t, est), align="se3").rmse
