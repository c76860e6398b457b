"""The whole pipeline on small generated sequences: outputs, resume, bad frames, run folders."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from dynslam.config import load_config
from dynslam.errors import DynSlamError
from dynslam.io.tum import read_trajectory
from dynslam.pipeline import Pipeline, open_sequence, run_sequence

from conftest import interrupt_run, signal_at_frame

FAST = ["mapping.voxel_size=0.04", "run.threads=1"]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A small synthetic room (160x120, 48 frames, a loop, one mover) with exact ground truth."""
    from dynslam.synth import generate_room

    out = tmp_path_factory.mktemp("seq") / "room"
    generate_room(str(out), frames=48, loop=True, movers=1, seed=7, scale=0.25)
    return str(out)


def _run(seq, out, overrides, **kw):
    cfg = load_config(None, FAST + overrides)
    return run_sequence(seq, out, cfg, overwrite=True, **kw)


def test_groundtruth_poses_give_zero_ate_and_valid_outputs(room, tmp_path):
    out = str(tmp_path / "run")
    summary = _run(room, out, ["odometry.method=groundtruth", "masking.mode=none"], save_masks=True)
    assert summary["frames"] == 48 and summary["skipped"] == 0 and summary["lost"] == 0
    traj = read_trajectory(os.path.join(out, "trajectory.txt"))
    gt = read_trajectory(os.path.join(room, "groundtruth.txt"))
    assert len(traj) == 48
    # Ground-truth poses pass through keyframes and relative poses unchanged.
    from dynslam.evaluation import ate

    assert ate(gt, traj, align="none").rmse < 1e-6
    metrics = json.load(open(os.path.join(out, "metrics.json")))
    assert metrics["ate"]["pairs"] == 48 and metrics["ate"]["rmse"] < 1e-6
    assert set(metrics["rpe"]) >= {"trans_rmse", "rot_rmse_deg", "pairs"}
    timings = json.load(open(os.path.join(out, "timings.json")))
    assert timings["frames"] == 48 and timings["fps"] > 0
    assert "odometry" in timings["stages"]
    assert all(0.0 <= st["cpu_mean_ms"] for st in timings["stages"].values() if "cpu_mean_ms" in st)
    assert "cpu_mean_ms" in timings["stages"]["frame_total"] and "cpu_mean_ms" in timings["stages"]["read"]
    # Each thread's own clocks over the loop: its CPU covers the stages timed in it, within its wall time.
    threads, st = timings["threads"], timings["stages"]
    assert set(threads) == {"main", "reader", "keyframes", "process"}
    for name, parts in (("main", ("frame_total", "read_wait")), ("reader", ("read",)),
                        ("keyframes", ("mapping",))):
        t = threads[name]
        in_stages = sum(st[n]["cpu_mean_ms"] * st[n]["count"] for n in parts) / 1000.0
        assert in_stages <= t["cpu_s"] + 1e-3 and t["cpu_s"] <= t["wall_s"] + 1e-3
        assert t["blocked_s"] >= -1e-3 and (np.isnan(t["runqueue_s"]) or t["runqueue_s"] >= 0.0)
    assert threads["process"]["cpu_s"] >= sum(threads[n]["cpu_s"] for n in ("main", "reader", "keyframes")) - 1e-3
    # The process's phases, in order; the loop's equals the run's own loop clock; the total is
    # the phases' sum plus what came before run_sequence (this test process's age: not checked).
    phases = timings["process"]
    names = ["before_run_sequence", "validate", "build_stages", "run", "first_frame", "loop", "finish", "total"]
    assert list(phases) == names
    assert all(phases[n]["wall_s"] >= 0.0 and phases[n]["cpu_s"] >= 0.0 for n in names[1:-1])
    assert phases["first_frame"]["wall_s"] + phases["loop"]["wall_s"] == pytest.approx(timings["wall_s"], abs=0.05)
    assert phases["total"]["wall_s"] == pytest.approx(sum(phases[n]["wall_s"] for n in names[:-1]), rel=1e-6)
    assert "report" in st and st["report"]["count"] == 1
    assert len(os.listdir(os.path.join(out, "masks"))) == 48
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(os.path.join(out, "map_mesh.ply"))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_colors()
    pcd = o3d.io.read_point_cloud(os.path.join(out, "map_points.ply"))
    assert len(pcd.points) > 1000 and pcd.has_colors()
    report = open(os.path.join(out, "report.md")).read()
    assert "ATE RMSE" in report and "map.png" in report
    assert json.load(open(os.path.join(out, "run.json")))["status"] == "complete"
    # The checkpoint is removed once the run is complete.
    assert not os.path.exists(os.path.join(out, "checkpoint"))


