#!/usr/bin/env python
"""Benchmark of the masking stage (issue 5): mask quality, time per frame, and ATE per masking.mode.

Sequences (all need masks/ with the true dynamic masks): by default the issue's benchmark,
``dynslam synth people SRC WORK/synth_sN --people 2 --seed N`` for ``--synth-seeds`` (real-size
people standing on the floor of freiburg1_rpy, often near and cut by the border); or given
(``--sequence DIR``); or the older billboards made here (``--billboard-seeds``): real people cut-outs
(shared people/person_01.png) pasted into freiburg1_rpy as billboards that walk in the WORLD
(back and forth along a random horizontal line), projected with the ground-truth camera poses,
drawn only where they are in front of the scene, with their depth; masks/ holds the true masks.

For every sequence and mode the same small loop runs (the pipeline's recipe, see dynslam.masking):
  1. semantic mask of frame k;  2. Open3D hybrid RGB-D odometry frame k -> k-1 with the mask
  (masked pixels get depth 0, which Open3D ignores), constant-velocity initial guess;
  3. motion check against the frame ``--motion-gap`` frames back (a stand-in for the keyframe),
  re-estimate if it found movers;  4. combine (temporal carry).  Poses are chained frame to
  frame; ATE (SE(3)-aligned RMSE, dynslam.evaluation.ate) against the ground truth. The same loop
  on the original person-free sequence with mode none is the reference.

Masking time = semantic (detection + box masks) + motion check + combine, per frame. Peers timed in
the same run: the detector alone, and full-resolution GrabCut (5 iterations) from the true box on
every 20th frame (the naive way to turn boxes into masks).

With ``--oracle`` the pipeline also runs with the TRUE masks (read from masks/, dilated by
masking.margin_px, given as the semantic mask): the ATE floor that perfect masks reach.

Example (the figures in BENCHMARKS.md):
  OMP_NUM_THREADS=1 python tools/bench_masking.py --synth-seeds 1 2 3 --oracle
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SHARED = os.environ.get("DYNSLAM_SHARED_DATA", os.path.join(HERE, "..", "..", "shared", "data"))
MODES = ("none", "semantic", "motion", "semantic+motion")
ORACLE = "true masks"


# ---- sequence with world-moving pasted people ---------------------------------------------------

def make_people_sequence(src: str, out: str, seed: int, n_people: int = 2, person_png: str = "") -> str:
    """Write a copy of the TUM sequence ``src`` with ``n_people`` walking billboards into ``out``."""
    import cv2

    from dynslam.geometry import inverse
    from dynslam.io.files import write_png
    from dynslam.io.tum import TumSequence, write_associations, write_camera_yaml, write_file_list

    seq = TumSequence(src)
    cam = seq.intrinsics
    poses, ok = seq.groundtruth_at()
    if not ok.all():
        raise SystemExit(f"{src}: ground truth does not cover every frame")
    sprite = cv2.imread(person_png or os.path.join(SHARED, "people", "person_01.png"), cv2.IMREAD_UNCHANGED)
    rng = np.random.default_rng(seed)
    t0 = seq.timestamps[0]
    people = []
    for _ in range(n_people):
        # Start 0.7..1.0 m in front of the first camera, within the central part of its view.
        z = rng.uniform(0.7, 1.0)
        p_cam = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.15, 0.1) * z, z, 1.0])
        p_world = (poses[0] @ p_cam)[:3]
        ang = rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(ang), np.sin(ang), 0.0])  # mocap world: z up, so walk horizontally
        # Billboard heights are scaled to the room: the desk scene is 0.8..2.5 m away, so a person in
        # front of it, 300..500 px tall, covers 5..10 % of the image like a real person 2 m away.
        people.append(dict(p=p_world, d=direction, amp=rng.uniform(0.2, 0.4), period=rng.uniform(2.5, 5.0),
                           phase=rng.uniform(0, 2 * np.pi), height=rng.uniform(0.5, 0.7)))
    os.makedirs(os.path.join(out, "rgb"), exist_ok=True)
    os.makedirs(os.path.join(out, "depth"), exist_ok=True)
    os.makedirs(os.path.join(out, "masks"), exist_ok=True)
    rgb_list, depth_list, assoc = [], [], []
    for k in range(len(seq)):
        f = seq[k]
        rgb, depth = f.rgb.copy(), f.depth.copy()
        mask = np.zeros(depth.shape, bool)
        T_cam_world = inverse(poses[k])
        placed = []
        for pp in people:
            t = seq.timestamps[k] - t0
            pw = pp["p"] + pp["d"] * pp["amp"] * np.sin(2 * np.pi * t / pp["period"] + pp["phase"])
            pc = T_cam_world[:3, :3] @ pw + T_cam_world[:3, 3]
            if pc[2] > 0.3:
                placed.append((pc, pp["height"]))
        for pc, height in sorted(placed, key=lambda q: -q[0][2]):  # far first; the z-test does the rest
            z = pc[2]
            h_px = cam.fy * height / z
            if h_px < 20:
                continue
            s = h_px / sprite.shape[0]
            spr = cv2.resize(sprite, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            u = cam.fx * pc[0] / z + cam.cx
            v = cam.fy * pc[1] / z + cam.cy
            x, y = int(round(u - spr.shape[1] / 2)), int(round(v - spr.shape[0] / 2))
            H, W = depth.shape
            x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + spr.shape[1], W), min(y + spr.shape[0], H)
            if x1 <= x0 or y1 <= y0:
                continue
            alpha = spr[y0 - y:y1 - y, x0 - x:x1 - x, 3] > 127
            scene = depth[y0:y1, x0:x1]
            vis = alpha & ((scene == 0) | (scene > z))
            rgb[y0:y1, x0:x1][vis] = spr[y0 - y:y1 - y, x0 - x:x1 - x, 2::-1][vis]
            depth[y0:y1, x0:x1][vis] = z
            mask[y0:y1, x0:x1] |= vis
        name = f.name
        write_png(os.path.join(out, "rgb", name + ".png"), rgb[..., ::-1])
        dname = os.path.splitext(os.path.basename(f.depth_path))[0]
        write_png(os.path.join(out, "depth", dname + ".png"),
                  np.round(depth * cam.depth_factor).astype(np.uint16))
        write_png(os.path.join(out, "masks", name + ".png"), mask.astype(np.uint8) * 255)
        r = seq.records[k]
        rgb_list.append((r.timestamp, f"rgb/{name}.png"))
        depth_list.append((r.depth_timestamp, f"depth/{dname}.png"))
        assoc.append((r.timestamp, f"rgb/{name}.png", r.depth_timestamp, f"depth/{dname}.png"))
    write_file_list(os.path.join(out, "rgb.txt"), rgb_list, f"pasted people (seed {seed}) on {seq.name}")
    write_file_list(os.path.join(out, "depth.txt"), depth_list, f"pasted people (seed {seed}) on {seq.name}")
    write_associations(os.path.join(out, "associations.txt"), assoc)
    write_camera_yaml(os.path.join(out, "camera.yaml"), cam)
    import shutil

    shutil.copy(os.path.join(src, "groundtruth.txt"), os.path.join(out, "groundtruth.txt"))
    return out


# ---- the masked odometry loop -----------------------------------------------------------------

class Open3DOdometry:
    """Open3D tensor hybrid RGB-D odometry between two frames, masked pixels removed."""

    def __init__(self, K: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.K = o3d.core.Tensor(K)

    def _image(self, frame, mask):
        o3d = self.o3d
        depth = frame.depth if mask is None else np.where(mask, 0.0, frame.depth).astype(np.float32)
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(frame.rgb)),
                                        o3d.t.geometry.Image(np.ascontiguousarray(depth)))

    def __call__(self, ref, ref_mask, cur, cur_mask, T_init: np.ndarray) -> np.ndarray:
        """T_ref_cur (Open3D's source-to-target with source = cur, target = ref)."""
        o3d = self.o3d
        res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            self._image(cur, cur_mask), self._image(ref, ref_mask), self.K,
            o3d.core.Tensor(T_init), 1.0, 4.0)
        T = res.transformation.numpy()
        return T if np.all(np.isfinite(T)) else T_init


