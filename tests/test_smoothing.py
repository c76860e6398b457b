"""The end-of-run trajectory smoother (dynslam.smoothing) on trajectories with known truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from dynslam.config import SmoothingConfig
from dynslam.geometry import se3_exp, so3_exp
from dynslam.smoothing import (ACCEL_TIME, estimate_noise_scale, marginal_translation_information,
                               smooth_positions, smooth_run)
from dynslam.tracking import FrameMeasurements
from dynslam.types import Trajectory


def _truth(n, rng, accel_sigma=0.5):
    """A white-noise-acceleration path sampled at ~30 Hz with jittered stamps (m, s)."""
    dt = 1.0 / 30.0 + rng.uniform(-0.005, 0.005, n - 1)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    q = accel_sigma ** 2 * ACCEL_TIME
    v = np.zeros((n, 3))
    v[0] = [0.2, -0.1, 0.05]
    for k in range(1, n):
        v[k] = v[k - 1] + rng.normal(0.0, np.sqrt(q * dt[k - 1]), 3)
    p = np.concatenate([[np.zeros(3)], np.cumsum(v[:-1] * dt[:, None], axis=0)])
    return t, p


def _measure(t, p, rng, kf_every=6, sigma=(0.006, 0.002, 0.004), outlier=None):
    """Every frame measured against its keyframe (every kf_every-th frame, itself measured
    against the previous keyframe) with anisotropic noise of known information."""
    n = len(t)
    kf = np.arange(0, n, kf_every)
    ref = np.array([kf[max(0, np.searchsorted(kf, j, side="right") - 1 - (1 if j in kf else 0))] for j in range(n)])
    mj = np.arange(1, n)
    mi = ref[1:]
    R = so3_exp(np.array([0.3, -0.5, 0.2]))  # noise axes not along the world axes
    cov = R @ np.diag(np.square(sigma)) @ R.T
    W = np.repeat(np.linalg.inv(cov)[None], len(mj), axis=0)
    noise = rng.multivariate_normal(np.zeros(3), cov, len(mj))
    d = p[mj] - p[mi] + noise
    if outlier is not None:
        d[outlier] += [0.10, 0.0, 0.0]
    return mi, mj, d, W, kf


def _rms(x):
    return float(np.sqrt(np.mean(np.sum(np.square(x), axis=1))))


def test_smoother_removes_most_of_the_frame_noise_and_estimates_its_scale(rng):
    t, p = _truth(600, rng)
    mi, mj, d, W, kf = _measure(t, p, rng)
    # The chained measurements (what the run writes: keyframe position + offset) ...
    anchors = p[kf] + rng.normal(0.0, 0.002, (len(kf), 3))
    raw = p.copy()
    raw[mj] = anchors[np.searchsorted(kf, mi)] + d
    raw[kf] = anchors
    q = 1.0 ** 2 * ACCEL_TIME
    res = smooth_positions(t, mi, mj, d, W, kf, anchors, 0.01, q)
    err_raw, err = _rms(raw - p), _rms(res.positions - p)
    # ... are off by ~7.5 mm per frame; the smoother takes out ~45 % of it (4.2 mm; what is
    # left is mostly the anchors' and the keyframes' own measurement noise).
    assert err_raw > 0.006
    assert err < 0.65 * err_raw, (err, err_raw)
    # The information was exact (scale 1): the estimate finds it (0.97 here) although the prior
    # is twice as wide as the true motion's.
    assert 0.8 < res.noise_scale < 1.25
    assert res.triples > 300


def test_exact_measurements_on_a_constant_velocity_path_are_kept_exactly():
    t = np.arange(50) / 30.0
    p = np.outer(t, [0.3, -0.2, 0.1]) + [1.0, 2.0, 3.0]
    mi = (np.arange(1, 50) // 5) * 5
    mi[np.arange(1, 50) % 5 == 0] -= 5
    mj = np.arange(1, 50)
    W = np.repeat(np.eye(3)[None] * 1e4, 49, axis=0)
    res = smooth_positions(t, mi, mj, p[mj] - p[mi], W, np.arange(0, 50, 5), p[::5], 0.01, ACCEL_TIME,
                           noise_scale=1.0)
    np.testing.assert_allclose(res.positions, p, atol=1e-9, rtol=0)


def test_a_bad_measurement_is_reweighted(rng):
    t, p = _truth(300, rng)
    mi, mj, d, W, kf = _measure(t, p, rng, outlier=100)
    q = ACCEL_TIME
    robust = smooth_positions(t, mi, mj, d, W, kf, p[kf], 0.01, q)
    plain = smooth_positions(t, mi, mj, d, W, kf, p[kf], 0.01, q, robust_iterations=0)
    assert robust.reweighted >= 1
    row = mj[100]
    # 10 cm off: 10.1 mm error at that frame without reweighting, 3.8 mm with it
    assert np.linalg.norm(robust.positions[row] - p[row]) < 0.5 * np.linalg.norm(plain.positions[row] - p[row])


def test_noise_scale_follows_the_noise(rng):
    t, p = _truth(900, rng)
    mi, mj, d, W, _ = _measure(t, p, rng)
    s1, n1 = estimate_noise_scale(t, mi, mj, d, W, 0.5 ** 2 * ACCEL_TIME)
    # The same noise claimed 100x more confident: the estimate takes the factor back out.
    s2, n2 = estimate_noise_scale(t, mi, mj, d, W * 100.0, 0.5 ** 2 * ACCEL_TIME)
    assert n1 == n2 > 500
    assert 0.7 < s1 < 1.4
    assert s2 == pytest.approx(s1 / 100.0, rel=1e-6)


def test_marginal_information_is_the_inverse_of_the_translation_covariance(rng):
    A = rng.normal(size=(6, 6))
    info = A @ A.T + 6 * np.eye(6)
    R = so3_exp(rng.normal(size=3))
    W = marginal_translation_information(info[None], R[None])[0]
    cov_t = np.linalg.inv(info)[3:, 3:]
    np.testing.assert_allclose(W, np.linalg.inv(R @ cov_t @ R.T), rtol=1e-9)


def test_smooth_run_keeps_rotations_and_is_rigidly_invariant(rng):
    """smooth_run on a run-like trajectory; moving the whole world rigidly moves the result with it."""
    t, p = _truth(120, rng)
    n = len(t)
    R = np.array([so3_exp(np.array([0.0, 0.02 * k, 0.01 * k])) for k in range(n)])
    T_true = np.tile(np.eye(4), (n, 1, 1))
    T_true[:, :3, :3], T_true[:, :3, 3] = R, p
    kf = list(range(0, n, 6))
    meas_rows, refs, T_rel, infos = [], [], [], []
    info6 = np.diag([1e6, 1e6, 1e6, 1e5, 3e4, 5e4])
    for j in range(1, n):
        ref = max(k for k in kf if k < j) if j in kf else max(k for k in kf if k <= j)
        E = se3_exp(rng.normal(0.0, [0.001, 0.001, 0.001, 0.005, 0.005, 0.005]))
        meas_rows.append(j)
        refs.append(kf.index(ref))
        T_rel.append(np.linalg.inv(T_true[ref]) @ T_true[j] @ E)
        infos.append(info6)
    meas = FrameMeasurements(np.array(meas_rows), np.array(refs), np.array(T_rel), np.array(infos))
    kf_frames = {i: f for i, f in enumerate(kf)}
    cfg = SmoothingConfig()

    def run(G):
        kf_poses = {i: G @ T_true[f] for i, f in enumerate(kf)}
        traj = np.array([kf_poses[meas.ref_keyframe[m]] @ meas.T_ref_cur[m] for m in range(n - 1)])
        traj = Trajectory(t, np.concatenate([kf_poses[0][None], traj]), "x")
        return traj, smooth_run(traj, np.arange(n), kf_poses, kf_frames, meas, cfg)

    raw, (smoothed, result) = run(np.eye(4))
    assert result is not None
    np.testing.assert_array_equal(smoothed.poses[:, :3, :3], raw.poses[:, :3, :3])
    assert _rms(smoothed.poses[:, :3, 3] - p) < 0.6 * _rms(raw.poses[:, :3, 3] - p)
    G = se3_exp(np.array([0.4, -0.3, 1.2, 2.0, -1.0, 0.5]))
    _, (moved, _) = run(G)
    np.testing.assert_allclose(moved.poses, G @ smoothed.poses, atol=1e-9)


def test_ten_thousand_frames_take_seconds(rng):
    t, p = _truth(10_000, rng)
    mi, mj, d, W, kf = _measure(t, p, rng, kf_every=8)
    c0 = time.process_time()
    res = smooth_positions(t, mi, mj, d, W, kf, p[kf], 0.01, ACCEL_TIME)
    assert time.process_time() - c0 < 10.0
    assert np.all(np.isfinite(res.positions))


def test_a_run_writes_the_smoothed_trajectory_and_evaluates_it(tmp_path):
    """dynslam run with smoothing on (the default): trajectory.txt is the smoothed trajectory,
    trajectory_raw.txt the one before, metrics.json evaluates trajectory.txt and says so."""
    import json
    import os

    from dynslam.config import load_config
    from dynslam.evaluation import ate, rpe
    from dynslam.io.tum import read_trajectory
    from dynslam.pipeline import run_sequence
    from dynslam.synth import generate_room

    seq = str(tmp_path / "room")
    generate_room(seq, frames=40, loop=True, movers=1, seed=3, scale=0.25)
    out = str(tmp_path / "run")
    cfg = load_config(None, ["mapping.enabled=false", "run.threads=1", "masking.mode=motion"])
    assert cfg.smoothing.enabled
    run_sequence(seq, out, cfg, overwrite=True)
    gt = read_trajectory(os.path.join(seq, "groundtruth.txt"))
    final = read_trajectory(os.path.join(out, "trajectory.txt"))
    raw = read_trajectory(os.path.join(out, "trajectory_raw.txt"))
    assert len(final) == len(raw) == 40
    np.testing.assert_array_equal(final.poses[0], raw.poses[0])  # the first pose stays where it was
    np.testing.assert_allclose(final.poses[:, :3, :3], raw.poses[:, :3, :3], atol=1e-9)
    metrics = json.load(open(os.path.join(out, "metrics.json")))
    assert metrics["ate"]["rmse"] == pytest.approx(ate(gt, final, align="se3").rmse, rel=1e-9)
    assert metrics["smoothing"]["raw_ate_rmse"] == pytest.approx(ate(gt, raw, align="se3").rmse, rel=1e-9)
    r_final = rpe(gt, final, delta=1, delta_unit="frames").trans_rmse
    r_raw = rpe(gt, raw, delta=1, delta_unit="frames").trans_rmse
    assert r_final < r_raw


def test_frames_without_measurements_are_bridged_by_the_prior(rng):
    """Lost frames (no measurement) between tracked ones: the prior carries the path across."""
    t, p = _truth(200, rng)
    mi, mj, d, W, kf = _measure(t, p, rng)
    gap = (mj >= 90) & (mj < 100) & ~np.isin(mj, kf)
    res = smooth_positions(t, mi[~gap], mj[~gap], d[~gap], W[~gap], kf, p[kf], 0.01, ACCEL_TIME)
    full = smooth_positions(t, mi, mj, d, W, kf, p[kf], 0.01, ACCEL_TIME)
    inside = np.arange(90, 100)[~np.isin(np.arange(90, 100), kf)]
    assert np.all(np.isfinite(res.positions))
    # 1/3 s without measurements on a path moving ~0.2 m/s: 7.2 mm off there, against 6.0 mm
    # with the (7.5 mm noisy) measurements
    err_gap, err_full = _rms(res.positions[inside] - p[inside]), _rms(full.positions[inside] - p[inside])
    assert err_gap < 0.01 and err_gap < 1.5 * err_full