def test_dvo_tracks_the_room(room, tmp_path):
    out = str(tmp_path / "run")
    summary = _run(room, out, ["masking.mode=motion", "mapping.enabled=false"])
    assert summary["lost"] == 0
    # 48 frames, 1.6 s of a handheld path: the dense tracker must stay within a few cm.
    assert summary["ate_rmse"] < 0.05


@pytest.mark.parametrize("queue", [1, 3])
def test_interrupted_run_resumes_to_the_same_trajectory(room, tmp_path, monkeypatch, queue):
    overrides = ["masking.mode=motion", "run.checkpoint_every=10", "mapping.voxel_size=0.05",
                 f"run.keyframe_queue={queue}"]
    full = str(tmp_path / "full")
    _run(room, full, overrides)
    part = str(tmp_path / "part")
    interrupt_run(monkeypatch, 26, lambda: _run(room, part, overrides))
    marker = json.load(open(os.path.join(part, "run.json")))
    assert marker["status"] == "interrupted" and marker["next_frame"] == 26
    # What the interrupted run wrote is valid: its trajectory so far reads back.
    assert len(read_trajectory(os.path.join(part, "trajectory.txt"))) == 26
    cfg = load_config(None, FAST + overrides)
    run_sequence(room, part, cfg, resume=True)
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    assert len(a) == len(b) == 48
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)
    assert open(os.path.join(full, "keyframes.txt")).read() == open(os.path.join(part, "keyframes.txt")).read()
    # The same map, colours included: the first fusion paints with the stored (JPEG) colour that
    # the resumed run's replay reads back (the raw colour gave other map colours after a resume).
    for name in ("map_points.ply", "map_mesh.ply"):
        assert open(os.path.join(full, name), "rb").read() == open(os.path.join(part, name), "rb").read(), name


def test_ctrl_c_in_the_end_of_run_work_leaves_a_resumable_interrupted_run(room, tmp_path, monkeypatch):
    """Ctrl-C while the run finishes (map, smoothing, report) marked nothing: run.json said
    "running" for a dead run. Now "interrupted", and --resume gives the uninterrupted result."""
    import dynslam.report

    overrides = ["masking.mode=motion", "run.checkpoint_every=10", "mapping.enabled=false"]
    full = str(tmp_path / "full")
    _run(room, full, overrides)
    part = str(tmp_path / "part")

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(dynslam.report, "write_report", ctrl_c)
        with pytest.raises(KeyboardInterrupt):
            _run(room, part, overrides)
    assert json.load(open(os.path.join(part, "run.json")))["status"] == "interrupted"
    run_sequence(room, part, load_config(None, FAST + overrides), resume=True)
    assert json.load(open(os.path.join(part, "run.json")))["status"] == "complete"
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    assert len(a) == len(b) == 48
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)


def test_resume_with_fewer_frames_than_the_checkpoint_is_refused(room, tmp_path, monkeypatch):
    """A resumed checkpoint at frame 20 with max_frames 12 'completed' the run at 20 frames (the
    CLI's check reads run.json, which a killed run leaves at "running"); now a one-line error,
    and the run still resumes to the uninterrupted result."""
    from dynslam.errors import ConfigError

    overrides = ["masking.mode=motion", "run.checkpoint_every=10", "mapping.enabled=false"]
    full = str(tmp_path / "full")
    _run(room, full, overrides)
    part = str(tmp_path / "part")
    interrupt_run(monkeypatch, 26, lambda: _run(room, part, overrides))
    marker = os.path.join(part, "run.json")
    data = json.load(open(marker))
    data.update(status="running")  # as a SIGKILL leaves it
    data.pop("next_frame", None)
    with open(marker, "w") as fh:
        json.dump(data, fh)
    with pytest.raises(ConfigError, match="already processed 26 frames") as exc:
        run_sequence(room, part, load_config(None, FAST + overrides), resume=True, max_frames=12)
    assert "\n" not in str(exc.value)
    run_sequence(room, part, load_config(None, FAST + overrides), resume=True)
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    assert len(a) == len(b) == 48
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)


