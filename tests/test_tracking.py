"""dynslam.tracking / dynslam.keyframes: poses against ground truth, keyframes, loss, checkpoints."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest

from dynslam.config import DynSlamConfig
from dynslam.errors import TrackingError
from dynslam.geometry import inverse, rotation_angle, se3_exp
from dynslam.tracking import Tracker
from dynslam.types import RGBDFrame
from test_odometry import CAM, render_room

STEP = np.array([0.004, -0.006, 0.002, 0.008, -0.004, 0.010])  # per frame: ~0.43 deg, 1.3 cm


def _cfg(**keyframes) -> DynSlamConfig:
    cfg = DynSlamConfig()
    cfg.odometry.levels = 3
    cfg.keyframes.max_translation = 0.05
    for k, v in keyframes.items():
        setattr(cfg.keyframes, k, v)
    return cfg


@pytest.fixture(scope="module")
def sequence():
    """14 rendered frames of a smooth camera motion, with their true poses T_world_cam."""
    poses = [se3_exp(STEP * k) for k in range(14)]
    frames = [render_room(T, index=k)[0] for k, T in enumerate(poses)]
    frames = [RGBDFrame(k, k / 30.0, f.rgb, f.depth) for k, f in enumerate(frames)]
    return frames, poses


def _track(tracker, frames):
    return [tracker.commit(f, None, tracker.estimate(f, None)) for f in frames]


def _err(T_est, T_true):
    E = inverse(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(rotation_angle(E[:3, :3]))


def test_tracker_follows_the_true_motion_with_keyframes(sequence):
    frames, poses = sequence
    steps = _track(Tracker(_cfg(), CAM), frames)
    for step, T in zip(steps, poses):
        dt, dr = _err(step.T_world_cam, T)
        assert dt < 3e-3 and dr < 1.5e-3, (step.frame_index, dt, dr)
        assert not step.lost
    kfs = [s for s in steps if s.new_keyframe is not None]
    assert kfs[0].frame_index == 0 and kfs[0].edge is None and kfs[0].new_keyframe.id == 0
    # 14 frames x 1.3 cm with a new keyframe beyond 5 cm: 3 or 4 keyframes
    assert 3 <= len(kfs) <= 5
    kf_pose = {s.new_keyframe.id: s.new_keyframe.T_world_cam for s in kfs}
    for s in kfs[1:]:
        e = s.edge
        assert (e.prev_id, e.new_id) == (s.new_keyframe.id - 1, s.new_keyframe.id) and e.reliable
        np.testing.assert_allclose(e.T_prev_new, inverse(kf_pose[e.prev_id]) @ kf_pose[e.new_id], atol=1e-9)
        assert np.linalg.eigvalsh(e.information)[0] > 0
        np.testing.assert_array_equal(s.T_kf_cur, np.eye(4))
    for s in steps:
        np.testing.assert_allclose(s.T_world_cam, kf_pose[s.keyframe_id] @ s.T_kf_cur, atol=1e-9)


def test_first_pose_is_the_given_one(sequence):
    frames, poses = sequence
    T0 = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 0.5]))
    steps = _track(Tracker(_cfg(), CAM, T_world_first=T0), frames[:4])
    np.testing.assert_allclose(steps[0].T_world_cam, T0)
    dt, dr = _err(inverse(T0) @ steps[3].T_world_cam, poses[3])
    assert dt < 2e-3 and dr < 1e-3


def test_checkpoint_and_resume_give_identical_poses(sequence):
    frames, _ = sequence
    straight = _track(Tracker(_cfg(), CAM), frames)
    first = Tracker(_cfg(), CAM)
    _track(first, frames[:7])
    # numpy arrays, plain values and the kept keyframe images as bytes (the pipeline's checkpoint
    # pickles it, writing large byte strings once)
    state = pickle.loads(pickle.dumps(first.state_dict()))
    resumed = Tracker(_cfg(), CAM)
    resumed.load_state_dict(state)
    rest = _track(resumed, frames[7:])
    for a, b in zip(straight[7:], rest):
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        assert a.keyframe_id == b.keyframe_id and (a.new_keyframe is None) == (b.new_keyframe is None)


def test_estimate_changes_nothing_and_can_be_repeated(sequence):
    frames, _ = sequence
    tracker = Tracker(_cfg(), CAM)
    _track(tracker, frames[:3])
    a = tracker.estimate(frames[3], None)
    mask = np.zeros(frames[3].depth.shape, bool)
    mask[:60, :80] = True
    b = tracker.estimate(frames[3], mask)
    c = tracker.estimate(frames[3], None)
    np.testing.assert_array_equal(a.T_ref_cur, c.T_ref_cur)
    assert np.abs(a.T_ref_cur - b.T_ref_cur).max() < 2e-3  # a static region masked: still the same motion
    step = tracker.commit(frames[3], mask, b)
    np.testing.assert_allclose(step.T_kf_cur, b.T_ref_cur, atol=1e-12)


def test_lost_frame_keeps_the_last_pose_and_tracking_resumes(sequence):
    frames, poses = sequence
    tracker = Tracker(_cfg(), CAM)
    steps = _track(tracker, frames[:5])
    blind = RGBDFrame(5, 5 / 30, frames[5].rgb, np.zeros_like(frames[5].depth))
    est = tracker.estimate(blind, None)
    assert not est.ok and est.reason
    lost = tracker.commit(blind, None, est)
    assert lost.lost and tracker.lost
    np.testing.assert_array_equal(lost.T_world_cam, steps[-1].T_world_cam)
    back = _track(tracker, frames[6:9])
    for s, T in zip(back, poses[6:9]):
        assert not s.lost
        dt, dr = _err(s.T_world_cam, T)
        assert dt < 3e-3 and dr < 1.5e-3


def test_after_long_loss_a_new_keyframe_starts_with_an_unreliable_edge(sequence):
    frames, _ = sequence
    tracker = Tracker(_cfg(reset_after_lost=2), CAM)
    steps = _track(tracker, frames[:3])
    out = []
    for k in (3, 4):  # blind frames (no depth): lost, and never a keyframe to restart from
        blind = RGBDFrame(k, k / 30, frames[k].rgb, np.zeros_like(frames[k].depth))
        out.append(tracker.commit(blind, None, tracker.estimate(blind, None)))
    assert all(s.lost and s.new_keyframe is None for s in out)
    # A frame with depth that still cannot be tracked (noise): now the tracker restarts there.
    rng = np.random.default_rng(5)
    h, w = frames[5].depth.shape
    noise = RGBDFrame(5, 5 / 30, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                      rng.uniform(0.5, 4.0, (h, w)).astype(np.float32))
    step = tracker.commit(noise, None, tracker.estimate(noise, None))
    assert step.lost and step.new_keyframe is not None and not step.edge.reliable
    np.testing.assert_allclose(step.T_world_cam, steps[-1].T_world_cam)
    assert np.linalg.eigvalsh(step.edge.information).max() < 10.0  # weak


def test_set_keyframe_poses_moves_the_following_frames(sequence):
    frames, _ = sequence
    a, b = Tracker(_cfg(), CAM), Tracker(_cfg(), CAM)
    _track(a, frames[:3])
    _track(b, frames[:3])
    D = se3_exp(np.array([0.0, 0.0, 0.1, 0.5, 0.0, 0.0]))
    b.set_keyframe_poses({k: D @ T for k, T in b.keyframe_poses().items()})
    sa, sb = _track(a, frames[3:5]), _track(b, frames[3:5])
    for x, y in zip(sa, sb):
        np.testing.assert_allclose(y.T_world_cam, D @ x.T_world_cam, atol=1e-9)
    with pytest.raises(TrackingError, match="unknown keyframe"):
        b.set_keyframe_poses({99: np.eye(4)})


def test_real_fr1_rpy_beats_open3d_on_the_same_frames(shared):
    """First 40 real frames (fast rotation, motion blur): the dvo Tracker's ATE (SE(3)-aligned)
    and 1-frame RPE against ground truth, and against Open3D's point-to-plane odometry chained
    frame to frame on the same frames (its best method here). Measured when written: dvo
    0.030 m / 0.0062 m, Open3D 0.043 m / 0.0076 m."""
    from dynslam.evaluation import ate, rpe
    from dynslam.io.tum import TumSequence, read_trajectory
    from dynslam.odometry import make_odometry
    from dynslam.types import Trajectory

    folder = shared("rgbd_dataset_freiburg1_rpy")
    seq = TumSequence(str(folder))
    gt = read_trajectory(str(folder / "groundtruth.txt"))
    frames = [seq.frame(i) for i in range(40)]
    steps = _track(Tracker(DynSlamConfig(), seq.intrinsics), frames)
    assert not any(s.lost for s in steps)
    est = Trajectory(seq.timestamps[:40], np.array([s.T_world_cam for s in steps]))
    ours, ours_rpe = ate(gt, est).rmse, rpe(gt, est).trans_rmse

    cfg = DynSlamConfig()
    cfg.odometry.method = "open3d-p2plane"
    o3d = make_odometry(cfg.odometry, seq.intrinsics)
    prev, T, poses = o3d.prepare(frames[0]), np.eye(4), [np.eye(4)]
    for f in frames[1:]:
        cur = o3d.prepare(f)
        T = T @ o3d.track(prev, cur).T_ref_cur
        poses.append(T)
        prev = cur
    peer = Trajectory(seq.timestamps[:40], np.array(poses))
    theirs, theirs_rpe = ate(gt, peer).rmse, rpe(gt, peer).trans_rmse
    assert ours < 0.035 and ours < 0.85 * theirs, (ours, theirs)
    assert ours_rpe < 0.007 and ours_rpe < theirs_rpe, (ours_rpe, theirs_rpe)


def test_local_constraints_align_a_new_keyframe_to_earlier_ones(sequence):
    """Kerl et al. IROS 2013 local constraints: every new keyframe is aligned to the keyframes
    before its previous one; on exact rendered frames each accepted constraint is the true
    relative pose, and a checkpointed tracker offers the same earlier keyframes."""
    frames, poses = sequence
    tracker = Tracker(_cfg(local_constraints=2), CAM)
    steps = _track(tracker, frames)
    kfs = [s for s in steps if s.new_keyframe is not None]
    kf_frame = {s.new_keyframe.id: s.frame_index for s in kfs}
    assert len(kfs) >= 4
    seen = 0
    for s in kfs:
        kid = s.new_keyframe.id
        assert [r[0] for r in s.local_refs] == list(range(kid - 2, max(kid - 4, -1), -1))
        found = tracker.local_constraints(s)
        assert len(found.log) == len(s.local_refs)
        assert len(found.accepted) == len(s.local_refs), found.log  # exact frames: all pass
        for c in found.accepted:
            assert (c.j, c.i < c.j - 1) == (kid, True)
            true = inverse(poses[kf_frame[c.i]]) @ poses[kf_frame[c.j]]
            dt, dr = _err(c.T_i_j, true)
            assert dt < 3e-3 and dr < 1.5e-3, (c.i, c.j, dt, dr)
            assert np.linalg.eigvalsh(c.information)[0] > 0
            seen += 1
    assert seen >= 3

    # a resumed tracker keeps the earlier keyframes it would align the next one to
    first = Tracker(_cfg(local_constraints=2), CAM)
    _track(first, frames[:9])
    resumed = Tracker(_cfg(local_constraints=2), CAM)
    resumed.load_state_dict(first.state_dict())
    a, b = _track(first, frames[9:]), _track(resumed, frames[9:])
    for x, y in zip(a, b):
        assert [r[0] for r in x.local_refs] == [r[0] for r in y.local_refs]
        for r, q in zip(x.local_refs, y.local_refs):
            np.testing.assert_array_equal(r[3], q[3])
        if x.local_refs:
            ca, cb = first.local_constraints(x).accepted, resumed.local_constraints(y).accepted
            assert len(ca) == len(cb)
            for u, v in zip(ca, cb):
                np.testing.assert_array_equal(u.T_i_j, v.T_i_j)


def test_local_constraints_are_off_after_loss_and_when_disabled(sequence):
    frames, _ = sequence
    steps = _track(Tracker(_cfg(local_constraints=0), CAM), frames)
    assert all(s.local_refs == () for s in steps)
    tracker = Tracker(_cfg(reset_after_lost=2, local_constraints=3), CAM)
    _track(tracker, frames[:9])
    rng = np.random.default_rng(5)
    h, w = frames[9].depth.shape
    for k in (9, 10):  # untrackable noise with depth: the second one restarts a keyframe
        noise = RGBDFrame(k, k / 30, rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                          rng.uniform(0.5, 4.0, (h, w)).astype(np.float32))
        step = tracker.commit(noise, None, tracker.estimate(noise, None))
    assert step.new_keyframe is not None and not step.edge.reliable
    assert step.local_refs == () and tracker.local_constraints(step).accepted == []


def test_local_constraint_acceptance_tests():
    """keyframes.reject_local: health, residual, overlap and the entropy ratio (log det ratio)."""
    from dynslam.keyframes import KeyframePolicy
    from dynslam.types import OdometryEstimate

    cfg = DynSlamConfig().keyframes
    policy = KeyframePolicy(cfg)
    edge = np.diag([1e6, 1e6, 1e6, 1e5, 1e5, 1e5])  # log det = 6 * ln(1e6) - 3 * ln(10) = 75.98

    def est(info, **kw):
        return OdometryEstimate(np.eye(4), info, ok=kw.pop("ok", True), residual=kw.pop("residual", 0.03),
                                valid_fraction=kw.pop("valid_fraction", 0.7), **kw)

    assert policy.reject_local(est(edge), edge) == ""
    # 0.5 x the information in every direction: ratio (75.98 - 6 ln 2) / 75.98 = 0.945 >= 0.9
    assert policy.reject_local(est(0.5 * edge), edge) == ""
    # 0.1 x: ratio (75.98 - 6 ln 10) / 75.98 = 0.818 < 0.9
    assert "entropy ratio 0.818" in policy.reject_local(est(0.1 * edge), edge)
    assert "residual" in policy.reject_local(est(edge, residual=cfg.local_max_residual + 0.01), edge)
    assert "overlap" in policy.reject_local(est(edge, valid_fraction=cfg.min_valid_fraction - 0.01), edge)
    assert policy.reject_local(est(edge, ok=False, reason="too few"), edge) == "too few"
    assert policy.reject_local(est(edge, converged=False), edge) == "did not converge"


def _mover_sequence(n: int = 8):
    """Camera moving by STEP per frame while a textured cube (26 % of the image) slides and turns."""
    poses = [se3_exp(STEP * k) for k in range(n)]
    frames, masks = [], []
    for k, T in enumerate(poses):
        box = (se3_exp(np.array([0.0, 0.03 * k, 0.0, 0.25 + 0.02 * k, 0.1 - 0.01 * k, 1.6])), 0.35, 5)
        f, m = render_room(T, box=box, index=k)
        frames.append(RGBDFrame(k, k / 30.0, f.rgb, f.depth))
        masks.append(m)
    return frames, masks, poses


@pytest.mark.parametrize("first_mask_frames", [0, 60])
def test_first_keyframe_takes_the_movers_mask_of_later_frames(first_mask_frames):
    """The first frame has no mask (nothing to compare against, as in the pipeline's motion check);
    later frames have the mover's true mask. Warped back into keyframe 0, it keeps the mover out of
    the reference: the first keyframe edge then matches the ground truth (it is off by several
    millimetres and far beyond its chi2 when keyframe 0 keeps the mover)."""
    frames, masks, poses = _mover_sequence()
    assert 0.15 < masks[0].mean() < 0.4
    tracker = Tracker(_cfg(max_translation=0.08, first_mask_frames=first_mask_frames), CAM)
    steps = [tracker.commit(frames[0], None, tracker.estimate(frames[0], None))]
    for f, m in zip(frames[1:], masks[1:]):
        steps.append(tracker.commit(f, m, tracker.estimate(f, m)))
    dt, dr = _err(steps[-1].T_world_cam, poses[-1])
    if first_mask_frames:
        assert dt < 2e-3 and dr < 1e-3, (dt, dr)
        # keyframe 0's grown mask covers the cube as it was in frame 0
        kf0_mask = tracker.keyframe_mask(0)
        assert kf0_mask is not None and (kf0_mask & masks[0]).sum() > 0.95 * masks[0].sum()
        assert steps[0].new_keyframe.mask is None
    else:
        assert dt > 4e-3 or dr > 2e-3, (dt, dr)


@pytest.mark.parametrize("warm_levels", [0, 1])
def test_a_grown_mask_reestimate_starts_from_the_first_estimate(warm_levels):
    """As in the pipeline: estimate with part of the mover's mask (the detector's), then again with
    all of it (the motion check added the rest). The second estimate starts from the first (fewer
    iterations from the finest level alone) and lands where a start from the prediction lands;
    the smaller mask once more gives bit for bit the first call's estimate (no warm start)."""
    frames, masks, poses = _mover_sequence(6)
    results = {}
    for warm in (False, True):
        cfg = _cfg(max_translation=0.5)
        cfg.odometry.warm_start = warm
        cfg.odometry.warm_start_levels = warm_levels
        tracker = Tracker(cfg, CAM)
        tracker.commit(frames[0], masks[0], tracker.estimate(frames[0], masks[0]))
        out = []
        for f, m in zip(frames[1:], masks[1:]):
            rows = np.flatnonzero(m.any(axis=1))
            part = m.copy()
            part[rows[0] + int(0.8 * rows.size):] = False  # the bottom fifth of the mover missed
            before = tracker.estimate(f, part)
            est = tracker.estimate(f, m)
            out.append(est)
            np.testing.assert_array_equal(tracker.estimate(f, part).T_ref_cur, before.T_ref_cur)
            tracker.commit(f, m, est)
        results[warm] = out
    cold, warm = results[False], results[True]
    for c, w, T_true in zip(cold, warm, poses[1:]):
        assert c.ok and w.ok
        dt, dr = _err(w.T_ref_cur, c.T_ref_cur)
        assert dt < 3e-4 and dr < 2e-4, (dt, dr)
        dt, dr = _err(w.T_ref_cur, T_true)
        assert dt < 3e-3 and dr < 2e-3, (dt, dr)
    if warm_levels == 1:
        # frame 1's first estimate is 2 cm off (the prediction is the identity): the finest level
        # alone does not converge from there, so that frame is redone from the prediction
        its_cold, its_warm = sum(e.iterations for e in cold[1:]), sum(e.iterations for e in warm[1:])
        assert its_warm < 0.5 * its_cold, (its_warm, its_cold)


