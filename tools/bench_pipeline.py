#!/usr/bin/env python
"""End-to-end speed and accuracy (issue 8): the whole pipeline with detection on every frame.

For each seed: `synth people` (2 walking people) into a copy of freiburg1_rpy (generated once under
--work), then, in the same process and one after the other on the same frames:
  1. dynslam (dynslam.pipeline.Pipeline) with the YOLO-FastestV2 detector on every frame and
     semantic+motion masking (configs/semantic.yaml, the model path made absolute);
  2. the peer: Open3D's tensor RGB-D odometry + VoxelBlockGrid TSDF fusion of every frame
     (tools/baseline_open3d.py, frame to frame, point-to-plane, unmasked; and with the true masks as
     a reference).
  3. (unless --no-process) `python -m dynslam run` on the same frames in a process of its own, as a
     user runs it: the whole process's wall time (interpreter, imports, models, the frames, the
     finish, the exit) gives the process-level "end to end" frames/s, split into its phases by the
     run's timings.json "process" (dynslam.pipeline.process_phases) and the process's CPU (rusage).
It prints markdown tables: frames/s (wall), CPU ms per frame (the whole process, and dynslam's main
thread vs its reader/detector thread), ATE, the ratios to Open3D, the load average during each
run (the machine is shared: wall-clock figures are pessimistic), and dynslam's per-stage
breakdown from timings.json with each stage's share of the per-frame time.

"CPU-bound frames/s" = 1000 / max(main-thread CPU ms, other-threads CPU ms) per frame: what the
two-thread pipeline would reach on two otherwise idle cores if the threads overlap perfectly (an
estimate, not a measurement).

Examples (the BENCHMARKS.md figures):
    OMP_NUM_THREADS=1 python tools/bench_pipeline.py --seeds 1 2 --work /tmp/bench_pipeline
    OMP_NUM_THREADS=1 python tools/bench_pipeline.py --seeds 1 --max-frames 40     # quick check
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def shared_data_root() -> str:
    """DYNSLAM_SHARED_DATA, else ../shared/data beside the checkout (as the tests' `shared` fixture)."""
    return os.environ.get("DYNSLAM_SHARED_DATA", os.path.join(os.path.dirname(REPO), "shared", "data"))


def semantic_overrides(root: str) -> list[str]:
    """configs/semantic.yaml's model path is relative to the working directory; make it absolute."""
    model = os.path.join(root, "models", "yolo_fastestv2_onnx", "yolo-fastestv2_352.onnx")
    return [f"detection.model={model}"]


# Which thread runs each stage (dynslam.pipeline, run.async_keyframes on, the default).
READER_STAGES = ("read", "detect+semantic_mask", "prepare_ahead")
KEYFRAME_STAGES = ("backend", "loops", "mapping", "relocalise", "local_constraints")
# Main thread: inside frame_total, then the loop's own steps outside it.
MAIN_FRAME_STAGES = ("odometry", "motion_check", "odometry_refine", "mask_combine", "commit", "keyframe_wait")
MAIN_LOOP_STAGES = ("frame_total", "read_wait", "checkpoint")
FINISH_STAGES = ("loops_finish", "backend_finish", "mapping_finalize", "smoothing", "report")
# The phases of a `dynslam run` process (timings.json "process", in order), and what each holds.
PROCESS_PHASES = (("before_run_sequence", "interpreter, imports, command line, config"),
                  ("validate", "sequence opened and checked (first frame decoded)"),
                  ("build_stages", "stages built: models, Open3D, gtsam"),
                  ("run", "run folder prepared"),
                  ("first_frame", "threads started, first frame read, detected, tracked"),
                  ("loop", "the other frames"),
                  ("finish", "loops, back end, map, smoother, outputs, report"))


def stage_shares(stages: dict, frames: int) -> list[tuple[str, float, float, int, float, float]]:
    """(stage, mean ms, ms per frame, count, share of frame_total, CPU ms per frame) by ms per frame.

    ms per frame = mean * count / frames (a stage run per keyframe costs its mean times the
    keyframe rate). 'read', 'detect+semantic_mask' and 'prepare_ahead' run in the reader thread,
    beside the loop; frame_total is the main thread's per-frame work; the share is relative to it (with
    run.async_keyframes, backend/loops/mapping run in a keyframe thread too, beside the loop).
    CPU ms per frame: the same with the CPU time of the thread that ran the stage (nan if the
    stage has none).
    """
    total = stages.get("frame_total", {}).get("mean_ms", float("nan"))
    rows = []
    for name, st in stages.items():
        per_frame = st["mean_ms"] * st["count"] / max(frames, 1)
        cpu = st.get("cpu_mean_ms", float("nan")) * st["count"] / max(frames, 1)
        rows.append((name, st["mean_ms"], per_frame, st["count"], per_frame / total if total else float("nan"), cpu))
    return sorted(rows, key=lambda r: -r[2])


def thread_cpu(stages: dict, frames: int) -> dict:
    """CPU ms per frame of each pipeline thread, from the stages' own CPU times.

    main = frame_total (the per-frame loop, keyframe_wait included: waiting costs no CPU);
    reader = read + detection + the frame-only odometry preparation (run.prepare_ahead);
    keyframes = back end, loops, map (per keyframe, amortised);
    end = the once-per-run finish (final back-end settle, map extraction, report), amortised.
    """
    def cpu(names):
        return sum(stages[n].get("cpu_mean_ms", 0.0) * stages[n]["count"] for n in names if n in stages) / max(frames, 1)

    main = cpu(("frame_total",))
    if "checkpoint" in stages:
        main += cpu(("checkpoint",))
    return {"main": main, "reader": cpu(READER_STAGES), "keyframes": cpu(KEYFRAME_STAGES),
            "end": cpu(FINISH_STAGES)}


def thread_table(stages: dict, threads: dict, frames: int, process_cpu_ms: float | None = None) -> list[dict]:
    """Per pipeline thread, ms per frame over the loop: measured CPU (the thread's own clock,
    timings.json "threads"), the CPU of the stages timed inside it, the rest (measured - stages:
    Python glue, queue hand-offs, timer bookkeeping), the time it waited for a core (run queue), and
    the time it was blocked or idle (wall - CPU - run queue: waiting on the other threads, the GIL,
    I/O). The main thread's stages are the ones inside frame_total plus those around it (read_wait,
    checkpoint); frame_total's own rest is its glue. A last row, "other", is the process CPU not in
    the three threads (library threads, the benchmark's sampler), when ``process_cpu_ms`` is given.
    """
    def cpu(names):
        return {n: stages[n].get("cpu_mean_ms", 0.0) * stages[n]["count"] / max(frames, 1)
                for n in names if n in stages}

    per_thread = {"main": cpu(MAIN_FRAME_STAGES + ("read_wait", "checkpoint")),
                  "reader": cpu(READER_STAGES), "keyframes": cpu(KEYFRAME_STAGES)}
    rows = []
    for name, parts in per_thread.items():
        t = threads.get(name)
        measured = t["cpu_s"] * 1000.0 / max(frames, 1) if t else float("nan")
        in_stages = sum(parts.values())
        row = {"thread": name, "cpu": measured, "stages": in_stages, "rest": measured - in_stages, "parts": parts,
               "runqueue": (t["runqueue_s"] * 1000.0 / max(frames, 1)) if t else float("nan"),
               "blocked": (t["blocked_s"] * 1000.0 / max(frames, 1)) if t else float("nan"),
               "wall": (t["wall_s"] * 1000.0 / max(frames, 1)) if t else float("nan")}
        if name == "main" and "frame_total" in stages:
            ft = cpu(("frame_total",))["frame_total"]
            row["frame_total"] = ft
            row["frame_glue"] = ft - sum(parts.get(n, 0.0) for n in MAIN_FRAME_STAGES)
            row["loop_glue"] = measured - ft - parts.get("read_wait", 0.0) - parts.get("checkpoint", 0.0)
        rows.append(row)
    if process_cpu_ms is not None:
        # The checkpoint writer thread (pipeline._CheckpointWriter) is one of the "other" threads.
        known = sum(r["cpu"] for r in rows if np.isfinite(r["cpu"]))
        parts = cpu(("checkpoint_write",))
        rows.append({"thread": "other", "cpu": process_cpu_ms - known, "stages": sum(parts.values()),
                     "rest": process_cpu_ms - known - sum(parts.values()), "parts": parts,
                     "runqueue": float("nan"), "blocked": float("nan"), "wall": float("nan")})
    return rows


def thread_markdown(rows: list[dict]) -> list[str]:
    """The thread_table as markdown (ms per frame)."""
    out = ["| thread | CPU (measured) | in stages | stages (CPU) | rest (not in a stage) | waiting for a core | "
           "blocked / idle | wall |", "|---|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        parts = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r["parts"].items(), key=lambda kv: -kv[1]))
        if "frame_glue" in r:
            parts += f"; frame_total {r['frame_total']:.1f} of which glue {r['frame_glue']:.1f}; loop glue {r['loop_glue']:.1f}"
        out.append(f"| {r['thread']} | {r['cpu']:.1f} | {r['stages']:.1f} | {parts or '-'} | {r['rest']:.1f} | "
                   f"{r['runqueue']:.1f} | {r['blocked']:.1f} | {r['wall']:.1f} |")
    return out


def run_dynslam(seq: str, out_dir: str, cfg, max_frames: int | None) -> dict:
    """The pipeline, measured (bench_long.run_measured: wall and CPU per frame, RSS, load)."""
    from bench_long import run_measured

    from dynslam.io.run_folder import prepare_run_folder

    prepare_run_folder(out_dir, overwrite=True)
    return run_measured(seq, out_dir, cfg, max_frames=max_frames, sample_s=0.5)


def run_process(seq: str, out_dir: str, config: str | None, overrides: list[str], max_frames: int | None) -> dict:
    """`python -m dynslam run SEQ --out OUT ...` in a process of its own, as a user runs it: wall time
    from the start to the exit, the process's CPU (user + system, all threads), its peak RSS, and
    the run's timings.json (its "process" phases and stages)."""
    import json
    import subprocess

    cmd = [sys.executable, "-m", "dynslam", "run", seq, "--out", out_dir, "--overwrite", "--quiet"]
    if config:
        cmd += ["--config", config]
    for o in overrides:
        cmd += ["--set", o]
    if max_frames is not None:
        cmd += ["--max-frames", str(max_frames)]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {err.strip()[-500:]}")
    with open(os.path.join(out_dir, "timings.json"), encoding="utf-8") as fh:
        timings = json.load(fh)
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "max_rss_bytes": usage.ru_maxrss * 1024,
            "frames": timings["frames"], "process": timings.get("process", {}), "stages": timings["stages"],
            "load": (load0, os.getloadavg()[0]), "command": cmd}


def process_markdown(seed: int, r: dict, steady: float) -> list[str]:
    """The process run of one seed: end-to-end frames/s and where its wall time went."""
    n, ph = r["frames"], r["process"]
    total = ph.get("total", {}).get("wall_s", float("nan"))
    out = ["", f"dynslam as a process, seed {seed} (`python -m dynslam run`, {n} frames, load {r['load'][0]:.1f}-"
               f"{r['load'][1]:.1f}): **end to end {n / r['wall_s']:.2f} frames/s** ({r['wall_s']:.2f} s wall, "
               f"{r['cpu_s']:.2f} s CPU, peak RSS {r['max_rss_bytes'] / 1e9:.2f} GB); the in-process run's steady "
               f"state {steady:.2f} frames/s:", "",
           "| phase | what | wall s | CPU s (process) |", "|---|---|---:|---:|"]
    for name, what in PROCESS_PHASES:
        p = ph.get(name)
        if p is not None:
            out.append(f"| {name} | {what} | {p['wall_s']:.3f} | {p['cpu_s']:.3f} |")
    # rusage of the process includes its reaped children: the report's plot child (dynslam.report.start_plots).
    out.append(f"| exit | after the run (wall - phases); CPU: the rest, with the forked plot child's | {r['wall_s'] - total:.3f} | "
               f"{r['cpu_s'] - ph.get('total', {}).get('cpu_s', float('nan')):.3f} |")
    st = r["stages"]
    parts = ", ".join(f"{k} {st[k]['mean_ms'] * st[k]['count'] / 1000.0:.3f}" for k in FINISH_STAGES if k in st)
    out += ["", f"Finish stages (wall s): {parts}."]
    return out


def run_peer(seq: str, max_frames: int | None, masks: str, method: str = "point2plane") -> dict:
    from baseline_open3d import run_open3d_baseline

    from dynslam.evaluation import ate
    from dynslam.io.tum import TumSequence

    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = run_open3d_baseline(seq, max_frames, mode="f2f", method=method, masks=masks)
    r["wall_s"] = time.perf_counter() - t0
    r["load"] = (load0, os.getloadavg()[0])
    r["ate"] = ate(TumSequence(seq).groundtruth, r["trajectory"], align="se3").rmse
    return r


def make_people(src: str, out: str, seed: int, people: int, cutouts: list[str]) -> str:
    from dynslam.synth.people import insert_people

    if not os.path.isfile(os.path.join(out, "people.json")):
        print(f"synth people seed {seed} -> {out}", file=sys.stderr, flush=True)
        insert_people(src, out, people=people, seed=seed, cutouts=cutouts, overwrite=True)
    return out


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--source", default=None, help="TUM sequence the people walk through (default: shared fr1_rpy)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="synth people seeds (default 1 2)")
    p.add_argument("--people", type=int, default=2, help="people per sequence (default 2)")
    p.add_argument("--work", default="/tmp/bench_pipeline", help="folder for sequences and runs")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each sequence")
    p.add_argument("--config", default=os.path.join(REPO, "configs", "semantic.yaml"),
                   help="dynslam config (default configs/semantic.yaml; its model path is made absolute)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra config override")
    p.add_argument("--no-peer", action="store_true", help="skip the Open3D runs")
    p.add_argument("--no-process", action="store_true",
                   help="skip the `python -m dynslam run` process run (the process-level end-to-end figure)")
    p.add_argument("--peer-method", choices=("point2plane", "hybrid", "intensity"), default="point2plane",
                   help="Open3D odometry method of the peer (default point2plane, its best on fr1_rpy)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    from dynslam.config import load_config
    from dynslam.errors import DynSlamError

    root = shared_data_root()
    src = args.source or os.path.join(root, "rgbd_dataset_freiburg1_rpy")
    cutouts = sorted(os.path.join(root, "people", f) for f in os.listdir(os.path.join(root, "people"))
                     if f.endswith(".png"))
    rows, stage_tables = [], []
    try:
        # The target is real time WITH the detector on every frame: masking.detect_every=1 (its
        # default runs it on every 2nd frame), unless --set says otherwise.
        overrides = semantic_overrides(root) + ["masking.mode=semantic+motion", "masking.detect_every=1"] + args.set
        cfg = load_config(args.config if os.path.isfile(args.config) else None, overrides)
        for seed in args.seeds:
            seq = make_people(src, os.path.join(args.work, f"people{args.people}_s{seed}"), seed, args.people,
                              cutouts)
            d = run_dynslam(seq, os.path.join(args.work, f"run_s{seed}"), cfg, args.max_frames)
            if not args.no_process:
                d["process_run"] = run_process(seq, os.path.join(args.work, f"process_s{seed}"),
                                               args.config if os.path.isfile(args.config) else None, overrides,
                                               args.max_frames)
            peers = {} if args.no_peer else {m: run_peer(seq, args.max_frames, m, args.peer_method)
                                             for m in ("none", "truth")}
            rows.append((seed, d, peers))
            stage_tables.append((seed, d))
    except DynSlamError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"dynslam config: {args.config} + {' '.join(overrides)} (detector on every frame: "
          f"masking.detect_every={cfg.masking.detect_every}, masking.mode={cfg.masking.mode})\n")
    print(markdown_tables(rows, stage_tables, args.peer_method))
    return 0