def run_loop(seq_dir: str, mode: str, model: str, motion_gap: int, max_frames: int | None, overrides=(),
             source=None):
    from dynslam.config import load_config
    from dynslam.geometry import inverse
    from dynslam.io.tum import TumSequence
    from dynslam.masking import Masker
    from dynslam.types import Trajectory

    seq = TumSequence(seq_dir)
    n = len(seq) if max_frames is None else min(len(seq), max_frames)
    sets = [f"masking.mode={mode}"] + list(overrides)
    if mode in ("semantic", "semantic+motion"):
        sets.append(f"detection.model={model}")
    cfg = load_config(None, sets)
    masker = Masker(cfg, seq.intrinsics)
    odo = Open3DOdometry(seq.intrinsics.K)
    gt, _ = seq.groundtruth_at()
    T_world = [gt[0].copy()]
    frames, masks = [seq[0]], []
    stats = dict(tp=0, fp=0, fn=0, sem=[], mot=[], comb=[], odo=[], recall=[], precision=[], cpu=[])
    truth = seq.has_true_masks

    def account(k, final):
        if not truth:
            return
        true = seq.true_mask(k)
        tp = int(np.count_nonzero(final & true))
        score_mask(stats, final, true, None if source is None else source[k])
        if true.sum() > 500:
            stats["recall"].append(tp / true.sum())
            stats["precision"].append(tp / max(final.sum(), 1))

    t = time.perf_counter()
    sem0 = masker.semantic(frames[0])
    stats["sem"].append(time.perf_counter() - t)
    masks.append(masker.combine(0, sem0.mask, None, T_world[0], depth=frames[0].depth))
    account(0, masks[0])
    velocity = np.eye(4)
    for k in range(1, n):
        cur = seq[k]
        cpu = time.process_time()
        t = time.perf_counter()
        sem = masker.semantic(cur)
        stats["sem"].append(time.perf_counter() - t)
        cpu_mask = time.process_time() - cpu
        mask = sem.mask if masker.use_semantic else None
        t = time.perf_counter()
        T_prev_cur = odo(frames[-1], masks[-1], cur, mask, velocity)
        stats["odo"].append(time.perf_counter() - t)
        motion = None
        if masker.use_motion:
            r = max(0, len(frames) - motion_gap)
            T_ref_cur = inverse(T_world[r]) @ T_world[-1] @ T_prev_cur
            t, cpu = time.perf_counter(), time.process_time()
            motion = masker.motion(frames[r], masks[r], cur, T_ref_cur, known_mask=mask)
            stats["mot"].append(time.perf_counter() - t)
            cpu_mask += time.process_time() - cpu
            if motion.any():
                full = motion if mask is None else (mask | motion)
                T_prev_cur = odo(frames[-1], masks[-1], cur, full, T_prev_cur)
        T_w = T_world[-1] @ T_prev_cur
        t, cpu = time.perf_counter(), time.process_time()
        final = masker.combine(k, sem.mask, motion, T_w, depth=cur.depth)
        stats["comb"].append(time.perf_counter() - t)
        stats["cpu"].append(cpu_mask + time.process_time() - cpu)
        account(k, final)
        velocity = T_prev_cur
        T_world.append(T_w)
        frames.append(cur)
        masks.append(final)
        # Keep only what the motion reference needs.
        if len(frames) > motion_gap + 1:
            frames[-motion_gap - 2] = None
    traj = Trajectory(seq.timestamps[:n], np.array(T_world), f"{mode}")
    return traj, seq.groundtruth, stats


