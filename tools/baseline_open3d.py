#!/usr/bin/env python
"""Peer baseline for the end-to-end benchmarks: Open3D's tensor RGB-D odometry + TSDF fusion.

What a user would get from Open3D alone (open3d-cpu 0.19) on the same frames: each frame is
aligned to the previous one (frame to frame) or to the current keyframe (frame to keyframe,
new keyframe when the fitness drops or the camera moved) with
`o3d.t.pipelines.odometry.rgbd_odometry_multi_scale` (point-to-plane by default, three scales), poses are chained, and every --fuse-every-th frame is integrated into a
`o3d.t.geometry.VoxelBlockGrid` TSDF at the chained pose. Nothing is masked (Open3D has no notion
of dynamic objects) unless masks="truth" (the sequence's masks/, an upper bound). Frames are read
with dynslam.io.TumSequence and reading is timed apart from odometry and fusion.

    OMP_NUM_THREADS=1 python tools/baseline_open3d.py SEQUENCE [--max-frames N] [--mode f2kf]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

_BLOCK_RESOLUTION = 8
_INITIAL_BLOCKS = 20000
_DEPTH_UNITS = 5000.0  # 16-bit depth units per metre handed to the TSDF (TUM's factor)


def run_open3d_baseline(sequence: str, max_frames: int | None = None, mode: str = "f2f", method: str = "point2plane",
                        voxel_size: float = 0.02, depth_max: float = 4.0, fuse_every: int = 1,
                        masks: str = "none", keyframe_fitness: float = 0.7, keyframe_translation: float = 0.1,
                        keyframe_rotation_deg: float = 8.0) -> dict:
    """Run the Open3D peer on a TUM-layout sequence.

    mode: "f2f" (each frame against the previous one) or "f2kf" (against the current keyframe).
    method: Open3D odometry method, "point2plane" (default: Open3D's most accurate on freiburg1_rpy,
    ATE 0.095 m over 120 frames vs 0.19 m for hybrid and 0.18 m for intensity, measured here) |
    "hybrid" | "intensity".
    Returns dict: trajectory (dynslam.types.Trajectory, T_world_cam, first frame = identity),
    frames, ms (per-frame arrays, milliseconds: read, odometry, fusion, total wall time, and cpu =
    process CPU time, which the other jobs on a shared machine inflate far less than wall time), failures (frames whose odometry
    raised; they keep the previous pose), blocks (TSDF blocks allocated), extract_ms (point cloud
    extraction at the end), points.
    """
    import open3d as o3d

    from dynslam.errors import ConfigError
    from dynslam.geometry import inverse, rotation_angle
    from dynslam.io.tum import TumSequence
    from dynslam.types import Trajectory

    o3c = o3d.core
    odo = o3d.t.pipelines.odometry
    names = {"hybrid": odo.Method.Hybrid, "intensity": odo.Method.Intensity, "point2plane": odo.Method.PointToPlane}
    if method not in names:
        raise ConfigError(f"open3d baseline: method {method!r}: expected one of {', '.join(names)}")
    if mode not in ("f2f", "f2kf"):
        raise ConfigError(f"open3d baseline: mode {mode!r}: expected f2f or f2kf")
    seq = TumSequence(sequence)
    cam = seq.intrinsics
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    K = o3c.Tensor(cam.K, o3c.float64)
    criteria = [odo.OdometryConvergenceCriteria(k) for k in (10, 5, 3)]
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
        attr_channels=((1), (1), (3)), voxel_size=float(voxel_size), block_resolution=_BLOCK_RESOLUTION,
        block_count=_INITIAL_BLOCKS, device=o3c.Device("CPU:0"))
    ms = {"read": [], "odometry": [], "fusion": [], "total": [], "cpu": []}
    times, poses, failures = [], [], 0
    ref, T_world_ref, T_ref_prev = None, np.eye(4), np.eye(4)
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        frame = seq.frame(i)
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0.0).astype(np.float32)
        if masks == "truth":
            depth[seq.true_mask(i)] = 0.0
        color = np.ascontiguousarray(frame.rgb)
        rgbd = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3c.Tensor(color.astype(np.float32) / 255.0)),
                                        o3d.t.geometry.Image(o3c.Tensor(depth)))
        t1 = time.perf_counter()
        if ref is None:
            T_world_cam, T_ref_cur = np.eye(4), np.eye(4)
            ref, T_world_ref = rgbd, np.eye(4)
        else:
            try:
                # source = current, target = reference: the result maps current points into the
                # reference frame (T_ref_cur). Initialised with the last relative pose (constant
                # position for f2f, the last frame's offset from the keyframe for f2kf).
                result = odo.rgbd_odometry_multi_scale(rgbd, ref, K, o3c.Tensor(T_ref_prev), 1.0, float(depth_max),
                                                       criteria, names[method])
                T_ref_cur = result.transformation.numpy().astype(np.float64)
                fitness = float(result.fitness)
                if not np.all(np.isfinite(T_ref_cur)):
                    raise RuntimeError("non-finite transformation")
            except RuntimeError:
                failures += 1
                T_ref_cur, fitness = T_ref_prev.copy(), 0.0
            T_world_cam = T_world_ref @ T_ref_cur
            new_kf = mode == "f2f" or (fitness < keyframe_fitness
                                       or np.linalg.norm(T_ref_cur[:3, 3]) > keyframe_translation
                                       or np.degrees(rotation_angle(T_ref_cur[:3, :3])) > keyframe_rotation_deg)
            if new_kf:
                ref, T_world_ref = rgbd, T_world_cam
                T_ref_cur = np.eye(4)
        T_ref_prev = T_ref_cur if mode == "f2kf" else np.eye(4)
        t2 = time.perf_counter()
        if i % fuse_every == 0:
            extrinsic = o3c.Tensor(inverse(T_world_cam), o3c.float64)
            # Open3D 0.19 integrates (float, float) or (uint16 depth, uint8 colour) images; the
            # latter is its file-reading path, so depth goes back to TUM's 16-bit units.
            d = o3d.t.geometry.Image(o3c.Tensor(np.round(depth * _DEPTH_UNITS).astype(np.uint16)))
            c = o3d.t.geometry.Image(o3c.Tensor(color))
            blocks = grid.compute_unique_block_coordinates(d, K, extrinsic, _DEPTH_UNITS, float(depth_max), 4.0)
            grid.integrate(blocks, d, c, K, K, extrinsic, _DEPTH_UNITS, float(depth_max), 4.0)
        t3 = time.perf_counter()
        times.append(frame.timestamp)
        poses.append(T_world_cam)
        for key, v in zip(("read", "odometry", "fusion", "total", "cpu"),
                          (t1 - t0, t2 - t1, t3 - t2, t3 - t0, time.process_time() - c0)):
            ms[key].append(v * 1000.0)
    t4 = time.perf_counter()
    pcd = grid.extract_point_cloud()
    extract_ms = (time.perf_counter() - t4) * 1000.0
    return {"trajectory": Trajectory(np.array(times), np.array(poses).reshape(-1, 4, 4), f"open3d-{mode}"),
            "frames": n, "ms": {k: np.array(v) for k, v in ms.items()}, "failures": failures,
            "blocks": int(grid.hashmap().size()), "extract_ms": extract_ms, "points": int(len(pcd.point.positions))}


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("sequence", metavar="SEQUENCE", help="TUM-layout sequence folder")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--mode", choices=("f2f", "f2kf"), default="f2f", help="frame to frame or frame to keyframe")
    p.add_argument("--method", choices=("point2plane", "hybrid", "intensity"), default="point2plane")
    p.add_argument("--voxel-size", type=float, default=0.02, help="TSDF voxel (m), as dynslam's mapping default")
    p.add_argument("--fuse-every", type=int, default=1, help="fuse every Nth frame (default every frame)")
    p.add_argument("--masks", choices=("none", "truth"), default="none", help="mask the true movers' depth")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    from dynslam.errors import DynSlamError
    from dynslam.evaluation import ate

    try:
        r = run_open3d_baseline(args.sequence, args.max_frames, args.mode, args.method, args.voxel_size,
                                fuse_every=args.fuse_every, masks=args.masks)
        from dynslam.io.tum import TumSequence

        gt = TumSequence(args.sequence).groundtruth
        a = ate(gt, r["trajectory"], align="se3").rmse if gt is not None else float("nan")
    except DynSlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    ms = r["ms"]
    print("| frames | ATE rmse (m) | read ms | odometry ms | fusion ms | total ms | CPU ms | frames/s | failures |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {r['frames']} | {a:.4f} | {ms['read'].mean():.1f} | {ms['odometry'].mean():.1f} | "
          f"{ms['fusion'].mean():.1f} | {ms['total'].mean():.1f} | {ms['cpu'].mean():.1f} | "
          f"{1000.0 / ms['total'].mean():.1f} | "
          f"{r['failures']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