def test_measurements_are_every_committed_relative_pose_and_survive_a_checkpoint(sequence):
    """Tracker.measurements(): what the end-of-run smoother reads (dynslam.smoothing)."""
    frames, _ = sequence
    tracker = Tracker(_cfg(), CAM)
    steps = _track(tracker, frames)
    meas = tracker.measurements()
    np.testing.assert_array_equal(meas.frame_index, np.arange(1, len(frames)))
    for m, step in enumerate(steps[1:]):
        if step.new_keyframe is None:
            assert meas.ref_keyframe[m] == step.keyframe_id
            np.testing.assert_array_equal(meas.T_ref_cur[m], step.T_kf_cur)
        else:  # a keyframe's own frame: its edge to the previous keyframe
            assert meas.ref_keyframe[m] == step.edge.prev_id
            np.testing.assert_array_equal(meas.T_ref_cur[m], step.edge.T_prev_new)
            np.testing.assert_array_equal(meas.information[m], step.edge.information)
        assert np.linalg.eigvalsh(meas.information[m])[0] > 0
    assert tracker.keyframe_frames() == {s.new_keyframe.id: s.frame_index for s in steps if s.new_keyframe}
    first = Tracker(_cfg(), CAM)
    _track(first, frames[:7])
    resumed = Tracker(_cfg(), CAM)
    resumed.load_state_dict(first.state_dict())
    _track(resumed, frames[7:])
    again = resumed.measurements()
    for name in ("frame_index", "ref_keyframe", "T_ref_cur", "information"):
        np.testing.assert_array_equal(getattr(again, name), getattr(meas, name))