def test_killed_process_resumes_to_the_same_trajectory(room, tmp_path):
    """SIGKILL (no chance to clean up) after a checkpoint; --resume must finish identically."""
    args = ["--set", "masking.mode=motion", "--set", "run.checkpoint_every=8", "--set", "mapping.enabled=false",
            "--set", "run.threads=1", "--quiet"]
    cmd = [sys.executable, "-m", "dynslam", "run", room]
    full = str(tmp_path / "full")
    subprocess.run(cmd + ["--out", full] + args, check=True, timeout=600)
    part = str(tmp_path / "part")
    proc = subprocess.Popen(cmd + ["--out", part] + args)
    ckpt = os.path.join(part, "checkpoint", "state.pkl")
    deadline = time.time() + 300
    while not os.path.exists(ckpt) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(ckpt), "the run ended before its first checkpoint"
    # Every file present after the kill is complete: no temporary files are left behind
    # under their final names, and the trajectory reads back.
    if os.path.exists(os.path.join(part, "trajectory.txt")):
        read_trajectory(os.path.join(part, "trajectory.txt"))
    subprocess.run(cmd + ["--out", part, "--resume"] + args, check=True, timeout=600)
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)
    assert np.array_equal(a.timestamps, b.timestamps)


def test_resume_refuses_another_config(room, tmp_path, monkeypatch):
    part = str(tmp_path / "part")
    interrupt_run(monkeypatch, 12, lambda: _run(room, part, ["odometry.method=groundtruth", "mapping.enabled=false"]))
    cfg = load_config(None, FAST + ["odometry.method=groundtruth", "mapping.enabled=true"])
    with pytest.raises(DynSlamError, match="another config"):
        run_sequence(room, part, cfg, resume=True)


def test_bad_frame_is_skipped_and_counted_or_stops(room, tmp_path):
    seq = tmp_path / "broken"
    shutil.copytree(room, seq)
    first = sorted(os.listdir(seq / "depth"))[5]
    (seq / "depth" / first).write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    out = str(tmp_path / "run")
    summary = _run(str(seq), out, ["odometry.method=groundtruth", "masking.mode=none", "mapping.enabled=false"])
    assert summary["skipped"] == 1 and summary["frames"] == 48
    assert len(read_trajectory(os.path.join(out, "trajectory.txt"))) == 47
    assert "skipped frame 5" in open(os.path.join(out, "report.md")).read()
    with pytest.raises(DynSlamError, match=first):
        _run(str(seq), str(tmp_path / "run2"),
             ["odometry.method=groundtruth", "masking.mode=none", "mapping.enabled=false", "input.on_bad_frame=stop"])