def peer_timings(seq_dir: str, model: str, every: int = 20):
    """Detector alone (every frame sampled) and full-resolution GrabCut from the true box."""
    import cv2

    from dynslam.config import DetectionConfig
    from dynslam.detection import Detector
    from dynslam.io.tum import TumSequence

    seq = TumSequence(seq_dir)
    dcfg = DetectionConfig()
    dcfg.model = model
    det = Detector(dcfg)
    t_det, t_gc = [], []
    for k in range(0, len(seq), every):
        f = seq[k]
        t = time.perf_counter()
        det.detect(f.rgb)
        t_det.append(time.perf_counter() - t)
        if seq.has_true_masks:
            true = seq.true_mask(k)
            if true.sum() < 500:
                continue
            ys, xs = np.nonzero(true)
            rect = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
            if rect[2] * rect[3] > 0.9 * true.size:
                continue  # GrabCut needs background outside the box (a person cut by both borders)
            gc = np.zeros(true.shape, np.uint8)
            bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
            t = time.perf_counter()
            cv2.grabCut(np.ascontiguousarray(f.rgb[..., ::-1]), gc, rect, bgd, fgd, 5, cv2.GC_INIT_WITH_RECT)
            t_gc.append(time.perf_counter() - t)
    return float(np.mean(t_det)), (float(np.mean(t_gc)) if t_gc else float("nan"))


