#!/usr/bin/env python
"""Cost of dynslam's input checks, against plain reading measured in the same run.

Measures (and prints as a markdown table):
1. reading a frame through TumSequence.frame (every check: existence, decode, type, size,
   empty depth) vs plain cv2.imread of the same two files converted to the same output (RGB,
   float metres) without checks, on a real TUM sequence;
2. validate_sequence in its three modes on that sequence;
3. opening and validating (no decoding) a long sequence of N listed frames (hard links to one
   image pair), and the rgb-depth association against a transcription of TUM's associate.py
   (O(n m)) on the first M frames, checking both give the same pairs;
4. the peak Python-heap memory while iterating every frame of the sequence (frames are read
   lazily: the peak should be about one frame, not the sequence).

The machine is shared with other engineers, so absolute timings are pessimistic; the ratios to
the peer measured in the same run are the figures to compare.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import tracemalloc

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_SEQ = os.path.join(os.environ.get("DYNSLAM_SHARED_DATA", os.path.join(REPO, "..", "shared", "data")),
                           "rgbd_dataset_freiburg1_rpy")


def best_of(fn, repeat: int) -> float:
    """Smallest wall time of ``repeat`` calls (s): the least disturbed by other processes."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def best_of_interleaved(fn_a, fn_b, repeat: int) -> tuple[float, float]:
    """Best times of two functions run alternately, so that both see the same machine load."""
    a, b = [], []
    for _ in range(repeat):
        for fn, out in ((fn_a, a), (fn_b, b)):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return min(a), min(b)