def test_cli_errors_are_one_line(room, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    cmd = [sys.executable, "-m", "dynslam", "run", room, "--quiet"]
    cases = [
        (cmd + ["--out", str(foreign)], 1, "not a dynslam run"),
        (cmd + ["--out", str(tmp_path / "x"), "--set", "odometry.metod=dvo"], 1, "odometry.method"),
        (cmd + ["--out", str(tmp_path / "x"), "--set", "mapping.voxel_size=-1"], 1, "minimum"),
        ([sys.executable, "-m", "dynslam", "run", str(tmp_path / "nope"), "--out", str(tmp_path / "y")], 1,
         "sequence folder not found"),
        ([sys.executable, "-m", "dynslam", "run", str(foreign), "--out", str(tmp_path / "z")], 1, "rgb.txt"),
        ([sys.executable, "-m", "dynslam", "run", room], 2, "--out"),
    ]
    for argv, code, text in cases:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert p.returncode == code, (argv, p.stderr)
        assert text in p.stderr
        assert "Traceback" not in p.stderr
        if code == 1:
            assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert (foreign / "thesis.tex").read_text() == "keep me"
    # Bad input is found before the run folder is made: nothing is left behind.
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_open_sequence_uses_input_config(room):
    cfg = load_config(None, ["input.camera=freiburg2"])
    seq = open_sequence(room, cfg)
    assert seq.intrinsics.fx == pytest.approx(520.9)


def test_tracking_loss_recovers_and_every_frame_keeps_a_pose(room, tmp_path):
    """Ten blank frames (no depth, black colour) in the middle: flagged lost, run completes,
    tracking comes back, and the ATE stays within 1.5x of the undamaged run."""
    from dynslam.evaluation import ate
    from dynslam.synth import damage_sequence

    damaged = str(tmp_path / "damaged")
    damage_sequence(room, damaged, start=18, length=10)
    overrides = ["masking.mode=motion", "mapping.enabled=false"]
    clean = _run(room, str(tmp_path / "clean"), overrides)
    out = str(tmp_path / "run")
    summary = _run(damaged, out, overrides)
    assert summary["frames"] == 48 and summary["skipped"] == 0
    rows = open(os.path.join(out, "frames.csv")).read().splitlines()[1:]
    status = [r.split(",")[3] for r in rows]
    assert status[18:28] == ["lost"] * 10
    assert "lost" not in status[:18] and status[-10:].count("lost") == 0
    traj = read_trajectory(os.path.join(out, "trajectory.txt"))
    assert len(traj) == 48
    gt = read_trajectory(os.path.join(room, "groundtruth.txt"))
    after = traj.subset(np.arange(28, 48))
    assert ate(gt, after, align="se3").rmse <= 1.5 * max(clean["ate_rmse"], 0.005)
    assert summary["ate_rmse"] <= 1.5 * max(clean["ate_rmse"], 0.005)


def test_a_failing_keyframe_stage_surfaces_its_own_error(room, tmp_path, monkeypatch):
    """An error inside the keyframe thread reaches the caller as itself (not hidden by a
    follow-up error while saving), and no checkpoint is taken of half-updated stages."""
    calls = {"n": 0}
    original = Pipeline._keyframe_job

    def failing(self, step):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("stage exploded")
        return original(self, step)

    monkeypatch.setattr(Pipeline, "_keyframe_job", failing)
    out = str(tmp_path / "run")
    with pytest.raises(RuntimeError, match="stage exploded"):
        _run(room, out, ["masking.mode=none", "mapping.enabled=false"])
    assert json.load(open(os.path.join(out, "run.json")))["status"] == "interrupted"
    assert not os.path.exists(os.path.join(out, "checkpoint", "state.pkl"))


def test_stage_timer_separates_cpu_from_waiting():
    """_Clock records the calling thread's CPU time beside the wall time: a stage that waits
    (sleep, another thread, a loaded machine) costs wall time but no CPU."""
    from dynslam.pipeline import StageTimer, _Clock

    timer = StageTimer()
    with _Clock(timer, "waits"):
        time.sleep(0.05)
    with _Clock(timer, "works"):
        t_end = time.thread_time() + 0.03
        while time.thread_time() < t_end:
            pass
    s = timer.summary()
    assert s["waits"]["mean_ms"] >= 49.0 and s["waits"]["cpu_mean_ms"] < 5.0
    assert s["works"]["cpu_mean_ms"] >= 29.0 and s["works"]["mean_ms"] >= s["works"]["cpu_mean_ms"] - 1.0
    timer.add("no_cpu", 3.0)  # a stage timed elsewhere with wall time only has no CPU entry
    assert "cpu_mean_ms" not in timer.summary()["no_cpu"]


@pytest.mark.parametrize("queue", [1, 3])
def test_keyframe_results_reach_tracking_at_fixed_points(room, tmp_path, monkeypatch, queue):
    """With run.keyframe_queue = Q, the optimised poses of keyframe i's job are applied when
    keyframe i + Q arrives, however fast the keyframe thread is (here it is slowed down)."""
    applied = []
    original_job, original_apply = Pipeline._keyframe_job, Pipeline._apply_poses

    def slow_job(self, step):
        time.sleep(0.05)
        return original_job(self, step)

    def apply(self, poses):
        applied.append((max(poses), len(self.keyframe_times)))
        return original_apply(self, poses)

    monkeypatch.setattr(Pipeline, "_keyframe_job", slow_job)
    monkeypatch.setattr(Pipeline, "_apply_poses", apply)
    summary = _run(room, str(tmp_path / "run"), ["masking.mode=none", "mapping.enabled=false",
                                                  "run.checkpoint_every=1000", f"run.keyframe_queue={queue}"])
    n = summary["keyframes"]
    assert n >= 6
    during = [(kf, known) for kf, known in applied if kf < n - queue]
    assert [kf for kf, _ in during] == list(range(n - queue))  # each job once, in order
    assert all(known == kf + queue + 1 for kf, known in during)


def test_only_changed_keyframe_poses_are_handed_on(rng):
    """_changed_poses passes on new and moved poses only (the stages already hold the others)."""
    from types import SimpleNamespace

    holder = SimpleNamespace(_handed=np.zeros((0, 4, 4)), _handed_rows={})
    change = lambda poses: Pipeline._changed_poses(holder, poses)  # noqa: E731
    poses = {k: np.eye(4) + 0.01 * rng.normal(size=(4, 4)) for k in range(5)}
    assert sorted(change(poses)) == [0, 1, 2, 3, 4]
    again = {k: T.copy() for k, T in poses.items()}
    assert change(again) == {}
    again[2] = again[2].copy()
    again[2][0, 3] += 1e-12  # any change at all is handed on: results stay bit-identical
    again[5] = np.eye(4)
    out = change(again)
    assert sorted(out) == [2, 5] and out[2] is again[2]


@pytest.mark.parametrize("factor, lo, hi", [(5000.0, 0.2, 5.0), (1000.0, 0.1, 6.0), (5000.0, 0.0, 100.0),
                                             (5000.0, 3.0, 2.0)])
def test_depth_outside_the_input_range_is_cleared_while_decoding(tmp_path, factor, lo, hi):
    """Every 16-bit reading, read with the input range: the same float32 metres as converting
    first and clearing after (the pipeline's former two-pass clip), bit for bit, at the bounds too."""
    import cv2

    from dynslam.io.tum import read_depth

    raw = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    path = str(tmp_path / "d.png")
    cv2.imwrite(path, raw)
    d = raw.astype(np.float32) / np.float32(factor)
    expected = np.where(~((d >= lo) & (d <= hi)), np.float32(0.0), d)
    out = read_depth(path, factor, valid_range=(lo, hi))
    assert out.dtype == np.float32 and out.shape == raw.shape
    np.testing.assert_array_equal(out.view(np.uint32), expected.view(np.uint32))
    np.testing.assert_array_equal(read_depth(path, factor).view(np.uint32), d.view(np.uint32))


def test_ctrl_c_stops_after_the_frame_and_resumes_to_the_same_trajectory(room, tmp_path, monkeypatch):
    """A real SIGINT in the middle of a frame: that frame is finished, a checkpoint is written
    (not only the periodic one: 27 frames are kept, the last periodic checkpoint had 20) and
    --resume gives the uninterrupted run's trajectory."""
    overrides = ["masking.mode=motion", "run.checkpoint_every=10", "mapping.enabled=false"]
    full = str(tmp_path / "full")
    _run(room, full, overrides)
    part = str(tmp_path / "part")
    with signal_at_frame(monkeypatch, 26, signal.SIGINT):
        with pytest.raises(KeyboardInterrupt):
            _run(room, part, overrides)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    marker = json.load(open(os.path.join(part, "run.json")))
    assert marker["status"] == "interrupted" and marker["next_frame"] == 27
    assert len(read_trajectory(os.path.join(part, "trajectory.txt"))) == 27
    run_sequence(room, part, load_config(None, FAST + overrides), resume=True)
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    assert len(a) == len(b) == 48
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)


