"""Offline trajectory smoother: every frame's position from all measurements and a motion prior.

The tracker measures each frame against its keyframe (and each keyframe against the previous one);
the back end optimises the keyframe poses. A frame's pose is then "its keyframe's pose @ its own
measurement", and nothing ties it to the frames before and after it. On fast rotation the
translation of one frame-to-keyframe alignment is poorly observed (a rotation error about x is
almost the same image change as a translation along y), so the per-frame positions scatter by more
than the camera moves between frames (fr1_rpy: 1-frame RPE 6.9 mm for a camera moving 3.5 mm per
frame, whose second difference is 0.9 mm). A handheld camera cannot do that: its acceleration is
bounded. This module solves, once at the end of a run, for all frame positions p_i (rotations are
kept as they are) minimising

    sum_meas  || p_j - p_i - d_ij ||^2_{s W_ij}       the tracker's measurements (world frame)
  + sum_kf    || p_k - c_k ||^2 / sigma_kf^2           the optimised keyframe positions
  + sum_i     || a_i ||^2 / var_i                       the motion prior

with a_i = (p_{i+1} - p_i) / dt_2 - (p_i - p_{i-1}) / dt_1 the change of the mean velocity between
consecutive frame intervals. The prior is white-noise acceleration (the constant-velocity Gaussian
process of Barfoot, Tong, Sarkka, RSS 2014 / Anderson & Barfoot, IROS 2015): acceleration is white
noise of power spectral density q, so velocity is a Wiener process and the difference of its means
over adjacent intervals dt_1, dt_2 has variance q (dt_1 + dt_2) / 3 per axis, which scales the prior
with the real time steps (dropped frames, irregular timestamps). q is set from a physical bound on
handheld acceleration: q = accel_sigma^2 * accel_time, i.e. accel_sigma is the standard deviation
of the acceleration averaged over accel_time seconds (see the config keys).

W_ij is the odometry's information of the translation, marginalised over the rotation (the
Schur complement: on fast rotation the translation is mostly uncertain along the directions a
rotation error can imitate), rotated into the world frame. The dense information treats every
pixel as independent and is too confident by a large, scene-dependent factor, so its overall
scale s is estimated from the data itself: within one keyframe the measured positions' second
differences are the true motion's (prior variance) plus the measurement noise; s is the value at
which their whitened squared norms have the median of a chi-square with 3 degrees of freedom
(robust to the few bad alignments). Outlying measurements are then down-weighted by iterated
reweighting (Cauchy kernel on the whitened residual). The normal equations are sparse and banded
(a measurement spans at most the frames of one keyframe); they are solved with scipy's sparse LU,
in time and memory linear in the number of frames, deterministically.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["SmoothResult", "smooth_positions", "smooth_run", "marginal_translation_information", "estimate_noise_scale"]

# Median of the chi-square distribution with 3 degrees of freedom (the whitened residual of a
# 3-vector): the robust scale estimate matches it.
_CHI2_3_MEDIAN = 2.365973884375338


@dataclass(frozen=True)
class SmoothResult:
    """positions (N, 3): smoothed world positions; noise_scale: the factor s on the measurement
    information (estimated or given); triples: how many within-keyframe second differences the
    estimate of s used; reweighted: measurements with a robust weight below 0.5 at the end."""

    positions: np.ndarray
    noise_scale: float
    triples: int
    reweighted: int


def marginal_translation_information(information: np.ndarray, R_world_cur: np.ndarray) -> np.ndarray:
    """(M, 6, 6) right-perturbation information (rotation first) -> (M, 3, 3) information of the
    frame's world position, the rotation marginalised out (Schur complement).

    With T' = T exp(eps), eps = (w, v), the position moves by R_world_cur v to first order (w does
    not move it), so the position's information is R Lambda_v R^T with Lambda_v the marginal one.
    """
    info = np.asarray(information, dtype=np.float64).reshape(-1, 6, 6)
    A, B, D = info[:, :3, :3], info[:, :3, 3:], info[:, 3:, 3:]
    # Lambda_v = D - B^T A^-1 B; A is positive definite for every accepted estimate.
    marg = D - np.einsum("mji,mjk->mik", B, np.linalg.solve(A, B))
    marg = 0.5 * (marg + np.transpose(marg, (0, 2, 1)))
    R = np.asarray(R_world_cur, dtype=np.float64).reshape(-1, 3, 3)
    return np.einsum("mij,mjk,mlk->mil", R, marg, R)


def _prior_weights(times: np.ndarray, q: float):
    """Rows (i-1, i, i+1) of the motion prior with their coefficients and weights 1 / var."""
    t = np.asarray(times, dtype=np.float64)
    dt = np.diff(t)
    i = np.arange(1, len(t) - 1)
    dt1, dt2 = dt[:-1], dt[1:]
    ok = (dt1 > 0) & (dt2 > 0)
    i, dt1, dt2 = i[ok], dt1[ok], dt2[ok]
    coef = np.stack([1.0 / dt1, -(1.0 / dt1 + 1.0 / dt2), 1.0 / dt2], axis=1)
    weight = 3.0 / (q * (dt1 + dt2))
    return i, coef, weight


def estimate_noise_scale(times, meas_i, meas_j, meas_d, meas_W, q: float) -> tuple[float, int]:
    """Scale s of the measurement information, from within-keyframe second differences.

    For three consecutive frames j-1, j, j+1 measured against the same reference i, the second
    difference of the measured offsets e = (d_{j+1} - d_j) / dt_2 - (d_j - d_{j-1}) / dt_1 is the
    true motion's a_j (variance q (dt_1 + dt_2) / 3 per axis) plus the noise sum_k c_k^2 W_k^-1 / s.
    s is where the median of e^T Cov(e; s)^-1 e equals the chi-square(3) median. Returns (s, number
    of triples); s = 1 when there are fewer than 10 triples.
    """
    t = np.asarray(times, dtype=np.float64)
    order = np.argsort(meas_j, kind="stable")
    mi, mj = np.asarray(meas_i)[order], np.asarray(meas_j)[order]
    d, W = np.asarray(meas_d)[order], np.asarray(meas_W)[order]
    k = np.arange(1, len(mj) - 1)
    same = (mi[k - 1] == mi[k]) & (mi[k + 1] == mi[k]) & (mj[k - 1] == mj[k] - 1) & (mj[k + 1] == mj[k] + 1)
    k = k[same]
    if k.size < 10:
        return 1.0, int(k.size)
    dt1, dt2 = t[mj[k]] - t[mj[k - 1]], t[mj[k + 1]] - t[mj[k]]
    good = (dt1 > 0) & (dt2 > 0)
    k, dt1, dt2 = k[good], dt1[good], dt2[good]
    if k.size < 10:
        return 1.0, int(k.size)
    c0, c1, c2 = 1.0 / dt1, -(1.0 / dt1 + 1.0 / dt2), 1.0 / dt2
    e = c0[:, None] * d[k - 1] + c1[:, None] * d[k] + c2[:, None] * d[k + 1]
    Winv = np.linalg.inv(W)
    S = (c0 ** 2)[:, None, None] * Winv[k - 1] + (c1 ** 2)[:, None, None] * Winv[k] \
        + (c2 ** 2)[:, None, None] * Winv[k + 1]
    P = (q * (dt1 + dt2) / 3.0)[:, None, None] * np.eye(3)

    def median_chi2(log_s: float) -> float:
        C = S / np.exp(log_s) + P
        return float(np.median(np.einsum("mi,mi->m", e, np.linalg.solve(C, e[:, :, None])[:, :, 0])))

    # median_chi2 grows with s (less noise assumed): bisection in log s on a wide bracket.
    lo, hi = -40.0, 40.0
    if median_chi2(lo) >= _CHI2_3_MEDIAN:
        return float(np.exp(lo)), int(k.size)
    if median_chi2(hi) <= _CHI2_3_MEDIAN:
        return float(np.exp(hi)), int(k.size)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if median_chi2(mid) < _CHI2_3_MEDIAN:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi))), int(k.size)


def smooth_positions(times, meas_i, meas_j, meas_d, meas_W, anchor_rows, anchor_positions,
                     anchor_sigma: float, q: float, noise_scale: float | None = None,
                     robust_iterations: int = 3, robust_c: float = 3.0, robust_anchors: bool = False,
                     anchor_information: np.ndarray | None = None) -> SmoothResult:
    """Solve for the positions of N frames (see the module docstring).

    times (N,): seconds, increasing; meas_i, meas_j (M,): row indices, measurement p_j - p_i =
    meas_d (M, 3) with information meas_W (M, 3, 3) (world frame, before the scale s);
    anchor_rows (K,), anchor_positions (K, 3): positions held with std anchor_sigma (m) each (K
    >= 1, else the problem has no gauge); q: the prior's PSD (m^2/s^3); noise_scale: s, or None
    to estimate it. robust_c: Cauchy kernel width on the whitened residual norm.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    t = np.asarray(times, dtype=np.float64)
    N = len(t)
    mi, mj = np.asarray(meas_i, dtype=np.int64), np.asarray(meas_j, dtype=np.int64)
    d = np.asarray(meas_d, dtype=np.float64).reshape(-1, 3)
    W = np.asarray(meas_W, dtype=np.float64).reshape(-1, 3, 3)
    rows_a = np.asarray(anchor_rows, dtype=np.int64)
    c = np.asarray(anchor_positions, dtype=np.float64).reshape(-1, 3)
    if rows_a.size == 0:
        raise ValueError("smooth_positions needs at least one anchor (the problem has no gauge)")
    triples = 0
    if noise_scale is None:
        noise_scale, triples = estimate_noise_scale(t, mi, mj, d, W, q)
    s = float(noise_scale)

    # Constant part of the normal equations: the prior (3x3 blocks = scalar x I, per axis).
    pi, coef, pw = _prior_weights(t, q)
    rows = np.concatenate([pi - 1 + a for a in range(3) for _ in range(3)])
    cols = np.concatenate([pi - 1 + b for _ in range(3) for b in range(3)])
    vals = np.concatenate([pw * coef[:, a] * coef[:, b] for a in range(3) for b in range(3)])
    axis = np.tile(np.arange(3), rows.size)
    H_prior = sp.coo_matrix((np.repeat(vals, 3), (3 * np.repeat(rows, 3) + axis, 3 * np.repeat(cols, 3) + axis)),
                            shape=(3 * N, 3 * N)).tocsr()
    wa = 1.0 / float(anchor_sigma) ** 2
    if anchor_information is None:
        Wa = np.repeat(np.eye(3)[None] * wa, len(rows_a), axis=0)
    else:  # in units of the measurement information: scaled by s like it
        Wa = np.asarray(anchor_information, dtype=np.float64).reshape(-1, 3, 3) * s
    ar = np.broadcast_to(3 * rows_a[:, None, None] + np.arange(3)[None, :, None], (len(rows_a), 3, 3)).ravel()
    ac = np.broadcast_to(3 * rows_a[:, None, None] + np.arange(3)[None, None, :], (len(rows_a), 3, 3)).ravel()

    # Measurement blocks: (i,i) += W, (j,j) += W, (i,j) = (j,i) -= W; b_i -= W d, b_j += W d.
    blk = np.arange(3)
    ri = np.broadcast_to(3 * mi[:, None, None] + blk[None, :, None], (len(mi), 3, 3))
    ci_ = np.broadcast_to(3 * mi[:, None, None] + blk[None, None, :], (len(mi), 3, 3))
    rj = np.broadcast_to(3 * mj[:, None, None] + blk[None, :, None], (len(mj), 3, 3))
    cj = np.broadcast_to(3 * mj[:, None, None] + blk[None, None, :], (len(mj), 3, 3))
    R_idx = np.concatenate([ri, rj, ri, rj]).ravel()
    C_idx = np.concatenate([ci_, cj, cj, ci_]).ravel()

    weights = np.ones(len(mi))
    a_weights = np.ones(len(rows_a))
    x = None
    reweighted = 0
    for it in range(max(1, robust_iterations + 1)):
        Wm = W * (s * weights)[:, None, None]
        V = np.concatenate([Wm, Wm, -Wm, -Wm]).ravel()
        Wak = Wa * a_weights[:, None, None]
        H = (H_prior + sp.coo_matrix((V, (R_idx, C_idx)), shape=(3 * N, 3 * N))
             + sp.coo_matrix((Wak.ravel(), (ar, ac)), shape=(3 * N, 3 * N)))
        Wd = np.einsum("mij,mj->mi", Wm, d)
        b = np.zeros((N, 3))
        np.add.at(b, rows_a, np.einsum("kij,kj->ki", Wak, c))
        np.add.at(b, mi, -Wd)
        np.add.at(b, mj, Wd)
        x = spsolve(H.tocsc(), b.ravel(), permc_spec="MMD_AT_PLUS_A").reshape(N, 3)
        if it == robust_iterations:
            break
        # Cauchy weights on the whitened residual norms (3 dof: ~sqrt(3) for an inlier): a bad
        # frame alignment, or a keyframe the frames around it disagree with, gives way.
        r = x[mj] - x[mi] - d
        chi2 = s * np.einsum("mi,mij,mj->m", r, W, r)
        weights = 1.0 / (1.0 + chi2 / (robust_c ** 2 * 3.0))
        reweighted = int(np.count_nonzero(weights < 0.5))
        if robust_anchors:
            ra = x[rows_a] - c
            chi2_a = np.einsum("ki,kij,kj->k", ra, Wa, ra)
            a_weights = 1.0 / (1.0 + chi2_a / (robust_c ** 2 * 3.0))
            reweighted += int(np.count_nonzero(a_weights < 0.5))
    return SmoothResult(x, s, int(triples), reweighted)