_SOURCE_MASKS: dict = {}


def source_masks(src: str, model: str, n: int, overrides=()) -> list:
    """Semantic masks of the person-free source frames (cached).

    freiburg1_rpy is not free of people: a real person sits behind the monitor, and the detector
    calls the monitor a person now and then. The pasted sequences' true masks know neither, so
    besides the plain precision the tables give the precision outside these source masks, which
    counts only the errors the pasted people cause.
    """
    key = (src, n)
    if key not in _SOURCE_MASKS:
        from dynslam.config import load_config
        from dynslam.io.tum import TumSequence
        from dynslam.masking import Masker

        seq = TumSequence(src)
        cfg = load_config(None, [f"detection.model={model}", "masking.mode=semantic"] + list(overrides))
        masker = Masker(cfg, seq.intrinsics)
        _SOURCE_MASKS[key] = [masker.semantic(seq[k]).mask for k in range(min(n, len(seq)))]
    return _SOURCE_MASKS[key]


def score_mask(st: dict, est: np.ndarray, true: np.ndarray, source: np.ndarray | None) -> None:
    st["tp"] += int(np.count_nonzero(est & true))
    st["fp"] += int(np.count_nonzero(est & ~true))
    st["fn"] += int(np.count_nonzero(~est & true))
    if source is not None:
        st["fp_new"] = st.get("fp_new", 0) + int(np.count_nonzero(est & ~true & ~source))


def run_pipeline(seq_dir: str, mode: str, model: str, out: str, max_frames: int | None, overrides=(),
                 reuse: bool = False, source=None):
    """``dynslam run`` with one masking mode; returns (ATE, stats like run_loop's, timings)."""
    import json
    import subprocess

    from dynslam.io.tum import TumSequence, read_mask

    cmd = [sys.executable, "-m", "dynslam", "run", seq_dir, "--out", out, "--overwrite", "--quiet", "--save-masks",
           "--set", f"masking.mode={mode}"]
    if mode == ORACLE:
        cmd = [sys.executable, os.path.abspath(__file__), "--oracle-run", seq_dir, out]
    if mode in ("semantic", "semantic+motion"):
        cmd += ["--set", f"detection.model={model}"]
    for o in overrides:
        cmd += ["--set", o]
    if max_frames:
        cmd += ["--max-frames", str(max_frames)]
    if not (reuse and os.path.isfile(os.path.join(out, "metrics.json"))):
        subprocess.run(cmd, check=True)
    with open(os.path.join(out, "metrics.json"), encoding="utf-8") as fh:
        ate_rmse = json.load(fh)["ate"]["rmse"]
    with open(os.path.join(out, "timings.json"), encoding="utf-8") as fh:
        stages = json.load(fh)["stages"]
    seq = TumSequence(seq_dir)
    st = dict(tp=0, fp=0, fn=0)
    if seq.has_true_masks:
        n = len(seq) if max_frames is None else min(len(seq), max_frames)
        for k in range(n):
            path = os.path.join(out, "masks", seq.frame_name(k) + ".png")
            if not os.path.isfile(path):
                continue
            score_mask(st, read_mask(path), seq.true_mask(k), None if source is None else source[k])

    def ms(name, key="mean_ms"):
        e = stages.get(name)
        return e.get(key, float("nan")) * e["count"] if e else 0.0

    frames = stages["frame_total"]["count"]
    st["sem_ms"] = ms("detect+semantic_mask") / frames
    st["mot_ms"] = ms("motion_check") / frames
    st["comb_ms"] = ms("mask_combine") / frames
    st["odo_ms"] = (ms("odometry") + ms("odometry_refine")) / frames
    # Thread CPU time of the masking stages (the detector runs in the reader thread): under load
    # this is what the stage costs, wall time is mostly waiting for a core.
    st["cpu_ms"] = sum(ms(k, "cpu_mean_ms") for k in ("detect+semantic_mask", "motion_check", "mask_combine")) / frames
    return ate_rmse, st


