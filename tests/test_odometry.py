"""dynslam.odometry: exact recovery on rendered frames, masking, failure detection, information."""

from __future__ import annotations

import numpy as np
import pytest

from dynslam.config import OdometryConfig
from dynslam.errors import ConfigError, InputError
from dynslam.geometry import inverse, rotation_angle, se3_exp, se3_log
from dynslam.odometry import _dvo_linearize, _kernels, make_odometry
from dynslam.types import CameraIntrinsics, RGBDFrame

# Half VGA keeps the tests fast; the method does not depend on the image size.
CAM = CameraIntrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
ROOM = ((-2.0, 2.0), (-1.5, 1.5), (-1.0, 3.0))


def _texture(points: np.ndarray, seed: int) -> np.ndarray:
    """Smooth random texture on 3D points: a sum of 12 random plane waves."""
    r = np.random.default_rng(seed)
    out = np.zeros(points.shape[:-1])
    for k in range(12):
        f = r.normal(size=3) * r.uniform(2.0, 12.0)
        out += np.sin(points @ f + r.uniform(0.0, 2 * np.pi)) / (1.0 + 0.3 * k)
    return out


def render_room(T_world_cam: np.ndarray, cam: CameraIntrinsics = CAM, seed: int = 0, index: int = 0,
                box=None) -> tuple[RGBDFrame, np.ndarray]:
    """Ray-cast a textured box-shaped room (inside view) and optionally an object.

    box: None or (T_world_obj, half_size, seed): a textured axis-aligned cube in object
    coordinates. Returns the frame and the object's pixel mask.
    """
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)  # z = 1: s is depth
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = rays @ R.T
    depth = np.full(u.shape, np.inf)
    for ax in range(3):
        for bound in ROOM[ax]:
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (bound - t[ax]) / d[..., ax]
            depth = np.minimum(depth, np.where(s > 0, s, np.inf))
    gray = 0.5 + 0.12 * _texture(t + d * depth[..., None], seed)
    mask = np.zeros(u.shape, dtype=bool)
    if box is not None:
        T_world_obj, half, obj_seed = box
        T_obj_cam = inverse(T_world_obj) @ T_world_cam
        o = T_obj_cam[:3, 3]
        do = rays @ T_obj_cam[:3, :3].T
        # slab method for the ray/cube intersection
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / do
            t2 = (half - o) / do
        tnear = np.nanmax(np.minimum(t1, t2), axis=-1)
        tfar = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tnear <= tfar) & (tnear > 0) & (tnear < depth)
        depth = np.where(hit, tnear, depth)
        gray = np.where(hit, 0.5 + 0.2 * _texture(o + do * tnear[..., None], obj_seed), gray)
        mask = hit
    g8 = (np.clip(gray, 0.0, 1.0) * 255).round().astype(np.uint8)
    frame = RGBDFrame(index, index / 30.0, np.repeat(g8[..., None], 3, axis=2), depth.astype(np.float32))
    return frame, mask