def test_interrupted_wait_for_a_keyframe_job_is_not_a_failed_job():
    """KeyboardInterrupt while tracking waits for a keyframe job leaves the job queued (it runs
    on and its poses are applied later), so the run can still be checkpointed; a job that
    raised is a failure (no checkpoint of half-updated stages)."""
    from collections import deque
    from concurrent.futures import Future
    from types import SimpleNamespace

    class Waiting(Future):
        def result(self, timeout=None):
            raise KeyboardInterrupt  # what Ctrl-C does to the main thread's wait

    applied = []
    holder = SimpleNamespace(_kf_jobs=deque([Waiting()]), _job_failed=False)
    holder._apply_poses = applied.append
    with pytest.raises(KeyboardInterrupt):
        Pipeline._sync_keyframe_work(holder)
    assert not holder._job_failed and len(holder._kf_jobs) == 1
    done = Future()
    done.set_result({0: np.eye(4)})
    holder._kf_jobs = deque([done])
    Pipeline._sync_keyframe_work(holder)
    assert len(applied) == 1 and not holder._kf_jobs
    failed = Future()
    failed.set_exception(RuntimeError("stage exploded"))
    holder._kf_jobs = deque([failed, Future()])
    with pytest.raises(RuntimeError):
        Pipeline._sync_keyframe_work(holder)
    assert holder._job_failed and not holder._kf_jobs