def oracle_run(seq_dir: str, out: str, max_frames: int | None) -> int:
    """The pipeline with the TRUE masks as its semantic masks (masking.mode semantic, so they are
    carried like detections). An oracle for the table, not a product feature."""
    from dynslam import masking
    from dynslam.config import load_config
    from dynslam.io.tum import read_mask
    from dynslam.pipeline import run_sequence

    cfg = load_config(None, ["masking.mode=semantic", "detection.model=unused-by-the-oracle"])

    class TrueMasks:  # stands in for the detector; semantic() below never calls it
        pass

    def semantic(self, frame):
        path = os.path.join(seq_dir, "masks", frame.name + ".png")
        mask = read_mask(path) if os.path.isfile(path) else np.zeros(frame.depth.shape, bool)
        return masking.SemanticResult(masking._dilate(mask, self.cfg.margin_px), (), 0.0)

    original = masking.Masker.__init__

    def init(self, cfg_, intrinsics, detector=None):
        original(self, cfg_, intrinsics, detector=TrueMasks())

    masking.Masker.__init__ = init
    masking.Masker.semantic = semantic
    run_sequence(seq_dir, out, cfg, max_frames=max_frames, save_masks=True, overwrite=True)
    return 0


def make_synth_people(src: str, out: str, seed: int, people: int) -> str:
    import subprocess

    subprocess.run([sys.executable, "-m", "dynslam", "synth", "people", src, out, "--people", str(people),
                    "--seed", str(seed)], check=True)
    return out