def steady_fps(d: dict, skip: int = 20) -> float:
    """Frames/s of the per-frame loop alone: frame completions ``skip`` .. last (no start-up, no
    warm-up of the first frames, no finish). "frames/s (wall)" is the run (loop + finish, the
    stages built before); "end to end" adds the start-up (models, Open3D import) as a user sees."""
    ends = np.cumsum(d["frame_ms"])
    if ends.size <= skip + 1:
        return float("nan")
    return 1000.0 * (ends.size - 1 - skip) / (ends[-1] - ends[skip])


def markdown_tables(rows, stage_tables, peer_method: str = "point2plane") -> str:
    out = ["| seed | system | frames | frames/s (wall) | steady / end-to-end frames/s (in process; as a process) | CPU ms/frame | "
           "main / other threads CPU ms | CPU-bound frames/s (est.) | ATE rmse (m) | load avg (1 min) |",
           "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ratios = []
    for seed, d, peers in rows:
        s = d["summary"]
        n = s["frames"]
        main_cpu = float(np.mean(d["frame_cpu_ms"][1:])) if d["frame_cpu_ms"].size > 1 else float("nan")
        other = d["cpu_ms_per_frame"] - main_cpu
        fps = n / d["wall_s"]
        load = d["samples"][:, 3]
        steady, e2e = steady_fps(d), n / (d["wall_s"] + d.get("startup_s", 0.0))
        pr = d.get("process_run")
        e2e_process = f"; **{pr['frames'] / pr['wall_s']:.2f}**" if pr else ""
        out.append(f"| {seed} | dynslam (semantic+motion, detector every frame) | {n} | {fps:.2f} | "
                   f"{steady:.2f} / {e2e:.2f}{e2e_process} | {d['cpu_ms_per_frame']:.0f} | {main_cpu:.0f} / {other:.0f} | {1000.0 / max(main_cpu, other):.1f} | "
                   f"{s.get('ate_rmse', float('nan')):.4f} | {load.mean():.1f} |")
        for masks, p in peers.items():
            pf = p["frames"] / p["wall_s"]
            label = (f"Open3D f2f {peer_method} odometry + TSDF, "
                     + ("unmasked" if masks == "none" else "true masks (reference)"))
            pcpu = float(p["ms"]["cpu"].mean())
            out.append(f"| {seed} | {label} | {p['frames']} | {pf:.2f} | - | {pcpu:.0f} | - | {1000.0 / pcpu:.1f} | "
                       f"{p['ate']:.4f} | {np.mean(p['load']):.1f} |")
            if masks == "none":
                ratios.append((seed, fps / pf, d["cpu_ms_per_frame"] / pcpu, s.get("ate_rmse", np.nan) / p["ate"]))
    if ratios:
        out += ["", "| seed | frames/s dynslam / Open3D (wall) | CPU per frame dynslam / Open3D | "
                    "ATE dynslam / Open3D unmasked |", "|---:|---:|---:|---:|"]
        out += [f"| {a} | {b:.2f} | {c:.2f} | {e:.2f} |" for a, b, c, e in ratios]
    for seed, d in stage_tables:
        n = d["summary"]["frames"]
        if "process_run" in d:
            out += process_markdown(seed, d["process_run"], steady_fps(d))
        out += ["", f"dynslam stages, seed {seed} ({n} frames, {d['summary']['keyframes']} keyframes, "
                    f"{d['summary']['loops']} loops; read, detect+semantic_mask and prepare_ahead run in the reader "
                    "thread, and "
                    "with run.async_keyframes backend, loops and mapping in the keyframe thread):", "",
                "| stage | mean ms (wall) | ms per frame (wall) | CPU ms per frame | count | "
                "share of main-thread frame_total (wall) |",
                "|---|---:|---:|---:|---:|---:|"]
        for name, mean, per_frame, count, share, cpu in stage_shares(d["stages"], n):
            out.append(f"| {name} | {mean:.1f} | {per_frame:.1f} | {cpu:.1f} | {count} | {share:.0%} |")
        t = thread_cpu(d["stages"], n)
        threads = d.get("threads") or {}
        if threads:  # the threads' own clocks (the pipeline's timings.json "threads")
            proc = threads.get("process")
            rows_t = thread_table(d["stages"], threads, n, proc["cpu_s"] * 1000.0 / max(n, 1) if proc else None)
            for r in rows_t:
                if r["thread"] in t and np.isfinite(r["cpu"]):
                    t[r["thread"]] = r["cpu"]
            out += ["", f"dynslam threads, seed {seed}, ms per frame over the loop (CPU from each thread's own clock; "
                        "waiting for a core = run queue, /proc schedstat; blocked / idle = wall - CPU - run queue):", ""]
            out += thread_markdown(rows_t)
        busiest = max(("main", "reader", "keyframes"), key=lambda k: t[k])
        total = t["main"] + t["reader"] + t["keyframes"]
        out += ["", f"CPU ms per frame by thread, seed {seed}: main {t['main']:.1f}, reader {t['reader']:.1f}, "
                    f"keyframes {t['keyframes']:.1f} (sum {total:.1f}; once-per-run finish {t['end']:.1f} amortised). "
                    f"On two idle cores: <= {1000.0 / max(t[busiest], 1e-9):.1f} frames/s by the busiest thread "
                    f"({busiest}), <= {2000.0 / max(total, 1e-9):.1f} by the sum."]
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
