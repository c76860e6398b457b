"""dynslam.evaluation: association, alignment, ATE and RPE against evo 1.38.1 and against ground truth.

Three kinds of checks: (1) the reference values listed in the shared data's SOURCE.md files,
(2) evo itself on the same files (a test extra; under CI its absence fails), (3) properties we
know exactly: a trajectory moved by a random SE(3)/Sim(3) aligns back to ATE 0, a constant
per-step drift gives that drift as RPE, file round trips, and every documented error.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dynslam.errors import EvaluationError, InputError
from dynslam.evaluation import (
    AteResult,
    RpeResult,
    alignment,
    associate_trajectories,
    ate,
    delta_pairs,
    matching_time_indices,
    rpe,
)
from dynslam.geometry import make_transform, rotation_angle, se3_exp, so3_exp
from dynslam.io.tum import read_trajectory, write_trajectory
from dynslam.types import Trajectory

EVO = "evo_tum_trajectories"
BONN = "bonn_dynamic_amos_slam_trajectories"


def _evo():
    """evo's modules, or fail (CI) / skip (elsewhere) saying the test extra is missing."""
    try:
        import evo.core.metrics as metrics
        import evo.core.sync as sync
        from evo import main_ape, main_rpe
        from evo.tools import file_interface
    except ImportError:  # pragma: no cover - depends on the environment
        from conftest import fail_or_skip

        fail_or_skip("evo is not installed (pip install -e '.[test]')")
    return metrics, sync, main_ape, main_rpe, file_interface


def _random_trajectory(rng, n=200, dt=1 / 30, t0=1000.0, name="traj") -> Trajectory:
    """A smooth random camera path (random-walk twists), like a hand-held camera."""
    poses = [np.eye(4)]
    xi = np.zeros(6)
    for _ in range(n - 1):
        xi = 0.9 * xi + 0.1 * np.concatenate([rng.normal(0, 0.05, 3), rng.normal(0, 0.03, 3)])
        poses.append(poses[-1] @ se3_exp(xi))
    return Trajectory(t0 + dt * np.arange(n), np.array(poses), name)


def _random_rigid(rng) -> np.ndarray:
    return make_transform(so3_exp(rng.normal(0, 1.5, 3)), rng.normal(0, 3.0, 3))


# ---- (1) the reference values listed in SOURCE.md (evo 1.38.1, t_max_diff 0.01 unless noted) --

# (gt file, est file, align, max_diff, pairs, {stat: value}); values are printed to 6 decimals.
ATE_REFERENCE = [
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "none", 0.01, 785,
     {"rmse": 0.020079, "mean": 0.018063, "median": 0.016518, "max": 0.043289}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3", 0.01, 785,
     {"rmse": 0.013470, "mean": 0.012024, "median": 0.011183, "max": 0.034760}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift.txt", "se3", 0.01, 785,
     {"rmse": 0.013470, "mean": 0.012025}),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "se3", 0.01, 2174,
     {"rmse": 0.008119, "mean": 0.007492, "median": 0.007415, "max": 0.024300}),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "sim3", 0.01, 32,
     {"rmse": 0.009755, "mean": 0.008219, "median": 0.007909, "max": 0.027924}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", "se3", 0.01, 210,
     {"rmse": 0.007083, "mean": 0.006015, "median": 0.005404, "max": 0.028437}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", "se3", 0.02, 357, {"rmse": 0.008198}),
]

# (gt, est, delta, align, max_diff, pairs, {key: value})
RPE_REFERENCE = [
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", 1, "none", 0.01, 784,
     {"trans_rmse": 0.005764, "trans_mean": 0.004816, "trans_median": 0.004139, "trans_max": 0.020866,
      "rot_rmse_deg": 0.353613, "rot_mean_deg": 0.300307, "rot_median_deg": 0.262139, "rot_max_deg": 1.633296}),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", 30, "se3", 0.01, 72, {"trans_rmse": 0.007844}),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt", 1, "none", 0.01, None,
     {"trans_rmse": 0.007408, "trans_mean": 0.005925}),
]


@pytest.mark.parametrize("folder,gt,est,align,max_diff,pairs,values", ATE_REFERENCE,
                         ids=[f"{r[2]}-{r[3]}-{r[4]}" for r in ATE_REFERENCE])
def test_ate_reproduces_listed_evo_values(shared, folder, gt, est, align, max_diff, pairs, values):
    res = ate(shared(folder, gt), shared(folder, est), align=align, max_diff=max_diff)
    assert res.pairs == pairs
    for key, expected in values.items():
        # Listed to 6 decimals: agreement to half a unit in the last digit.
        assert getattr(res, key) == pytest.approx(expected, abs=5e-7), key