def test_prepare_ahead_gives_the_trackers_own_preparation(room):
    """The reader thread's frame-only preparation (run.prepare_ahead) is bit-identical to the one
    the tracker's odometry makes itself, and once installed the tracker uses it."""
    from dynslam.pipeline import _PrepareAhead
    from dynslam.tracking import Tracker

    cfg = load_config(None, FAST + ["run.prepare_ahead=true"])
    seq = open_sequence(room, cfg)
    tracker = Tracker(cfg, seq.intrinsics)
    ahead = _PrepareAhead(tracker, cfg, seq.intrinsics)
    assert ahead.available and ahead._own is not tracker.odometry
    frame = seq.frame(5)
    parts = ahead.compute(frame)
    own = tracker.odometry.frame_part(seq.frame(5))
    assert len(parts) == len(own) == cfg.odometry.levels
    for a, b in zip(parts, own):
        for x, y in zip(a[1:], b[1:]):
            # bit for bit (the stack holds NaN where the depth is invalid)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    ahead.install(frame, parts)
    assert tracker.odometry.frame_part(frame) is parts
    off = _PrepareAhead(tracker, load_config(None, FAST + ["run.prepare_ahead=false"]), seq.intrinsics)
    assert not off.available


def test_loop_refinement_takes_the_trackers_preparation_of_the_new_keyframe(room, tmp_path, monkeypatch):
    """The tracker's preparation of a new keyframe, handed to the loop refinement's cache, equals
    the one the refinement would make of the keyframe itself, level by level, bit for bit; a run
    that makes its own gives byte-identical outputs."""
    from dynslam.pipeline import Pipeline

    overrides = ["mapping.enabled=false", "loops.skip_recent=2", "loops.vocabulary_keyframes=3"]
    seeded = Pipeline._seed_refine
    checked = []

    def check(self, step):
        seeded(self, step)
        kf, mine = step.new_keyframe, step.prepared
        if self._refine_cache._items.get(kf.id) is not mine:
            return
        fresh = self._refine_odometry.prepare(kf.frame, kf.mask)
        assert mine.valid_fraction == fresh.valid_fraction and len(mine.levels) == len(fresh.levels)
        for a, b in zip(mine.levels, fresh.levels):
            for name in ("gray", "depth", "usable", "stack", "blocked"):
                x, y = getattr(a, name), getattr(b, name)
                assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        checked.append(kf.id)

    monkeypatch.setattr(Pipeline, "_seed_refine", check)
    _run(room, str(tmp_path / "seeded"), overrides)
    assert len(checked) >= 5
    monkeypatch.setattr(Pipeline, "_seed_refine", lambda self, step: None)
    _run(room, str(tmp_path / "own"), overrides)
    for name in ("trajectory.txt", "keyframes.txt", "loops.json"):
        assert open(tmp_path / "seeded" / name, "rb").read() == open(tmp_path / "own" / name, "rb").read(), name


def test_records_pack_for_checkpoints_exactly(rng):
    """The per-frame records go into checkpoints as arrays (fast to pickle) and come back equal."""
    from dynslam.pipeline import FrameResult, pack_records, unpack_records

    records = [FrameResult(i, 1305031102.175304 + 0.0333 * i, i // 4 if i != 5 else -1, rng.normal(size=(4, 4)),
                           ("ok", "keyframe", "lost", "skipped")[i % 4], 10.0 + rng.random()) for i in range(9)]
    back = unpack_records(pack_records(records))
    assert [(r.index, r.timestamp, r.keyframe_id, r.status, r.ms) for r in back] == \
           [(r.index, r.timestamp, r.keyframe_id, r.status, r.ms) for r in records]
    assert all(np.array_equal(a.T_kf_cur, b.T_kf_cur) for a, b in zip(back, records))
    assert unpack_records(pack_records([])) == []


