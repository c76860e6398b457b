"""dynslam.geometry: exp/log round trips, quaternions, SLERP, interpolation, Umeyama.

Reference values come from closed forms (rotations about known axes), from gtsam's Pose3
(whose twist convention, rotation first, dynslam shares), from scipy's Rotation and from evo's
Umeyama implementation.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynslam import geometry as g

# Angles that exercise every branch of so3_log: the Taylor branch, the general formula and the
# near-pi branch, up to one ulp-scale step below pi.
ANGLES = [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 2e-6, 1e-5, 1e-4, 1e-3, 0.1, 1.0, 2.0, 3.0,
          np.pi - 0.2, np.pi - 1e-2, np.pi - 1e-3, np.pi - 1e-4, np.pi - 1e-6, np.pi - 1e-9, np.pi - 1e-12]


def random_axis(rng):
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def random_rotation(rng):
    return g.so3_exp(random_axis(rng) * rng.uniform(0, np.pi))


def random_transform(rng, scale=3.0):
    return g.make_transform(random_rotation(rng), rng.normal(size=3) * scale)


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---- SO(3) / SE(3) -------------------------------------------------------------------------

def test_so3_exp_matches_closed_form_rotation_about_z():
    for angle in (0.0, 0.3, -1.2, np.pi):
        np.testing.assert_allclose(g.so3_exp([0.0, 0.0, angle]), rot_z(angle), atol=1e-15)


@pytest.mark.parametrize("angle", ANGLES)
def test_so3_log_inverts_exp_at_every_angle(rng, angle):
    for _ in range(40):
        w = random_axis(rng) * angle
        R = g.so3_exp(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(g.so3_log(R), w, atol=1e-12, rtol=0)
        assert g.rotation_angle(R) == pytest.approx(angle, abs=1e-12)


def test_so3_log_at_exactly_pi_gives_a_valid_rotation_vector():
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        w = g.so3_log(R)
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-15)
        np.testing.assert_allclose(g.so3_exp(w), R, atol=1e-15)
    # A half turn about a diagonal axis.
    a = np.array([1.0, 2.0, -2.0]) / 3.0
    R = 2.0 * np.outer(a, a) - np.eye(3)
    w = g.so3_log(R)
    np.testing.assert_allclose(np.abs(w), np.abs(a) * np.pi, atol=1e-14)
    np.testing.assert_allclose(g.so3_exp(w), R, atol=1e-14)


def test_se3_exp_log_agree_with_gtsam_pose3(rng):
    gtsam = pytest.importorskip("gtsam")
    for angle in (0.0, 1e-7, 1e-3, 0.7, 2.5, np.pi - 1e-5):
        xi = np.concatenate([random_axis(rng) * angle, rng.normal(size=3)])
        T = g.se3_exp(xi)
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-12)
        np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-9)
        np.testing.assert_allclose(g.se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-8)


def test_adjoint_moves_twists_between_frames(rng):
    gtsam = pytest.importorskip("gtsam")
    for _ in range(10):
        T = random_transform(rng)
        xi = rng.normal(size=6) * 0.5
        lhs = g.se3_exp(g.adjoint(T) @ xi)
        rhs = T @ g.se3_exp(xi) @ g.inverse(T)
        np.testing.assert_allclose(lhs, rhs, atol=1e-10)
        np.testing.assert_allclose(g.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)


def test_inverse_transform_points_and_orthonormalize(rng):
    T = random_transform(rng)
    np.testing.assert_allclose(T @ g.inverse(T), np.eye(4), atol=1e-14)
    p = rng.normal(size=(20, 3))
    np.testing.assert_allclose(g.transform_points(g.inverse(T), g.transform_points(T, p)), p, atol=1e-12)
    noisy = T[:3, :3] + rng.normal(size=(3, 3)) * 1e-6
    R = g.orthonormalize(noisy)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.abs(R - T[:3, :3]).max() < 1e-5


# ---- quaternions ----------------------------------------------------------------------------

def test_quaternion_of_known_rotation():
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z, (x, y, z, w)
    R = g.quat_xyzw_to_matrix(q)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(g.matrix_to_quat_xyzw(rot_z(np.pi / 2)), q, atol=1e-15)
    # Not normalised: the reader normalises, as the TUM tools do.
    np.testing.assert_allclose(g.quat_xyzw_to_matrix(3.0 * q), R, atol=1e-15)


@pytest.mark.parametrize("angle", ANGLES)
def test_quaternion_round_trip_and_sign(rng, angle):
    scipy_rot = pytest.importorskip("scipy.spatial.transform").Rotation
    Rs = np.array([g.so3_exp(random_axis(rng) * angle) for _ in range(30)])
    q = g.matrix_to_quat_xyzw(Rs)
    assert q.shape == (30, 4)
    assert np.all(q[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(g.quat_xyzw_to_matrix(q), Rs, atol=1e-14)
    ref = scipy_rot.from_matrix(Rs).as_quat()  # scipy is (x, y, z, w) too, sign arbitrary
    ref *= np.where(ref[:, 3:] < 0, -1.0, 1.0)
    if angle < np.pi - 1e-6:  # at pi, w = 0 and both signs are right
        np.testing.assert_allclose(q, ref, atol=1e-12)
    else:
        dots = np.abs(np.sum(q * ref, axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-12)


def test_quaternion_of_each_shepperd_branch():
    # trace > 0, and each of the three diagonal-dominant branches (half turns about x, y, z).
    for R in (rot_z(0.1), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        np.testing.assert_allclose(g.quat_xyzw_to_matrix(g.matrix_to_quat_xyzw(R)), R, atol=1e-15)


# ---- SLERP and interpolation ------------------------------------------------------------------

def test_slerp_turns_at_constant_rate_and_takes_the_short_way(rng):
    # 0.01-0.06 rad steps are where a linear (nlerp) shortcut would be off by up to 1e-6 rad.
    for angle in (1e-9, 1e-4, 0.01, 0.05, 0.06, 0.5, 2.0, 3.1):
        a = random_axis(rng)
        R0 = random_rotation(rng)
        q0 = g.matrix_to_quat_xyzw(R0)
        q1 = g.matrix_to_quat_xyzw(R0 @ g.so3_exp(a * angle))
        for alpha in (0.0, 0.25, 0.5, 0.9, 1.0):
            expected = R0 @ g.so3_exp(a * angle * alpha)
            np.testing.assert_allclose(g.quat_xyzw_to_matrix(g.slerp(q0, q1, alpha)), expected, atol=1e-13)
            # -q1 is the same rotation: the result must not take the long way round.
            np.testing.assert_allclose(g.quat_xyzw_to_matrix(g.slerp(q0, -q1, alpha)), expected, atol=1e-13)


def test_interpolate_poses_follows_a_constant_twist(rng):
    T0 = random_transform(rng)
    w = random_axis(rng) * 0.8  # rad/s about a fixed body axis
    v = np.array([0.3, -0.2, 0.5])  # m/s, world frame, constant
    times = np.arange(0.0, 2.0001, 0.1)

    def pose(t):
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ g.so3_exp(w * t)
        T[:3, 3] = T0[:3, 3] + v * t
        return T

    poses = np.array([pose(t) for t in times])
    query = np.array([-0.05, 0.0, 0.03, 0.55, 1.234, 2.0, 2.01])
    out, valid = g.interpolate_poses(times, poses, query, max_gap=0.15)
    assert valid.tolist() == [False, True, True, True, True, True, False]
    for T, t, ok in zip(out, query, valid):
        if ok:
            np.testing.assert_allclose(T, pose(t), atol=1e-12)
        else:
            np.testing.assert_array_equal(T, np.eye(4))
    # A gap longer than max_gap makes the poses inside it invalid.
    keep = (times < 0.75) | (times > 1.25)
    _, valid = g.interpolate_poses(times[keep], poses[keep], np.array([0.7, 1.0, 1.3]), max_gap=0.15)
    assert valid.tolist() == [True, False, True]


def test_interpolate_poses_with_repeated_timestamps():
    times = np.array([0.0, 1.0, 1.0, 2.0])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 1.0, 3.0]
    out, valid = g.interpolate_poses(times, poses, np.array([0.5, 1.0, 1.5]))
    assert valid.all()
    np.testing.assert_allclose(out[:, 0, 3], [0.5, 1.0, 2.0])


# ---- Umeyama --------------------------------------------------------------------------------

@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_a_known_similarity(rng, with_scale):
    src = rng.normal(size=(50, 3)) * 2.0
    R = random_rotation(rng)
    t = rng.normal(size=3) * 5.0
    s = 1.7 if with_scale else 1.0
    dst = s * src @ R.T + t
    R_est, t_est, s_est = g.umeyama(src, dst, with_scale)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-11)
    assert s_est == pytest.approx(s, abs=1e-12)


def test_umeyama_never_returns_a_reflection(rng):
    # A mirrored point set: the best orthogonal matrix is a reflection; Umeyama's S (eq. 39)
    # must turn it into the best rotation.
    src = rng.normal(size=(30, 3)) * [3.0, 2.0, 0.5]
    dst = src * [1.0, 1.0, -1.0]
    R, _, _ = g.umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_umeyama_agrees_with_evo_on_noisy_points(rng):
    evo_geometry = pytest.importorskip("evo.core.geometry")
    src = rng.normal(size=(40, 3))
    dst = 0.8 * src @ random_rotation(rng).T + [1.0, 2.0, 3.0] + rng.normal(size=(40, 3)) * 0.05
    for with_scale in (False, True):
        R, t, s = g.umeyama(src, dst, with_scale)
        R_ref, t_ref, s_ref = evo_geometry.umeyama_alignment(src.T, dst.T, with_scale)
        np.testing.assert_allclose(R, R_ref, atol=1e-12)
        np.testing.assert_allclose(t, t_ref, atol=1e-12)
        assert s == pytest.approx(s_ref, rel=1e-12)


def test_umeyama_rejects_mismatched_shapes():
    with pytest.raises(ValueError):
        g.umeyama(np.zeros((4, 3)), np.zeros((5, 3)))