@pytest.mark.parametrize("folder,gt,est,delta,align,max_diff,pairs,values", RPE_REFERENCE,
                         ids=[f"{r[2]}-d{r[3]}" for r in RPE_REFERENCE])
def test_rpe_reproduces_listed_evo_values(shared, folder, gt, est, delta, align, max_diff, pairs, values):
    res = rpe(shared(folder, gt), shared(folder, est), delta=delta, align=align, max_diff=max_diff)
    if pairs is not None:
        assert res.pairs == pairs
    for key, expected in values.items():
        assert getattr(res, key) == pytest.approx(expected, abs=5e-7), key


def test_bonn_pair_counts_at_both_tolerances(shared):
    gt = read_trajectory(shared(BONN, "groundtruth.txt"))
    est = read_trajectory(shared(BONN, "CameraTrajectory.txt"))
    assert len(associate_trajectories(gt, est, max_diff=0.01)) == 210
    assert len(associate_trajectories(gt, est, max_diff=0.02)) == 357
    # The default is the TUM tools' 0.02 s, not evo's 0.01 s.
    assert ate(gt, est).pairs == 357


# ---- (2) evo itself, on several files, both tolerances, every alignment -------------------------

EVO_CASES = [
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam_drift_short.txt"),
    (EVO, "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
    (EVO, "fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt"),
    (BONN, "groundtruth.txt", "CameraTrajectory.txt"),
    (BONN, "groundtruth.txt", "KeyFrameTrajectory.txt"),
]
_STATS = ("rmse", "mean", "median", "std", "min", "max")


@pytest.mark.parametrize("folder,gt_file,est_file", EVO_CASES, ids=[c[2] for c in EVO_CASES])
def test_matches_evo(shared, folder, gt_file, est_file):
    metrics, sync, main_ape, main_rpe, file_interface = _evo()
    gt_path, est_path = shared(folder, gt_file), shared(folder, est_file)
    evo_gt = file_interface.read_tum_trajectory_file(str(gt_path))
    evo_est = file_interface.read_tum_trajectory_file(str(est_path))
    gt, est = read_trajectory(gt_path), read_trajectory(est_path)
    for max_diff in (0.01, 0.02):
        ref, syn = sync.associate_trajectories(evo_gt, evo_est, max_diff=max_diff)
        assoc = associate_trajectories(gt, est, max_diff=max_diff)
        np.testing.assert_array_equal(assoc.gt.timestamps, ref.timestamps)
        np.testing.assert_array_equal(assoc.est.timestamps, syn.timestamps)
        for align in ("none", "se3", "sim3"):
            expected = main_ape.ape(copy.deepcopy(ref), copy.deepcopy(syn), metrics.PoseRelation.translation_part,
                                    align=align != "none", correct_scale=align == "sim3")
            ours = ate(gt, est, align=align, max_diff=max_diff)
            assert ours.pairs == expected.np_arrays["error_array"].size
            for key in _STATS:
                assert getattr(ours, key) == pytest.approx(expected.stats[key], rel=1e-9), (max_diff, align, key)
        for delta in (1, 5):
            ours = rpe(gt, est, delta=delta, max_diff=max_diff)
            for relation, prefix, suffix in ((metrics.PoseRelation.translation_part, "trans_", ""),
                                             (metrics.PoseRelation.rotation_angle_deg, "rot_", "_deg")):
                expected = main_rpe.rpe(copy.deepcopy(ref), copy.deepcopy(syn), relation, delta=delta,
                                        delta_unit=metrics.Unit.frames)
                assert ours.pairs == expected.np_arrays["error_array"].size
                for key in _STATS:
                    assert getattr(ours, prefix + key + suffix) == pytest.approx(expected.stats[key], rel=1e-9), \
                        (max_diff, delta, prefix + key)


def test_association_matches_evo_with_offset_and_sparse_estimates(rng):
    _, sync, _, _, _ = _evo()
    from evo.core.trajectory import PoseTrajectory3D

    gt = _random_trajectory(rng, 300, dt=0.01)
    # Sparse, jittered, with a gap: some estimates share a ground-truth partner, some have none.
    t = np.sort(gt.timestamps[0] - 0.05 + rng.uniform(0, 3.2, 80))
    est = Trajectory(t, np.tile(np.eye(4), (80, 1, 1)))
    for offset, max_diff in ((0.0, 0.01), (0.013, 0.02), (-0.3, 0.005)):
        for a, b in ((gt, est), (est, gt)):
            def evo_traj(tr):
                q = np.tile([1.0, 0, 0, 0], (len(tr), 1))
                return PoseTrajectory3D(tr.positions, q, tr.timestamps.copy())
            try:
                r1, r2 = sync.associate_trajectories(evo_traj(a), evo_traj(b), max_diff=max_diff, offset_2=offset)
            except sync.SyncException:
                with pytest.raises(EvaluationError):
                    associate_trajectories(a, b, max_diff, offset)
                continue
            ours = associate_trajectories(a, b, max_diff, offset)
            np.testing.assert_array_equal(ours.gt.timestamps, r1.timestamps)
            np.testing.assert_array_equal(ours.est.timestamps, r2.timestamps)


# ---- association rules (evo's nearest-timestamp matching) ---------------------------------------

def test_matching_equals_evo_on_generated_stamps():
    """Stamps on a coarse grid, so ties, duplicates and exact max_diff boundaries are common."""
    _, sync, _, _, _ = _evo()
    from hypothesis import given, settings
    from hypothesis import strategies as st

    stamps = st.lists(st.integers(0, 60), min_size=1, max_size=25).map(lambda v: np.array(v, float) * 0.005)

    @settings(max_examples=200, deadline=None, derandomize=True)
    @given(stamps, stamps, st.sampled_from([0.0, 0.005, 0.01, 0.02]), st.sampled_from([0.0, 0.005, -0.0125]),
           st.booleans())
    def check(s1, s2, max_diff, offset, sort2):
        if sort2:
            s2 = np.sort(s2)
        ours = matching_time_indices(s1, s2, max_diff, offset)
        theirs = sync.matching_time_indices(s1.copy(), s2.copy(), max_diff, offset)
        assert ours[0].tolist() == theirs[0] and ours[1].tolist() == theirs[1]

    check()


def test_matching_is_nearest_not_one_to_one():
    long = np.array([0.0, 1.0, 2.0, 3.0])
    short = np.array([0.9, 1.05, 2.5, 5.0])
    i1, i2 = matching_time_indices(short, long, max_diff=0.2)
    # 0.9 and 1.05 both take 1.0 (TUM's one-to-one associate.py would give 0.9 nothing).
    assert i1.tolist() == [0, 1]
    assert i2.tolist() == [1, 1]


def test_matching_ties_boundaries_and_offset():
    long = np.array([0.0, 1.0, 2.0])
    # Exactly between 0.0 and 1.0: the earlier wins a tie.
    i1, i2 = matching_time_indices(np.array([0.5]), long, max_diff=0.5)
    assert (i1.tolist(), i2.tolist()) == ([0], [0])
    # The tolerance is inclusive (<=), as evo's.
    i1, i2 = matching_time_indices(np.array([2.25]), long, max_diff=0.25)
    assert i2.tolist() == [2]
    i1, _ = matching_time_indices(np.array([2.25]), long, max_diff=0.2)
    assert i1.size == 0
    # Offset is added to the second stamps: 1.3 matches 1.0 + 0.3 exactly.
    i1, i2 = matching_time_indices(np.array([1.3]), long, max_diff=0.01, offset_2=0.3)
    assert i2.tolist() == [1]


def test_unsorted_second_stamps_use_linear_search():
    long = np.array([2.0, 0.0, 1.0])
    i1, i2 = matching_time_indices(np.array([0.95, 2.1, 7.0]), long, max_diff=0.2)
    assert i1.tolist() == [0, 1]
    assert i2.tolist() == [2, 0]


def test_association_starts_from_the_shorter_trajectory(rng):
    gt = _random_trajectory(rng, 100, dt=0.01)
    est = gt.subset(np.arange(0, 100, 7))
    a = associate_trajectories(gt, est, max_diff=0.001)
    assert len(a) == len(est)
    np.testing.assert_array_equal(a.est_indices, np.arange(len(est)))
    np.testing.assert_array_equal(a.gt_indices, np.arange(0, 100, 7))
    # Swapping roles keeps the same pairs.
    b = associate_trajectories(est, gt, max_diff=0.001)
    np.testing.assert_array_equal(b.gt_indices, a.est_indices)
    # Equal lengths: evo starts from the estimate (the second trajectory).
    poses = np.tile(np.eye(4), (3, 1, 1))
    g = Trajectory(np.array([0.0, 1.0, 2.0]), poses)
    e = Trajectory(np.array([0.9, 1.05, 2.0]), poses)
    eq = associate_trajectories(g, e, max_diff=0.2)
    assert eq.gt_indices.tolist() == [1, 1, 2]
    assert eq.est_indices.tolist() == [0, 1, 2]


# ---- (3) properties known exactly ---------------------------------------------------------------

def test_random_se3_aligns_back_to_zero(rng):
    gt = _random_trajectory(rng)
    for _ in range(5):
        T = _random_rigid(rng)
        res = ate(gt, gt.transformed(T), align="se3")
        assert res.rmse < 1e-9
        # The alignment found is the inverse of the motion applied.
        np.testing.assert_allclose(res.T_gt_est @ T, np.eye(4), atol=1e-9)
        assert res.scale == 1.0
        assert ate(gt, gt.transformed(T), align="none").rmse > 0.1


def test_random_sim3_aligns_back_to_zero_only_with_scale(rng):
    gt = _random_trajectory(rng)
    for s in (0.2, 3.7):
        T = _random_rigid(rng)
        moved = gt.transformed(T, scale=s)
        res = ate(gt, moved, align="sim3")
        assert res.rmse < 1e-9
        assert res.scale == pytest.approx(1.0 / s, rel=1e-9)
        assert ate(gt, moved, align="se3").rmse > 1e-3


def test_alignment_does_not_depend_on_the_estimate_frame(rng):
    gt = _random_trajectory(rng)
    noisy = Trajectory(gt.timestamps, gt.poses.copy())
    noisy.poses[:, :3, 3] += rng.normal(0, 0.01, (len(gt), 3))
    base = ate(gt, noisy, align="se3")
    moved = ate(gt, noisy.transformed(_random_rigid(rng)), align="se3")
    assert base.rmse > 0.005
    assert moved.rmse == pytest.approx(base.rmse, rel=1e-9)
    np.testing.assert_allclose(moved.errors, base.errors, atol=1e-12)


def test_ate_of_a_known_offset_without_alignment(rng):
    gt = _random_trajectory(rng)
    shifted = gt.transformed(make_transform(np.eye(3), [0.03, -0.04, 0.0]))
    res = ate(gt, shifted, align="none")
    assert res.rmse == pytest.approx(0.05, rel=1e-12)
    assert res.min == pytest.approx(0.05, rel=1e-12)
    assert res.std == pytest.approx(0.0, abs=1e-12)


def _drifted(gt: Trajectory, D: np.ndarray) -> Trajectory:
    """Estimate whose every step is the true step followed by the constant error D."""
    poses = [gt.poses[0]]
    for k in range(1, len(gt)):
        step = np.linalg.inv(gt.poses[k - 1]) @ gt.poses[k]
        poses.append(poses[-1] @ step @ D)
    return Trajectory(gt.timestamps, np.array(poses), "drifted")


def test_constant_drift_gives_known_rpe(rng):
    gt = _random_trajectory(rng, 150)
    D = se3_exp(np.array([0.002, -0.001, 0.003, 0.004, 0.0, -0.003]))
    res = rpe(gt, _drifted(gt, D), delta=1)
    assert res.pairs == len(gt) - 1
    expected_t = float(np.linalg.norm(D[:3, 3]))
    expected_r = np.degrees(rotation_angle(D[:3, :3]))
    np.testing.assert_allclose(res.trans_errors, expected_t, rtol=1e-7)
    np.testing.assert_allclose(res.rot_errors_deg, expected_r, rtol=1e-7)
    assert res.trans_rmse == pytest.approx(expected_t, rel=1e-7)
    assert res.rot_max_deg == pytest.approx(expected_r, rel=1e-7)
    # SE(3) alignment cannot change RPE.
    aligned = rpe(gt, _drifted(gt, D), delta=1, align="se3")
    assert aligned.trans_rmse == pytest.approx(res.trans_rmse, rel=1e-9)


def test_pure_translation_drift_accumulates_over_delta(rng):
    gt = _random_trajectory(rng, 121)
    D = make_transform(np.eye(3), [0.001, 0.002, -0.002])  # 3 mm per frame, camera frame
    # Over d frames the errors compose to (I, sum of rotated offsets); for a pure translation
    # error the norm is exactly d * 3 mm only if the camera does not rotate, so check that case.
    still = Trajectory(gt.timestamps, np.tile(np.eye(4), (len(gt), 1, 1)))
    res = rpe(still, _drifted(still, D), delta=10)
    assert res.pairs == 12
    np.testing.assert_allclose(res.trans_errors, 0.03, rtol=1e-12)
    np.testing.assert_allclose(res.rot_errors_deg, 0.0, atol=1e-12)


def test_scale_drift_is_removed_by_sim3_only(rng):
    gt = _random_trajectory(rng)
    half = gt.transformed(np.eye(4), scale=0.5)
    steps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    res = rpe(gt, half, delta=1)
    # Each estimated step is half the true one (same rotation): error is half the step length.
    np.testing.assert_allclose(res.trans_errors, 0.5 * steps, rtol=1e-9, atol=1e-15)
    assert rpe(gt, half, delta=1, align="sim3").trans_rmse < 1e-12


def test_delta_pairs_frames_and_seconds():
    t = np.arange(10) * 0.1
    assert delta_pairs(t, 3).tolist() == [[0, 3], [3, 6], [6, 9]]
    assert delta_pairs(t, 1).shape == (9, 2)
    assert delta_pairs(t, 0.3, "seconds").tolist() == [[0, 3], [3, 6], [6, 9]]
    # A gap: 0.0 0.1 0.2 then 1.0 1.1 1.2. From 0.2 the nearest to +0.1 s is 1.0 (0.8 s away):
    # not a pair, the chain restarts at 1.0.
    g = np.array([0.0, 0.1, 0.2, 1.0, 1.1, 1.2])
    assert delta_pairs(g, 0.1, "seconds").tolist() == [[0, 1], [1, 2], [3, 4], [4, 5]]
    with pytest.raises(EvaluationError, match="whole number"):
        delta_pairs(t, 1.5)
    with pytest.raises(EvaluationError):
        delta_pairs(t, 0)
    with pytest.raises(EvaluationError):
        delta_pairs(t, 1, "meters")


def test_rpe_in_seconds_equals_frames_at_a_fixed_rate(rng):
    gt = _random_trajectory(rng, 90, dt=0.05)
    est = _drifted(gt, se3_exp(np.array([0.001, 0, 0, 0.002, 0, 0])))
    frames = rpe(gt, est, delta=4)
    seconds = rpe(gt, est, delta=0.2, delta_unit="seconds")
    np.testing.assert_array_equal(frames.index_pairs, seconds.index_pairs)
    assert seconds.trans_rmse == pytest.approx(frames.trans_rmse, rel=1e-12)


# ---- results, inputs, round trips ---------------------------------------------------------------

def test_result_dicts_have_exactly_the_documented_keys(rng):
    gt = _random_trajectory(rng, 50)
    a = ate(gt, gt)
    r = rpe(gt, gt)
    assert list(a.to_dict()) == ["rmse", "mean", "median", "std", "min", "max", "pairs"]
    assert list(r.to_dict()) == ["trans_rmse", "trans_mean", "trans_median", "trans_max", "rot_rmse_deg",
                                 "rot_mean_deg", "rot_median_deg", "rot_max_deg", "pairs"]
    assert isinstance(a, AteResult) and isinstance(r, RpeResult)
    with pytest.raises(AttributeError):
        a.rmse = 1.0  # frozen


def test_per_pair_arrays_are_consistent(rng):
    gt = _random_trajectory(rng, 120)
    est = gt.subset(np.arange(0, 120, 2))
    noisy = Trajectory(est.timestamps, est.poses.copy(), "noisy")
    noisy.poses[:, :3, 3] += rng.normal(0, 0.02, (len(est), 3))
    res = ate(gt, noisy, align="se3")
    assert res.errors.shape == res.timestamps.shape == (res.pairs,)
    np.testing.assert_array_equal(res.timestamps, noisy.timestamps)
    assert res.rmse == pytest.approx(np.sqrt(np.mean(res.errors ** 2)))
    np.testing.assert_allclose(np.linalg.norm(res.aligned.positions - res.reference.positions, axis=1), res.errors)
    assert res.min <= res.median <= res.max


def test_inputs_are_not_modified(rng):
    gt = _random_trajectory(rng)
    est = gt.transformed(_random_rigid(rng), scale=2.0)
    before_gt, before_est = gt.poses.copy(), est.poses.copy()
    ate(gt, est, align="sim3")
    rpe(gt, est, align="sim3")
    np.testing.assert_array_equal(gt.poses, before_gt)
    np.testing.assert_array_equal(est.poses, before_est)


def test_tum_round_trip_keeps_the_numbers(rng, tmp_path):
    gt = _random_trajectory(rng, 80)
    est = gt.transformed(_random_rigid(rng), scale=1.3)
    est.poses[:, :3, 3] += rng.normal(0, 0.01, (len(est), 3))
    gt_path, est_path = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_trajectory(str(gt_path), gt)
    write_trajectory(str(est_path), est, header="round trip")
    back = read_trajectory(str(est_path))
    np.testing.assert_allclose(back.poses, est.poses, atol=5e-9)
    np.testing.assert_allclose(back.timestamps, est.timestamps, atol=1e-6)
    direct = ate(gt, est, align="sim3")
    from_files = ate(str(gt_path), str(est_path), align="sim3")
    assert from_files.rmse == pytest.approx(direct.rmse, rel=1e-6)
    assert from_files.pairs == direct.pairs == 80
    # evo reads what we write and gets the same numbers.
    metrics, sync, main_ape, _, file_interface = _evo()
    r, e = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_path)),
                                       file_interface.read_tum_trajectory_file(str(est_path)), max_diff=0.02)
    expected = main_ape.ape(r, e, metrics.PoseRelation.translation_part, align=True, correct_scale=True)
    assert from_files.rmse == pytest.approx(expected.stats["rmse"], rel=1e-9)