def semantic_variants(sequences, model, variants, overrides) -> int:
    """Semantic masks alone on every 3rd frame: recall, precision and CPU time per variant."""
    from dynslam.config import load_config
    from dynslam.io.tum import TumSequence
    from dynslam.masking import Masker

    seqs = [TumSequence(d) for d in sequences]
    frames = [(sq[k], sq.true_mask(k)) for sq in seqs for k in range(0, len(sq), 3)]
    print(f"Semantic masks only, {len(frames)} frames of {len(seqs)} sequences\n")
    print("| variant | recall | precision | CPU ms/frame | wall ms/frame |")
    print("|---|---|---|---|---|")
    for variant in variants:
        sets = [f"detection.model={model}", "masking.mode=semantic"] + list(overrides)
        sets += [v for v in variant.split(",") if v]
        masker = Masker(load_config(None, sets), seqs[0].intrinsics)
        tp = fp = fn = 0
        cpu = wall = 0.0
        for frame, true in frames:
            c, w = time.process_time(), time.perf_counter()
            m = masker.semantic(frame).mask
            cpu += time.process_time() - c
            wall += time.perf_counter() - w
            tp += int(np.count_nonzero(m & true))
            fp += int(np.count_nonzero(m & ~true))
            fn += int(np.count_nonzero(~m & true))
        print(f"| {variant or 'defaults'} | {tp / max(tp + fn, 1):.3f} | {tp / max(tp + fp, 1):.3f} "
              f"| {1e3 * cpu / len(frames):.1f} | {1e3 * wall / len(frames):.1f} |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", default=os.path.join(SHARED, "rgbd_dataset_freiburg1_rpy"),
                   help="person-free TUM sequence the people are pasted into (default: shared fr1_rpy)")
    p.add_argument("--sequence", action="append", default=[], metavar="DIR",
                   help="use this dynamic sequence (with masks/) instead of making one (repeatable)")
    p.add_argument("--synth-seeds", type=int, nargs="*", default=[1, 2, 3],
                   help="seeds of the 'dynslam synth people' sequences (the issue's benchmark; made in WORK)")
    p.add_argument("--billboard-seeds", type=int, nargs="*", default=[],
                   help="instead: seeds of the pasted-billboard sequences made by this script")
    p.add_argument("--people", type=int, default=2, help="people per made sequence")
    p.add_argument("--oracle", action="store_true", help="also run the pipeline with the true masks (ATE floor)")
    p.add_argument("--oracle-run", nargs=2, metavar=("SEQ", "OUT"), help=argparse.SUPPRESS)
    p.add_argument("--work", default="/tmp/bench_masking", help="folder for made sequences and runs (not the repo)")
    p.add_argument("--model", default=os.path.join(SHARED, "models", "yolo_fastestv2_onnx", "yolo-fastestv2_352.onnx"),
                   help="YOLO ONNX model for the semantic modes")
    p.add_argument("--modes", nargs="*", default=list(MODES), choices=MODES)
    p.add_argument("--engine", choices=("loop", "pipeline"), default="pipeline",
                   help="loop: the masked Open3D odometry loop here; pipeline: 'dynslam run' (its tracker, "
                        "keyframes, back end) with --save-masks")
    p.add_argument("--motion-gap", type=int, default=5, help="loop engine: frames between the motion check's "
                                                             "reference and the current frame (stand-in keyframe)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="config override for every run, e.g. masking.grabcut_every=0")
    p.add_argument("--reuse-runs", action="store_true",
                   help="pipeline engine: score run folders already in WORK/runs instead of running again")
    p.add_argument("--semantic-variants", nargs="*", metavar="KEY=VALUE[,KEY=VALUE]",
                   help="instead: semantic masks only (every 3rd frame, no odometry) for each variant, e.g. "
                        "masking.grabcut_every=0 masking.grabcut_every=1")
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.oracle_run:
        return oracle_run(args.oracle_run[0], args.oracle_run[1], args.max_frames)
    import cv2

    cv2.setNumThreads(1)
    from dynslam.evaluation import ate

    sequences = list(args.sequence)
    billboards = bool(args.billboard_seeds) and not args.sequence
    for seed in ([] if args.sequence else (args.billboard_seeds or args.synth_seeds)):
        out = os.path.join(args.work, f"people_s{seed}" if billboards else f"synth_s{seed}")
        if not os.path.isfile(os.path.join(out, "rgb.txt")):
            print(f"making {out} ...", file=sys.stderr)
            if billboards:
                make_people_sequence(args.src, out, seed, args.people)
            else:
                make_synth_people(args.src, out, seed, args.people)
        sequences.append(out)

    if args.semantic_variants is not None:
        return semantic_variants(sequences, args.model, args.semantic_variants or [""], args.overrides)

    def one(seq_dir, mode, tag):
        source = None
        if mode not in ("none", ORACLE) and seq_dir != args.src and billboards:
            source = source_masks(args.src, args.model, args.max_frames or 10**9, args.overrides)
        if args.engine == "pipeline":
            out = os.path.join(args.work, "runs", f"{tag}_{mode.replace('+', '_')}")
            return run_pipeline(seq_dir, mode, args.model, out, args.max_frames, args.overrides,
                                reuse=args.reuse_runs, source=source)
        traj, gt, st = run_loop(seq_dir, mode, args.model, args.motion_gap, args.max_frames, args.overrides,
                                source=source)
        st["sem_ms"] = 1e3 * np.mean(st["sem"])
        st["mot_ms"] = 1e3 * np.mean(st["mot"]) if st["mot"] else 0.0
        st["comb_ms"] = 1e3 * np.mean(st["comb"])
        st["odo_ms"] = 1e3 * np.mean(st["odo"])
        st["cpu_ms"] = 1e3 * np.mean(st["cpu"])
        return ate(gt, traj).rmse, st

    print(f"reference: the person-free sequence {args.src}, mode none ({args.engine})", file=sys.stderr)
    ate_free, _ = one(args.src, "none", "person_free")

    modes = list(args.modes) + ([ORACLE] if args.oracle and args.engine == "pipeline" else [])
    rows, timing = [], []
    for seq_dir in sequences:
        for mode in modes:
            print(f"{os.path.basename(seq_dir)} {mode} ...", file=sys.stderr)
            a, st = one(seq_dir, mode, os.path.basename(seq_dir).replace(" ", "_"))
            tp, fp, fn = st["tp"], st["fp"], st["fn"]
            recall = tp / max(tp + fn, 1)
            precision = tp / max(tp + fp, 1) if mode != "none" else float("nan")
            precision_new = tp / max(tp + st["fp_new"], 1) if "fp_new" in st else float("nan")
            wall = st["sem_ms"] + st["mot_ms"] + st["comb_ms"]
            rows.append(dict(seq=os.path.basename(seq_dir), mode=mode, ate=a, ratio=a / ate_free, recall=recall,
                             tp=tp, fp=fp, fn=fn,
                             precision=precision, precision_new=precision_new, wall=wall, cpu=st.get("cpu_ms", float("nan")),
                             sem=st["sem_ms"], mot=st["mot_ms"], comb=st["comb_ms"], odo=st["odo_ms"]))
        timing.append(peer_timings(seq_dir, args.model))

    print(f"\nEngine: {args.engine}. Person-free reference ({os.path.basename(os.path.normpath(args.src))}, "
          f"mode none): ATE {ate_free:.4f} m\n")
    print("| sequence | mode | ATE (m) | ATE / person-free | recall | precision | precision outside source masks "
          "| masking ms/frame (wall) | masking CPU ms/frame | semantic ms | motion ms | combine ms | odometry ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['seq']} | {r['mode']} | {r['ate']:.4f} | {r['ratio']:.2f} | {r['recall']:.3f} | "
              f"{r['precision']:.3f} | {r['precision_new']:.3f} | {r['wall']:.1f} | {r['cpu']:.1f} | {r['sem']:.1f} | {r['mot']:.1f} | "
              f"{r['comb']:.1f} | {r['odo']:.1f} |")
    print("\nMean over sequences (share of the harm removed = (none - mode) / (none - 1) on the mean ATE ratio;"
          " recall and precision pooled over all frames' pixels):\n")
    print("| mode | ATE / person-free | share of the harm removed | recall | precision | precision outside source masks "
          "| masking ms/frame (wall) | masking CPU ms/frame |")
    print("|---|---|---|---|---|---|---|---|")
    none_ratio = np.mean([r["ratio"] for r in rows if r["mode"] == "none"]) if "none" in modes else float("nan")
    for mode in modes:
        sel = [r for r in rows if r["mode"] == mode]
        ratio = np.mean([r["ratio"] for r in sel])
        harm = 100.0 * (none_ratio - ratio) / (none_ratio - 1.0) if none_ratio > 1.0 else float("nan")
        tp, fp, fn = (sum(r[k] for r in sel) for k in ("tp", "fp", "fn"))
        print(f"| {mode} | {ratio:.2f} | {harm:.0f} % | {tp / max(tp + fn, 1):.3f} "
              f"| {tp / max(tp + fp, 1) if mode != 'none' else float('nan'):.3f} | {np.mean([r['precision_new'] for r in sel]):.3f} "
              f"| {np.mean([r['wall'] for r in sel]):.1f} | {np.mean([r['cpu'] for r in sel]):.1f} |")
    det_ms = 1e3 * np.mean([t[0] for t in timing])
    gc_ms = 1e3 * np.nanmean([t[1] for t in timing])
    sm = [r["wall"] for r in rows if r["mode"] == "semantic+motion"]
    print(f"\nPeers in the same run (wall time): detector alone {det_ms:.1f} ms/frame; full-resolution GrabCut "
          f"(5 iterations, true box) {gc_ms:.0f} ms per person"
          + (f"; semantic+motion masking {np.mean(sm):.1f} ms/frame = {np.mean(sm) / det_ms:.2f}x the detector, "
             f"{np.mean(sm) / gc_ms:.3f}x one full-res GrabCut" if sm else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
