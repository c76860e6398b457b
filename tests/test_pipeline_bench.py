"""The pipeline benchmark's bookkeeping (tools/bench_pipeline.py): CPU per thread from stage timings."""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

TOOLS = pathlib.Path(__file__).resolve().parents[1] / "tools"


def _bench_pipeline():
    if "bench_pipeline" not in sys.modules:
        spec = importlib.util.spec_from_file_location("bench_pipeline", TOOLS / "bench_pipeline.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["bench_pipeline"] = module
        spec.loader.exec_module(module)
    return sys.modules["bench_pipeline"]


def test_thread_cpu_sums_each_threads_stages_per_frame():
    bp = _bench_pipeline()
    st = lambda mean, cpu, count: {"mean_ms": mean, "cpu_mean_ms": cpu, "count": count}  # noqa: E731
    stages = {"frame_total": st(60.0, 30.0, 100), "odometry": st(40.0, 20.0, 100),  # odometry is inside frame_total
              "read": st(20.0, 12.0, 100), "detect+semantic_mask": st(15.0, 9.0, 100),
              "loops": st(200.0, 50.0, 20), "mapping": st(30.0, 10.0, 20), "backend": st(2.0, 1.0, 40),
              "checkpoint": st(100.0, 40.0, 1), "mapping_finalize": st(900.0, 500.0, 1)}
    t = bp.thread_cpu(stages, 100)
    assert t["main"] == pytest.approx(30.0 + 0.4)
    assert t["reader"] == pytest.approx(21.0)
    assert t["keyframes"] == pytest.approx(10.0 + 2.0 + 0.4)
    assert t["end"] == pytest.approx(5.0)
    rows = {r[0]: r for r in bp.stage_shares(stages, 100)}
    assert rows["loops"][5] == pytest.approx(10.0) and rows["loops"][2] == pytest.approx(40.0)


def test_thread_table_splits_each_threads_measured_cpu_into_its_stages_and_the_rest():
    bp = _bench_pipeline()
    st = lambda mean, cpu, count: {"mean_ms": mean, "cpu_mean_ms": cpu, "count": count}  # noqa: E731
    stages = {"frame_total": st(60.0, 30.0, 100), "odometry": st(40.0, 20.0, 100), "commit": st(3.0, 2.0, 100),
              "read_wait": st(5.0, 0.1, 100), "checkpoint": st(100.0, 40.0, 1),
              "read": st(20.0, 12.0, 100), "detect+semantic_mask": st(15.0, 9.0, 100),
              "loops": st(200.0, 50.0, 20), "backend": st(2.0, 1.0, 40)}
    th = lambda wall, cpu, queue: {"wall_s": wall, "cpu_s": cpu, "runqueue_s": queue,  # noqa: E731
                                   "blocked_s": wall - cpu - queue}
    threads = {"main": th(8.0, 3.1, 1.0), "reader": th(8.0, 2.2, 0.5), "keyframes": th(7.9, 1.05, 0.2)}
    rows = {r["thread"]: r for r in bp.thread_table(stages, threads, 100, process_cpu_ms=70.0)}
    main = rows["main"]
    assert main["cpu"] == pytest.approx(31.0) and main["stages"] == pytest.approx(20.0 + 2.0 + 0.1 + 0.4)
    assert main["rest"] == pytest.approx(31.0 - 22.5)
    assert main["frame_glue"] == pytest.approx(30.0 - 22.0)  # frame_total minus the stages inside it
    assert main["loop_glue"] == pytest.approx(31.0 - 30.0 - 0.1 - 0.4)
    assert main["runqueue"] == pytest.approx(10.0) and main["blocked"] == pytest.approx(80.0 - 31.0 - 10.0)
    assert rows["reader"]["rest"] == pytest.approx(22.0 - 21.0)
    assert rows["keyframes"]["stages"] == pytest.approx(10.0 + 0.4) and rows["keyframes"]["cpu"] == pytest.approx(10.5)
    assert rows["other"]["cpu"] == pytest.approx(70.0 - 31.0 - 22.0 - 10.5)
    assert len(bp.thread_markdown(list(rows.values()))) == 2 + 4


def test_steady_fps_leaves_out_the_first_frames_and_the_finish():
    """Steady-state frames/s counts only the per-frame loop after the warm-up frames: a slow
    first frame (models, numba) changes nothing; the finish is not in frame_ms at all."""
    bp = _bench_pipeline()
    frame_ms = np.full(101, 40.0)
    frame_ms[0] = 3000.0
    assert bp.steady_fps({"frame_ms": frame_ms}, skip=20) == pytest.approx(25.0)
    frame_ms[30:] = 50.0  # 10 frames at 40 ms, 71 at 50 ms after the skip
    assert bp.steady_fps({"frame_ms": frame_ms}, skip=20) == pytest.approx(1000.0 * 80 / (9 * 40 + 71 * 50))
    assert np.isnan(bp.steady_fps({"frame_ms": np.full(10, 40.0)}, skip=20))


def test_process_phases_and_their_table():
    """timings.json "process": each phase is the difference of consecutive process clocks; the
    first one's age is the phase before it; the benchmark's table adds the exit (wall - phases)."""
    from dynslam.pipeline import process_phases

    clock = lambda wall, cpu, age=float("nan"): {"wall": wall, "cpu": cpu, "age": age}  # noqa: E731
    marks = {"run_sequence": clock(100.0, 0.4, age=0.5), "validate": clock(100.3, 0.6), "build_stages": clock(101.0, 1.2),
             "run": clock(101.1, 1.25), "first_frame": clock(101.3, 1.4), "loop": clock(108.3, 13.4),
             "finish": clock(109.3, 14.4)}
    ph = process_phases(marks)
    assert ph["before_run_sequence"] == {"wall_s": 0.5, "cpu_s": 0.4}
    assert ph["validate"]["wall_s"] == pytest.approx(0.3) and ph["build_stages"]["cpu_s"] == pytest.approx(0.6)
    assert ph["loop"]["wall_s"] == pytest.approx(7.0) and ph["finish"]["cpu_s"] == pytest.approx(1.0)
    assert ph["total"]["wall_s"] == pytest.approx(9.8) and ph["total"]["cpu_s"] == pytest.approx(14.4)
    bp = _bench_pipeline()
    run = {"frames": 240, "wall_s": 10.3, "cpu_s": 14.9, "max_rss_bytes": 9e8, "process": ph, "load": (1.0, 1.2),
           "stages": {"mapping_finalize": {"mean_ms": 900.0, "count": 1}, "report": {"mean_ms": 300.0, "count": 1}}}
    text = "\n".join(bp.process_markdown(1, run, steady=33.0))
    assert "**end to end 23.30 frames/s**" in text and "| loop | the other frames | 7.000 | 12.000 |" in text
    assert "| exit |" in text and "| 0.500 | 0.500 |" in text  # 10.3 - 9.8 s wall, 14.9 - 14.4 s CPU
    assert "mapping_finalize 0.900, report 0.300" in text