@pytest.fixture(scope="module")
def pingpong_room(room, tmp_path_factory):
    """The room played forward and back (tools/bench_long.py): the way back revisits every place."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "tools" / "bench_long.py"
    spec = importlib.util.spec_from_file_location("bench_long_for_tests", path)
    bench_long = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_long)
    return bench_long.make_pingpong_sequence(room, str(tmp_path_factory.mktemp("seq") / "pingpong"), 100)


def test_revisits_reuse_keyframes_and_resume_exactly(pingpong_room, tmp_path, monkeypatch):
    overrides = ["masking.mode=motion", "mapping.enabled=false", "run.checkpoint_every=20",
                 "keyframes.reuse_skip_recent=2"]
    off = _run(pingpong_room, str(tmp_path / "off"), overrides + ["keyframes.reuse=false"])
    full = str(tmp_path / "full")
    on = _run(pingpong_room, full, overrides)
    reuse = json.load(open(os.path.join(full, "loops.json")))["reuse"]
    # The way back (frames 48-99) makes keyframes without reuse; with it, it goes back to the
    # earlier ones, and the trajectory is as good (ground truth).
    assert on["keyframe_reuses"] == sum(e["accepted"] for e in reuse) >= 3
    assert on["keyframes"] <= off["keyframes"] - 3, (on["keyframes"], off["keyframes"])
    assert on["ate_rmse"] < 0.01 and on["ate_rmse"] <= 1.1 * off["ate_rmse"] + 1e-3, (on["ate_rmse"], off["ate_rmse"])
    # Interrupted after the first reuse, between two checkpoints (the keyframe jobs that finished
    # but were not yet taken back are kept for the resumed run), resumed: the same result.
    first = min(e["frame"] for e in reuse if e["accepted"])
    stop = first + 7 if (first + 7) % 20 else first + 8
    assert stop < 95
    part = str(tmp_path / "part")
    interrupt_run(monkeypatch, stop, lambda: _run(pingpong_room, part, overrides))
    run_sequence(pingpong_room, part, load_config(None, FAST + overrides), resume=True)
    a = read_trajectory(os.path.join(full, "trajectory.txt"))
    b = read_trajectory(os.path.join(part, "trajectory.txt"))
    np.testing.assert_array_equal(b.poses, a.poses)
    assert open(os.path.join(full, "keyframes.txt")).read() == open(os.path.join(part, "keyframes.txt")).read()
    assert json.load(open(os.path.join(part, "loops.json")))["reuse"] == reuse


def test_cli_ends_at_once_with_its_output_flushed(capsys):
    """The `dynslam` process ends without the interpreter's teardown (dynslam.cli._exit_at_once):
    piped stdout is flushed first, so it is the same as the in-process command's, with its exit
    status; an atexit handler still runs."""
    from dynslam.cli import main

    assert main(["config"]) == 0
    expected = capsys.readouterr().out
    code = ("import atexit, sys\n"
            "atexit.register(lambda: sys.stderr.write('atexit ran\\n'))\n"
            "from dynslam.cli import main\n"
            "sys.argv = ['dynslam', 'config']\n"
            "sys.exit(main())\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout == expected and len(expected) > 1000
    assert p.stderr == "atexit ran\n"
    p = subprocess.run([sys.executable, "-m", "dynslam", "eval", "ate", "/nonexistent/gt.txt", "/nonexistent/est.txt"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and p.stderr.startswith("dynslam: error:")


def test_progress_bar_leaves_no_thread_behind():
    """The progress bar starts no tqdm monitor thread: one that outlives the bar would keep the
    finish from forking the report's plots (dynslam.report.start_plots runs only single-threaded)."""
    import threading
    from types import SimpleNamespace

    from dynslam.pipeline import Pipeline

    before = threading.active_count()
    bar = Pipeline._progress_bar(SimpleNamespace(progress=True, next_index=0), 10)
    bar.update(3)
    assert threading.active_count() == before
    bar.close()
    assert threading.active_count() == before
