"""Tests of the end-to-end benchmark scripts' helpers (tools/bench_long.py, bench_pipeline.py,
bench_recovery.py, baseline_open3d.py) on tiny data: numbers against known values."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from dynslam.geometry import make_transform, so3_exp
from dynslam.io.tum import TumSequence
from dynslam.synth.writer import SequenceWriter
from dynslam.types import CameraIntrinsics, Trajectory

TOOLS = Path(__file__).resolve().parent.parent / "tools"
TINY = CameraIntrinsics(40.0, 40.0, 15.5, 11.5, 32, 24, 5000.0)


def _tool(name: str):
    """Import tools/NAME.py as module NAME (the scripts import each other by that name)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _tiny_sequence(folder: Path, rng, n: int = 5) -> tuple[Path, list, np.ndarray]:
    """A random n-frame TUM folder with ground truth; returns (folder, [(rgb, depth u16)], poses)."""
    writer = SequenceWriter(str(folder), TINY, with_masks=True)
    frames, poses, times = [], [], []
    for i in range(n):
        rgb = rng.integers(0, 256, (TINY.height, TINY.width, 3), dtype=np.uint8)
        depth = np.round(rng.uniform(0.5, 3.0, (TINY.height, TINY.width)) * 5000.0) / 5000.0
        mask = rng.random((TINY.height, TINY.width)) < 0.1
        t = 100.0 + i / 30.0
        writer.add(t, rgb, depth.astype(np.float32), mask)
        frames.append((rgb, depth))
        poses.append(make_transform(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 1, 3)))
        times.append(t)
    writer.close(Trajectory(np.array(times), np.array(poses), "gt"), "tiny")
    return folder, frames, np.array(poses)


def test_pingpong_index_is_continuous_and_covers_every_frame():
    bl = _tool("bench_long")
    for n in (2, 3, 7):
        idx = np.array([bl.pingpong_index(k, n) for k in range(5 * n)])
        assert idx.min() == 0 and idx.max() == n - 1
        np.testing.assert_array_equal(np.abs(np.diff(idx)), 1)  # one frame step each time, never a jump
        np.testing.assert_array_equal(idx[: 2 * (n - 1)], list(range(n)) + list(range(n - 2, 0, -1)))
    assert bl.pingpong_index(10, 1) == 0


def test_pingpong_sequence_replays_source_frames_and_poses(tmp_path, rng):
    bl = _tool("bench_long")
    src, frames, poses = _tiny_sequence(tmp_path / "src", rng, n=4)
    long = TumSequence(bl.make_pingpong_sequence(str(src), str(tmp_path / "long"), 11))
    assert len(long) == 11
    assert np.all(np.diff(long.timestamps) > 0)
    gt_poses, valid = long.groundtruth_at()
    assert valid.all()
    # The source's own ground truth at its frame times (its list files round timestamps to 1 us,
    # so that is an interpolation very close to the written poses).
    src_poses = TumSequence(str(src)).groundtruth_at()[0]
    np.testing.assert_allclose(src_poses, poses, atol=1e-3)
    for k in range(11):
        j = bl.pingpong_index(k, 4)
        f = long.frame(k)
        np.testing.assert_array_equal(f.rgb, frames[j][0])
        np.testing.assert_allclose(f.depth, frames[j][1], atol=1e-6)
        np.testing.assert_allclose(gt_poses[k], src_poses[j], atol=1e-9)
        np.testing.assert_array_equal(long.true_mask(k), TumSequence(str(src)).true_mask(j))


def test_flatness_and_rolling_mean_numbers():
    bl = _tool("bench_long")
    x = np.concatenate([[500.0], np.full(10, 10.0), np.full(10, 12.0)])  # first frame (warm-up) left out
    first, last, ratio = bl.flatness(x, 10)
    assert (first, last) == (10.0, 12.0) and ratio == pytest.approx(1.2)
    # A window longer than half the run shrinks to (len - 1) // 2.
    assert bl.flatness(np.array([9.0, 1.0, 2.0, 3.0, 4.0]), 100) == (1.5, 3.5, pytest.approx(3.5 / 1.5))
    np.testing.assert_allclose(bl.rolling_mean(np.arange(6.0), 3), [1, 2, 3, 4])
    np.testing.assert_allclose(bl.rolling_mean(np.arange(3.0), 1), [0, 1, 2])


def test_stage_shares_weights_keyframe_stages_by_their_rate():
    bp = _tool("bench_pipeline")
    stages = {"frame_total": {"mean_ms": 40.0, "count": 100}, "odometry": {"mean_ms": 20.0, "count": 100},
              "loops": {"mean_ms": 100.0, "count": 10}}
    rows = {r[0]: r for r in bp.stage_shares(stages, 100)}
    assert rows["loops"][2] == pytest.approx(10.0) and rows["loops"][4] == pytest.approx(0.25)
    assert rows["odometry"][2] == pytest.approx(20.0) and rows["odometry"][4] == pytest.approx(0.5)
    assert [r[0] for r in bp.stage_shares(stages, 100)] == ["frame_total", "odometry", "loops"]


