#!/usr/bin/env python
"""Benchmark of the static map (issue 7): accuracy, completeness, ghosts and fusion cost.

Reads a `dynslam synth room` folder (scene_mesh.ply = the true static surface, masks/ = the
true dynamic masks, movers.json + movers/*.txt = where each mover was) or a `dynslam synth
people` folder (people.json: each person's world corners per frame). Keyframes are every
--keyframe-every-th frame; poses are the ground truth, or a TUM trajectory (--trajectory, e.g.
a `dynslam run` estimate, aligned to the ground truth first with SE(3) Umeyama).

Metrics (per variant):
- accuracy: distance of map points to scene_mesh.ply (median, mean, 90th percentile);
- completeness: share of the true surface seen by the keyframes (sensor gave depth there, not
  dynamic, within mapping.max_depth) that has a map point within 2 cm;
- ghosts: share of map points within 5 cm of any place a mover/person stood (any frame), and
  the share of those that are also more than 3 cm off the static surface (scene_mesh.ply, or
  for people pasted into a real sequence, the map of the source sequence, fused the same way:
  people walk on the floor, so the floor at their feet is within 5 cm of where they stood);
- cost: fusion time per keyframe and amortised per input frame, and for a peer, Open3D's
  ScalableTSDFVolume fed the same cleaned keyframes, measured in the same run.

Variants: masked with the true masks, unmasked (contrast), and optionally masks from a folder
(--masks DIR, e.g. a run's masks/). Prints a markdown table.

Example:
  OMP_NUM_THREADS=1 python tools/bench_mapping.py /tmp/map_bench/room_m2 --voxel 0.01
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np


def _load_world_mesh_points(seq_folder: str, frame_times: np.ndarray, stride: int):
    """Triangle meshes of every place a mover / person stood, in the world frame (open3d legacy)."""
    import open3d as o3d

    from dynslam.geometry import interpolate_poses
    from dynslam.io.tum import read_trajectory

    places = []
    movers_json = os.path.join(seq_folder, "movers.json")
    people_json = os.path.join(seq_folder, "people.json")
    times = frame_times[::stride]
    if os.path.isfile(movers_json):
        with open(movers_json, encoding="utf-8") as fh:
            info = json.load(fh)["movers"]
        for m in info:
            traj = read_trajectory(os.path.join(seq_folder, m["trajectory"]))
            poses, ok = interpolate_poses(traj.timestamps, traj.poses, times, max_gap=1.0)
            if m["shape"] == "box":
                base = o3d.geometry.TriangleMesh.create_box(*m["size_m"])
                base.translate(-0.5 * np.array(m["size_m"]))
            else:
                d, h = m["size_m"]
                base = o3d.geometry.TriangleMesh.create_cylinder(radius=d / 2, height=h, resolution=24)
            for T, good in zip(poses, ok):
                if good:
                    places.append(o3d.geometry.TriangleMesh(base).transform(T))
    if os.path.isfile(people_json):
        with open(people_json, encoding="utf-8") as fh:
            people = json.load(fh)
        places.extend(_people_quads(people, times))
    return places


def _people_quads(people: dict, times: np.ndarray):
    """people.json (`dynslam synth people`) -> the billboard quad of every person in every frame.

    Layout: {"frames": [{"timestamp": t, "people": [{"corners_world": [[x, y, z] x 4]}, ...]}, ...]},
    corners in the world frame, in order around the quad.
    """
    import open3d as o3d

    quads = []
    for fr in people.get("frames", []):
        for person in fr.get("people", []):
            c = np.asarray(person["corners_world"], dtype=np.float64).reshape(4, 3)
            quads.append(o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(c),
                                                   o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))))
    return quads


# A map point near where a person stood counts as a ghost proper only this far (m) from the
# static surface: 3 cm is ~3 sigma of Kinect depth noise at 3 m plus a voxel.
GHOST_OFF_STATIC = 0.03


def _people_source(folder: str) -> str | None:
    path = os.path.join(folder, "people.json")
    if not os.path.isfile(path):
        return None
    with open(path, encoding="utf-8") as fh:
        source = json.load(fh).get("source", "")
    return source if source and os.path.isdir(source) else None


def _distance_to(meshes, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    if len(points) == 0:
        return np.zeros(0)
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _seen_surface(scene_mesh, cam, frames, poses, masks, max_depth: float, step: int = 4) -> np.ndarray:
    """Exact surface points hit by keyframe pixel rays where the sensor gave depth (not dynamic)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scene_mesh))
    out = []
    for frame, T, mask in zip(frames, poses, masks):
        v, u = np.mgrid[0:cam.height:step, 0:cam.width:step]
        v, u = v.ravel(), u.ravel()
        d = frame.depth[v, u]
        keep = (d > 0) & (d <= max_depth)
        if mask is not None:
            keep &= ~mask[v, u]
        v, u = v[keep], u[keep]
        rays_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(u))], 1)
        dirs = rays_cam @ T[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        ok = np.isfinite(t) & (t <= max_depth)   # ray z-component is 1: t is depth
        out.append(T[:3, 3] + dirs[ok] * t[ok, None])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _peer_scalable(cfg, cam, cleaned, poses) -> tuple[float, int]:
    """Open3D legacy ScalableTSDFVolume on the same cleaned keyframes: (s per keyframe, points)."""
    import open3d as o3d

    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=cfg.voxel_size, sdf_trunc=cfg.truncation_voxels * cfg.voxel_size,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intr = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    t0 = time.perf_counter()
    for (depth_u16, rgb, units), T in zip(cleaned, poses):
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(rgb), o3d.geometry.Image(depth_u16), depth_scale=units,
            depth_trunc=cfg.max_depth, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intr, np.linalg.inv(T))
    per_kf = (time.perf_counter() - t0) / max(len(cleaned), 1)
    return per_kf, len(vol.extract_point_cloud().points)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("sequences", nargs="+", help="synth room / synth people folders")
    ap.add_argument("--voxel", type=float, default=0.01, help="mapping.voxel_size (m), default 0.01")
    ap.add_argument("--keyframe-every", type=int, default=10, help="keyframe stride in frames (default 10)")
    ap.add_argument("--trajectory", default="", help="TUM file of estimated poses (default: ground truth)")
    ap.add_argument("--masks", default="", help="extra variant: masks from this folder (NAME.png, 255 = dynamic)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="mapping config override, e.g. --set mapping.min_weight=1")
    ap.add_argument("--no-peer", action="store_true", help="skip the Open3D ScalableTSDFVolume timing")
    ap.add_argument("--save", default="", help="write each variant's map files under this folder")
    args = ap.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import open3d as o3d

    from dynslam.config import load_config
    from dynslam.geometry import interpolate_poses, umeyama
    from dynslam.io.tum import TumSequence, read_mask, read_trajectory
    from dynslam.mapping import StaticMap
    from dynslam.types import Keyframe
    from scipy.spatial import cKDTree

    cfg = dataclasses.replace(load_config(None, args.set).mapping, voxel_size=args.voxel)
    rows = []
    for folder in args.sequences:
        seq = TumSequence(folder)
        cam = seq.intrinsics
        idx = list(range(0, len(seq), args.keyframe_every))
        frames = [seq[i] for i in idx]
        gt, ok = seq.groundtruth_at(np.array([f.timestamp for f in frames]))
        if not ok.all():
            raise SystemExit(f"{folder}: ground truth missing for some keyframes")
        poses, pose_name = gt, "ground truth"
        if args.trajectory:
            est = read_trajectory(args.trajectory)
            est_p, est_ok = interpolate_poses(est.timestamps, est.poses, np.array([f.timestamp for f in frames]),
                                              max_gap=0.2)
            R, t, _ = umeyama(est_p[est_ok, :3, 3], gt[est_ok, :3, 3])
            T_align = np.eye(4)
            T_align[:3, :3], T_align[:3, 3] = R, t
            keep = np.nonzero(est_ok)[0]
            frames = [frames[k] for k in keep]
            gt = gt[keep]
            poses, pose_name = np.einsum("ij,njk->nik", T_align, est_p[keep]), "estimated"
        true_masks = [seq.true_mask(f.index) if seq.has_true_masks else None for f in frames]
        variants = [("true masks", true_masks), ("no masks", [None] * len(frames))]
        if args.masks:
            variants.append(("given masks", [read_mask(os.path.join(args.masks, seq.frame_name(f.index) + ".png"),
                                                       seq.shape) for f in frames]))
        # A real sequence with pasted people has no true surface: accuracy/completeness are n/a.
        mesh_path = os.path.join(folder, "scene_mesh.ply")
        scene_mesh = o3d.io.read_triangle_mesh(mesh_path) if os.path.isfile(mesh_path) else None
        places = _load_world_mesh_points(folder, seq.timestamps, 1)
        # "Seen": within the fused range (what the map is asked to cover), and everywhere the
        # sensor returned depth (what the camera saw; the difference is mapping.max_depth's cost).
        seen = (_seen_surface(scene_mesh, cam, frames, gt, true_masks, cfg.max_depth)
                if scene_mesh is not None else None)
        seen_all = (_seen_surface(scene_mesh, cam, frames, gt, true_masks, 100.0)
                    if scene_mesh is not None else None)
        source = _people_source(folder)
        if source is not None:
            # Control for the ghost metric: the same keyframes of the sequence the people were
            # pasted into. Static surfaces near where people stood (the floor at their feet)
            # count as "ghosts" here too; that share is the metric's floor, not ghosting.
            src = TumSequence(source)
            variants.insert(0, ("source, no people", [None] * len(frames)))
        static_points = None  # the source map, the static reference of a people sequence
        # Warm-up (first-touch page faults of the first grid, lazy imports) outside the timings.
        warm = StaticMap(cfg, cam, (0.1, 6.0))
        warm.add_keyframe(Keyframe(0, frames[0].index, frames[0].timestamp, frames[0], poses[0], None))
        warm.close()
        for name, masks in variants:
            fused = frames if name != "source, no people" else [src[f.index] for f in frames]
            smap = StaticMap(cfg, cam, (0.1, 6.0))
            cpu0 = time.process_time()
            for k, (f, T, m) in enumerate(zip(fused, poses, masks)):
                smap.add_keyframe(Keyframe(k, f.index, f.timestamp, f, T, m))
            fuse_cpu = time.process_time() - cpu0
            fuse_s = smap.fuse_seconds
            pts = smap.points().positions
            st = smap.stats()
            d = _distance_to([scene_mesh], pts) if scene_mesh is not None else np.zeros(0)
            near_person = _distance_to(places, pts) < 0.05 if places and len(pts) else None
            ghosts = float(np.mean(near_person)) if near_person is not None else float("nan")
            # Ghosts proper: near where a person/mover stood AND off the static surface (more than
            # GHOST_OFF_STATIC from scene_mesh.ply, or from the source map of a people sequence).
            if name == "source, no people":
                static_points = pts
            if near_person is not None and scene_mesh is not None:
                off_static = d > GHOST_OFF_STATIC
            elif near_person is not None and static_points is not None and len(static_points):
                off_static = cKDTree(static_points).query(pts, k=1)[0] > GHOST_OFF_STATIC
            else:
                off_static = None
            ghosts_off = float(np.mean(near_person & off_static)) if off_static is not None else float("nan")
            complete = complete_all = float("nan")
            if seen is not None:
                tree = cKDTree(pts) if len(pts) else None
                dist_seen, _ = tree.query(seen, k=1, distance_upper_bound=0.02) if tree else (np.full(1, np.inf), 0)
                complete = float(np.mean(np.isfinite(dist_seen)))
                dist_all, _ = tree.query(seen_all, k=1, distance_upper_bound=0.02) if tree else (np.full(1, np.inf), 0)
                complete_all = float(np.mean(np.isfinite(dist_all)))
            row = {
                "sequence": os.path.basename(os.path.normpath(folder)), "poses": pose_name, "masks": name,
                "keyframes": len(frames), "points": len(pts),
                "median_mm": 1000 * float(np.median(d)) if len(d) else float("nan"),
                "mean_mm": 1000 * float(np.mean(d)) if len(d) else float("nan"),
                "p90_mm": 1000 * float(np.percentile(d, 90)) if len(d) else float("nan"),
                "complete": complete, "complete_all": complete_all, "ghosts": ghosts, "ghosts_off": ghosts_off,
                "ms_per_kf": 1000 * fuse_s / len(frames), "ms_per_frame": 1000 * fuse_s / len(seq),
                "cpu_ms_per_kf": 1000 * fuse_cpu / len(frames), "cpu_ms_per_frame": 1000 * fuse_cpu / len(seq),
                "grid_mb": st["grid_memory_bytes"] / 2**20, "store_mb": st["store_memory_bytes"] / 2**20,
            }
            if name == "true masks":
                # Re-fusion after a loop closure: every pose moves, the whole map is rebuilt.
                bump = np.eye(4)
                bump[:3, 3] = [0.02, 0.0, 0.0]
                t0 = time.perf_counter()
                smap.update_poses({k: bump @ T for k, T in enumerate(poses)})
                smap.finalize()
                row["refuse_s"] = time.perf_counter() - t0
                if not args.no_peer:
                    shape = (smap.fuse_intrinsics.height, smap.fuse_intrinsics.width)
                    cleaned = [smap._store.get(k, shape) + (smap.depth_units,) for k in range(len(frames))]
                    cpu0 = time.process_time()
                    peer_s, peer_pts = _peer_scalable(cfg, smap.fuse_intrinsics, cleaned, poses)
                    row["peer_ms_per_kf"] = 1000 * peer_s
                    row["peer_cpu_ms_per_kf"] = 1000 * (time.process_time() - cpu0) / len(cleaned)
            if args.save:
                out = os.path.join(args.save, row["sequence"], name.replace(" ", "_"))
                smap.save(out)
            smap.close()
            rows.append(row)
            print(f"# {row}", file=sys.stderr)

    print(f"voxel {args.voxel} m, keyframe every {args.keyframe_every} frames, mapping config: "
          + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(cfg).items() if k != "enabled"))
    print()
    print("| sequence | poses | masks | kf | points | median mm | mean mm | p90 mm | complete (2 cm): in range "
          "/ all seen "
          "| ghosts (5 cm) / of them off the static surface | wall ms/kf | CPU ms/kf | CPU ms/frame | peer CPU ms/kf (peer/ours) | re-fuse all s "
          "| grid MB | store MB |")
    print("|" + "---|" * 17)
    for r in rows:
        peer = (f"{r['peer_cpu_ms_per_kf']:.1f} ({r['peer_cpu_ms_per_kf'] / r['cpu_ms_per_kf']:.2f}x)"
                if "peer_cpu_ms_per_kf" in r else "")
        refuse = f"{r['refuse_s']:.2f}" if "refuse_s" in r else ""
        print(f"| {r['sequence']} | {r['poses']} | {r['masks']} | {r['keyframes']} | {r['points']} | "
              f"{r['median_mm']:.2f} | {r['mean_mm']:.2f} | {r['p90_mm']:.2f} | "
              f"{100 * r['complete']:.1f} / {100 * r['complete_all']:.1f} % | "
              f"{100 * r['ghosts']:.2f} / {100 * r['ghosts_off']:.2f} % | {r['ms_per_kf']:.1f} | {r['cpu_ms_per_kf']:.1f} | {r['cpu_ms_per_frame']:.2f} | "
              f"{peer} | {refuse} | "
              f"{r['grid_mb']:.0f} | {r['store_mb']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
