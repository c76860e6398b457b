"""Keyframe policy: when the tracker starts a new keyframe, and the edge it hands the back end.

A frame becomes the new keyframe when, relative to the current keyframe, the camera moved more
than keyframes.max_translation or turned more than keyframes.max_rotation_deg, when fewer than
keyframes.min_valid_fraction of the keyframe's selected pixels still match (overlap), when the
fit is poor (odometry residual above keyframes.max_residual), or when keyframes.max_frames frames
were tracked against it. Each new keyframe comes with a
KeyframeEdge to the previous one: the odometry constraint of the back end's pose graph.
``reject_local`` decides which dense alignments of a new keyframe to earlier keyframes become
extra (local) constraints (Kerl et al., IROS 2013; the Tracker runs them). ``symmetric`` turns a
keyframe-to-keyframe alignment and the reverse one (the older keyframe aligned against the newer)
into the constraint the back end gets: their midpoint (keyframes.symmetric_edges).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynslam.config import KeyframeConfig
from dynslam.geometry import inverse, rotation_angle, se3_exp, se3_log
from dynslam.types import OdometryEstimate

__all__ = ["KeyframeEdge", "KeyframePolicy"]


@dataclass(frozen=True)
class KeyframeEdge:
    """Relative pose constraint between consecutive keyframes ``prev_id`` -> ``new_id``.

    T_prev_new: 4x4 pose of the new keyframe in the previous keyframe's camera frame.
    information: 6x6, rotation first, right perturbation (T_prev_new exp(eps)), like
        OdometryEstimate.information: use it as BetweenFactor<Pose3>(prev, new).
    reliable: False when tracking was lost and the new keyframe was started at the last known
        pose (the information is then a weak placeholder: keyframes.reset_sigma_*).
    """

    prev_id: int
    new_id: int
    T_prev_new: np.ndarray
    information: np.ndarray
    reliable: bool = True


class KeyframePolicy:
    """Decides, per tracked frame, whether it becomes the next keyframe."""

    def __init__(self, cfg: KeyframeConfig):
        self.cfg = cfg

    def decide(self, T_kf_cur: np.ndarray, estimate: OdometryEstimate, frames_since_keyframe: int) -> str:
        """Why the current frame should become a keyframe ('' = it should not).

        T_kf_cur: the current camera in the keyframe's frame; estimate: its (ok) odometry;
        frames_since_keyframe: frames tracked against the keyframe, this one included.
        """
        cfg = self.cfg
        dist = float(np.linalg.norm(T_kf_cur[:3, 3]))
        angle = math.degrees(rotation_angle(T_kf_cur[:3, :3]))
        if dist > cfg.max_translation:
            return f"moved {dist:.3f} m > keyframes.max_translation {cfg.max_translation}"
        if angle > cfg.max_rotation_deg:
            return f"turned {angle:.1f} deg > keyframes.max_rotation_deg {cfg.max_rotation_deg}"
        if estimate.valid_fraction < cfg.min_valid_fraction:
            return (f"overlap {estimate.valid_fraction:.2f} < keyframes.min_valid_fraction "
                    f"{cfg.min_valid_fraction}")
        if cfg.max_residual > 0 and estimate.residual > cfg.max_residual:
            # A poor fit (blur, exposure change, a stale keyframe): tracking further frames
            # against this keyframe would repeat it, so the next frames get a fresh reference.
            return f"residual {estimate.residual:.3f} > keyframes.max_residual {cfg.max_residual}"
        if frames_since_keyframe >= cfg.max_frames:
            return f"{frames_since_keyframe} frames >= keyframes.max_frames {cfg.max_frames}"
        return ""

    def reject_local(self, estimate: OdometryEstimate, edge_information: np.ndarray) -> str:
        """Why a dense alignment of a new keyframe to an earlier one is NOT a usable constraint ('' = use it).

        Kerl et al., IROS 2013 Sec. IV-B/D: a constraint is kept when the estimate is healthy and
        its entropy is close to that of the keyframe's own odometry edge, the best-conditioned
        estimate available at that keyframe. The entropy of a Gaussian is
        H = const - 1/2 log det(information), so with the constants dropped (as the paper does)
        the entropy ratio is log det(information) / log det(edge information); a poorly
        overlapping or blurred pair has a flatter cost and a lower ratio.
        """
        cfg = self.cfg
        if not estimate.ok:
            return estimate.reason or "odometry not ok"
        if not estimate.converged:
            return "did not converge"
        if estimate.residual > cfg.local_max_residual:
            return f"residual {estimate.residual:.3f} > keyframes.local_max_residual {cfg.local_max_residual}"
        if estimate.valid_fraction < cfg.min_valid_fraction:
            return f"overlap {estimate.valid_fraction:.2f} < keyframes.min_valid_fraction {cfg.min_valid_fraction}"
        sign_e, logdet_edge = np.linalg.slogdet(np.asarray(edge_information, dtype=np.float64))
        sign_l, logdet = np.linalg.slogdet(np.asarray(estimate.information, dtype=np.float64))
        if sign_l <= 0:
            return "information not positive definite"
        if sign_e > 0 and logdet_edge > 0:
            ratio = logdet / logdet_edge
            if ratio < cfg.local_min_entropy_ratio:
                return f"entropy ratio {ratio:.3f} < keyframes.local_min_entropy_ratio {cfg.local_min_entropy_ratio}"
        return ""

    def symmetric(self, T_i_j: np.ndarray, reverse: OdometryEstimate) -> tuple[np.ndarray, str]:
        """The constraint between two keyframes from both directions of their dense alignment:
        ``T_i_j`` (keyframe j aligned against i) and ``reverse`` (i aligned against j, so its
        T_ref_cur is T_j_i). Returns (pose, '') with the SE(3) midpoint T_i_j exp(e / 2),
        e = log(T_i_j^-1 T_j_i^-1), or (T_i_j, why) when the reverse alignment cannot be used.

        A dense alignment is not symmetric: it warps the reference's selected pixels, with the
        reference's depth, into the other image, so the reference's depth noise and the pixels
        only one side sees (occlusions, the edges of a mask) pull it one way, and the reverse
        alignment the other. On synth room one-lap seeds 1-3 the two directions' errors against
        the truth partly cancel: the midpoint's translation error is 0.66-0.77x the forward
        one's on average (odometry edges and local constraints; BENCHMARKS.md issue 6). The
        information stays the forward estimate's: both see the same pixels, so averaging them
        does not make the constraint much more certain. A reverse alignment that failed its
        health checks, did not converge, or disagrees by more than keyframes.symmetric_max_m /
        symmetric_max_deg (one of the two is broken, and half of it would stay) is not used.
        """
        cfg = self.cfg
        T_i_j = np.asarray(T_i_j, dtype=np.float64)
        if not reverse.ok:
            return T_i_j, reverse.reason or "reverse alignment not ok"
        if not reverse.converged:
            return T_i_j, "reverse alignment did not converge"
        e = se3_log(inverse(T_i_j) @ inverse(np.asarray(reverse.T_ref_cur, dtype=np.float64)))
        dist, angle = float(np.linalg.norm(e[3:])), math.degrees(float(np.linalg.norm(e[:3])))
        if dist > cfg.symmetric_max_m or angle > cfg.symmetric_max_deg:
            return T_i_j, (f"directions disagree by {dist:.3f} m / {angle:.2f} deg > keyframes.symmetric_max_m "
                           f"{cfg.symmetric_max_m} / symmetric_max_deg {cfg.symmetric_max_deg}")
        M = T_i_j @ se3_exp(0.5 * e)
        M[3] = (0.0, 0.0, 0.0, 1.0)
        return M, ""

    def reset_information(self) -> np.ndarray:
        """The weak information of an edge created after tracking was lost."""
        cfg = self.cfg
        rot = 1.0 / math.radians(cfg.reset_sigma_rot_deg) ** 2
        trans = 1.0 / cfg.reset_sigma_trans ** 2
        return np.diag([rot, rot, rot, trans, trans, trans])
