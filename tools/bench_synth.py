"""Benchmark of the synthetic sequence generators (issue 3); prints markdown tables.

Measures, in one run:
1. `synth room` generation speed (frames/s, 640x480 unless --scale) and, as the peer, Open3D's
   own pinhole ray cast of the same scene (RaycastingScene.create_rays_pinhole + cast_rays),
   plus resident memory at the start and end of the run (streaming: it must not grow);
2. image statistics of the room frames next to the real TUM frames (ORB keypoints per frame,
   mean gradient, valid depth), so the texture is judged against a real sequence;
3. `synth people` on a real TUM sequence for several seeds: speed, the rules (visible in >= half
   the frames, <= 35 % coverage), and whether the YOLO-FastestV2 model finds the inserted people:
   a person counts as found in a frame when a 'person' detection overlaps its visible box with
   IoU >= 0.3; frames where some inserted person's visible box is >= 80 px tall are scored, and
   separately the person instances of which >= 70 % of the silhouette is visible.

Timings on the shared 2-core machine are pessimistic (other engineers run at the same time):
compare the ratios, not the absolute numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.environ.get("DYNSLAM_SHARED_DATA", os.path.join(os.path.dirname(REPO), "shared", "data"))


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def bench_room(args, out_root: str) -> list[str]:
    from dynslam.synth.room import generate_room, make_room_scene, DEFAULT_INTRINSICS

    rows = []
    marks = {}

    def progress(done, total):
        if done in (min(20, total), total):
            marks[done] = (time.perf_counter(), rss_mb())

    for loop in (True, False):
        out = os.path.join(out_root, f"room_loop{int(loop)}")
        marks.clear()
        t0 = time.perf_counter()
        generate_room(out, frames=args.frames, loop=loop, movers=args.movers, seed=args.seed, scale=args.scale,
                      progress=progress)
        wall = time.perf_counter() - t0
        first = min(marks)
        fps_steady = (args.frames - first) / (marks[args.frames][0] - marks[first][0]) if args.frames > first else 0
        # Peer: Open3D's own pinhole rays and ray cast of the same static scene and poses.
        import open3d as o3d

        cam = DEFAULT_INTRINSICS if args.scale == 1.0 else DEFAULT_INTRINSICS.scaled(args.scale)
        scene = make_room_scene(args.frames, loop, args.movers, args.seed, intrinsics=cam)
        v, f, _ = scene.layout.static_mesh()
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        poses = scene.camera_poses()
        K = o3d.core.Tensor(cam.K)
        n_peer = min(args.frames, 60)
        t1 = time.perf_counter()
        for T in poses[:n_peer]:
            rays = rs.create_rays_pinhole(K, o3d.core.Tensor(np.linalg.inv(T)), cam.width, cam.height)
            rs.cast_rays(rays, nthreads=1)
        peer_fps = n_peer / (time.perf_counter() - t1)
        rows.append(f"| room {'--loop' if loop else 'no loop'} | {args.frames} | {cam.width}x{cam.height} | "
                    f"{args.frames / wall:.2f} | {fps_steady:.2f} | {peer_fps:.1f} | {fps_steady / peer_fps:.3f} | "
                    f"{marks[first][1]:.0f} -> {marks[args.frames][1]:.0f} |")
    return rows


def bench_long(args, out_root: str) -> list[str]:
    """Resident memory while a long looping room streams to disk (it must stay flat)."""
    from dynslam.synth.room import generate_room

    marks = []
    t0 = time.perf_counter()
    step = max(1, args.long // 8)

    def progress(done, total):
        if done == 50 or done % step == 0:
            marks.append((done, rss_mb(), time.perf_counter() - t0))

    generate_room(os.path.join(out_root, "room_long"), frames=args.long, loop=True, movers=3, seed=args.seed,
                  scale=args.long_scale, progress=progress)
    rows = [f"| {d} | {r:.1f} | {t:.0f} |" for d, r, t in marks]
    rows.append(f"| growth frame 50 -> {marks[-1][0]} | {marks[-1][1] - marks[0][1]:+.1f} MB "
                f"({1024 * (marks[-1][1] - marks[0][1]) / max(marks[-1][0] - 50, 1):.2f} KB/frame) | |")
    return rows


def image_stats(folder: str, every: int = 1) -> dict:
    import cv2

    from dynslam.io import TumSequence

    seq = TumSequence(folder)
    orb = cv2.ORB_create(nfeatures=2000)
    kps, grads, valid, cells = [], [], [], []
    for i in range(0, len(seq), every):
        f = seq[i]
        g = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY)
        k = orb.detect(g, None)
        kps.append(len(k))
        # Spread: fraction of an 8x6 grid of cells with at least 5 keypoints.
        h, w = g.shape
        grid = np.zeros((6, 8), int)
        for p in k:
            grid[min(int(p.pt[1] * 6 / h), 5), min(int(p.pt[0] * 8 / w), 7)] += 1
        cells.append(np.mean(grid >= 5))
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)
        grads.append(float(np.mean(np.hypot(gx, gy))))
        valid.append(float(np.mean(f.depth > 0)))
    return {"frames": len(kps), "orb": float(np.mean(kps)), "cells": float(np.mean(cells)),
            "grad": float(np.mean(grads)), "valid": float(np.mean(valid))}


def bench_people(args, out_root: str) -> tuple[list[str], list[str]]:
    from dynslam.config import DetectionConfig
    from dynslam.detection import Detector, box_iou
    from dynslam.io import TumSequence
    from dynslam.synth.people import insert_people

    cfg = DetectionConfig()
    cfg.model = os.path.join(SHARED, "models", "yolo_fastestv2_onnx", "yolo-fastestv2_352.onnx")
    cfg.score_threshold = args.score
    det = Detector(cfg)
    cutouts = [os.path.join(SHARED, "people", "person_01.png")]
    src = os.path.join(SHARED, "rgbd_dataset_freiburg1_rpy")
    rows, det_rows = [], []
    totals = {"frames": 0, "found": 0, "inst": 0, "inst_found": 0, "full": 0, "full_found": 0, "heads": 0,
              "heads_found": 0}
    for seed in args.people_seeds:
        out = os.path.join(out_root, f"people_seed{seed}")
        t0 = time.perf_counter()
        reused = args.reuse and os.path.isfile(os.path.join(out, "people.json"))
        if not reused:
            insert_people(src, out, people=args.people, seed=seed, cutouts=cutouts)
        wall = time.perf_counter() - t0
        with open(os.path.join(out, "people.json"), encoding="utf-8") as fh:
            info = json.load(fh)
        n = info["frames_total"]
        for p in info["people"]:
            rows.append(f"| {seed} | {p['id']} | {p['visible_frames']}/{n} ({100 * p['visible_frames'] / n:.0f} %) | "
                        f"{100 * p['max_coverage']:.1f} % | {p['speed_mps']:.2f} | {p['rules_met']} | "
                        f"{'(reused)' if reused else f'{n / wall:.2f}'} |")
        seq = TumSequence(out)
        poses, _ = seq.groundtruth_at()
        K = seq.intrinsics
        frames = found = inst = inst_found = full = full_found = 0
        heads = heads_found = 0
        t_det = 0.0
        for i in range(len(seq)):
            tall = [q for q in info["frames"][i]["people"]
                    if q["visible_box"] is not None and q["visible_box"][3] - q["visible_box"][1] >= args.min_height]
            if not tall:
                continue
            rgb = seq[i].rgb
            t1 = time.perf_counter()
            people_boxes = np.array([d.box for d in det.detect(rgb) if d.class_name == "person"]).reshape(-1, 4)
            t_det += time.perf_counter() - t1
            hits = []
            for q in tall:
                box = np.array(q["visible_box"], float)
                hit = bool(len(people_boxes)) and float(box_iou(box, people_boxes).max()) >= args.iou
                hits.append(hit)
                # "Mostly visible": >= 70 % of the silhouette shows (little cut by the border,
                # the desk or the others); the rest are torsos or legs only.
                whole = (q.get("visible_part") or 0.0) >= 0.7
                full += whole
                full_found += whole and hit
                # Head in view: the point 0.12 m below the top edge's middle projects inside the
                # image and inside the person's visible box (the camera often looks down past it).
                c = np.array(q["corners_world"])
                head = (c[0] + c[1]) / 2 - np.array([0.0, 0.0, 0.12])
                hc = (head - poses[i][:3, 3]) @ poses[i][:3, :3]
                if hc[2] > 0.1:
                    u, v = K.fx * hc[0] / hc[2] + K.cx, K.fy * hc[1] / hc[2] + K.cy
                    bx = q["visible_box"]
                    if bx[0] <= u < bx[2] and bx[1] <= v < bx[3] and 0 <= u < K.width and 0 <= v < K.height:
                        heads += 1
                        heads_found += hit
            frames += 1
            found += any(hits)
            inst += len(hits)
            inst_found += sum(hits)
        for k, v in zip(totals, (frames, found, inst, inst_found, full, full_found, heads, heads_found)):
            totals[k] += v
        det_rows.append(f"| {seed} | {frames} | {100 * found / max(frames, 1):.1f} % | {inst} | "
                        f"{100 * inst_found / max(inst, 1):.1f} % | {full} | {100 * full_found / max(full, 1):.1f} % | "
                        f"{heads} | {100 * heads_found / max(heads, 1):.1f} % | {1000 * t_det / max(frames, 1):.1f} |")
    t = totals
    det_rows.append(f"| all | {t['frames']} | {100 * t['found'] / max(t['frames'], 1):.1f} % | {t['inst']} | "
                    f"{100 * t['inst_found'] / max(t['inst'], 1):.1f} % | {t['full']} | "
                    f"{100 * t['full_found'] / max(t['full'], 1):.1f} % | {t['heads']} | "
                    f"{100 * t['heads_found'] / max(t['heads'], 1):.1f} % | |")
    return rows, det_rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 epilog="Example: OMP_NUM_THREADS=1 python tools/bench_synth.py --frames 150")
    ap.add_argument("--frames", type=int, default=150, help="room frames per variant (default 150)")
    ap.add_argument("--movers", type=int, default=2, help="movers in the room (default 2)")
    ap.add_argument("--scale", type=float, default=1.0, help="room image scale (default 1 = 640x480)")
    ap.add_argument("--seed", type=int, default=0, help="room seed")
    ap.add_argument("--people", type=int, default=2, help="people per inserted sequence (default 2)")
    ap.add_argument("--people-seeds", type=int, nargs="*", default=[0, 1, 2], help="seeds for synth people")
    ap.add_argument("--min-height", type=float, default=80.0, help="score frames with a person this tall (px)")
    ap.add_argument("--iou", type=float, default=0.3, help="IoU for a detection to match an inserted person")
    ap.add_argument("--score", type=float, default=0.25, help="detector score threshold (default 0.25)")
    ap.add_argument("--long", type=int, default=0, metavar="N",
                    help="also stream an N-frame looping room and sample resident memory (default off)")
    ap.add_argument("--long-scale", type=float, default=0.125, help="image scale of the --long run (default 1/8)")
    ap.add_argument("--reuse", action="store_true",
                    help="with --keep: use people sequences already in DIR instead of generating them")
    ap.add_argument("--skip-room", action="store_true")
    ap.add_argument("--skip-people", action="store_true")
    ap.add_argument("--keep", metavar="DIR", help="write the sequences here (default: a temporary folder)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    root = args.keep or tempfile.mkdtemp(prefix="bench_synth_", dir="/tmp")
    os.makedirs(root, exist_ok=True)
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores)\n")
    if not args.skip_room:
        rows = bench_room(args, root)
        print("| sequence | frames | size | frames/s (whole run) | frames/s (after frame 20) | peer: Open3D "
              "pinhole ray cast only, frames/s | ratio | RSS MB (frame 20 -> last) |")
        print("|---|---|---|---|---|---|---|---|")
        print("\n".join(rows))
        print()
        real = image_stats(os.path.join(SHARED, "rgbd_dataset_freiburg1_rpy"), every=4)
        print("| frames of | n | ORB keypoints / frame (max 2000) | grid cells with >= 5 keypoints | "
              "mean Sobel gradient | valid depth |")
        print("|---|---|---|---|---|---|")
        for name in ("room_loop1", "room_loop0"):
            s = image_stats(os.path.join(root, name), every=max(1, args.frames // 40))
            print(f"| synth {name} | {s['frames']} | {s['orb']:.0f} | {s['cells']:.2f} | {s['grad']:.1f} | "
                  f"{s['valid']:.3f} |")
        print(f"| real fr1_rpy (peer) | {real['frames']} | {real['orb']:.0f} | {real['cells']:.2f} | "
              f"{real['grad']:.1f} | {real['valid']:.3f} |")
        print()
    if args.long:
        print(f"| --long: frame | RSS MB | s since start |")
        print("|---|---|---|")
        print("\n".join(bench_long(args, root)))
        print()
    if not args.skip_people:
        rows, det_rows = bench_people(args, root)
        print("| seed | person | visible (>= 5 % of image) | max coverage | speed m/s | rules met | frames/s |")
        print("|---|---|---|---|---|---|---|")
        print("\n".join(rows))
        print()
        print(f"| seed | frames with a person >= {args.min_height:.0f} px | frames with a detected person | "
              "person instances | instances detected | instances >= 70 % visible | of those detected | "
              "instances with the head in view | of those detected | detector ms/frame |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        print("\n".join(det_rows))
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}; sequences in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
