"""Loop closure (dynslam.loops): retrieval index == brute force, RANSAC, loops on real frames
against ground truth, masked pixels ignored, no false loops on a repeated texture, exact resume."""

from __future__ import annotations

import numpy as np
import pytest

from dynslam.config import LoopConfig
from dynslam.geometry import inverse, rotation_angle, se3_exp, transform_points
from dynslam.loops import (InvertedIndex, LoopDetector, LoopError, Vocabulary, changed_pixels, point_information,
                           ransac_rigid)
from dynslam.types import Keyframe, OdometryEstimate


def _cam(rpy):
    return rpy[0].intrinsics


def _error(T_est, T_gt):
    e = inverse(T_gt) @ T_est
    return float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e[:3, :3])))


@pytest.fixture(scope="module")
def rpy_keyframes():
    """Every 3rd of the first 150 fr1_rpy frames as keyframes at their ground-truth poses."""
    from conftest import shared_path
    from dynslam.io.tum import TumSequence

    seq = TumSequence(str(shared_path("rgbd_dataset_freiburg1_rpy")))
    gt, valid = seq.groundtruth_at()
    kfs = []
    for n, fi in enumerate(range(0, 150, 3)):
        assert valid[fi]
        f = seq[fi]
        kfs.append(Keyframe(n, fi, f.timestamp, f, gt[fi]))
    return seq, kfs


def _indexed(vocab, descs):
    """An InvertedIndex of the keyframes' descriptors and their dense BoW vectors (rows)."""
    index = InvertedIndex(vocab.size)
    dense = np.zeros((len(descs), vocab.size))
    for k, d in enumerate(descs):
        words, w = vocab.bow(d)
        index.add(k, words, w)
        dense[k, words] = w
        assert w.sum() == pytest.approx(1.0)
    return index, dense


def _brute_scores(dense, words, weights):
    """L1 scores of a query against the dense vectors (Galvez-Lopez 2012, eq. 2)."""
    q = np.zeros(dense.shape[1])
    q[words] = weights
    return 1.0 - 0.5 * np.abs(dense - q).sum(axis=1)


def test_inverted_index_scores_equal_brute_force_l1(rng):
    descs = [rng.integers(0, 2**63, size=(200, 4), dtype=np.uint64) for _ in range(6)]
    # Make keyframes share descriptors so scores are not all zero.
    descs[3][:100] = descs[1][:100]
    vocab = Vocabulary.train(descs, branching=10, depth=3, iterations=4, rng=rng)
    index, dense = _indexed(vocab, descs)
    qw, qv = vocab.bow(descs[1])
    brute = _brute_scores(dense, qw, qv)
    assert np.allclose(index.scores(qw, qv, len(descs)), brute, atol=1e-12)
    assert brute[1] == pytest.approx(1.0)
    assert brute[3] > max(brute[[0, 2, 4, 5]]) + 0.2  # keyframe 3 shares half of its descriptors
    # Many keyframes: the flat layout is rebuilt as words fill up, and scores stay those of the
    # dense vectors; every keyframe scores 1 against itself.
    more = [descs[k % 6].copy() for k in range(40)]
    for k, d in enumerate(more):
        d[rng.random(d.shape[0]) < 0.3] = rng.integers(0, 2**63, size=4, dtype=np.uint64)
    index, dense = _indexed(vocab, more)
    assert index.rebuilds >= 2
    for k in (0, 17, 39):
        qw, qv = vocab.bow(more[k])
        got = index.scores(qw, qv, len(more))
        assert np.allclose(got, _brute_scores(dense, qw, qv), atol=1e-12)
        assert got[k] == pytest.approx(1.0)
    with pytest.raises(LoopError, match="twice"):
        index.add(40, np.array([3, 3]), np.array([0.5, 0.5]))


