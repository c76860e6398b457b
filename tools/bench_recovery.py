#!/usr/bin/env python
"""Tracking-loss recovery (issue 9): the pipeline on a sequence with a stretch of blank frames.

For each source sequence: `synth damage` (dynslam.synth.damage_sequence) blanks --length frames
(black colour, zero depth) starting in the middle; then the pipeline runs on the undamaged and on
the damaged copy with the same config, in the same process. Reported per sequence:
  - the damaged run completes, frames.csv has a row for every input frame and trajectory.txt a
    pose for every processed frame (checked, not assumed);
  - how many frames are flagged lost inside and outside the blank stretch, and the first frame
    after it that is tracked again (status ok/keyframe);
  - ATE (SE(3)-aligned over the whole run) of both runs and the ratio damaged / undamaged
    (target <= 1.5), plus the RMSE over the frames after the blank stretch only (same alignment),
    which shows whether the pose after recovery was re-localised or just carried on from the
    last pose before the loss;
  - loops accepted from a keyframe after the blank stretch (re-localisation by loop closure).

Examples (the BENCHMARKS.md figures):
    OMP_NUM_THREADS=1 python tools/bench_recovery.py --room-frames 300 --people-seeds 1 --work /tmp/bench_recovery
    OMP_NUM_THREADS=1 python tools/bench_recovery.py --sequence SEQ --length 30    # any sequence with ground truth
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

import numpy as np


def read_frames_csv(path: str) -> list[dict]:
    """Rows of a run's frames.csv (index, timestamp, keyframe_id, status) as dicts of typed values."""
    from dynslam.errors import InputError

    if not os.path.isfile(path):
        raise InputError(path, "not found (expected the frames.csv of a finished run)")
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [{"index": int(r["index"]), "timestamp": float(r["timestamp"]), "keyframe_id": int(r["keyframe_id"]),
                 "status": r["status"]} for r in rows]
    except (KeyError, ValueError, TypeError) as exc:
        raise InputError(path, f"malformed row ({exc}); expected index,timestamp,keyframe_id,status") from None


def recovery_stats(rows: list[dict], start: int, end: int) -> dict:
    """Loss and recovery figures of a run whose frames start..end-1 were blank.

    Returns dict: frames, lost_in_gap, skipped_in_gap, lost_outside, skipped (all), first_tracked_after (index of the
    first frame >= end with status ok/keyframe, None if none), recovery_delay (frames from end to
    it), every_frame_listed (indices are exactly 0..frames-1).
    """
    status = {r["index"]: r["status"] for r in rows}
    n = len(rows)
    lost_in = sum(1 for i, s in status.items() if start <= i < end and s == "lost")
    skipped_in = sum(1 for i, s in status.items() if start <= i < end and s == "skipped")
    lost_out = sum(1 for i, s in status.items() if not start <= i < end and s == "lost")
    first = next((i for i in range(end, n) if status.get(i) in ("ok", "keyframe")), None)
    return {"frames": n, "lost_in_gap": lost_in, "skipped_in_gap": skipped_in, "lost_outside": lost_out,
            "skipped": sum(1 for s in status.values() if s == "skipped"), "first_tracked_after": first,
            "recovery_delay": None if first is None else first - end,
            "every_frame_listed": sorted(status) == list(range(n))}


def ate_split(gt, est, t_split: float) -> tuple[float, float, int]:
    """(ATE rmse over all frames, rmse over the frames at or after ``t_split`` with the same
    whole-run SE(3) alignment, their number)."""
    from dynslam.evaluation import ate

    a = ate(gt, est, align="se3")
    after = a.errors[a.timestamps >= t_split - 1e-9]
    rmse_after = float(np.sqrt(np.mean(after ** 2))) if after.size else float("nan")
    return a.rmse, rmse_after, int(after.size)


def run_pair(seq: str, work: str, cfg, start: int | None, length: int) -> dict:
    """Damage ``seq`` (blank frames start..start+length-1, default: centred), run both, measure."""
    from dynslam.io.run_folder import prepare_run_folder
    from dynslam.io.tum import TumSequence, read_trajectory
    from dynslam.pipeline import run_sequence
    from dynslam.synth import damage_sequence

    src = TumSequence(seq)
    n = len(src)
    start = (n - length) // 2 if start is None else start
    name = os.path.basename(os.path.abspath(seq))
    damaged = os.path.join(work, f"{name}_blank{start}_{length}")
    if not os.path.isfile(os.path.join(damaged, "damage.json")):
        damage_sequence(seq, damaged, start=start, length=length, overwrite=True)
    end = min(start + length, n)
    out = {"sequence": seq, "frames": n, "start": start, "end": end}
    for label, path in (("undamaged", seq), ("damaged", damaged)):
        run_dir = os.path.join(work, f"run_{name}_{label}")
        prepare_run_folder(run_dir, overwrite=True)
        summary = run_sequence(path, run_dir, cfg)
        rows = read_frames_csv(os.path.join(run_dir, "frames.csv"))
        traj = read_trajectory(os.path.join(run_dir, "trajectory.txt"))
        t_split = src.records[end].timestamp if end < n else float("inf")
        rmse, rmse_after, n_after = ate_split(src.groundtruth, traj, t_split)
        with open(os.path.join(run_dir, "loops.json"), encoding="utf-8") as fh:
            loops = json.load(fh)["accepted"]
        out[label] = {"summary": summary, "stats": recovery_stats(rows, start, end), "poses": len(traj),
                      "ate": rmse, "ate_after": rmse_after, "after_frames": n_after,
                      "loops_after_gap": _loops_after(loops, t_split), "run_dir": run_dir}
    out["ratio"] = out["damaged"]["ate"] / out["undamaged"]["ate"]
    return out


