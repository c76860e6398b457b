"""SE(3)/SO(3) helpers, quaternions, twists, Umeyama alignment and pose interpolation.

Twist order is rotation first, xi = (w, v), with T = exp(xi) (see dynslam.types).
Quaternions here are (x, y, z, w), as TUM files store them; conversion from files happens in io.
"""

from __future__ import annotations

import numpy as np


def hat(w: np.ndarray) -> np.ndarray:
    """3x3 skew-symmetric matrix of a 3-vector: hat(w) @ p == cross(w, p)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation matrix of the rotation vector w (radians)."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    W = hat(w)
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(theta) / theta * W + (1.0 - np.cos(theta)) / theta**2 * W @ W


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (radians, angle in [0, pi]) of a rotation matrix; accurate near 0 and pi.

    The angle comes from atan2(sin, cos) rather than arccos(cos), which loses half the digits
    near 0 and pi. Near pi the axis is taken from the symmetric part of R,
    (R + R^T) / 2 = cos(theta) I + (1 - cos(theta)) a a^T, and its sign from the antisymmetric
    part (which vanishes at pi, where both signs give the same rotation).
    """
    R = np.asarray(R, dtype=np.float64)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(theta) a
    sin_theta = 0.5 * float(np.linalg.norm(v))
    cos_theta = 0.5 * (float(np.trace(R)) - 1.0)
    theta = float(np.arctan2(sin_theta, cos_theta))
    if theta < 1e-6:
        return 0.5 * (1.0 + theta * theta / 6.0) * v  # theta / (2 sin theta) to second order
    if cos_theta > -0.99:
        return theta / (2.0 * sin_theta) * v
    M = (0.5 * (R + R.T) - cos_theta * np.eye(3)) / (1.0 - cos_theta)  # = a a^T
    k = int(np.argmax(np.diag(M)))
    axis = M[k] / np.sqrt(max(M[k, k], 1e-300))
    axis /= np.linalg.norm(axis)
    if np.dot(axis, v) < 0:
        axis = -axis
    return axis * theta


