"""report.md's plots drawn by a forked child while the map is written (dynslam.report.start_plots)."""

from __future__ import annotations

import os
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from dynslam import report
from dynslam.evaluation import ate
from dynslam.types import Trajectory

pytestmark = pytest.mark.skipif(not hasattr(os, "fork") or not os.uname().sysname == "Linux",
                                reason="the plots are forked on Linux only (inline elsewhere)")


def _fake_pipeline(out: str) -> SimpleNamespace:
    """What _plots reads: the ground truth, the ATE result with its aligned estimate, the folder."""
    t = np.arange(60) * 0.1
    poses = np.repeat(np.eye(4)[None], 60, axis=0)
    poses[:, 0, 3], poses[:, 1, 3] = np.cos(t), np.sin(t)
    gt = Trajectory(t, poses)
    est_poses = poses.copy()
    est_poses[:, 2, 3] += 0.01 * np.sin(3 * t)
    return SimpleNamespace(seq=SimpleNamespace(groundtruth=gt), ate_result=ate(gt, Trajectory(t, est_poses)), out=out)


def test_forked_plots_are_the_inline_plots(tmp_path):
    forked, inline = tmp_path / "forked", tmp_path / "inline"
    forked.mkdir()
    inline.mkdir()
    job = report.start_plots(_fake_pipeline(str(forked)))
    assert job is not None and job.wait() and job.wait()  # reaped once, the answer kept
    assert report._plots(_fake_pipeline(str(inline)), str(inline)) == report._PICTURES
    for name in ("trajectory.png", "errors.png"):
        assert (forked / name).read_bytes() == (inline / name).read_bytes()
    assert sorted(os.listdir(forked)) == ["errors.png", "trajectory.png"]  # no temporary file left


def test_a_failed_child_is_reported_and_a_running_one_cancelled(tmp_path, monkeypatch):
    broken = _fake_pipeline(str(tmp_path))
    broken.ate_result = SimpleNamespace(aligned=None)  # plot_trajectories fails on it
    job = report.start_plots(broken)
    assert job is not None and job.wait() is False  # the parent draws them again (and reports the error)
    monkeypatch.setattr(report, "_plots", lambda pipeline, out: time.sleep(60))  # the child inherits it
    job = report.start_plots(_fake_pipeline(str(tmp_path)))
    t0 = time.perf_counter()
    job.cancel()
    assert time.perf_counter() - t0 < 5.0 and job.wait() is False


def test_no_fork_without_ground_truth_or_beside_another_thread(tmp_path):
    p = _fake_pipeline(str(tmp_path))
    assert report.start_plots(SimpleNamespace(ate_result=None, out=str(tmp_path))) is None
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert report.start_plots(p) is None  # a fork would copy only this thread
    finally:
        stop.set()
        other.join()
    assert os.listdir(tmp_path) == []


def test_a_stuck_child_is_killed_after_the_timeout(tmp_path, monkeypatch):
    """A child that never ends (a lock held at the fork) must not hang the run: after
    PlotJob.TIMEOUT_S it is killed and wait() says False, so the parent draws the plots inline."""
    monkeypatch.setattr(report, "_plots", lambda pipeline, out: time.sleep(60))  # the child inherits it
    monkeypatch.setattr(report.PlotJob, "TIMEOUT_S", 0.5)
    job = report.start_plots(_fake_pipeline(str(tmp_path)))
    t0 = time.perf_counter()
    assert job.wait() is False
    assert 0.5 <= time.perf_counter() - t0 < 5.0
    with pytest.raises(ChildProcessError):
        os.waitpid(job.pid, os.WNOHANG)  # killed and reaped: no zombie left