def _reference_train(descriptors, branching, depth, iterations, rng):
    """Vocabulary tree by the book (Galvez-Lopez 2012): k-means++ seeding with rng.choice, Lloyd
    iterations, per-cluster bitwise majority; Hamming distances by popcount. Returns
    (centers, children) as Vocabulary.train builds them."""
    data = np.concatenate(descriptors)
    ham = lambda a, b: np.bitwise_count(a[:, None, :] ^ b[None, :, :]).sum(axis=-1)
    centers, children, todo = [np.zeros(4, np.uint64)], [[-1] * branching], [(0, np.arange(data.shape[0]), 0)]
    while todo:
        node, idx, level = todo.pop(0)
        if level >= depth or idx.shape[0] <= branching:
            continue
        sub = data[idx]
        seeds = [int(rng.integers(sub.shape[0]))]
        dmin = ham(sub, sub[seeds]).min(axis=1).astype(np.float64)
        for _ in range(1, branching):
            p = dmin**2
            if p.sum() <= 0:
                break
            seeds.append(int(rng.choice(sub.shape[0], p=p / p.sum())))
            dmin = np.minimum(dmin, ham(sub, sub[seeds[-1:]])[:, 0])
        cent, assign = sub[seeds].copy(), None
        for _ in range(iterations):
            new_assign = np.argmin(ham(sub, cent), axis=1)
            if assign is not None and np.array_equal(new_assign, assign):
                break
            assign = new_assign
            for c in range(cent.shape[0]):
                members = sub[assign == c]
                if members.shape[0]:
                    bits = np.unpackbits(members.view(np.uint8), axis=1)
                    cent[c] = np.packbits(bits.sum(axis=0) * 2 > members.shape[0]).view(np.uint64)
        for c in range(cent.shape[0]):
            if np.any(assign == c):
                children[node][c] = len(centers)
                centers.append(cent[c])
                children.append([-1] * branching)
                todo.append((len(centers) - 1, idx[assign == c], level + 1))
    return np.array(centers, dtype=np.uint64), np.array(children, dtype=np.int32)


def test_vocabulary_training_equals_the_reference_k_majority_tree(rng):
    """Vocabulary.train (cv2's Hamming kernel, all clusters' votes in one product, the weighted
    seed drawn without rng.choice's checks) builds exactly the tree of the plain algorithm, ties
    and duplicate descriptors included, and uses the random stream the same way."""
    pool = rng.integers(0, 2**63, size=(150, 4), dtype=np.uint64)
    sparse = lambda n: (rng.integers(0, 2**63, (n, 4), dtype=np.uint64) & rng.integers(0, 2**63, (n, 4), dtype=np.uint64)
                        & rng.integers(0, 2**63, (n, 4), dtype=np.uint64))
    descs = [pool[rng.integers(0, 150, 300)] ^ sparse(300) for _ in range(6)]  # few bits apart: many ties
    descs.append(np.repeat(pool[:3], 40, axis=0))  # duplicates: a node whose seeds run out
    for branching, depth, iterations in ((8, 3, 8), (5, 4, 3)):
        a, b = np.random.default_rng(11), np.random.default_rng(11)
        vocab = Vocabulary.train(descs, branching, depth, iterations, a)
        centers, children = _reference_train(descs, branching, depth, iterations, b)
        np.testing.assert_array_equal(vocab.centers, centers)
        np.testing.assert_array_equal(vocab.children, children)
        assert vocab.size == int((children < 0).all(axis=1).sum()) > branching ** (depth - 1)
        assert a.integers(1 << 30) == b.integers(1 << 30)  # the same draws were taken


def test_compiled_word_lookup_equals_the_numpy_descent(rng):
    """Vocabulary.transform (the compiled descent) gives every descriptor the word of the numpy
    reference, level by level with np.argmin's lowest-index tie rule, on a trained tree and on
    descriptors a few bits from its centres (many equal distances)."""
    pool = rng.integers(0, 2**63, size=(200, 4), dtype=np.uint64)
    descs = [pool[rng.integers(0, 200, 400)] ^ (rng.integers(0, 2**63, (400, 4), dtype=np.uint64)
                                                & rng.integers(0, 2**63, (400, 4), dtype=np.uint64)) for _ in range(4)]
    vocab = Vocabulary.train(descs, 8, 3, 5, np.random.default_rng(3))
    near = vocab.centers[rng.integers(1, vocab.centers.shape[0], 3000)] ^ (np.uint64(1) << rng.integers(0, 64, (3000, 4)).astype(np.uint64))
    for q in (np.concatenate(descs), near, rng.integers(0, 2**63, (3000, 4), dtype=np.uint64), np.zeros((0, 4), np.uint64)):
        words = vocab.transform(q)
        assert words.dtype == np.int32 and words.shape == (q.shape[0],)
        np.testing.assert_array_equal(words, vocab.transform_numpy(q))
    assert np.unique(vocab.transform(near)).size > vocab.size // 2
    with pytest.raises(LoopError, match=r"expected \(N, 4\)"):
        vocab.transform(np.zeros((5, 3), np.uint64))