def tum_associate_reference(first, second, max_difference):
    """TUM associate.py's rule over all pairs (the peer for the association timing)."""
    first_keys, second_keys = set(first), set(second)
    potential = sorted((abs(a - b), a, b) for a in first for b in second if abs(a - b) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def make_long_sequence(folder: str, src, n: int) -> None:
    """N listed frames at 30 Hz whose images are hard links to one real image pair."""
    from dynslam.io.tum import write_camera_yaml, write_file_list

    os.makedirs(os.path.join(folder, "rgb"))
    os.makedirs(os.path.join(folder, "depth"))
    t = 1000.0 + np.arange(n) / 30.0
    rgb = [(x, f"rgb/{k:06d}.png") for k, x in enumerate(t)]
    # Depth stamped 0-14 ms after colour, jittered, so the association has work to do.
    jitter = np.random.default_rng(0).uniform(0.0, 0.014, n)
    depth = [(x + j, f"depth/{k:06d}.png") for k, (x, j) in enumerate(zip(t, jitter))]
    for (_, r), (_, d) in zip(rgb, depth):
        os.link(src.rgb_path, os.path.join(folder, r))
        os.link(src.depth_path, os.path.join(folder, d))
    write_file_list(os.path.join(folder, "rgb.txt"), rgb, "colour")
    write_file_list(os.path.join(folder, "depth.txt"), depth, "depth")
    write_camera_yaml(os.path.join(folder, "camera.yaml"), src_intrinsics)


def main(argv=None) -> int:
    global src_intrinsics
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", default=DEFAULT_SEQ, help="a TUM sequence folder (default: shared fr1_rpy)")
    parser.add_argument("--frames", type=int, default=20000, help="length of the long listed sequence")
    parser.add_argument("--assoc-frames", type=int, default=1500,
                        help="frames for the association comparison with TUM's O(n m) rule")
    parser.add_argument("--read-frames", type=int, default=60, help="frames read for the per-frame timing")
    parser.add_argument("--repeat", type=int, default=3, help="repetitions; the best time is reported")
    args = parser.parse_args(argv)

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    from dynslam.io.tum import TumSequence, associate, validate_sequence

    seq = TumSequence(args.sequence)
    src_intrinsics = seq.intrinsics
    rows = []

    # 1. Checked frame reading vs plain cv2.imread.
    k = min(args.read_frames, len(seq))

    def checked():
        for i in range(k):
            seq.frame(i)

    def plain():
        # The same output (RGB uint8, float32 metres) without any check.
        for r in seq.records[:k]:
            cv2.cvtColor(cv2.imread(os.path.join(seq.folder, r.rgb_file), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            cv2.imread(os.path.join(seq.folder, r.depth_file), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0

    t_checked, t_plain = (t / k for t in best_of_interleaved(checked, plain, 2 * args.repeat))
    rows.append(("frame read, all checks (TumSequence.frame)", f"{t_checked * 1e3:.2f} ms/frame",
                 "cv2.imread x2 + BGR->RGB + metres", f"{t_plain * 1e3:.2f} ms/frame", f"{t_checked / t_plain:.2f}"))

    # 2. validate_sequence modes.
    for mode in (False, "first", "all"):
        t = best_of(lambda: validate_sequence(TumSequence(args.sequence), check_images=mode),
                    1 if mode == "all" else args.repeat)
        peer = t_plain * len(seq)
        rows.append((f"validate_sequence({mode!r}), {len(seq)} frames + ground truth", f"{t * 1e3:.0f} ms",
                     f"plain decode of all {len(seq)} frames", f"{peer * 1e3:.0f} ms", f"{t / peer:.3f}"))

    # 3. A long listed sequence.
    tmp = tempfile.mkdtemp(prefix="dynslam_bench_robust_")
    try:
        long_dir = os.path.join(tmp, "long")
        first = seq.frame(0)
        make_long_sequence(long_dir, first, args.frames)
        t_open = best_of(lambda: TumSequence(long_dir), args.repeat)
        t_val = best_of(lambda: validate_sequence(TumSequence(long_dir), check_images=False), args.repeat)
        rows.append((f"open a {args.frames}-frame sequence (parse + associate)", f"{t_open * 1e3:.0f} ms",
                     "decode its first frame", f"{t_plain * 1e3:.1f} ms", f"{t_open / t_plain:.1f}"))
        rows.append((f"validate_sequence(False), {args.frames} frames (stat every file)", f"{t_val * 1e3:.0f} ms",
                     f"plain decode of all {args.frames} frames (estimated)", f"{t_plain * args.frames:.0f} s",
                     f"{t_val / (t_plain * args.frames):.4f}"))
        opened = TumSequence(long_dir)
        m = min(args.assoc_frames, args.frames)
        a = np.array([r.timestamp for r in opened.records[:m]])
        b = np.array([r.depth_timestamp for r in opened.records[:m]])
        t_ours = best_of(lambda: associate(a, b, 0.02), args.repeat)
        t0 = time.perf_counter()
        ref = tum_associate_reference(list(a), list(b), 0.02)
        t_ref = time.perf_counter() - t0
        ours = [(a[i], b[j]) for i, j in associate(a, b, 0.02)]
        same = "same pairs" if ours == ref else "DIFFERENT PAIRS"
        rows.append((f"associate {m} x {m} timestamps ({same})", f"{t_ours * 1e3:.1f} ms",
                     "TUM associate.py rule, all pairs", f"{t_ref * 1e3:.0f} ms", f"{t_ours / t_ref:.4f}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    # 4. Memory while iterating every frame.
    one = first.rgb.nbytes + first.depth.nbytes
    tracemalloc.start()
    for frame in TumSequence(args.sequence):
        del frame
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rows.append((f"peak heap iterating all {len(seq)} frames", f"{peak / 2**20:.1f} MiB",
                 "one decoded frame (rgb + depth)", f"{one / 2**20:.1f} MiB", f"{peak / one:.2f}"))

    print(f"dynslam input checks, {os.path.basename(os.path.normpath(args.sequence))}; "
          f"python {sys.version.split()[0]}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}\n")
    print("| measurement | dynslam | peer | peer value | ratio |")
    print("|---|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    return 0


src_intrinsics = None

if __name__ == "__main__":
    sys.exit(main())