def _loops_after(loops: list[dict], t_split: float) -> int:
    """Accepted loops (loops.json entries) whose newer keyframe is at or after time ``t_split``."""
    return sum(1 for lp in loops if float(lp.get("timestamp_j", -np.inf)) >= t_split - 1e-9)


def markdown(results: list[dict]) -> str:
    out = ["| sequence | frames | blank | run | completes: frames.csv rows / poses | every frame has a pose | "
           "lost / skipped in gap | lost outside | first tracked after gap (+frames) | loops after gap | "
           "ATE rmse (m) | ATE after gap (m) | ATE damaged / undamaged |",
           "|---|---:|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        for label in ("undamaged", "damaged"):
            d = r[label]
            st = d["stats"]
            ok = "yes" if st["every_frame_listed"] and st["frames"] == r["frames"] else "NO"
            first = "-" if label == "undamaged" else (
                "never" if st["first_tracked_after"] is None else f"{st['first_tracked_after']} (+{st['recovery_delay']})")
            ratio = f"{r['ratio']:.2f} ({'<= 1.5' if r['ratio'] <= 1.5 else '> 1.5'})" if label == "damaged" else ""
            out.append(f"| {os.path.basename(r['sequence'])} | {r['frames']} | {r['start']}..{r['end'] - 1} | {label} | "
                       f"{ok}, {st['frames']} / {d['poses']} | {'yes' if d['poses'] == r['frames'] else 'NO'} | "
                       f"{st['lost_in_gap']} / {st['skipped_in_gap']} | {st['lost_outside']} | {first} | "
                       f"{d['loops_after_gap']} | {d['ate']:.4f} | {d['ate_after']:.4f} | {ratio} |")
    return "\n".join(out)


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--sequence", action="append", default=[], help="a sequence with ground truth (repeatable)")
    p.add_argument("--room-frames", type=int, default=0, help="also render a synth room --loop of N frames (0 = no)")
    p.add_argument("--room-seed", type=int, default=3, help="synth room seed")
    p.add_argument("--people-seeds", type=int, nargs="*", default=[],
                   help="also use synth people (2 people) in fr1_rpy with these seeds")
    p.add_argument("--length", type=int, default=30, help="blank frames (default 30)")
    p.add_argument("--start", type=int, default=None, help="first blank frame (default: centred)")
    p.add_argument("--work", default="/tmp/bench_recovery", help="folder for sequences and runs")
    p.add_argument("--config", default=None, help="YAML config overrides (default: the defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    from bench_pipeline import make_people, shared_data_root

    from dynslam.config import load_config
    from dynslam.errors import DynSlamError
    from dynslam.synth import generate_room

    os.makedirs(args.work, exist_ok=True)
    try:
        cfg = load_config(args.config, args.set)
        seqs = list(args.sequence)
        if args.room_frames:
            room = os.path.join(args.work, f"room_loop{args.room_frames}_m2_s{args.room_seed}")
            if not os.path.isfile(os.path.join(room, "synth.json")):
                generate_room(room, frames=args.room_frames, loop=True, movers=2, seed=args.room_seed, overwrite=True)
            seqs.append(room)
        root = shared_data_root()
        cutouts = sorted(os.path.join(root, "people", f) for f in os.listdir(os.path.join(root, "people"))
                         if f.endswith(".png"))
        for seed in args.people_seeds:
            seqs.append(make_people(os.path.join(root, "rgbd_dataset_freiburg1_rpy"),
                                    os.path.join(args.work, f"people2_s{seed}"), seed, 2, cutouts))
        if not seqs:
            print("error: no sequence (give --sequence, --room-frames or --people-seeds)", file=sys.stderr)
            return 2
        results = [run_pair(s, args.work, cfg, args.start, args.length) for s in seqs]
    except DynSlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"config: {args.config or 'defaults'} {' '.join(args.set)}\n")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