def _pingpong(frames, poses):
    """Forward over the sequence, then back to its start (the way back revisits every place)."""
    order = list(range(len(frames))) + list(range(len(frames) - 2, -1, -1))
    return ([RGBDFrame(k, k / 30.0, frames[i].rgb, frames[i].depth) for k, i in enumerate(order)],
            [poses[i] for i in order])


def test_revisit_reuses_the_keyframes_instead_of_making_new_ones(sequence):
    frames, poses = _pingpong(*sequence)
    off = _track(Tracker(_cfg(reuse=False), CAM), frames)
    steps = _track(Tracker(_cfg(reuse_skip_recent=1), CAM), frames)
    n_forward = len(sequence[0])
    made_off = [s.frame_index for s in off if s.new_keyframe is not None]
    made = [s.frame_index for s in steps if s.new_keyframe is not None]
    reused = [s for s in steps if s.reused is not None]
    # Without reuse the way back makes as many keyframes again; with it, none, and every due
    # keyframe on the way back is an earlier one (ids decreasing back to keyframe 0).
    assert max(made_off) >= n_forward and len(made_off) >= 2 * len([f for f in made if f < n_forward]) - 1
    assert all(f < n_forward for f in made), made
    assert len(reused) >= 2 and [s.keyframe_id for s in reused] == sorted({s.keyframe_id for s in reused},
                                                                            reverse=True)
    kf_pose = {s.new_keyframe.id: s.new_keyframe.T_world_cam for s in steps if s.new_keyframe is not None}
    truth = {s.new_keyframe.id: poses[s.frame_index] for s in steps if s.new_keyframe is not None}
    for s in reused:
        assert s.reuse_log[-1]["accepted"] and s.reuse_log[-1]["to"] == s.keyframe_id
        # The edge handed to the back end: reused keyframe (i) to the one before (j), vs ground truth.
        e = s.reuse_edge
        assert e.i == s.keyframe_id and e.j == s.reuse_log[-1]["from"]
        dt, dr = _err(e.T_i_j, inverse(truth[e.i]) @ truth[e.j])
        assert dt < 3e-3 and dr < 1.5e-3, (e.i, e.j, dt, dr)
        assert np.linalg.eigvalsh(e.information)[0] > 0
    for step, T in zip(steps, poses):
        dt, dr = _err(step.T_world_cam, T)
        assert dt < 4e-3 and dr < 2e-3, (step.frame_index, dt, dr)
        np.testing.assert_allclose(step.T_world_cam, kf_pose[step.keyframe_id] @ step.T_kf_cur, atol=1e-9)
    # The smoother's measurements: a reusing frame is measured against both keyframes.
    meas = Tracker(_cfg(reuse_skip_recent=1), CAM)
    _track(meas, frames)
    m = meas.measurements()
    for s in reused:
        refs = set(m.ref_keyframe[m.frame_index == s.frame_index].tolist())
        assert refs == {s.keyframe_id, s.reuse_log[-1]["from"]}