# The prior's power spectral density is q = accel_sigma^2 * ACCEL_TIME: accel_sigma (config) is the
# standard deviation of the acceleration averaged over one frame of a 30 Hz camera.
ACCEL_TIME = 1.0 / 30.0


def smooth_run(trajectory, frame_indices, keyframe_poses: dict, keyframe_frames: dict, measurements, cfg):
    """Smooth a run's trajectory (dynslam.pipeline): positions re-solved, rotations kept.

    trajectory: the run's Trajectory (optimised keyframe pose @ T_kf_cur per processed frame);
    frame_indices: the sequence frame index of each of its rows; keyframe_poses: {id: optimised
    T_world_kf}; keyframe_frames: {id: frame index of the keyframe}; measurements:
    dynslam.tracking.FrameMeasurements; cfg: SmoothingConfig. Returns (Trajectory, SmoothResult),
    or (trajectory, None) when there is nothing to smooth (fewer than 3 frames, no keyframe or no
    measurement in the trajectory).
    """
    from dynslam.types import Trajectory

    times = np.asarray(trajectory.timestamps, dtype=np.float64)
    poses = np.asarray(trajectory.poses, dtype=np.float64)
    row_of = {int(f): r for r, f in enumerate(frame_indices)}
    anchors = sorted((row_of[int(f)], int(k)) for k, f in keyframe_frames.items()
                     if int(f) in row_of and int(k) in keyframe_poses)
    kf_row = {k: r for r, k in anchors}
    use = [m for m in range(len(measurements.frame_index))
           if int(measurements.frame_index[m]) in row_of and int(measurements.ref_keyframe[m]) in kf_row]
    if len(times) < 3 or not anchors or not use:
        return trajectory, None
    ref_ids = measurements.ref_keyframe[use]
    mi = np.array([kf_row[int(k)] for k in ref_ids], dtype=np.int64)
    mj = np.array([row_of[int(f)] for f in measurements.frame_index[use]], dtype=np.int64)
    R_world_ref = np.array([np.asarray(keyframe_poses[int(k)], dtype=np.float64)[:3, :3] for k in ref_ids])
    T = measurements.T_ref_cur[use]
    d = np.einsum("mij,mj->mi", R_world_ref, T[:, :3, 3])
    W = marginal_translation_information(measurements.information[use], R_world_ref @ T[:, :3, :3])
    rows_a = np.array([r for r, _ in anchors], dtype=np.int64)
    c = np.array([np.asarray(keyframe_poses[k], dtype=np.float64)[:3, 3] for _, k in anchors])
    # A keyframe's optimised position is held with the information of the one measurement that
    # placed it (its edge to the previous keyframe; the same scale s applies): the back end's
    # loops add to that, the chain of edges before it takes away. One without an edge of its own
    # (started after tracking loss) gets the median one; the first keyframe is the gauge (the
    # first pose stays where the run put it: identity or the ground truth).
    edge_of = {int(j): m for m, j in enumerate(mj)}
    W_a = np.array([W[edge_of[r]] if r in edge_of else np.full((3, 3), np.nan) for r, _ in anchors])
    have = ~np.isnan(W_a[:, 0, 0])
    if have.any():
        traces = np.trace(W_a[have], axis1=1, axis2=2)
        median = W_a[have][np.argsort(traces, kind="stable")[len(traces) // 2]]
        strongest = float(traces.max())
    else:
        median, strongest = np.median(W, axis=0), float(np.trace(W, axis1=1, axis2=2).max())
    W_a[~have] = median
    first = rows_a == 0
    W_a[first] = np.eye(3) * strongest * 1e6
    q = float(cfg.accel_sigma) ** 2 * ACCEL_TIME
    result = smooth_positions(times, mi, mj, d, W, rows_a, c, 1.0, q,
                              noise_scale=cfg.noise_scale if cfg.noise_scale > 0 else None,
                              robust_iterations=cfg.robust_iterations, robust_anchors=True,
                              anchor_information=W_a * cfg.keyframe_weight)
    if first.any():  # exactly, not to the solver's precision
        positions = result.positions + (c[first][0] - result.positions[0])
        positions[0] = c[first][0]
        result = replace(result, positions=positions)
    out = poses.copy()
    out[:, :3, 3] = result.positions
    return Trajectory(times, out, trajectory.name), result