def _cfg(**kw) -> OdometryConfig:
    cfg = OdometryConfig()
    cfg.levels = 3
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = inverse(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(rotation_angle(E[:3, :3]))


XI = np.array([0.01, -0.02, 0.005, 0.02, -0.01, 0.03])  # ~1.3 deg, 3.7 cm


def test_recovers_known_motion_exactly():
    odo = make_odometry(_cfg(), CAM)
    T_true = se3_exp(XI)
    ref, _ = render_room(np.eye(4))
    cur, _ = render_room(T_true)
    est = odo.track(odo.prepare(ref), odo.prepare(cur))
    dt, dr = _errors(est.T_ref_cur, T_true)
    assert est.ok and est.converged, est.reason
    assert dt < 5e-4 and dr < 2e-4, (dt, dr)
    assert est.valid_fraction > 0.8
    # The reverse problem gives the inverse motion.
    back = odo.track(odo.prepare(cur), odo.prepare(ref))
    dt, dr = _errors(back.T_ref_cur, inverse(T_true))
    assert dt < 5e-4 and dr < 2e-4, (dt, dr)


@pytest.mark.parametrize("depth_noise", ["quadratic", "quadratic-far"])
def test_depth_noise_models_recover_known_motion_exactly(depth_noise):
    # a view into a corner of the room: depths 1.5-3.0 m, so the whitening differs per point
    T0 = se3_exp(np.array([0.1, 0.6, 0.0, 0.3, 0.2, 0.5]))
    ref, _ = render_room(T0)
    cur, _ = render_room(T0 @ se3_exp(XI))
    odo = make_odometry(_cfg(depth_noise=depth_noise), CAM)
    pref = odo.prepare(ref)
    est = odo.track(pref, odo.prepare(cur))
    dt, dr = _errors(est.T_ref_cur, se3_exp(XI))
    assert est.ok and est.converged, est.reason
    assert dt < 1e-4 and dr < 2e-5, (dt, dr)
    # the kernel's floor: 1/Z^2 everywhere, or only beyond the median depth of the level's points
    z = odo._selection(pref.levels[0])[0][:, 2]
    from dynslam import odometry as O

    floor = O._depth_floor(depth_noise, odo._selection(pref.levels[0])[0])
    if depth_noise == "quadratic":
        assert 0.0 < floor < z.min()
    else:
        assert floor == np.median(z) and 2.2 < floor < 2.6
    assert O._depth_floor("constant", z[:, None].repeat(3, 1)) == 0.0


def test_initial_guess_and_prior_do_not_bias_a_well_constrained_estimate():
    odo = make_odometry(_cfg(), CAM)
    T_true = se3_exp(XI)
    ref, _ = render_room(np.eye(4))
    cur, _ = render_room(T_true)
    guess = T_true @ se3_exp(np.array([0.005, -0.004, 0.003, 0.01, 0.01, -0.01]))
    est = odo.track(odo.prepare(ref), odo.prepare(cur), T_init=guess)
    dt, dr = _errors(est.T_ref_cur, T_true)
    assert dt < 5e-4 and dr < 2e-4, (dt, dr)


def _moving_box_frames(obj_seed: int, obj_shift: float):
    """Reference/current frames where a cube moves independently of the camera."""
    T_true = se3_exp(XI)
    box_ref = (se3_exp(np.array([0, 0, 0, 0.25, 0.1, 1.6])), 0.35, obj_seed)
    box_cur = (se3_exp(np.array([0.2, 0.3, 0, 0.25 + obj_shift, 0.1 - obj_shift, 1.6])), 0.35, obj_seed)
    ref, mref = render_room(np.eye(4), box=box_ref)
    cur, mcur = render_room(T_true, box=box_cur, index=1)
    return T_true, ref, mref, cur, mcur


def test_masked_pixels_never_enter_the_cost():
    odo = make_odometry(_cfg(), CAM)
    T_true, ref, mref, cur, mcur = _moving_box_frames(obj_seed=5, obj_shift=0.15)
    assert 0.1 < mref.mean() < 0.4 and 0.1 < mcur.mean() < 0.4
    masked = odo.track(odo.prepare(ref, mref), odo.prepare(cur, mcur))
    dt, dr = _errors(masked.T_ref_cur, T_true)
    assert masked.ok and dt < 2e-3 and dr < 1e-3, (dt, dr)
    # Other content under the same masks (different texture, moved further) changes nothing at all.
    _, ref2, _, cur2, _ = _moving_box_frames(obj_seed=9, obj_shift=0.15)
    ref2 = RGBDFrame(0, 0.0, np.where(mref[..., None], 255 - ref2.rgb, ref.rgb), np.where(mref, 0.5, ref.depth))
    cur2 = RGBDFrame(1, 1 / 30, np.where(mcur[..., None], cur2.rgb // 2, cur.rgb), np.where(mcur, 9.0, cur.depth))
    again = odo.track(odo.prepare(ref2, mref), odo.prepare(cur2, mcur))
    np.testing.assert_array_equal(again.T_ref_cur, masked.T_ref_cur)
    np.testing.assert_array_equal(again.information, masked.information)
    # Without the mask the moving cube pulls the estimate away.
    unmasked = odo.track(odo.prepare(ref), odo.prepare(cur))
    dt_u, dr_u = _errors(unmasked.T_ref_cur, T_true)
    assert dt_u > 5 * max(dt, 1e-3) or dr_u > 5 * max(dr, 5e-4), (dt_u, dr_u, dt, dr)


def test_depth_taken_at_another_instant_is_compensated():
    """Depth rendered from a slightly different pose than colour (unsynchronised sensor): with
    T_color_depth given, the motion is recovered exactly; ignoring it biases the estimate."""
    odo = make_odometry(_cfg(), CAM)
    T_true = se3_exp(XI)
    T_cd = {0: se3_exp(np.array([0.0, 0.008, 0.0, 0.0, 0.0, 0.0])),
            1: se3_exp(np.array([0.0, -0.006, 0.003, 0.002, 0.0, 0.0]))}

    def frame(T_world_cam, k):
        colour, _ = render_room(T_world_cam, index=k)
        depth, _ = render_room(T_world_cam @ T_cd[k], index=k)
        return RGBDFrame(k, k / 30, colour.rgb, depth.depth, depth_timestamp=k / 30 + 0.01)

    ref, cur = frame(np.eye(4), 0), frame(T_true, 1)
    fixed = odo.track(odo.prepare(ref, None, T_cd[0]), odo.prepare(cur, None, T_cd[1]))
    dt, dr = _errors(fixed.T_ref_cur, T_true)
    assert dt < 5e-4 and dr < 2e-4, (dt, dr)
    ignored = odo.track(odo.prepare(ref), odo.prepare(cur))
    assert _errors(ignored.T_ref_cur, T_true)[0] > 0.01


def _rolling_shutter_frame(T_world_cam, velocity, readout, k):
    """A frame whose row v is rendered from T_world_cam exp((v - cy) / H * readout * velocity)
    (each row by a one-row camera with the principal point moved to it)."""
    h = CAM.height
    rows = []
    for v in range(h):
        tau = (v - CAM.cy) / h * readout
        row_cam = CameraIntrinsics(CAM.fx, CAM.fy, CAM.cx, CAM.cy - v, CAM.width, 1)
        rows.append(render_room(T_world_cam @ se3_exp(tau * np.asarray(velocity)), cam=row_cam, index=k)[0])
    return RGBDFrame(k, k / 30, np.concatenate([f.rgb for f in rows]), np.concatenate([f.depth for f in rows]))


def test_rolling_shutter_frames_are_recovered_with_the_velocities():
    """Both frames rolling shutter (30 ms readout) while the camera turns at ~60 deg/s and speeds
    up between them: with the velocities (fixed, or the current one from its own motion since a
    previous frame) the motion is recovered; a global-shutter model is biased by the skew."""
    from dynslam.odometry import CameraMotion

    xi_ref = np.array([0.6, -0.9, 0.3, 0.2, -0.1, 0.15])   # rad/s, m/s
    xi_cur = np.array([1.1, -0.3, -0.2, -0.1, 0.2, 0.3])
    T_true = se3_exp(XI)
    ref = _rolling_shutter_frame(np.eye(4), xi_ref, 0.03, 0)
    cur = _rolling_shutter_frame(T_true, xi_cur, 0.03, 1)
    odo = make_odometry(_cfg(rolling_shutter_ms=30.0), CAM)
    pr, pc = odo.prepare(ref), odo.prepare(cur)
    fixed = odo.track(pr, pc, motion=CameraMotion(xi_ref, cur_velocity=xi_cur))
    dt_prev = 1 / 30
    own = odo.track(pr, pc, motion=CameraMotion(xi_ref, T_ref_prev=T_true @ se3_exp(-dt_prev * xi_cur), dt=dt_prev))
    glob = odo.track(pr, pc)
    e_fixed, e_own, e_glob = (_errors(e.T_ref_cur, T_true) for e in (fixed, own, glob))
    assert fixed.ok and own.ok
    assert e_fixed[0] < 5e-4 and e_fixed[1] < 2e-4, e_fixed  # as exact as a global-shutter pair
    assert e_own[0] < 5e-4 and e_own[1] < 2e-4, e_own
    assert e_glob[0] > 10 * e_fixed[0] and e_glob[0] > 5e-3, (e_glob, e_fixed)
    # rolling_shutter_ms = 0 ignores the velocities: the global-shutter estimate, bit for bit
    off = make_odometry(_cfg(), CAM).track(pr, pc, motion=CameraMotion(xi_ref, cur_velocity=xi_cur))
    np.testing.assert_array_equal(off.T_ref_cur, glob.T_ref_cur)


def test_a_looser_threshold_on_the_coarse_levels_saves_iterations_not_accuracy():
    """odometry.epsilon_level_scale 2: level l stops at epsilon * 2^l (its pixels are 2^l wider);
    the finest level still converges to the same pose."""
    T_true = se3_exp(XI)
    ref, _ = render_room(np.eye(4))
    cur, _ = render_room(T_true)
    ests = []
    for scale in (1.0, 2.0):
        odo = make_odometry(_cfg(levels=4, epsilon_level_scale=scale), CAM)
        ests.append(odo.track(odo.prepare(ref), odo.prepare(cur)))
    for est in ests:
        dt, dr = _errors(est.T_ref_cur, T_true)
        assert est.ok and dt < 5e-4 and dr < 2e-4, (dt, dr)
    assert ests[1].iterations < ests[0].iterations, (ests[1].iterations, ests[0].iterations)


def test_no_valid_depth_is_a_detected_failure():
    odo = make_odometry(_cfg(), CAM)
    ref, _ = render_room(np.eye(4))
    cur, _ = render_room(se3_exp(XI))
    empty = RGBDFrame(1, 0.1, cur.rgb, np.zeros_like(cur.depth))
    for a, b in ((ref, empty), (empty, ref)):
        est = odo.track(odo.prepare(a), odo.prepare(b))
        assert not est.ok
        assert "valid" in est.reason
        assert np.all(est.information == 0)
    # An all-dynamic mask is the same failure.
    full = np.ones(ref.depth.shape, dtype=bool)
    est = odo.track(odo.prepare(ref), odo.prepare(cur, full))
    assert not est.ok and "valid" in est.reason
    # Depth beyond the configured range counts as missing.
    far = make_odometry(_cfg(), CAM, depth_range=(0.1, 0.5))
    assert not far.track(far.prepare(ref), far.prepare(cur)).ok


def test_textureless_flat_scene_is_not_ok():
    """A uniform wall constrains only 3 of 6 directions: the verdict must say so, not guess."""
    odo = make_odometry(_cfg(), CAM)
    flat = RGBDFrame(0, 0.0, np.full((240, 320, 3), 128, np.uint8), np.full((240, 320), 2.0, np.float32))
    est = odo.track(odo.prepare(flat), odo.prepare(flat))
    assert not est.ok


def test_information_is_symmetric_positive_definite_and_scales():
    ref, _ = render_room(np.eye(4))
    cur, _ = render_room(se3_exp(XI))
    odo = make_odometry(_cfg(), CAM)
    est = odo.track(odo.prepare(ref), odo.prepare(cur))
    info = est.information
    assert info.shape == (6, 6)
    np.testing.assert_allclose(info, info.T, rtol=0, atol=1e-9 * np.abs(info).max())
    assert np.linalg.eigvalsh(info)[0] > 0
    half = make_odometry(_cfg(information_scale=0.5), CAM).track(odo.prepare(ref), odo.prepare(cur))
    np.testing.assert_allclose(half.information, 0.5 * info, rtol=1e-9)


def test_information_is_the_curvature_of_the_cost_in_the_right_perturbation():
    """Perturb the result as T_ref_cur exp(eps) along the weakest and strongest eigen-directions
    of the information: the robust cost must rise about 1/2 eps^T I eps / n in both."""
    ref_f, _ = render_room(np.eye(4))
    cur_f, _ = render_room(se3_exp(XI))
    odo = make_odometry(_cfg(epsilon=1e-8, iterations=60), CAM)  # at the optimum: the curvature is at stake
    ref, cur = odo.prepare(ref_f), odo.prepare(cur_f)
    est = odo.track(ref, cur)
    pts, intens = odo._selection(ref.levels[0])
    level = cur.levels[0]

    def cost(T_ref_cur, Sigma):
        T = inverse(T_ref_cur)
        H, g, c_before, c, n, S = _kernels()(pts, intens, T[:3, :3].copy(), T[:3, 3].copy(), level.cam.fx,
                                             level.cam.fy, level.cam.cx, level.cam.cy, level.gray.shape[1],
                                             level.gray.shape[0], level.stack, level.blocked, Sigma, True, 5.0, 3,
                                             True, False, False, np.eye(3), np.zeros(3), False, np.zeros(7))
        return c_before, n, S

    _, n, Sigma = cost(est.T_ref_cur, np.eye(2))
    c0, n, _ = cost(est.T_ref_cur, Sigma)
    w, V = np.linalg.eigh(est.information)
    for k in (0, 5):
        eps = V[:, k] * 0.5 / np.sqrt(w[k])  # half a standard deviation
        # the mean of +eps and -eps cancels what remains of the gradient
        c1 = 0.5 * (cost(est.T_ref_cur @ se3_exp(eps), Sigma)[0] + cost(est.T_ref_cur @ se3_exp(-eps), Sigma)[0])
        # IRLS curvature of the t cost: d2/de2 mean log(1 + m/nu) ~ (2/(nu+2)) * e^T H e / n at the
        # optimum, with H = sum w J^T Sigma^-1 J (weights (nu+2)/(nu+m)).
        predicted = 0.5 * (2.0 / (5.0 + 2.0)) * float(eps @ est.information @ eps) / n
        # (the IRLS matrix omits the t-cost's negative curvature term, so it over-predicts a bit)
        assert 0.15 * predicted < c1 - c0 < 2.0 * predicted, (k, c1 - c0, predicted)
    # The same test rejects the wrong conventions: translation first, or the left perturbation.
    swap = np.r_[3:6, 0:3]
    eps = V[:, 0] * 0.5 / np.sqrt(w[0])
    predicted = (1.0 / 7.0) * float(eps @ est.information @ eps) / n
    for T_wrong in (est.T_ref_cur @ se3_exp(eps[swap]), se3_exp(eps) @ est.T_ref_cur):
        plus = cost(T_wrong, Sigma)[0]
        assert not (0.15 * predicted < plus - c0 < 2.0 * predicted), (plus - c0, predicted)


def test_compiled_kernel_matches_python():
    ref_f, _ = render_room(np.eye(4))
    cur_f, _ = render_room(se3_exp(XI))
    odo = make_odometry(_cfg(), CAM)
    ref, cur = odo.prepare(ref_f), odo.prepare(cur_f)
    pts, intens = odo._selection(ref.levels[1])
    pts, intens = pts[::10].copy(), intens[::10].copy()
    level = cur.levels[1]
    T = inverse(se3_exp(XI * 0.8))
    args = (pts, intens, T[:3, :3].copy(), T[:3, 3].copy(), level.cam.fx, level.cam.fy, level.cam.cx,
            level.cam.cy, level.gray.shape[1], level.gray.shape[0], level.stack, level.blocked, np.eye(2) * 0.01,
            True, 5.0, 3, True, True, True, se3_exp(np.array([0.0, 0.01, 0.0, 0.01, 0.0, 0.0]))[:3, :3], np.array([0.01, 0, 0.0]),
            1.0)
    # without and with the rolling-shutter row (30 ms readout, 1 rad/s and 0.2 m/s)
    for rs in (np.zeros(7), np.array([0.03 / level.gray.shape[0], 0.5, -0.8, 0.3, 0.2, 0.05, -0.1])):
        fast = _kernels()(*args, rs)
        slow = _dvo_linearize(*args, rs)
        assert fast[4] == slow[4] and fast[4] > 100
        for a, b in zip(fast, slow):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_bad_inputs_raise():
    odo = make_odometry(_cfg(), CAM)
    frame, _ = render_room(np.eye(4))
    with pytest.raises(InputError, match="dynamic mask"):
        odo.prepare(frame, np.zeros((10, 10), bool))
    small = RGBDFrame(0, 0.0, frame.rgb[:100], frame.depth[:100])
    with pytest.raises(InputError, match="expected"):
        odo.prepare(small)
    with pytest.raises(ConfigError, match="pipeline"):
        make_odometry(_cfg(method="groundtruth"), CAM)


def test_open3d_baseline_recovers_motion_and_uses_the_mask():
    # (point-to-plane alone is degenerate here: the rendered view is mostly one wall)
    odo = make_odometry(_cfg(method="open3d-hybrid"), CAM)
    T_true, ref, mref, cur, mcur = _moving_box_frames(obj_seed=5, obj_shift=0.15)
    est = odo.track(odo.prepare(ref, mref), odo.prepare(cur, mcur))
    dt, dr = _errors(est.T_ref_cur, T_true)
    assert est.ok and dt < 2e-3 and dr < 2e-3, (dt, dr)
    unmasked = odo.track(odo.prepare(ref), odo.prepare(cur))
    assert _errors(unmasked.T_ref_cur, T_true)[0] > 5 * dt
    info = est.information
    assert np.allclose(info, info.T) and np.linalg.eigvalsh(info)[0] > 0
    empty = RGBDFrame(1, 0.1, cur.rgb, np.zeros_like(cur.depth))
    assert not odo.track(odo.prepare(ref), odo.prepare(empty)).ok


def test_compiled_level_loop_helpers_match_geometry():
    """The compiled Gauss-Newton loop's SE(3) exp/log and linear solve equal dynslam.geometry's
    and numpy's, including the small-angle and near-pi branches."""
    from dynslam import odometry as O
    from dynslam.geometry import se3_log

    O._level_kernel()
    rng = np.random.default_rng(3)
    for scale in (1e-9, 1e-5, 1e-2, 0.5, 3.1):
        for _ in range(5):
            xi = rng.normal(size=6)
            xi[:3] *= scale / np.linalg.norm(xi[:3])
            np.testing.assert_allclose(O._nb_se3_exp(xi), se3_exp(xi), rtol=1e-12, atol=1e-14)
            T = se3_exp(xi)
            np.testing.assert_allclose(O._nb_se3_log(T), se3_log(T), rtol=1e-9, atol=1e-12)
    A = rng.normal(size=(6, 6))
    A = A @ A.T + np.eye(6)
    b = rng.normal(size=6)
    x, ok = O._nb_solve(A, b)
    assert ok
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10)
    assert not O._nb_solve(np.zeros((6, 6)), b)[1]


def test_a_second_prepare_with_a_grown_mask_is_bit_identical_to_a_fresh_one():
    """The mask-independent part of the last frame is cached (the pipeline prepares each frame
    again after the motion check); what comes out must not differ by a bit from a fresh prepare."""
    _, ref, mref, cur, mcur = _moving_box_frames(obj_seed=5, obj_shift=0.15)
    grown = mcur.copy()
    grown[40:90, 30:200] = True  # more pixels, at every level's scale
    odo = make_odometry(_cfg(levels=4), CAM)
    first = odo.prepare(cur, mcur)
    again = odo.prepare(cur, grown)
    fresh = make_odometry(_cfg(levels=4), CAM).prepare(cur, grown)
    assert again.levels[0].gray is first.levels[0].gray  # the cache was used
    assert again.valid_fraction == fresh.valid_fraction < first.valid_fraction
    for a, b in zip(again.levels, fresh.levels):
        assert a.cam == b.cam
        for name in ("gray", "depth", "usable", "stack", "blocked"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y, err_msg=name)
        for x, y in zip(odo._selection(a), odo._selection(b)):
            np.testing.assert_array_equal(x, y)
    # Any sequence of masks on the same frame (grown, shrunk, at the image's top and bottom rows,
    # none, the same again) gives the fresh preparation bit for bit, at every (lazily built) level.
    edge = grown.copy()
    edge[:3, 100:140] = True
    edge[-2:, :20] = True
    for m in (edge, mcur, None, None, grown, np.ones_like(grown)):
        again = odo.prepare(cur, m)
        fresh = make_odometry(_cfg(levels=4), CAM).prepare(cur, m)
        assert again.valid_fraction == fresh.valid_fraction
        for a, b in zip(again.levels, fresh.levels):
            for name in ("depth", "usable", "stack", "blocked"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # Another frame object is prepared from scratch, not served from the cache.
    other = odo.prepare(ref, mref)
    assert other.levels[0].gray is not first.levels[0].gray
    np.testing.assert_array_equal(other.levels[1].stack, make_odometry(_cfg(levels=4), CAM).prepare(ref, mref).levels[1].stack)


def _old_masked_stack(level) -> np.ndarray:
    """The stack as the code before 2026-12-17 built it for each mask: NaN'd depth wherever the
    pixel is not usable, then the depth Sobel of that (the reference for the blocked map)."""
    import cv2

    h, w = level.gray.shape
    st = level.stack.reshape(h, w, 6)
    zn = np.where(level.usable, st[..., 1], np.float32(np.nan))
    zx = cv2.Sobel(zn, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    zy = cv2.Sobel(zn, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return cv2.merge([st[..., 0], zn, st[..., 2], st[..., 3], zx, zy]).reshape(h * w, 6)


def test_blocked_map_equals_nan_in_the_masked_depth():
    """The mask no longer goes into the stack: the frame's stack plus the blocked map must drop
    exactly the samples that NaN'ing the masked depth before the Sobel dropped, and keep the same
    bits in every other one (masks touching every border and corner, holes in the depth, every level)."""
    from dynslam import odometry as O

    _, ref, mref, cur, mcur = _moving_box_frames(obj_seed=5, obj_shift=0.15)
    holes = cur.depth.copy()
    holes[100:104, 50:200] = 0.0
    holes[:, 300:] = 0.0
    holes[0, :] = 0.0
    cur = RGBDFrame(cur.index, cur.timestamp, cur.rgb, holes)
    rng = np.random.default_rng(4)
    corners = np.zeros_like(mcur)
    corners[:2, :2] = corners[-1:, -3:] = corners[:5, -1:] = corners[-4:, :1] = True
    blobs = rng.random(mcur.shape) > 0.995
    odo = make_odometry(_cfg(levels=4), CAM)
    checked = 0
    for m in (mcur, corners, blobs, mcur | corners):
        prep = odo.prepare(cur, m)
        for level in prep.levels:
            assert level.blocked.size == level.usable.size
            old = _old_masked_stack(level)
            old_bad = np.isnan(old[:, 1]) | np.isnan(old[:, 4]) | np.isnan(old[:, 5])
            s = level.stack
            new_bad = np.isnan(s[:, 1]) | np.isnan(s[:, 4]) | np.isnan(s[:, 5]) | (level.blocked != 0)
            np.testing.assert_array_equal(new_bad, old_bad)
            assert np.array_equal(s[~new_bad].view(np.uint32), old[~old_bad].view(np.uint32))
            checked += int(np.count_nonzero(level.blocked))
        # and the kernel: the same sums from (stack, blocked) as from the old stack
        lvl = prep.levels[1]
        pts, intens = odo._selection(odo.prepare(ref, mref).levels[1])
        T = inverse(se3_exp(XI * 0.9))
        args = (pts, intens, T[:3, :3].copy(), T[:3, 3].copy(), lvl.cam.fx, lvl.cam.fy, lvl.cam.cx, lvl.cam.cy,
                lvl.gray.shape[1], lvl.gray.shape[0])
        rest = (np.eye(2) * 0.01, True, 5.0, 3, True, False, False, np.eye(3), np.zeros(3), 0.0, np.zeros(7))
        new = _kernels()(*args, lvl.stack, lvl.blocked, *rest)
        before = _kernels()(*args, _old_masked_stack(lvl), O._NO_BLOCK, *rest)
        slow = _dvo_linearize(*args, lvl.stack, lvl.blocked, *rest)
        assert new[4] == before[4] == slow[4] > 100
        for a, b in zip(new, before):
            assert np.array_equal(a, b)
    assert checked > 1000
    # nothing masked: no blocked map, the frame's stack as it is
    masked = odo.prepare(cur, mcur)
    plain = odo.prepare(cur, None)
    assert plain.levels[0].blocked.size == 0 and plain.levels[0].stack is masked.levels[0].stack


@pytest.mark.parametrize("warm_levels", [0, 1])
def test_warm_start_converges_to_the_same_pose_in_fewer_iterations(warm_levels):
    """T_start only moves where Gauss-Newton begins: the prior stays on T_init, so the minimum is
    the same one as from the prediction."""
    odo = make_odometry(_cfg(warm_start_levels=warm_levels), CAM)
    T_true, ref, mref, cur, mcur = _moving_box_frames(obj_seed=5, obj_shift=0.15)
    pref = odo.prepare(ref, mref)
    guess = T_true @ se3_exp(np.array([0.02, -0.015, 0.01, 0.03, 0.02, -0.03]))
    first = odo.track(pref, odo.prepare(cur, None), T_init=guess)  # the mover pulls this one
    grown_cur = odo.prepare(cur, mcur)
    cold = odo.track(pref, grown_cur, T_init=guess)
    warm = odo.track(pref, grown_cur, T_init=guess, T_start=first.T_ref_cur)
    assert cold.ok and warm.ok, (cold.reason, warm.reason)
    dt, dr = _errors(warm.T_ref_cur, cold.T_ref_cur)
    assert dt < 2e-4 and dr < 1e-4, (dt, dr)
    dt, dr = _errors(warm.T_ref_cur, T_true)
    assert dt < 2e-3 and dr < 1e-3, (dt, dr)
    # from all levels the coarse ones each take at least one step even from the solution
    assert warm.iterations <= cold.iterations if warm_levels == 0 else warm.iterations < cold.iterations, \
        (warm.iterations, cold.iterations)
    # The plausibility check still measures from the prediction, not from the start.
    far = odo.track(pref, grown_cur, T_init=guess @ se3_exp(np.array([0, 0, 0, 0.8, 0, 0])),
                    T_start=first.T_ref_cur)
    assert not far.ok and "implausible" in far.reason


def test_clean_depth_equals_the_reference_mask_bit_for_bit():
    """_clean_depth (cv2.inRange + copyTo) gives the bits of np.where(isfinite & in range, d, 0):
    NaN, +-inf, -0.0, the range ends and the floats next to them, negative and huge depths."""
    from dynslam.odometry import _clean_depth

    rng = np.random.default_rng(5)
    lo, hi = 0.1, 6.0
    d = rng.normal(2.0, 3.0, (61, 83)).astype(np.float32)
    d[::7, ::5], d[::11, ::3], d[::13, ::2] = np.nan, np.inf, -np.inf
    ends = [lo, hi, np.nextafter(np.float32(lo), np.float32(0)), np.nextafter(np.float32(hi), np.float32(9)),
            np.nextafter(np.float32(lo), np.float32(9)), np.nextafter(np.float32(hi), np.float32(0)), -0.0, 0.0,
            1e-30, 3e38, -5.0]
    d[5, :len(ends)] = ends
    for depth, r in ((d, (lo, hi)), (d.astype(np.float64), (lo, hi)), (np.abs(d), (0.5, 4.0)), (d[::2, ::3], (lo, hi))):
        x = np.asarray(depth, dtype=np.float32)
        ref = np.where(np.isfinite(x) & (x >= r[0]) & (x <= r[1]), x, np.float32(0.0))
        out = _clean_depth(depth, r)
        assert out.dtype == np.float32 and out.shape == x.shape and out.tobytes() == ref.tobytes()
        assert out is not depth