def test_resume_across_keyframe_reuse_gives_identical_poses(sequence):
    frames, _ = _pingpong(*sequence)
    straight = _track(Tracker(_cfg(reuse_skip_recent=1), CAM), frames)
    first_reuse = min(s.frame_index for s in straight if s.reused is not None)
    cut = first_reuse + 2
    first = Tracker(_cfg(reuse_skip_recent=1, reuse_store_memory_mb=0.5), CAM)  # some kept images on disk
    _track(first, frames[:cut])
    assert len(first._kf_store.disk) > 0
    state = pickle.loads(pickle.dumps(first.state_dict()))
    resumed = Tracker(_cfg(reuse_skip_recent=1), CAM)
    resumed.load_state_dict(state)
    rest = _track(resumed, frames[cut:])
    assert any(s.reused is not None for s in rest)
    for a, b in zip(straight[cut:], rest):
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        assert a.keyframe_id == b.keyframe_id and (a.reused is None) == (b.reused is None)



@pytest.fixture(scope="module")
def left_box_pingpong():
    """A pan to the right (1.2 deg and 6 mm per frame, 20 frames) and back. On the way out a box
    stands still at the left of the view (31 % of frame 0, out of view by frame 20), unmasked (a
    motion check cannot see a box that does not move); it has gone by the way back, which sees the
    wall behind it. (frames, true poses T_world_cam, number of frames out)."""
    n = 20
    step = np.array([0.0, 0.021, 0.0, 0.006, 0.0, 0.004])
    poses = [se3_exp(step * k) for k in range(n)]
    T_box = np.eye(4)
    T_box[:3, 3] = (-0.7, 0.0, 2.0)
    out = [render_room(T, box=(T_box, 0.5, 5))[0] for T in poses]
    back = [render_room(poses[i])[0] for i in range(n - 2, -1, -1)]
    frames = [RGBDFrame(k, k / 30.0, f.rgb, f.depth) for k, f in enumerate(out + back)]
    return frames, [poses[i] for i in list(range(n)) + list(range(n - 2, -1, -1))], n