# ---- errors -------------------------------------------------------------------------------------

def test_fewer_than_three_poses(rng, tmp_path):
    gt = _random_trajectory(rng, 30)
    with pytest.raises(EvaluationError, match="2 poses, at least 3"):
        ate(gt, gt.subset([0, 1]))
    path = tmp_path / "two.txt"
    write_trajectory(str(path), gt.subset([0, 1]))
    with pytest.raises(EvaluationError, match=str(path)):
        rpe(gt, str(path))


def test_no_matching_timestamps_names_both_files(rng, tmp_path):
    gt = _random_trajectory(rng, 30)
    late = Trajectory(gt.timestamps + 100.0, gt.poses)
    a, b = tmp_path / "gt.txt", tmp_path / "late.txt"
    write_trajectory(str(a), gt)
    write_trajectory(str(b), late)
    with pytest.raises(EvaluationError, match="no matching timestamps") as info:
        ate(str(a), str(b))
    assert str(a) in str(info.value) and str(b) in str(info.value)
    # The offset brings them together again.
    assert ate(str(a), str(b), offset=-100.0).rmse < 1e-6


def test_too_few_matches_and_degenerate_alignment(rng):
    gt = _random_trajectory(rng, 30)
    partly = Trajectory(np.concatenate([gt.timestamps[:2], gt.timestamps[2:] + 50]), gt.poses)
    with pytest.raises(EvaluationError, match="only 2 poses match"):
        ate(gt, partly)
    line = Trajectory(gt.timestamps, np.tile(np.eye(4), (30, 1, 1)))
    line.poses[:, 0, 3] = np.linspace(0, 1, 30)  # all positions on one line
    straight = Trajectory(gt.timestamps, line.poses.copy())
    with pytest.raises(EvaluationError, match="one line"):
        ate(straight, line, align="se3")
    assert ate(straight, line, align="none").rmse == 0.0


