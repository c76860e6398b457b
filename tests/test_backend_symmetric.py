"""keyframes.symmetric_edges: keyframe edges and local constraints from both directions of the alignment."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from dynslam.config import DynSlamConfig
from dynslam.geometry import inverse, se3_exp, se3_log
from dynslam.keyframes import KeyframePolicy
from dynslam.tracking import Tracker
from dynslam.types import OdometryEstimate, RGBDFrame
from test_odometry import CAM, render_room

STEP = np.array([0.004, -0.006, 0.002, 0.008, -0.004, 0.010])  # per frame: ~0.43 deg, 1.3 cm


def _reverse(T_i_j, e, ok=True, converged=True):
    """A reverse estimate (T_ref_cur = T_j_i) that disagrees with T_i_j by exp(e)."""
    return OdometryEstimate(inverse(T_i_j @ se3_exp(e)), np.eye(6), ok=ok, converged=converged, reason="")


def test_the_midpoint_of_both_directions_and_when_the_reverse_is_not_used():
    policy = KeyframePolicy(DynSlamConfig().keyframes)  # symmetric_max_m 0.1, symmetric_max_deg 5
    T = se3_exp(np.array([0.02, -0.01, 0.03, 0.05, 0.01, -0.02]))
    e = np.array([0.004, -0.002, 0.001, 0.006, -0.004, 0.002])
    M, why = policy.symmetric(T, _reverse(T, e))
    assert why == ""
    np.testing.assert_allclose(M, T @ se3_exp(0.5 * e), atol=1e-12)
    np.testing.assert_allclose(se3_log(inverse(T) @ M), 0.5 * e, atol=1e-12)
    for rev, text in [(_reverse(T, e, ok=False), "not ok"), (_reverse(T, e, converged=False), "did not converge"),
                      (_reverse(T, np.array([0, 0, 0, 0.12, 0, 0])), "disagree by 0.120 m"),
                      (_reverse(T, np.array([0.1, 0, 0, 0, 0, 0])), "5.73 deg")]:
        M, why = policy.symmetric(T, rev)
        assert text in why and np.array_equal(M, T), why


@functools.lru_cache(maxsize=2)
def _scene(seed: int):
    """14 frames of a smooth motion with an unmasked moving box and 1 % depth noise: the forward
    alignments are pulled by the box and the reference's depth noise, the reverse ones the other way."""
    rng = np.random.default_rng(seed)
    poses = [se3_exp(STEP * k) for k in range(14)]
    frames = []
    for k, T in enumerate(poses):
        box = (se3_exp(np.array([0, 0, 0, 0.1 + 0.03 * k, 0.05, 1.3])), 0.12, 3)
        f, _ = render_room(T, index=k, box=box)
        depth = (f.depth * (1 + 0.01 * rng.standard_normal(f.depth.shape))).astype(np.float32)
        frames.append(RGBDFrame(k, k / 30.0, f.rgb, depth))
    return frames, poses


@pytest.mark.parametrize("seed", [0, 3])
def test_symmetric_edges_are_nearer_the_truth_than_the_forward_alignments(seed):
    frames, poses = _scene(seed)
    cfg = DynSlamConfig()
    cfg.odometry.levels = 3
    cfg.keyframes.max_translation = 0.05
    cfg.keyframes.symmetric_edges = True
    tracker = Tracker(cfg, CAM)
    kf_frame, fwd, sym = {}, [], []

    def err(T, i, j):
        return float(np.linalg.norm((inverse(inverse(poses[i]) @ poses[j]) @ T)[:3, 3]))

    for f in frames:
        s = tracker.commit(f, None, tracker.estimate(f, None))
        if s.new_keyframe is None:
            continue
        kf_frame[s.new_keyframe.id] = s.frame_index
        if s.edge is None:
            continue
        assert s.edge_ref is not None
        fwd.append(err(s.edge.T_prev_new, kf_frame[s.edge.prev_id], s.frame_index))
        sym.append(err(tracker.symmetric_edge(s).T_prev_new, kf_frame[s.edge.prev_id], s.frame_index))
        cfg.keyframes.symmetric_edges = False
        one_way = tracker.local_constraints(s)
        cfg.keyframes.symmetric_edges = True
        both = tracker.local_constraints(s)
        assert [(c.i, c.j) for c in one_way.accepted] == [(c.i, c.j) for c in both.accepted]
        assert all(entry["reverse"] == "" for entry in both.log if entry["accepted"])
        for a, b in zip(one_way.accepted, both.accepted):
            np.testing.assert_array_equal(a.information, b.information)  # the information stays the forward one's
            fwd.append(err(a.T_i_j, kf_frame[a.i], s.frame_index))
            sym.append(err(b.T_i_j, kf_frame[b.i], s.frame_index))
    assert len(fwd) >= 5
    # measured 0.62-0.69 over noise seeds 0-4 (the one-lap rooms: 0.66-0.80 on average, BENCHMARKS.md issue 6)
    assert sum(sym) < 0.8 * sum(fwd), (fwd, sym)


def test_off_by_default_gives_the_forward_edge():
    frames, _ = _scene(3)
    cfg = DynSlamConfig()
    cfg.odometry.levels = 3
    cfg.keyframes.max_translation = 0.05
    assert not cfg.keyframes.symmetric_edges  # the default
    tracker = Tracker(cfg, CAM)
    for f in frames[:8]:
        s = tracker.commit(f, None, tracker.estimate(f, None))
        if s.edge is not None:
            assert s.edge_ref is None and tracker.symmetric_edge(s) is s.edge