def test_stored_images_are_exact_and_the_new_keyframe_is_the_callers(rpy_keyframes):
    """The detector keeps a keyframe's colour, depth and mask bit for bit (no codec), and hands the
    dense refinement the keyframe being added as the caller's own object (what the pipeline
    prepared for it then serves), the older one rebuilt from the store."""
    from dynslam.loops import _PackedKeyframe

    _, kfs = rpy_keyframes
    mask = np.zeros(kfs[0].frame.depth.shape, bool)
    mask[100:180, 200:333] = True
    kf = Keyframe(kfs[5].id, kfs[5].frame_index, kfs[5].timestamp, kfs[5].frame, kfs[5].T_world_cam, mask)
    meta, images = _PackedKeyframe.pack(kf)
    back = meta.unpack(images)
    assert back.frame.rgb.dtype == np.uint8 and np.array_equal(back.frame.rgb, kf.frame.rgb)
    assert back.frame.depth.dtype == np.float32 and back.frame.depth.tobytes() == kf.frame.depth.tobytes()
    assert back.mask.dtype == bool and np.array_equal(back.mask, mask)
    assert (back.id, back.frame_index, back.timestamp) == (kf.id, kf.frame_index, kf.timestamp)
    assert np.array_equal(back.T_world_cam, kf.T_world_cam)
    assert meta.unpack((images[0], images[1], None)).mask is None
    seen = []

    def refine(kf_i, kf_j, T_init):
        seen.append((kf_i, kf_j))
        return OdometryEstimate(T_init, np.eye(6) * 1e4, ok=True)

    det = LoopDetector(LoopConfig(skip_recent=8), _cam(rpy_keyframes))
    by_id = {k.id: k for k in kfs}
    for k in kfs:
        det.add_keyframe(k, refine=refine)
    assert seen
    for kf_i, kf_j in seen:
        assert kf_j is by_id[kf_j.id]
        old = by_id[kf_i.id if kf_i.id >= 0 else (-1 - kf_i.id) >> 32]
        assert kf_i is not old and np.array_equal(kf_i.frame.rgb, old.frame.rgb)
        assert kf_i.frame.depth.tobytes() == old.frame.depth.tobytes()


def test_ransac_recovers_transform_with_outliers(rng):
    T = se3_exp([0.2, -0.1, 0.3, 0.5, -0.2, 0.1])
    src = rng.uniform(-2, 2, size=(200, 3)) + [0, 0, 3]
    dst = transform_points(T, src) + rng.normal(0, 0.005, size=src.shape)
    outliers = rng.choice(200, 100, replace=False)
    dst[outliers] = rng.uniform(-2, 2, size=(100, 3)) + [0, 0, 3]
    T_est, inl = ransac_rigid(src, dst, 0.03, 400, np.random.default_rng(0))
    t_err, r_err = _error(T_est, T)
    assert t_err < 0.005 and r_err < 0.2
    assert inl.sum() >= 95 and not inl[outliers].sum() > 5