def test_non_finite_poses_in_memory(rng):
    gt = _random_trajectory(rng, 30)
    broken = Trajectory(gt.timestamps, gt.poses.copy(), "broken")
    broken.poses[7, 1, 3] = np.nan
    with pytest.raises(EvaluationError, match="broken: pose 7"):
        ate(gt, broken)


def test_bad_settings_raise_evaluation_errors(rng):
    gt = _random_trajectory(rng, 30)
    with pytest.raises(EvaluationError, match="align must be one of"):
        ate(gt, gt, align="umeyama")
    with pytest.raises(EvaluationError, match="max_diff"):
        ate(gt, gt, max_diff=-1.0)
    with pytest.raises(EvaluationError, match="leaves no pose pair"):
        rpe(gt, gt, delta=40)
    with pytest.raises(EvaluationError, match="delta_unit"):
        rpe(gt, gt, delta_unit="metres")
    with pytest.raises(EvaluationError):
        alignment(gt.positions, gt.positions, "sim2")


def test_malformed_and_missing_files_raise_input_errors(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=rf"{bad}:3: expected 8 columns"):
        ate(str(bad), str(bad))
    nan = tmp_path / "nan.txt"
    nan.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n")
    with pytest.raises(InputError, match=rf"{nan}:2"):
        ate(str(nan), str(nan))
    with pytest.raises(InputError, match="file not found"):
        ate(str(tmp_path / "missing.txt"), str(bad))