def _so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3), J(w) = I + (1 - cos t)/t^2 W + (t - sin t)/t^3 W^2 (t = |w|).

    Below 1e-4 rad the closed form cancels catastrophically ((t - sin t) loses ~8 digits), so
    its Taylor series is used; the truncation error there is below 1e-17.
    """
    theta = float(np.linalg.norm(w))
    W = hat(w)
    if theta < 1e-4:
        t2 = theta * theta
        return np.eye(3) + (0.5 - t2 / 24.0) * W + (1.0 / 6.0 - t2 / 120.0) * W @ W
    return (
        np.eye(3)
        + (1.0 - np.cos(theta)) / theta**2 * W
        + (theta - np.sin(theta)) / theta**3 * W @ W
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of the twist xi = (w, v) (rotation first)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    w, v = xi[:3], xi[3:]
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = _so3_left_jacobian(w) @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist (w, v) of a 4x4 transform; inverse of se3_exp."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[:3, :3])
    v = np.linalg.solve(_so3_left_jacobian(w), T[:3, 3])
    return np.concatenate([w, v])


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    T = np.asarray(T, dtype=np.float64)
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of T for rotation-first twists: exp(Ad_T xi) = T exp(xi) T^-1."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = hat(t) @ R
    return A


def rotation_angle(R: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix, in [0, pi].

    atan2(sin, cos) keeps full precision for small angles, where arccos((tr R - 1) / 2) gives
    errors of ~1e-8 rad (it matters for per-frame RPE rotations of a few millidegrees).
    """
    R = np.asarray(R, dtype=np.float64)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0)))


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two poses: the translation length and rotation angle of
    T_a^-1 T_b (T_b seen from T_a)."""
    D = inverse(np.asarray(T_a, dtype=np.float64)) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(rotation_angle(D[:3, :3])))


def pose_moved(T_a: np.ndarray, T_b: np.ndarray, max_translation: float, max_rotation_deg: float) -> bool:
    """True when the two poses differ by more than the translation (m) or rotation (deg) given."""
    metres, degrees = pose_difference(T_a, T_b)
    return metres > max_translation or degrees > max_rotation_deg


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Closest rotation matrix (in the Frobenius sense) to a nearly orthonormal matrix."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# ---- quaternions (x, y, z, w) -------------------------------------------------------------

def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); the quaternion is normalised first.

    Accepts (4,) or (N, 4); returns (3, 3) or (N, 3, 3).
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    q = q.reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R[0] if single else R


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) with w >= 0 of a rotation matrix (Shepperd's method).

    Accepts (3, 3) or (N, 3, 3); returns (4,) or (N, 4). Each matrix uses the branch with the
    largest of (trace, R00, R11, R22), which keeps the square root away from zero
    (S. W. Shepperd, "Quaternion from rotation matrix", J. Guidance and Control 1(3), 1978).
    """
    R = np.asarray(R, dtype=np.float64)
    single = R.ndim == 2
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    # The first branch wins while the trace is positive, as in the classic formulation.
    branch = np.where(tr > 0, 0, 1 + np.argmax(np.stack([m00, m11, m22], axis=1), axis=1))
    q = np.empty((R.shape[0], 4))
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cases = [
            (np.sqrt(np.maximum(tr + 1.0, 0.0)) * 2, lambda s: (d21 / s, d02 / s, d10 / s, 0.25 * s)),
            (np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2, lambda s: (0.25 * s, s01 / s, s02 / s, d21 / s)),
            (np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 0.0)) * 2, lambda s: (s01 / s, 0.25 * s, s12 / s, d02 / s)),
            (np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 0.0)) * 2, lambda s: (s02 / s, s12 / s, 0.25 * s, d10 / s)),
        ]
        for k, (s, parts) in enumerate(cases):
            sel = branch == k
            if np.any(sel):
                q[sel] = np.stack(parts(s), axis=1)[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q[0] if single else q


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (x, y, z, w).

    The angle between the quaternions is taken as 2 atan2(|q1 - q0|, |q1 + q0|), which stays
    accurate for nearly equal quaternions where arccos(q0 . q1) does not; so the exact SLERP
    formula can be used down to tiny angles (no linear fallback, which is off by ~1e-6 rad at
    a 3-degree step).
    """
    q0 = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    q1 = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    if float(np.dot(q0, q1)) < 0.0:  # take the short way round
        q1 = -q1
    theta = 2.0 * float(np.arctan2(np.linalg.norm(q1 - q0), np.linalg.norm(q1 + q0)))
    if theta < 1e-12:
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    q = (np.sin((1.0 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


def interpolate_poses(timestamps: np.ndarray, poses: np.ndarray, query: np.ndarray,
                      max_gap: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Poses at query times: linear in translation, SLERP in rotation.

    timestamps (N,) strictly increasing, poses (N, 4, 4), query (M,).
    Returns (poses (M, 4, 4), valid (M,) bool). A query outside [t0, tN-1], or between two
    samples further apart than ``max_gap`` seconds, is invalid (its pose is identity).
    """
    timestamps = np.asarray(timestamps, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64).reshape(-1)
    out = np.tile(np.eye(4), (query.shape[0], 1, 1))
    valid = np.zeros(query.shape[0], dtype=bool)
    if timestamps.shape[0] == 0:
        return out, valid
    quats = matrix_to_quat_xyzw(poses[:, :3, :3])
    hi = np.searchsorted(timestamps, query, side="left")
    for m, (t, h) in enumerate(zip(query, hi)):
        if h < timestamps.shape[0] and timestamps[h] == t:
            out[m] = poses[h]
            valid[m] = True
            continue
        if h == 0 or h >= timestamps.shape[0]:
            continue
        lo = h - 1
        gap = timestamps[h] - timestamps[lo]
        if max_gap is not None and gap > max_gap:
            continue
        a = (t - timestamps[lo]) / gap
        out[m, :3, :3] = quat_xyzw_to_matrix(slerp(quats[lo], quats[h], a))
        out[m, :3, 3] = (1 - a) * poses[lo, :3, 3] + a * poses[h, :3, 3]
        valid[m] = True
    return out, valid


# ---- alignment ----------------------------------------------------------------------------

def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False):
    """Least-squares similarity transform dst ~ s R src + t.

    S. Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE TPAMI 13(4), 1991. src, dst are (N, 3). Returns (R, t, s).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError("umeyama needs two (N, 3) arrays of the same shape")
    n = src.shape[0]
    mu_src = src.mean(axis=0)  # eq. (34)
    mu_dst = dst.mean(axis=0)  # eq. (35)
    src_c = src - mu_src
    dst_c = dst - mu_dst
    var_src = np.sum(src_c**2) / n  # eq. (36)
    cov = dst_c.T @ src_c / n  # eq. (38)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # eq. (39)
        S[2, 2] = -1.0
    R = U @ S @ Vt  # eq. (40)
    s = float(np.trace(np.diag(D) @ S) / var_src) if with_scale else 1.0  # eq. (42)
    t = mu_dst - s * R @ mu_src  # eq. (41)
    return R, t, s