def test_recovery_stats_counts_loss_and_recovery():
    br = _tool("bench_recovery")
    status = ["keyframe", "ok", "ok", "lost", "lost", "skipped", "lost", "lost", "ok", "keyframe"]
    rows = [{"index": i, "timestamp": float(i), "keyframe_id": 0, "status": s} for i, s in enumerate(status)]
    st = br.recovery_stats(rows, start=3, end=6)
    assert st["lost_in_gap"] == 2 and st["skipped_in_gap"] == 1 and st["lost_outside"] == 2
    assert st["first_tracked_after"] == 8 and st["recovery_delay"] == 2 and st["every_frame_listed"]
    assert br.recovery_stats(rows[:7], 3, 6)["first_tracked_after"] is None
    assert not br.recovery_stats(rows[:3] + rows[4:], 3, 6)["every_frame_listed"]


def test_ate_split_after_gap_error(rng):
    # The estimate is the ground truth in another world frame, with every pose from t = 6 on
    # shifted by 0.1 m along x: the whole-run alignment leaves errors e on those frames, and the
    # after-gap RMSE is their RMSE; a shift-free estimate gives zero.
    br = _tool("bench_recovery")
    n = 12
    gt = Trajectory(np.arange(n, dtype=float), np.array([make_transform(so3_exp(rng.normal(0, 0.3, 3)),
                                                                        rng.normal(0, 1, 3)) for _ in range(n)]))
    T = make_transform(so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 2, 3))
    est = Trajectory(gt.timestamps.copy(), np.array([T @ P for P in gt.poses]))
    rmse, after, count = br.ate_split(gt, est, 6.0)
    assert rmse < 1e-9 and after < 1e-9 and count == 6
    shifted = est.poses.copy()
    shifted[6:, :3, 3] += T[:3, :3] @ np.array([0.1, 0.0, 0.0])
    from dynslam.evaluation import ate

    a = ate(gt, Trajectory(gt.timestamps.copy(), shifted), align="se3")
    rmse, after, count = br.ate_split(gt, Trajectory(gt.timestamps.copy(), shifted), 6.0)
    assert rmse == pytest.approx(a.rmse) and count == 6
    assert after == pytest.approx(np.sqrt(np.mean(a.errors[6:] ** 2)))
    assert 0.03 < after < 0.1  # the alignment splits the shift between the two halves


@pytest.fixture(scope="module")
def tiny_room(tmp_path_factory) -> str:
    """A 6-frame ideal-sensor room at 160x120 (rendering is the slow part: made once)."""
    from dynslam.synth import SensorModel, generate_room

    return generate_room(str(tmp_path_factory.mktemp("bench") / "room"), frames=6, loop=True, seed=1, scale=0.25,
                         sensor=SensorModel.ideal())


def test_open3d_baseline_tracks_a_rendered_room(tiny_room):
    from dynslam.evaluation import ate

    bo = _tool("baseline_open3d")
    seq = tiny_room
    r = bo.run_open3d_baseline(seq, mode="f2kf")
    assert r["frames"] == 6 and r["failures"] == 0 and r["points"] > 500
    assert all(len(v) == 6 for v in r["ms"].values())
    np.testing.assert_allclose(r["trajectory"].poses[0], np.eye(4))
    assert ate(TumSequence(seq).groundtruth, r["trajectory"], align="se3").rmse < 0.01


def test_run_measured_records_every_frame(tmp_path, tiny_room):
    # Ground-truth "odometry" keeps the pipeline cheap; the measurement must still give one
    # end-to-end and one CPU time per frame, summing to about the run's wall time, and RSS.
    from dynslam.config import load_config

    bl = _tool("bench_long")
    seq = tiny_room
    cfg = load_config(None, ["odometry.method=groundtruth", "masking.mode=none", "run.initial_pose=groundtruth"])
    r = bl.run_measured(seq, str(tmp_path / "run"), cfg, sample_s=0.05)
    assert r["summary"]["frames"] == 6 and r["summary"]["ate_rmse"] < 1e-6
    assert r["frame_ms"].shape == (6,) and r["frame_cpu_ms"].shape == (6,) and r["frame_total_ms"].shape == (6,)
    assert np.all(r["frame_ms"] > 0) and np.all(r["frame_ms"] >= r["frame_total_ms"] - 1e-6)
    assert r["frame_ms"].sum() <= r["wall_s"] * 1000.0 + 1e-6
    assert r["peak_rss_bytes"] > 50 * 2 ** 20 and r["samples"].shape[1] == 4
    assert r["samples"][-1, 1] == 6