def test_point_information_matches_numeric_hessian(rng):
    T = se3_exp([0.1, 0.2, -0.1, 0.3, 0.0, 0.2])
    p = rng.uniform(-1, 1, size=(20, 3)) + [0, 0, 2]
    H = point_information(p, T, 0.01)
    J = np.zeros((60, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        J[:, k] = ((transform_points(T @ se3_exp(d), p) - transform_points(T @ se3_exp(-d), p)) / 2e-6).ravel()
    A = J.T @ J / 0.01**2
    assert np.allclose(H, A, rtol=1e-5, atol=1e-9 * np.abs(A).max())


@pytest.fixture(scope="module")
def rpy_run(rpy_keyframes):
    """One detector run over the fr1_rpy keyframes: (detector, results per keyframe)."""
    _, kfs = rpy_keyframes
    det = LoopDetector(LoopConfig(skip_recent=8), _cam(rpy_keyframes))
    return det, [det.add_keyframe(kf) for kf in kfs]


def test_loops_on_real_frames_match_ground_truth(rpy_keyframes, rpy_run):
    _, kfs = rpy_keyframes
    det, results = rpy_run
    accepted = [loop for r in results for loop in r.accepted]
    assert len(accepted) >= 10
    errors = []
    for loop in accepted:
        assert loop.j - loop.i >= 8
        T_gt = inverse(kfs[loop.i].T_world_cam) @ kfs[loop.j].T_world_cam
        errors.append(_error(loop.T_i_j, T_gt))
    errors = np.array(errors)
    # fr1 images keep their lens distortion (k1 = 0.26, not modelled here) and fr1_rpy turns fast
    # (blur, rolling shutter): single loops are off by up to ~0.17 m / 9 deg, typical ones by a few cm.
    assert errors[:, 0].max() < 0.2 and errors[:, 1].max() < 10.0, errors.max(axis=0)
    assert np.median(errors[:, 0]) < 0.06 and np.median(errors[:, 1]) < 4.0, np.median(errors, axis=0)
    # Relocalisation of a frame that is not a keyframe.
    seq, _ = rpy_keyframes
    gt, _ = seq.groundtruth_at()
    frame = seq[70]
    reloc = det.query(frame)
    assert reloc is not None and reloc.inliers >= det.cfg.min_inliers
    kf = kfs[reloc.keyframe_id]
    t_err, r_err = _error(reloc.T_kf_cur, inverse(kf.T_world_cam) @ gt[70])
    assert t_err < 0.1 and r_err < 6.0


def test_refine_is_used_and_can_reject(rpy_keyframes):
    _, kfs = rpy_keyframes
    calls = []

    def refine(kf_i, kf_j, T_init):
        calls.append((kf_i.id, kf_j.id))
        # A dense aligner that "converges" 0.5 m away: the loop must be rejected.
        return OdometryEstimate(T_init @ se3_exp([0, 0, 0, 0.5, 0, 0]), np.eye(6) * 1e4, ok=True)

    det = LoopDetector(LoopConfig(skip_recent=8), _cam(rpy_keyframes))
    results = [det.add_keyframe(kf, refine=refine) for kf in kfs]
    assert calls
    assert not any(r.accepted for r in results)
    reasons = [reason for r in results for _, reason in r.rejected]
    assert any("dense refinement moved" in reason for reason in reasons)
    # Every result is JSON-serialisable.
    import json

    json.dumps([r.to_dict() for r in results])


def test_refinement_must_agree_with_ransac_within_its_uncertainty(rpy_keyframes, rpy_run):
    """A dense alignment that slides 6 cm / 4.4 deg away (inside refine_max_*: the case of loop 0-96
    on synth room --loop seed 2) is rejected; the same pairs pass when it moves the pose by 2 mm /
    0.1 deg, with a small chi2 reported in loops.json; with the test off the slid loops pass."""
    from dataclasses import replace

    from dynslam.loops import LoopResult

    det, results = rpy_run
    slide = se3_exp([0.0, np.radians(4.4), 0.0, 0.06, 0.0, 0.0])
    nudge = se3_exp([np.radians(0.1), 0.0, 0.0, 0.0, 0.002, 0.0])

    def by(step):
        return lambda kf_i, kf_j, T_init: OdometryEstimate(T_init @ step, np.eye(6) * 1e4, ok=True)

    pairs = sorted({(loop.i, loop.j) for r in results for loop in r.accepted})
    assert len(pairs) >= 10
    for i, j in pairs:
        loop, why = det._verify(i, j, by(slide))
        assert loop is None and "disagrees with RANSAC" in why, why
        assert det._last_refine_chi2 > det.cfg.refine_max_chi2
        loop, why = det._verify(i, j, by(nudge))
        assert loop is not None, why
        assert 0.0 < det._last_refine_chi2 < 1.0
    cfg = det.cfg
    try:
        det.cfg = replace(cfg, refine_max_chi2=0.0)
        # (fr1_rpy's RANSAC poses are off by up to a few degrees, so slid ones may leave the drift budget.)
        off = [det._verify(i, j, by(slide)) for i, j in pairs]
    finally:
        det.cfg = cfg
    assert not any("disagrees" in why for _, why in off)
    assert sum(loop is not None for loop, _ in off) >= 0.7 * len(pairs), [why for _, why in off if why]
    # An accepted loop carries its chi2 into loops.json.
    fresh = LoopDetector(LoopConfig(), _cam(rpy_keyframes))
    loop, _ = det._verify(*pairs[0], by(nudge))
    result = LoopResult()
    fresh._accept({"i": loop.i, "j": loop.j, "loop": loop, "refine_chi2": 0.25}, result)
    assert result.accepted_dicts()[0]["refine_chi2"] == 0.25


def test_features_avoid_masked_pixels(rpy_keyframes):
    _, kfs = rpy_keyframes
    det = LoopDetector(LoopConfig(), _cam(rpy_keyframes))
    frame = kfs[0].frame
    mask = np.zeros(frame.depth.shape, bool)
    mask[:, :320] = True
    feats = det.features(frame, mask)
    assert feats.desc.shape[0] > 100
    assert feats.pixels[:, 0].min() >= 320 + det.cfg.mask_dilate_px - 1
    with pytest.raises(LoopError, match="mask shape"):
        det.features(frame, mask[:10])


def test_resume_gives_same_loops(rpy_keyframes, rpy_run):
    _, kfs = rpy_keyframes
    cfg = LoopConfig(skip_recent=8)
    ref = [r.to_dict() for r in rpy_run[1]]
    half = LoopDetector(cfg, _cam(rpy_keyframes))
    out = [half.add_keyframe(kf).to_dict() for kf in kfs[:25]]
    resumed = LoopDetector(cfg, _cam(rpy_keyframes))
    resumed.load_state_dict(half.state_dict())
    out += [resumed.add_keyframe(kf).to_dict() for kf in kfs[25:]]
    assert out == ref


def test_disabled_detects_nothing(rpy_keyframes):
    _, kfs = rpy_keyframes
    det = LoopDetector(LoopConfig(enabled=False, skip_recent=8), _cam(rpy_keyframes))
    assert not any(det.add_keyframe(kf).accepted for kf in kfs[:40])
    with pytest.raises(LoopError, match="already"):
        det.add_keyframe(kfs[0])


@pytest.mark.slow
def test_no_false_loop_on_repeated_texture(tmp_path):
    """A room with a periodic 1 m texture on every wall: matches onto the wrong wall (90 and 180
    degree turns) verify geometrically; the drift budget must reject them, and the true loop at
    the end of the lap must still be found."""
    from dynslam.io.tum import TumSequence
    from dynslam.synth.room import generate_room

    out = generate_room(tmp_path / "rep", frames=100, loop=True, texture="repeated", fps=3.0, scale=0.3)
    seq = TumSequence(str(out))
    gt, valid = seq.groundtruth_at()
    assert valid.all()

    def run(cfg):
        det = LoopDetector(cfg, seq.intrinsics)
        loops = []
        for n in range(len(seq)):
            f = seq[n]
            loops += det.add_keyframe(Keyframe(n, n, f.timestamp, f, gt[n])).accepted
        errors = [_error(loop.T_i_j, inverse(gt[loop.i]) @ gt[loop.j]) for loop in loops]
        return sum(t > 0.2 or r > 10.0 for t, r in errors), sum(t < 0.1 and r < 3.0 for t, r in errors)

    false, true = run(LoopConfig(skip_recent=8))
    assert false == 0 and true >= 1
    # Without the drift budget the same detector is fooled: the sequence does tempt it.
    unbounded = LoopConfig(skip_recent=8, max_drift_ratio=100.0, max_drift_rotation_deg_per_m=1000.0,
                           max_drift_rotation_offset_deg=180.0)
    false, _ = run(unbounded)
    assert false >= 3


def test_verification_stops_early_and_skips_closed_places(rpy_keyframes):
    """Best-first verification stops at the first verified candidate and a place closed by a recent
    loop is not verified again: far fewer verifications, loops still found and accurate."""
    _, kfs = rpy_keyframes

    def run(cfg):
        det = LoopDetector(cfg, _cam(rpy_keyframes))
        loops, verified, skipped = [], 0, 0
        for kf in kfs:
            r = det.add_keyframe(kf)
            loops += r.accepted
            verified += det.last_timing.get("verified_candidates", 0)
            skipped += sum("already closed" in why for _, why in r.rejected)
        return loops, verified, skipped

    loops, verified, skipped = run(LoopConfig(skip_recent=8))
    all_loops, all_verified, all_skipped = run(LoopConfig(skip_recent=8, max_verified=1000, closed_place_keyframes=0))
    assert skipped > 0 and all_skipped == 0
    assert verified < 0.5 * all_verified, (verified, all_verified)
    assert 5 <= len(loops) < len(all_loops)
    for loop in loops:
        t_err, r_err = _error(loop.T_i_j, inverse(kfs[loop.i].T_world_cam) @ kfs[loop.j].T_world_cam)
        assert t_err < 0.2 and r_err < 10.0


def test_dense_refinement_runs_only_within_the_drift_budget(rpy_keyframes):
    """The drift check on the RANSAC pose comes before the (costly) dense refinement."""
    _, kfs = rpy_keyframes
    shift = np.eye(4)
    shift[0, 3] = 3.0  # from keyframe 25 on, the pose estimate has "drifted" by 3 m at once
    moved = [Keyframe(kf.id, kf.frame_index, kf.timestamp, kf.frame,
                      shift @ kf.T_world_cam if kf.id >= 25 else kf.T_world_cam) for kf in kfs]
    calls = []

    def refine(kf_i, kf_j, T_init):
        # An older keyframe whose mask the change check grew comes as -1 - (i << 32 | j).
        calls.append((kf_i.id if kf_i.id >= 0 else (-1 - kf_i.id) >> 32, kf_j.id))
        return OdometryEstimate(T_init, np.eye(6) * 1e4, ok=True)

    det = LoopDetector(LoopConfig(skip_recent=8), _cam(rpy_keyframes))
    results = [det.add_keyframe(kf, refine=refine) for kf in moved]
    assert calls
    assert not any(i < 25 <= j for i, j in calls), calls
    crossing = [why for r in results for (i, j), why in r.rejected if i < 25 <= j]
    assert any("drift budget" in why for why in crossing)


def test_proximity_ranks_by_scene_motion_not_camera_distance():
    """Of two old keyframes, the one turned less wins over one slightly nearer but turned more."""
    from dynslam.loops import _Features
    from dynslam.types import CameraIntrinsics

    cfg = LoopConfig(skip_recent=1, proximity_candidates=1, island_size=0, vocabulary_keyframes=100)
    det = LoopDetector(cfg, CameraIntrinsics(300.0, 300.0, 160.0, 120.0, 320, 240))
    pts = np.column_stack([np.zeros(50), np.zeros(50), np.full(50, 2.0)])  # scene 2 m ahead
    feats = _Features(np.zeros((50, 4), np.uint64), pts, np.zeros((50, 2), np.float32))

    def pose(x, yaw_deg):
        return se3_exp([0.0, np.radians(yaw_deg), 0.0, x, 0.0, 0.0])

    det.add_features(0, feats, pose(0.35, 16.0), 0.0)  # 0.35 m away, turned 16 deg
    det.add_features(1, feats, pose(0.38, 11.6), 1.0)  # 0.38 m away, turned 11.6 deg
    det.add_features(2, feats, pose(5.0, 0.0), 2.0)  # elsewhere (the path in between)
    det.add_features(3, feats, pose(0.0, 0.0), 3.0)
    assert det._proximity_candidates(3, 2, set()) == [(1, 0.0)]


def test_images_on_disk_refine_and_resume_exactly(rpy_keyframes, tmp_path):
    """loops.store_memory_mb = 0: every keyframe image is read back from the spill file for the dense
    refinement; the inputs, the loops and a resume through a checkpoint folder equal the in-memory run."""
    from dynslam.io.checkpoint import CheckpointStore

    _, kfs = rpy_keyframes

    def run(cfg, resume_at=None):
        calls = []

        def refine(kf_i, kf_j, T_init):
            calls.append((kf_i.id, kf_j.id, hash(kf_i.frame.rgb.tobytes()), hash(kf_j.frame.depth.tobytes()),
                          None if kf_j.mask is None else int(kf_j.mask.sum())))
            return OdometryEstimate(T_init, np.eye(6) * 1e4, ok=True)

        det = LoopDetector(cfg, _cam(rpy_keyframes))
        out = []
        for n, kf in enumerate(kfs):
            if n == resume_at:
                ck = CheckpointStore(str(tmp_path / "ck"))
                ck.write({"loops": det.state_dict()})
                ck.write({"loops": det.state_dict()})
                assert ck.last_new_bytes == 0  # spilled images are not appended again
                det = LoopDetector(cfg, _cam(rpy_keyframes))
                det.load_state_dict(CheckpointStore(ck.folder).read()["loops"])
            out.append(det.add_keyframe(kf, refine=refine).to_dict())
        return out, calls, det

    corner = np.zeros(kfs[0].frame.depth.shape, bool)
    corner[:60, :80] = True  # a mask, so that its bit-packed copy is on disk too
    kfs = [Keyframe(k.id, k.frame_index, k.timestamp, k.frame, k.T_world_cam, corner) for k in kfs]
    ref, ref_calls, ref_det = run(LoopConfig(skip_recent=8))
    assert not ref_det._images.disk and ref_calls
    out, calls, det = run(LoopConfig(skip_recent=8, store_memory_mb=0.0), resume_at=25)
    assert len(det._images.disk) == len(kfs) and not det._images.memory
    assert out == ref and calls == ref_calls


def test_stored_features_are_compact_and_reproduce_points_exactly(rpy_keyframes):
    from dynslam.loops import _Features, _StoredFeatures

    _, kfs = rpy_keyframes
    det = LoopDetector(LoopConfig(), _cam(rpy_keyframes))
    feats = det.features(kfs[3].frame, None)
    det.add_features(3, feats, kfs[3].T_world_cam, kfs[3].timestamp)
    stored = det._features[3]
    assert isinstance(stored, _StoredFeatures)
    assert stored.points.dtype == np.float64 and np.array_equal(stored.points, feats.points)  # bit for bit
    n = feats.desc.shape[0]
    assert stored.desc.nbytes + stored.pixels.nbytes + stored.z.nbytes == 44 * n  # was 64 bytes per keypoint
    # Features that are not the back-projection of their pixels (synthetic ones) are kept as given.
    odd = _Features(feats.desc, feats.points + 1e-9, feats.pixels)
    assert _StoredFeatures.stored(odd, det.cam) is odd


def test_change_mask_finds_a_mover_that_left(rpy_keyframes):
    """A box pasted into keyframe i's depth 40 % nearer than the scene (a mover that left before
    keyframe j): under the ground-truth pose the depth check finds it, and little else; the dense
    refinement then gets keyframe i with the box masked, under an id of its own (so a cache of
    preparations by keyframe id cannot hand back the unmasked one)."""
    from dataclasses import replace

    seq, kfs = rpy_keyframes
    cam = _cam(rpy_keyframes)
    for a, b in ((0, 2), (20, 22)):  # frames 0-6 and 60-66
        ki, kj = kfs[a], kfs[b]
        depth = ki.frame.depth.copy()
        box = np.zeros(depth.shape, bool)
        box[200:300, 250:400] = True
        box &= depth > 0
        depth[box] *= 0.6
        moved = replace(ki, id=0, frame=replace(ki.frame, depth=depth))
        T = inverse(ki.T_world_cam) @ kj.T_world_cam
        found = changed_pixels(depth, kj.frame.depth, T, cam, 0.05, 0.02)
        assert (found & box).sum() >= 0.9 * box.sum()
        assert (found & ~box).sum() <= 0.03 * found.size  # occlusion edges, depth noise, lens distortion
        det = LoopDetector(LoopConfig(enabled=False), cam)
        det.add_keyframe(moved)
        det.add_keyframe(replace(kj, id=1))
        mi, mj = det._change_masked(0, 1, T)
        assert (mi.id, mj.id) == (-1 - 1, 1) and mj.mask is None
        assert (mi.mask & box).sum() >= 0.9 * box.sum()
        off = LoopDetector(LoopConfig(enabled=False, change_mask=False), cam)
        off.add_keyframe(moved)
        off.add_keyframe(replace(kj, id=1))
        assert [k.id for k in off._change_masked(0, 1, T)] == [0, 1]



def _end_of_lap(error=None, inlier_share=1.0):
    """A lap closed only by its last keyframe, on synthetic features: keyframes 0-29 on a circle of
    radius 1 m look out at a textured cylinder wall (radius 3 m) with a narrow field of view, so
    that only keyframe 29 (half a step before keyframe 0's place) sees keyframe 0's wall again; and
    a pose graph of the exact odometry. ``error`` moves keyframe 39's view (its loop then verifies
    off the truth by it); ``inlier_share`` keeps that share of keyframe 39's landmarks.
    Returns (detector, graph, true T_0_29)."""
    from dynslam.backend import PoseGraph
    from dynslam.config import BackendConfig
    from dynslam.loops import _Features
    from dynslam.types import CameraIntrinsics, RGBDFrame

    rng = np.random.default_rng(7)
    cam = CameraIntrinsics(600.0, 600.0, 160.0, 120.0, 320, 240)
    n_pts = 12000
    ang = rng.uniform(0, 2 * np.pi, n_pts)
    world = np.column_stack([3.0 * np.cos(ang), 3.0 * np.sin(ang), rng.uniform(-0.6, 0.6, n_pts)])
    desc = rng.integers(0, 2**63, size=(n_pts, 4), dtype=np.uint64)

    def pose(a):  # on the circle, optical axis (z) pointing outwards, y down
        z, y = np.array([np.cos(a), np.sin(a), 0.0]), np.array([0.0, 0.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        T[:3, 3] = [np.cos(a), np.sin(a), 0.0]
        return T

    def feats(T_view, keep):
        p = transform_points(inverse(T_view), world)
        z = np.where(p[:, 2] > 0.1, p[:, 2], 1.0)
        u, v = cam.fx * p[:, 0] / z + cam.cx, cam.fy * p[:, 1] / z + cam.cy
        ok = (p[:, 2] > 0.1) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height) & keep
        return _Features(desc[ok], p[ok], np.column_stack([u[ok], v[ok]]).astype(np.float32))

    # The dense refinement agrees with RANSAC; its information gives ~0.8 deg / 2.5 cm after the
    # back end's scale, as refined loops of synth rooms have.
    info = np.diag([5e6] * 3 + [1.6e6] * 3)

    def refine(kf_i, kf_j, T):
        return OdometryEstimate(T, info, ok=True)

    blank = (np.zeros((cam.height, cam.width, 3), np.uint8), np.zeros((cam.height, cam.width), np.float32))
    step = np.radians(12.0)
    poses = [pose(k * step) for k in range(29)] + [pose(-step / 2)]
    det = LoopDetector(LoopConfig(), cam)
    graph = PoseGraph(BackendConfig())
    for k, T in enumerate(poses):
        last = k == len(poses) - 1
        view = T @ error if last and error is not None else T
        keep = rng.random(n_pts) < inlier_share if last else np.ones(n_pts, bool)
        kf = Keyframe(k, k, float(k), RGBDFrame(k, float(k), *blank), T)
        det.add_features(k, feats(view, keep), T, float(k), kf, refine)
        if k == 0:
            graph.add_keyframe(0, T)
        else:
            graph.add_keyframe(k, T, prev_id=k - 1, T_prev_cur=inverse(poses[k - 1]) @ T, information=np.eye(6) * 1e7)
        graph.update()
    return det, graph, inverse(poses[0]) @ poses[-1]


def test_end_of_run_decides_a_lone_loop_with_the_graph():
    """A lap closed only by the last keyframe (synth room --loop seed 0's case): the loop it
    verified waits for a confirmation that cannot come, and is accepted at the end of the run when
    the pose graph finds it plausible; a loop verified 0.5 m / 2 deg off the truth (inside the
    drift budget, with every landmark an inlier) is rejected by the graph's prediction; one with
    few inliers by the stricter count; nothing is left waiting afterwards."""
    from dataclasses import replace

    det, graph, T_true = _end_of_lap()
    waiting = [(h["i"], h["j"]) for h in det._hypotheses if not h["confirmed"]]
    assert waiting == [(0, 29)] and not det._accepted
    r = det.finish(graph.loop_prediction_chi2)
    assert [(c.i, c.j) for c in r.accepted] == [(0, 29)] and not r.rejected
    t_err, r_err = _error(r.accepted[0].T_i_j, T_true)
    assert t_err < 1e-6 and r_err < 1e-4
    d = r.accepted_dicts()[0]
    assert d["end_of_run"] and 0.0 <= d["graph_chi2"] < 1.0
    assert not det._hypotheses and not det.finish(graph.loop_prediction_chi2).accepted  # decided once
    # The graph's uncertainty of the lap's relative pose: ~10 cm (4 deg over 29 edges at the
    # floors); 0.5 m off (inside the drift budget of 0.91 m) is far outside it.
    wrong = se3_exp([0.0, np.radians(2.0), 0.0, 0.0, 0.0, 0.5])
    det, graph, T_true = _end_of_lap(error=wrong)
    assert [(h["i"], h["j"]) for h in det._hypotheses] == [(0, 29)]  # verified: RANSAC and drift budget passed
    t_err, _ = _error(det._hypotheses[0]["T"], T_true)
    assert 0.45 < t_err < 0.55
    r = det.finish(graph.loop_prediction_chi2)
    assert not r.accepted and "from the pose graph's prediction" in r.rejected[0][1], r.rejected
    # Few inliers: rejected before the graph is asked; switched off: nothing is decided.
    det, graph, _ = _end_of_lap(inlier_share=0.2)
    assert det._hypotheses and det._hypotheses[0]["loop"].inliers < det.cfg.final_min_inliers
    r = det.finish(lambda loop: pytest.fail("the graph must not be asked"))
    assert not r.accepted and "RANSAC inliers <" in r.rejected[0][1]
    det, graph, _ = _end_of_lap()
    det.cfg = replace(det.cfg, final_loops=False)
    assert det.finish(graph.loop_prediction_chi2).to_dict() == {"accepted": [], "rejected": []}


def test_prematch_screen_is_exact_or_rejects_hopeless_pairs(rpy_keyframes, rng):
    """Matching every 4th descriptor first: a pair it rejects has fewer than min_inliers matches in
    full, and a pair it lets through gets exactly the one-pass matches (fr1_rpy keyframes 0-150
    frames apart, and unrelated descriptors)."""
    _, kfs = rpy_keyframes
    det = LoopDetector(LoopConfig(), _cam(rpy_keyframes))
    descs = [det.features(kf.frame, None).desc for kf in kfs[::7]]
    noise = [rng.integers(0, 2**63, size=(900, 4), dtype=np.uint64) for _ in range(2)]
    screened, kept = 0, 0
    for a, da in enumerate(descs + noise):
        for b, db in enumerate(descs):
            if a == b:
                continue
            full = det._match(da, db)
            got = det._match(da, db, screen=True)
            if isinstance(got, str):
                screened += 1
                assert full[0].shape[0] < det.cfg.min_inliers, (a, b, got)
            else:
                kept += 1
                assert np.array_equal(got[0], full[0]) and np.array_equal(got[1], full[1])
    assert screened >= 2 * len(descs) and kept >= 30, (screened, kept)