def test_a_reused_keyframe_is_tracked_without_what_has_left_since(left_box_pingpong):
    """keyframes.reuse_change_mask: the way back reuses the keyframes of the way out, which still
    hold the box; the pixels of a reused keyframe that see something in front of what the frame
    sees (the box) are masked while it is reused, so the way back stays on the truth. Without it
    a reuse is accepted against the box and the way back ends 10+ cm off (as lap 2 of synth room
    --loop seed 3 was after reusing lap-1 keyframes with a box in them)."""
    frames, truth, n = left_box_pingpong

    def run(**kw):
        steps = _track(Tracker(_cfg(reuse_skip_recent=1, **kw), CAM), frames)
        err = np.array([_err(s.T_world_cam, T) for s, T in zip(steps, truth)])
        return steps, err

    steps, err = run()
    reused = [s for s in steps if s.reused is not None]
    # Every keyframe due on the way back is one of the way out, the box masked in it.
    assert all(s.frame_index < n for s in steps if s.new_keyframe is not None)
    assert len(reused) >= 2 and reused[-1].keyframe_id == 0
    share = [s.reuse_log[-1]["changed_share"] for s in reused]
    assert share[-1] > 0.25 and all(0.1 < c < 0.45 for c in share), share  # keyframe 0: box on 31 %
    truth_kf = {s.new_keyframe.id: truth[s.frame_index] for s in steps if s.new_keyframe is not None}
    for s in reused:
        e = s.reuse_edge
        dt, dr = _err(e.T_i_j, inverse(truth_kf[e.i]) @ truth_kf[e.j])
        assert dt < 1.5e-3 and dr < 5e-4, (e.i, e.j, dt, dr)
    assert err[n:, 0].max() < 1.5e-3 and err[n:, 1].max() < 5e-4, err[n:].max(axis=0)
    # The same run without the change mask: the box pulls the way back off.
    _, err_off = run(reuse_change_mask=False)
    assert err_off[n:, 0].max() > 0.05, err_off[n:].max(axis=0)
    # A checkpoint while a change-masked keyframe is the current one resumes bit for bit.
    cut = reused[0].frame_index + 2
    first = Tracker(_cfg(reuse_skip_recent=1), CAM)
    _track(first, frames[:cut])
    assert first.keyframe_id == reused[0].keyframe_id and first.keyframe_mask(first.keyframe_id).any()
    resumed = Tracker(_cfg(reuse_skip_recent=1), CAM)
    resumed.load_state_dict(pickle.loads(pickle.dumps(first.state_dict())))
    for a, b in zip(steps[cut:], _track(resumed, frames[cut:])):
        np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
        assert a.keyframe_id == b.keyframe_id

def test_a_reestimate_is_skipped_when_the_grown_mask_holds_few_matched_points():
    """odometry.refine_min_share: the first estimate has the mover masked; the mask then grows by a
    strip of 4 columns at the image border (few matched points there: the first estimate stands,
    the same object, as good as a re-estimate) or by the left third of the image (many: it is
    estimated again, exactly as without the option)."""
    frames, masks, poses = _mover_sequence(4)
    cfg = _cfg(max_translation=0.5)
    cfg.odometry.refine_min_share = 0.05
    tracker = Tracker(cfg, CAM)
    tracker.commit(frames[0], masks[0], tracker.estimate(frames[0], masks[0]))
    ref = Tracker(_cfg(max_translation=0.5), CAM)  # always re-estimates
    ref.commit(frames[0], masks[0], ref.estimate(frames[0], masks[0]))
    for f, m, T_true in zip(frames[1:], masks[1:], poses[1:]):
        strip = m.copy()
        strip[:, :4] = True  # 4 columns at the left border
        block = m.copy()
        block[:, : m.shape[1] // 3] = True  # the left third of the image
        for first, grown, skipped in ((m, strip, True), (m, block, False)):
            est1 = tracker.estimate(f, first)
            share = tracker._refine_share(est1.T_ref_cur, first, grown)
            est2 = tracker.estimate(f, grown)
            full = ref.estimate(f, first) and ref.estimate(f, grown)
            assert (est2 is est1) == skipped, (share, skipped)
            if skipped:
                assert 0.0 < share < 0.03, share
                dt, dr = _err(est2.T_ref_cur, full.T_ref_cur)
                assert dt < 3e-4 and dr < 2e-4, (dt, dr)
            else:
                assert share > 0.05, share
                np.testing.assert_array_equal(est2.T_ref_cur, full.T_ref_cur)
            dt, dr = _err(est2.T_ref_cur, T_true)
            assert dt < 3e-3 and dr < 2e-3, (dt, dr)
        tracker.commit(f, m, est2)
        ref.commit(f, m, full)


def test_blind_first_frames_get_no_pose_and_the_first_frame_with_depth_becomes_keyframe_0(sequence):
    """A run that starts with the sensor covered: keyframe 0 must not be a frame without depth
    (it was, and every later frame failed against it until a reset)."""
    frames, poses = sequence
    tracker = Tracker(_cfg(), CAM)
    blind = [RGBDFrame(k, k / 30, frames[k].rgb, np.zeros_like(frames[k].depth)) for k in range(2)]
    out = _track(tracker, blind)
    assert all(s.lost and s.keyframe_id == -1 and s.new_keyframe is None for s in out)
    assert all("depth" in s.estimate.reason for s in out)
    steps = _track(tracker, frames[2:10])
    assert steps[0].new_keyframe is not None and steps[0].new_keyframe.id == 0 and steps[0].edge is None
    for s, T in zip(steps, poses[2:10]):
        assert not s.lost
        dt, dr = _err(s.T_world_cam, inverse(poses[2]) @ T)  # the first keyframe is the world origin
        assert dt < 3e-3 and dr < 1.5e-3, (s.frame_index, dt, dr)


def _off_estimate(est, shift_m: float, residual: float):
    """``est`` moved by ``shift_m`` along the camera's x axis and with a poor fit's residual."""
    from dataclasses import replace

    T = est.T_ref_cur.copy()
    T[:3, 3] += T[:3, :3] @ np.array([shift_m, 0.0, 0.0])
    return replace(est, T_ref_cur=T, residual=residual)


@pytest.mark.parametrize("poor_fit_frames", [0, 2])
def test_a_poor_fit_far_from_the_prediction_is_held_not_made_a_keyframe_edge(sequence, poor_fit_frames):
    """An ok estimate at residual 0.09 (> keyframes.max_residual) that moved the prediction by 13 cm,
    as a mover pulled frame 1180 of synth room two-lap seed 8: without the rule it becomes a
    keyframe whose edge is 13 cm off and every later frame inherits it; with it the frame keeps the
    constant-velocity prediction (flagged lost, no measurement) and the next frames are tracked
    against the same keyframe, to the true poses."""
    frames, poses = sequence
    tracker = Tracker(_cfg(poor_fit_frames=poor_fit_frames), CAM)
    steps = _track(tracker, frames[:6])
    kf_before = tracker.keyframe_id
    bad = _off_estimate(tracker.estimate(frames[6], None), 0.13, 0.09)
    assert bad.ok
    step = tracker.commit(frames[6], None, bad)
    later = _track(tracker, frames[7:10])
    if poor_fit_frames:
        assert step.lost and step.new_keyframe is None and step.keyframe_id == kf_before
        assert "poor fit" in step.estimate.reason and not step.estimate.ok
        assert 6 not in tracker.measurements().frame_index  # no measurement of the frame
        dt, dr = _err(step.T_world_cam, poses[6])  # the prediction
        assert dt < 3e-3 and dr < 1.5e-3, (dt, dr)
        for s, T in zip(later, poses[7:10]):
            assert not s.lost
            dt, dr = _err(s.T_world_cam, T)
            assert dt < 3e-3 and dr < 1.5e-3, (s.frame_index, dt, dr)
    else:  # the poor fit is a keyframe with a 13 cm edge, and the later frames follow it
        assert step.new_keyframe is not None and not step.lost
        assert _err(step.edge.T_prev_new, inverse(steps[-1].T_world_cam) @ poses[6])[0] > 0.1
        assert all(_err(s.T_world_cam, T)[0] > 0.1 for s, T in zip(later, poses[7:10]))


def test_a_poor_fit_near_the_prediction_or_a_lasting_one_still_starts_a_keyframe(sequence):
    """A poor fit that corrects the prediction by little (blur, a stale keyframe: what the residual
    rule is for) starts a keyframe as before; so does a far one after keyframes.poor_fit_frames
    frames in a row were held (the keyframe is then stale)."""
    frames, poses = sequence
    tracker = Tracker(_cfg(poor_fit_frames=2), CAM)
    _track(tracker, frames[:6])
    near = _off_estimate(tracker.estimate(frames[6], None), 0.01, 0.09)
    step = tracker.commit(frames[6], None, near)
    assert step.new_keyframe is not None and not step.lost
    kinds = []
    for f in frames[7:10]:
        s = tracker.commit(f, None, _off_estimate(tracker.estimate(f, None), 0.13, 0.09))
        kinds.append("held" if s.lost else ("keyframe" if s.new_keyframe is not None else "ok"))
    assert kinds == ["held", "held", "keyframe"]
    # after lost frames the last pose is no prediction: a far poor fit there is taken
    blind = RGBDFrame(10, 10 / 30, frames[10].rgb, np.zeros_like(frames[10].depth))
    assert tracker.commit(blind, None, tracker.estimate(blind, None)).lost
    s = tracker.commit(frames[11], None, _off_estimate(tracker.estimate(frames[11], None), 0.13, 0.09))
    assert not s.lost
    # a checkpoint keeps the count of held frames
    t2 = Tracker(_cfg(poor_fit_frames=2), CAM)
    t2.load_state_dict(tracker.state_dict())
    assert t2._poor_count == tracker._poor_count == 0
