"""Frame-to-keyframe tracking: every frame gets a pose, keyframes and their edges for the back end.

The pipeline calls, per frame (two phases, so it can run a motion check in between)::

    tracker = Tracker(cfg, intrinsics, T_world_first)
    est = tracker.estimate(frame, mask)          # vs the current keyframe; no state change
    est = tracker.estimate(frame, bigger_mask)   # (optional) again with a corrected mask
    step = tracker.commit(frame, mask, est)      # -> TrackStep
    if step.new_keyframe: backend.add(step.new_keyframe, step.edge)
    tracker.set_keyframe_poses({kf_id: T_world_kf, ...})   # after the back end corrected them

Each estimate starts from the constant-velocity prediction T_kf_prev @ T_prev_cur (Kerl et al.,
ICRA 2013 Sec. IV-C). When it is not ok the tracker retries with zero velocity, then against
the previous keyframe; if all fail the frame is flagged lost, keeps the last pose, and the
next frames try again. After keyframes.reset_after_lost lost frames in a row a new keyframe is
started at the last pose with a weak, unreliable edge (relocalisation by loop closure can then
tie it back).

Keyframe reuse (keyframes.reuse; auto = with loops.enabled, since the reuse edge closes a cycle
like a loop): when the policy asks for a new keyframe, the tracker first
looks for an earlier keyframe near the frame's world pose (the optimised keyframe poses), ranks
the candidates by the predicted overlap, and tracks the frame against the best ones with the
dense odometry, starting from the pose the world poses predict, with what has changed in the old
keyframe since it was taken masked (keyframes.reuse_change_mask: a mover that has left, seen by
the frame as the scene behind it). A healthy estimate that agrees
with that prediction makes the old keyframe the current one instead of a new keyframe
(``TrackStep.reused``), and its constraint to the keyframe the frame came from
(``TrackStep.reuse_edge``) goes to the back end behind the robust loop kernel: revisiting a
mapped place does not grow the map. The earlier keyframes' images are kept for this in a
memory-bounded store that spills to disk. ``state_dict()`` / ``load_state_dict()`` hold numpy
arrays, plain values and those images as bytes, so a run can be checkpointed and resumed to
identical results.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dynslam.cache import BoundedCache, SpillStore
from dynslam.config import DynSlamConfig, keyframe_reuse
from dynslam.errors import OutputError, TrackingError
from dynslam.geometry import adjoint, inverse, pose_difference, pose_moved, se3_exp, se3_log
from dynslam.keyframes import KeyframeEdge, KeyframePolicy
from dynslam.masking import _dilate
from dynslam.odometry import CameraMotion, Prepared, _rigid, make_odometry
from dynslam.types import CameraIntrinsics, Keyframe, LoopConstraint, OdometryEstimate, RGBDFrame

__all__ = ["Tracker", "TrackStep", "LocalConstraints", "FrameMeasurements"]

STATE_VERSION = 2  # 2: the keyframe images kept for reuse (keyframes.reuse)
# A keyframe (the first, or a restart after loss) is made only on a frame with depth on at least
# this share of its pixels.
_MIN_DEPTH_SHARE = 0.1


def _depth_share(frame: RGBDFrame) -> float:
    """The share of the frame's pixels with a depth reading."""
    return np.count_nonzero(frame.depth) / frame.depth.size


@dataclass(frozen=True)
class TrackStep:
    """What tracking one frame produced.

    T_world_cam: 4x4 pose of the frame (keyframe pose @ T_kf_cur; the last pose when lost).
    T_kf_cur: 4x4 pose of the frame in keyframe ``keyframe_id``'s camera frame (identity when
        the frame itself became that keyframe).
    new_keyframe: the keyframe this frame became, or None; edge: its constraint to the
        previous keyframe (None for the first keyframe).
    lost: tracking failed on this frame; estimate: the odometry used (or the failed one).
    local_refs: for a new keyframe, the earlier keyframes (before the edge's previous one) it
        should also be aligned to, as (keyframe id, timestamp, Prepared, T_ref_new initial
        guess) tuples, newest first; prepared: the new keyframe's own preparation. Pass the step
        to ``Tracker.local_constraints`` (keyframes.local_constraints; empty after tracking loss).
    reused: when a new keyframe was due but the frame was tracked against an earlier keyframe
        instead (keyframes.reuse), that keyframe (its images and mask; T_world_cam as the tracker
        knows it); ``keyframe_id`` is its id and T_kf_cur the frame in it. reuse_edge: the
        constraint this gives the back end between the reused keyframe (i) and the keyframe the
        frame was tracked against before (j), to add with ``add_loop`` (it closes a cycle, so it
        goes behind the robust kernel). reuse_log: one dict per candidate tried (accepted or why not).
    """

    frame_index: int
    timestamp: float
    T_world_cam: np.ndarray
    T_kf_cur: np.ndarray
    keyframe_id: int
    new_keyframe: Keyframe | None
    edge: KeyframeEdge | None
    lost: bool
    estimate: OdometryEstimate
    local_refs: tuple = ()
    prepared: Prepared | None = None
    reused: Keyframe | None = None
    reuse_edge: LoopConstraint | None = None
    reuse_log: tuple = ()
    edge_ref: Prepared | None = None  # the edge's previous keyframe's preparation (keyframes.symmetric_edges)


@dataclass(frozen=True)
class LocalConstraints:
    """What ``Tracker.local_constraints`` found: the accepted constraints and a log of every try."""

    accepted: list
    log: list


@dataclass(frozen=True)
class FrameMeasurements:
    """Every relative pose the tracker accepted, one row per measured frame (for the smoother).

    frame_index (M,) int: the measured frame; ref_keyframe (M,) int: the keyframe it was measured
    against (for a keyframe's own frame: the previous keyframe, i.e. its edge); T_ref_cur (M, 4, 4):
    the frame in that keyframe's camera frame; information (M, 6, 6): the odometry's information
    of T_ref_cur (right perturbation, rotation first, odometry.information_scale applied).
    Frames that were lost, and keyframes started with a weak edge after a loss, have no row.
    """

    frame_index: np.ndarray
    ref_keyframe: np.ndarray
    T_ref_cur: np.ndarray
    information: np.ndarray


@dataclass
class _KeyframeSlot:
    """A keyframe the tracker can track against (its prepared images are cached)."""

    id: int
    frame: RGBDFrame
    mask: np.ndarray | None
    prepared: Prepared


class Tracker:
    """Frame-to-keyframe tracker over one odometry method (cfg.odometry) and cfg.keyframes."""

    def __init__(self, cfg: DynSlamConfig, intrinsics: CameraIntrinsics, T_world_first: np.ndarray = np.eye(4)):
        if cfg.odometry.method == "groundtruth":
            raise TrackingError("odometry.method groundtruth: the pipeline reads poses from the ground truth; "
                                "the Tracker needs an odometry method")
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.odometry = make_odometry(cfg.odometry, intrinsics, (cfg.input.min_depth, cfg.input.max_depth))
        self.policy = KeyframePolicy(cfg.keyframes)
        self._T_world_first = np.asarray(T_world_first, dtype=np.float64).copy()
        self._reset_state()

    def _reset_state(self) -> None:
        self._kf_poses: dict[int, np.ndarray] = {}      # id -> T_world_kf
        self._kf_frames: dict[int, tuple[int, float]] = {}  # id -> (frame_index, timestamp)
        self._kf_velocity: dict[int, np.ndarray] = {}   # id -> the keyframe camera's twist per second
                                                        # (odometry.rolling_shutter_ms; its own last motion)
        self._current: _KeyframeSlot | None = None
        self._previous: _KeyframeSlot | None = None
        self._recent: list[_KeyframeSlot] = []          # keyframes before the current one, newest first
        self._T_prev_cur_kf: np.ndarray | None = None   # current keyframe in the previous one
        self._T_kf_last = np.eye(4)                     # last committed frame in the keyframe
        self._velocity = np.eye(4)                      # T_{last-1}_{last}: motion of one frame
        self._T_world_last = self._T_world_first.copy()
        self._lost_count = 0
        self._poor_count = 0                            # poor-fit frames in a row held at the prediction
        self._frames_since_kf = 0
        self._next_id = 0
        self._last_timestamp = float("nan")             # colour timestamp of the last committed frame
        self._frame_dt = 0.0                            # seconds spanned by self._velocity (0 = unknown)
        self._pending: tuple | None = None             # (frame index, mask, Prepared) from estimate()
        self._last_estimate: tuple | None = None       # ((frame index, timestamp, keyframe id), mask,
                                                        # T_kf_cur) of the last ok estimate()
        self._kf_mask_open = False                      # current keyframe's mask still takes later masks
        self._meas: list[tuple] = []                    # (frame index, ref keyframe id, T_ref_cur, information)
        # Earlier keyframes' images for reuse (keyframes.reuse): raw bytes in a memory-bounded store
        # that spills to disk (no codec cost on the tracking thread), kept when a keyframe stops being
        # the current one; _kf_meta holds what rebuilds its frame and preparation.
        old_store = getattr(self, "_kf_store", None)
        if old_store is not None:
            old_store.close()
        self._kf_store = SpillStore(self.cfg.keyframes.reuse_store_memory_mb * 1024 * 1024, prefix="dynslam_track_")
        self._kf_meta: dict[int, tuple] = {}            # id -> (index, timestamp, depth_timestamp, rgb_path,
                                                        #        depth_path, H, W, T_color_depth or None)
        self._reuse_slots = BoundedCache(4)             # id -> _KeyframeSlot rebuilt from the store

    # ---- public API -----------------------------------------------------------------------

    @property
    def keyframe_id(self) -> int:
        """Id of the current keyframe (-1 before the first frame)."""
        return self._current.id if self._current is not None else -1

    @property
    def lost(self) -> bool:
        return self._lost_count > 0

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """{id: T_world_kf} as currently known (copies)."""
        return {k: v.copy() for k, v in self._kf_poses.items()}

    def keyframe_frames(self) -> dict[int, int]:
        """{keyframe id: index of the frame it was made from}."""
        return {k: int(v[0]) for k, v in self._kf_frames.items()}

    def measurements(self) -> FrameMeasurements:
        """The relative poses of all committed frames so far (see FrameMeasurements)."""
        m = self._meas
        return FrameMeasurements(np.array([r[0] for r in m], dtype=np.int64),
                                 np.array([r[1] for r in m], dtype=np.int64),
                                 np.array([r[2] for r in m], dtype=np.float64).reshape(-1, 4, 4),
                                 np.array([r[3] for r in m], dtype=np.float64).reshape(-1, 6, 6))

    def keyframe_mask(self, kf_id: int) -> np.ndarray | None:
        """The dynamic mask the tracker uses for keyframe ``kf_id`` now (a copy), or None when it is
        not one of the keyframes it still holds. Keyframe 0's mask grows after it was started
        (keyframes.first_mask_frames), so it can differ from ``Keyframe.mask`` of its TrackStep."""
        for slot in [self._current, self._previous] + self._recent:
            if slot is not None and slot.id == int(kf_id):
                return None if slot.mask is None else slot.mask.copy()
        return None

    def estimate(self, frame: RGBDFrame, mask: np.ndarray | None = None) -> OdometryEstimate:
        """Odometry of ``frame`` against the current keyframe (T_ref_cur = T_kf_cur); no state change."""
        if self._current is None:
            # Keyframe 0 only on a frame that can be tracked against (as for a restart after
            # loss): a blind or depth-less first frame would make every later frame fail.
            share = _depth_share(frame)
            if share < _MIN_DEPTH_SHARE:
                return OdometryEstimate(np.eye(4), np.zeros((6, 6)), ok=False, converged=False,
                                        residual=float("inf"), valid_fraction=float(share),
                                        reason=f"no keyframe yet and only {100 * share:.1f} % of the "
                                               f"pixels have depth (< {100 * _MIN_DEPTH_SHARE:.0f} %)")
            self._prepare(frame, mask)
            return OdometryEstimate(np.eye(4), np.zeros((6, 6)), ok=True, converged=True, residual=0.0,
                                    valid_fraction=1.0, iterations=0, reason="first frame: becomes keyframe 0")
        kf = self._current.prepared
        prediction = self._T_kf_last @ self._velocity
        # 0. the same frame again, with a grown mask (pipeline: after the motion check): its first
        #    estimate is a far better start than the prediction, so fewer iterations are needed.
        #    The motion prior stays centred on the prediction, so the cost is the same one.
        #    Only for a strictly grown mask: estimating with the same or another mask again gives
        #    exactly what a first estimate would.
        key = (frame.index, frame.timestamp, self._current.id)
        mask = None if mask is None else np.array(mask, dtype=bool)
        last = self._last_estimate
        est = None
        again = last is not None and last[0] == key and _grown(last[1], mask)
        if again:
            # The same frame with a grown mask: when the pixels added to the mask hold only a
            # few of the points the estimate matched, it would barely move (the robust weights
            # already give them little say), so the first estimate stands, and the frame is
            # not prepared again for it (odometry.refine_min_share).
            share = self._refine_share(last[2], last[1], mask)
            if share is not None and share < self.cfg.odometry.refine_min_share:
                self._last_estimate = (key, mask, last[2], last[3])
                return last[3]
        cur = self._prepare(frame, mask)
        motion = self._motion(self._current.id, self._T_kf_last, frame)
        if self.cfg.odometry.warm_start and again:
            est = self.odometry.track(kf, cur, prediction, T_start=last[2], motion=motion)
        # A warm start that does not converge started too far away (the first estimate was pulled
        # by the pixels now masked, and the finest level alone is a narrow basin): start over.
        if est is None or not (est.ok and est.converged):
            est = self._estimate_chain(kf, cur, prediction, frame, motion)
        self._last_estimate = (key, mask, est.T_ref_cur.copy(), est) if est.ok else None
        return est

    def _refine_share(self, T_ref_cur: np.ndarray, before: np.ndarray | None, after: np.ndarray) -> float | None:
        """Share of the current keyframe's selected points (finest level used) that, warped with
        ``T_ref_cur``, land on or next to (the bilinear footprint) pixels that ``after`` masks
        and ``before`` did not; of the points landing inside the image. None when it does not
        apply (odometry.refine_min_share off, not dvo, or no point lands inside)."""
        cfg = self.cfg.odometry
        if cfg.refine_min_share <= 0 or cfg.method != "dvo":
            return None
        kf = self._current.prepared
        finest = min(cfg.finest_level, cfg.levels - 1)
        pts, _ = self.odometry._selection(kf.levels[finest], kf.T_color_depth)  # cached by the first estimate
        if pts.shape[0] == 0:
            return None
        T = inverse(T_ref_cur)
        q = pts @ T[:3, :3].T + T[:3, 3]
        q = q[q[:, 2] > 1e-6]
        u, v = self.intrinsics.project(q.T)
        H, W = after.shape
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        if not inside.any():
            return None
        added = after if before is None else (after & ~before)
        near = _dilate(added, 1)
        ui = np.rint(u[inside]).astype(np.int64)
        vi = np.rint(v[inside]).astype(np.int64)
        return float(np.count_nonzero(near[vi, ui])) / ui.size

    def _estimate_chain(self, kf: Prepared, cur: Prepared, prediction: np.ndarray, frame: RGBDFrame,
                        motion: CameraMotion | None) -> OdometryEstimate:
        """The fallback chain from the prediction: constant velocity, zero velocity, previous keyframe."""
        # 1. constant-velocity prediction
        est = self.odometry.track(kf, cur, prediction, motion=motion)
        if est.ok:
            return est
        first = est
        # 2. zero velocity (the motion model may be what failed)
        if not np.allclose(self._velocity, np.eye(4)):
            est = self.odometry.track(kf, cur, self._T_kf_last, motion=motion)
            if est.ok:
                return replace(est, reason="velocity reset")
        # 3. the previous keyframe, expressed back in the current keyframe's frame: the
        #    transform is fixed, so the right-perturbation information carries over unchanged.
        if self._previous is not None and self._T_prev_cur_kf is not None:
            T_prev_kf = self._T_prev_cur_kf
            est = self.odometry.track(self._previous.prepared, cur, T_prev_kf @ self._T_kf_last,
                                      motion=self._motion(self._previous.id, T_prev_kf @ self._T_kf_last, frame))
            if est.ok:
                return replace(est, T_ref_cur=inverse(T_prev_kf) @ est.T_ref_cur,
                               reason=f"tracked against the previous keyframe {self._previous.id}")
        return first

    def commit(self, frame: RGBDFrame, mask: np.ndarray | None, estimate: OdometryEstimate) -> TrackStep:
        """Accept ``estimate`` for ``frame`` (from estimate()); advance the state."""
        step = self._commit(frame, mask, estimate)
        dt = float(frame.timestamp) - self._last_timestamp
        self._frame_dt = dt if (not step.lost and np.isfinite(dt) and dt > 0) else 0.0
        if step.new_keyframe is not None and self.cfg.odometry.rolling_shutter_ms > 0:
            self._kf_velocity[step.new_keyframe.id] = self._own_velocity()
        self._last_timestamp = float(frame.timestamp)
        return step

    def _commit(self, frame: RGBDFrame, mask: np.ndarray | None, estimate: OdometryEstimate) -> TrackStep:
        if self._current is None:
            if not estimate.ok:  # no keyframe to track against yet: the frame gets no pose
                return TrackStep(frame.index, frame.timestamp, self._T_world_first.copy(), np.eye(4), -1,
                                 None, None, True, estimate)
            return self._start_keyframe(frame, mask, estimate, edge=None, T_world=self._T_world_first)
        if not estimate.ok:
            self._lost_count += 1
            self._velocity = np.eye(4)
            limit = self.cfg.keyframes.reset_after_lost
            # Never restart on a frame that cannot be tracked against (blank or depth-less, as
            # when the sensor is covered): a keyframe there would make every later frame fail.
            if limit and self._lost_count >= limit and _depth_share(frame) >= _MIN_DEPTH_SHARE:
                # Start over at the last known pose; the edge says only "somewhere near".
                edge_T = self._T_kf_last.copy()
                step = self._start_keyframe(
                    frame, mask, estimate, T_world=self._T_world_last.copy(),
                    edge=(edge_T, self.policy.reset_information(), False))
                return replace(step, lost=True)
            self._frames_since_kf += 1
            return TrackStep(frame.index, frame.timestamp, self._T_world_last.copy(), self._T_kf_last.copy(),
                             self._current.id, None, None, True, estimate)
        prediction = self._T_kf_last @ self._velocity
        if self._poor_fit(estimate, prediction):
            return self._hold_prediction(frame, estimate, prediction)
        self._poor_count = 0
        T_kf_cur = _rigid(estimate.T_ref_cur)
        # After lost frames the step since the last pose spans several frames: no velocity.
        self._velocity = _rigid(inverse(self._T_kf_last) @ T_kf_cur) if self._lost_count == 0 else np.eye(4)
        lost_before = self._lost_count
        self._lost_count = 0
        T_world_cur = self._kf_poses[self._current.id] @ T_kf_cur
        verify = self.cfg.keyframes.verify_after_lost
        if verify and lost_before >= verify:
            # Re-acquired after a long loss: the camera may have moved far, and dense alignment
            # can converge to a wrong pose that still looks "ok". Do not trust it as an odometry
            # edge: start a keyframe here with a weak edge, so that relocalisation against the
            # earlier keyframes (pipeline) decides where it is.
            return self._start_keyframe(frame, mask, estimate, T_world=T_world_cur,
                                        edge=(T_kf_cur, self.policy.reset_information(), False))
        self._meas.append((int(frame.index), int(self._current.id), T_kf_cur.copy(),
                           np.asarray(estimate.information, dtype=np.float64).copy()))
        why = self.policy.decide(T_kf_cur, estimate, self._frames_since_kf + 1)
        if why:
            reuse_log = ()
            if keyframe_reuse(self.cfg):
                step, reuse_log = self._try_reuse(frame, mask, estimate, T_kf_cur, T_world_cur)
                if step is not None:
                    return replace(step, reuse_log=reuse_log)
            step = self._start_keyframe(frame, mask, estimate, T_world=T_world_cur,
                                        edge=(T_kf_cur, estimate.information, True))
            return replace(step, reuse_log=reuse_log) if reuse_log else step
        if self._kf_mask_open:
            self._adopt_mask(frame, mask, T_kf_cur)
        self._T_kf_last = T_kf_cur.copy()
        self._T_world_last = T_world_cur
        self._frames_since_kf += 1
        return TrackStep(frame.index, frame.timestamp, T_world_cur.copy(), T_kf_cur.copy(), self._current.id,
                         None, None, False, estimate)

    def _poor_fit(self, estimate: OdometryEstimate, prediction: np.ndarray) -> bool:
        """An ok estimate that fits poorly (residual above keyframes.max_residual) and moved the
        constant-velocity ``prediction`` (T_kf_cur) by more than keyframes.poor_fit_max_correction
        (m) or poor_fit_max_correction_deg, while fewer than keyframes.poor_fit_frames frames in a
        row were held at the prediction for it.

        Such an estimate was pulled off by something the mask does not hold yet (a mover), though
        it passes the odometry's health checks (their plausibility bound is 0.5 m / 30 deg): the
        keyframe policy would start a keyframe on it (the residual rule) with the estimate as its
        edge. On synth room two-lap seed 8, frame 1180 (a mover on 16-28 % of the image) came out
        13 cm from the prediction of a 1.4 cm/frame motion at residual 0.091, and became keyframe
        115 with a 142 mm edge (BENCHMARKS.md issue 6). A poor fit that corrects the prediction
        by little is blur or a stale keyframe, what the residual rule is for (on TUM fr1_rpy the
        poor fits move it by <= 28 mm / 1 deg and are closer to the truth than the prediction), and
        one that lasts means the keyframe is stale: those are taken as before. The default bound
        (7.5 cm / 3 deg) lies between the largest correction of a poor fit on the fr1_rpy-based
        sequences (49 mm / 1.8 deg on people s1-s9, some closer to the truth than the prediction)
        and the smallest pulled-off one seen on the two-lap rooms (111 mm, 110-160 mm wrong).
        """
        cfg = self.cfg.keyframes
        if not (cfg.poor_fit_frames > 0 and cfg.max_residual > 0 and self._poor_count < cfg.poor_fit_frames
                and estimate.ok and estimate.residual > cfg.max_residual):
            return False
        if self._lost_count > 0:  # after lost frames there is no velocity: the "prediction" is the last pose
            return False
        return pose_moved(prediction, _rigid(estimate.T_ref_cur), cfg.poor_fit_max_correction,
                          cfg.poor_fit_max_correction_deg)

    def _hold_prediction(self, frame: RGBDFrame, estimate: OdometryEstimate, prediction: np.ndarray) -> TrackStep:
        """Give a poor-fit frame (``_poor_fit``) the constant-velocity prediction, unmeasured.

        It is flagged lost (no measurement row, no keyframe; the pipeline interpolates its pose
        between its measured neighbours), but the motion model goes on: the next frame is predicted
        from this prediction with the same velocity and tracked against the same keyframe.
        """
        self._poor_count += 1
        T_kf_cur = _rigid(prediction)
        self._T_kf_last = T_kf_cur.copy()
        self._T_world_last = self._kf_poses[self._current.id] @ T_kf_cur
        self._frames_since_kf += 1
        held = replace(estimate, ok=False,
                       reason=f"poor fit (residual {estimate.residual:.3f} > keyframes.max_residual "
                              f"{self.cfg.keyframes.max_residual}) far from the prediction: held at the prediction")
        return TrackStep(frame.index, frame.timestamp, self._T_world_last.copy(), T_kf_cur.copy(), self._current.id,
                         None, None, True, held)

    def set_keyframe_poses(self, poses: dict[int, np.ndarray]) -> None:
        """Replace keyframe poses (T_world_kf) after the back end corrected them."""
        for kf_id, T in poses.items():
            kf_id = int(kf_id)
            if kf_id not in self._kf_poses:
                raise TrackingError(f"set_keyframe_poses: unknown keyframe id {kf_id} "
                                    f"(known: 0..{self._next_id - 1})")
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise TrackingError(f"set_keyframe_poses: keyframe {kf_id} pose must be a finite 4x4 matrix")
            self._kf_poses[kf_id] = T.copy()
        if self._current is not None:
            self._T_world_last = self._kf_poses[self._current.id] @ self._T_kf_last

    # ---- internals ------------------------------------------------------------------------

    def _color_depth(self, frame: RGBDFrame) -> np.ndarray | None:
        """Where the depth camera was, in the colour camera's frame, when it took the depth image.

        Constant velocity: C(t) = C(t_c) exp((t - t_c) / dt * log(V)) with V the last frame-to-frame
        motion over dt seconds, so T_color_depth = exp((t_depth - t_colour) / dt * log(V)).
        """
        if not self.cfg.odometry.sync_depth or self._frame_dt <= 0:
            return None
        offset = float(frame.depth_timestamp) - float(frame.timestamp)
        if not np.isfinite(offset) or offset == 0.0:
            return None
        return se3_exp(se3_log(self._velocity) * (offset / self._frame_dt))

    def _own_velocity(self) -> np.ndarray:
        """The last committed frame's twist per second: its motion since the frame before."""
        if self._frame_dt <= 0:
            return np.zeros(6)
        return se3_log(self._velocity) / self._frame_dt

    def _motion(self, ref_id: int, T_ref_prev: np.ndarray, frame: RGBDFrame,
                cur_velocity: np.ndarray | None = None) -> CameraMotion | None:
        """The cameras' velocities for odometry.rolling_shutter_ms (None when it is off): keyframe
        ``ref_id``'s kept one and, unless given, the frame's own since the last committed frame
        (T_ref_prev: that frame in the reference), re-evaluated at every iterate."""
        if self.cfg.odometry.rolling_shutter_ms <= 0:
            return None
        ref_velocity = self._kf_velocity.get(int(ref_id), np.zeros(6))
        if cur_velocity is not None:
            return CameraMotion(ref_velocity, cur_velocity=cur_velocity)
        dt = float(frame.timestamp) - self._last_timestamp
        if self._lost_count > 0 or not np.isfinite(dt) or dt <= 0:
            return CameraMotion(ref_velocity, cur_velocity=np.zeros(6))
        return CameraMotion(ref_velocity, T_ref_prev=T_ref_prev, dt=dt)

    def _prepare(self, frame: RGBDFrame, mask: np.ndarray | None) -> Prepared:
        """Prepare a frame, reusing the last preparation when the same frame and mask come again."""
        if self._pending is not None:
            index, ts, pmask, prepared = self._pending
            if index == frame.index and ts == frame.timestamp and _same_mask(pmask, mask):
                return prepared
        prepared = self.odometry.prepare(frame, mask, self._color_depth(frame))
        self._pending = (frame.index, frame.timestamp, None if mask is None else np.array(mask, dtype=bool),
                         prepared)
        return prepared

    def _adopt_mask(self, frame: RGBDFrame, mask, T_kf_cur: np.ndarray) -> None:
        """Carry a tracked frame's dynamic mask back into the first keyframe (keyframes.first_mask_frames).

        The first keyframe's mask is made before there is any earlier view to compare against, so
        a model-free motion check cannot find movers in it: a person in the first frame stays in
        the reference, and its pixels pull every alignment against keyframe 0 (on synth room
        --loop seed 0 the 0 -> 1 edge came out 11 cm / 1.5 deg off with chi2 ~5e4; with the true
        mask 0.1 cm). Masked pixels with depth are warped into the keyframe with the frame's pose
        (T_kf_cur) and joined to its mask, dilated by ``first_mask_dilate_px`` for the mover's
        motion between the two frames and the splatting gaps; the keyframe is then prepared again.
        Warped pixels that land where the mover no longer is only drop static reference pixels.
        """
        n_frames = self.cfg.keyframes.first_mask_frames
        if self._frames_since_kf + 1 >= n_frames:
            self._kf_mask_open = False
        if mask is None:
            return
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            return
        slot = self._current
        H, W = mask.shape
        v, u = np.nonzero(mask & (frame.depth > 0))
        if u.size == 0:
            return
        z = frame.depth[v, u].astype(np.float64)
        cam = self.intrinsics
        Y = T_kf_cur[:3, :3] @ cam.backproject(u, v, z) + T_kf_cur[:3, 3:4]
        uk, vk = cam.project(Y[:, Y[2] > 1e-6])
        uk, vk = np.rint(uk).astype(np.int64), np.rint(vk).astype(np.int64)
        inside = (uk >= 0) & (uk < W) & (vk >= 0) & (vk < H)
        warped = np.zeros((H, W), bool)
        warped[vk[inside], uk[inside]] = True
        warped = _dilate(warped, self.cfg.keyframes.first_mask_dilate_px)
        old = slot.mask if slot.mask is not None else np.zeros((H, W), bool)
        new = old | warped
        if np.count_nonzero(new) == np.count_nonzero(old):
            return
        # A new array (the Keyframe handed to the pipeline keeps the mask it was started with).
        self._current = _KeyframeSlot(slot.id, slot.frame, new,
                                      self.odometry.prepare(slot.frame, new, slot.prepared.T_color_depth))

    def _start_keyframe(self, frame, mask, estimate, edge, T_world) -> TrackStep:
        new_id = self._next_id
        self._next_id += 1
        prepared = self._prepare(frame, mask)
        kf_mask = None if mask is None else np.array(mask, dtype=bool)
        slot = _KeyframeSlot(new_id, frame, kf_mask, prepared)
        kf_edge = None
        local_refs = ()
        if edge is not None:
            T_prev_new, info, reliable = edge
            kf_edge = KeyframeEdge(self._current.id, new_id, np.asarray(T_prev_new, dtype=np.float64).copy(),
                                   np.asarray(info, dtype=np.float64).copy(), reliable)
            # Fall back to the previous keyframe only across a reliable edge.
            self._previous = self._current if reliable else None
            self._T_prev_cur_kf = kf_edge.T_prev_new.copy() if reliable else None
            n_local = self.cfg.keyframes.local_constraints
            if reliable and n_local > 0:
                # Earlier keyframes to align the new one to, with the chained odometry as the guess.
                T_world_new = np.asarray(T_world, dtype=np.float64)
                local_refs = tuple((s.id, float(s.frame.timestamp), s.prepared,
                                    inverse(self._kf_poses[s.id]) @ T_world_new) for s in self._recent[:n_local])
                self._recent = ([self._current] + self._recent)[:n_local]
            else:
                # Across a weak edge the relative poses to the older keyframes are unknown.
                self._recent = []
        self._keep(self._current)
        self._current = slot
        # Only the first keyframe has no earlier view for the motion check (see _adopt_mask).
        self._kf_mask_open = edge is None and self.cfg.keyframes.first_mask_frames > 0
        self._kf_poses[new_id] = np.asarray(T_world, dtype=np.float64).copy()
        self._kf_frames[new_id] = (frame.index, frame.timestamp)
        self._T_kf_last = np.eye(4)
        self._T_world_last = self._kf_poses[new_id].copy()
        self._frames_since_kf = 0
        self._lost_count = 0
        keyframe = Keyframe(new_id, frame.index, frame.timestamp, frame, self._kf_poses[new_id].copy(), kf_mask)
        edge_ref = self._previous.prepared if (kf_edge is not None and kf_edge.reliable
                                               and self.cfg.keyframes.symmetric_edges) else None
        return TrackStep(frame.index, frame.timestamp, self._kf_poses[new_id].copy(), np.eye(4), new_id,
                         keyframe, kf_edge, False, estimate, local_refs, prepared, edge_ref=edge_ref)

    # ---- keyframe reuse (keyframes.reuse) -----------------------------------------------------

    def _keep(self, slot: _KeyframeSlot | None) -> None:
        """Keep a keyframe that stops being the current one, for reuse (its final mask included)."""
        if slot is None or not keyframe_reuse(self.cfg) or slot.id in self._kf_store:
            return
        f = slot.frame
        rgb = np.ascontiguousarray(f.rgb, dtype=np.uint8)
        depth = np.ascontiguousarray(f.depth, dtype=np.float32)
        H, W = depth.shape
        mask = None if slot.mask is None else np.packbits(np.asarray(slot.mask, dtype=bool)).tobytes()
        try:
            self._kf_store.put(slot.id, (rgb.tobytes(), depth.tobytes(), mask))
        except OSError as exc:
            raise OutputError(f"{self._kf_store.folder}: cannot keep keyframe images for reuse ({exc.strerror})") from None
        T_cd = slot.prepared.T_color_depth
        self._kf_meta[slot.id] = (int(f.index), float(f.timestamp), float(f.depth_timestamp), f.rgb_path,
                                  f.depth_path, int(H), int(W), None if T_cd is None else np.array(T_cd, np.float64))

    def _kept_slot(self, kf_id: int) -> _KeyframeSlot:
        """A kept keyframe rebuilt from the store: the same arrays, so the same preparation."""
        def make():
            index, ts, depth_ts, rgb_path, depth_path, H, W, T_cd = self._kf_meta[kf_id]
            rgb_b, depth_b, mask_b = self._kf_store.get(kf_id)
            rgb = np.frombuffer(rgb_b, dtype=np.uint8).reshape(H, W, 3).copy()
            depth = np.frombuffer(depth_b, dtype=np.float32).reshape(H, W).copy()
            mask = (None if mask_b is None else
                    np.unpackbits(np.frombuffer(mask_b, dtype=np.uint8), count=H * W).reshape(H, W).astype(bool))
            frame = RGBDFrame(index, ts, rgb, depth, rgb_path, depth_path, depth_ts)
            return _KeyframeSlot(kf_id, frame, mask, self.odometry.prepare(frame, mask, T_cd))

        return self._reuse_slots.get(int(kf_id), make)

    def _reuse_candidates(self, frame: RGBDFrame, mask, T_world_cur: np.ndarray) -> list[tuple]:
        """Kept keyframes near the frame's world pose, best predicted overlap first:
        [(overlap, distance m, angle deg, id)]."""
        cfg = self.cfg.keyframes
        limit = self._next_id - cfg.reuse_skip_recent
        ids = sorted(k for k in self._kf_store.keys() if k < limit and k != self._current.id)
        if not ids:
            return []
        T = np.stack([self._kf_poses[k] for k in ids])
        dist = np.linalg.norm(T[:, :3, 3] - T_world_cur[:3, 3], axis=1)
        cos = (np.einsum("kij,ij->k", T[:, :3, :3], T_world_cur[:3, :3]) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        near = np.flatnonzero((dist <= cfg.reuse_max_distance) & (angle <= cfg.reuse_max_angle_deg))
        if near.size == 0:
            return []
        # Predicted overlap: the frame's static pixels with depth (a sparse grid), moved into the
        # candidate's camera with the world poses, that land inside its image in front of it.
        H, W = frame.depth.shape
        step = max(1, W // 40)
        z = frame.depth[::step, ::step].astype(np.float64)
        use = z > 0
        if mask is not None:
            use &= ~np.asarray(mask, dtype=bool)[::step, ::step]
        v, u = np.nonzero(use)
        if u.size == 0:
            return []
        cam = self.intrinsics
        z = z[v, u]
        uu, vv = u * step, v * step
        X = cam.backproject(uu, vv, z)
        out = []
        for k in near:
            T_c_cur = inverse(T[k]) @ T_world_cur
            Y = T_c_cur[:3, :3] @ X + T_c_cur[:3, 3:4]
            uc, vc = cam.project(Y[:, Y[2] > 1e-3])
            inside = (uc >= 0) & (uc <= W - 1) & (vc >= 0) & (vc <= H - 1)
            overlap = float(np.count_nonzero(inside)) / u.size
            if overlap >= cfg.reuse_min_overlap:
                out.append((overlap, float(dist[k]), float(angle[k]), ids[k]))
        out.sort(key=lambda c: (-c[0], c[1], c[3]))
        return out[: cfg.reuse_candidates]

    def _try_reuse(self, frame, mask, estimate, T_kf_cur, T_world_cur) -> tuple:
        """A new keyframe is due: track the frame against nearby earlier keyframes instead and, if
        one gives a healthy estimate that agrees with the world poses, switch to it.

        Each candidate is tracked with what changed in it since it was taken masked
        (``_change_masked``). Returns (TrackStep or None, log entries). The estimate must pass the
        local-constraint tests (``KeyframePolicy.reject_local``: ok, converged, residual, overlap, and an entropy ratio to
        the frame's own estimate against the current keyframe), match at least
        reuse_min_valid_fraction of the candidate's pixels, move the predicted pose by at most
        reuse_max_correction / _deg, and not be due for a new keyframe itself (the keyframe policy
        on the reused keyframe), so that the switch lasts.
        """
        cfg = self.cfg.keyframes
        candidates = self._reuse_candidates(frame, mask, T_world_cur)
        if not candidates:
            return None, ()
        cur = self._prepare(frame, mask)
        log = []
        dt = float(frame.timestamp) - self._last_timestamp  # the frame's own velocity, the same for every candidate
        own = se3_log(self._velocity) / dt if np.isfinite(dt) and dt > 0 else np.zeros(6)
        for overlap, dist, angle, kf_id in candidates:
            prediction = inverse(self._kf_poses[kf_id]) @ T_world_cur
            slot, changed = self._change_masked(self._kept_slot(kf_id), frame, mask, prediction)
            est = self.odometry.track(slot.prepared, cur, prediction, motion=self._motion(kf_id, None, frame, own))
            why = self.policy.reject_local(est, estimate.information)
            corr_m, corr_deg = pose_difference(prediction, _rigid(est.T_ref_cur))
            if not why and est.valid_fraction < cfg.reuse_min_valid_fraction:
                why = (f"overlap {est.valid_fraction:.2f} < keyframes.reuse_min_valid_fraction "
                       f"{cfg.reuse_min_valid_fraction}")
            if not why and corr_m > cfg.reuse_max_correction:
                why = f"moved the prediction {corr_m:.3f} m > keyframes.reuse_max_correction {cfg.reuse_max_correction}"
            if not why and corr_deg > cfg.reuse_max_correction_deg:
                why = (f"turned the prediction {corr_deg:.2f} deg > keyframes.reuse_max_correction_deg "
                       f"{cfg.reuse_max_correction_deg}")
            if not why:
                due = self.policy.decide(_rigid(est.T_ref_cur), est, 1)
                if due:
                    why = f"would be due for a new keyframe itself: {due}"
            edge = None
            if not why:
                edge = self._reuse_edge(kf_id, T_kf_cur, estimate.information, _rigid(est.T_ref_cur), est.information)
                if edge is None:
                    why = "information not invertible"
            log.append({"frame": int(frame.index), "from": int(self._current.id), "to": int(kf_id),
                        "accepted": not why, "reason": why, "predicted_overlap": overlap, "distance_m": dist,
                        "angle_deg": angle, "changed_share": changed, "residual": float(est.residual),
                        "valid_fraction": float(est.valid_fraction), "correction_m": corr_m,
                        "correction_deg": corr_deg})
            if not why:
                return self._switch(frame, slot, est, edge), tuple(log)
        return None, tuple(log)

    def _change_masked(self, slot: _KeyframeSlot, frame: RGBDFrame, mask, T_c_cur: np.ndarray) -> tuple:
        """The kept keyframe ``slot`` with its mask grown by what changed since it was taken:
        (slot, share of its pixels added to the mask). keyframes.reuse_change_mask.

        A kept keyframe's mask holds what the motion check saw when it was made; a mover it missed
        then (or one that stood still) has left by the revisit, and the frame sees the static scene
        behind it. Dense odometry does not reject those pixels (they are a consistent surface, and
        the residual barely rises): on synth room --loop seed 3 (two laps) a box covering 14-28 % of
        lap-1 keyframes 17-20 pulled every lap-2 frame tracked against them 10-60 mm / 0.2-1.3 deg
        off, and the keyframe made after that reuse stretch carried it into the second lap (0.9-2.7
        mm with the change masked, offline, BENCHMARKS.md issue 6). As for a loop's refinement
        (``loops.changed_pixels``, loops.change_tolerance / change_relative / change_dilate_px):
        under the predicted pose ``T_c_cur``, a pixel of the keyframe that sees something in front
        of the surface the frame sees there is masked, for the try and, when the reuse is
        accepted, for as long as the keyframe stays the current one. The stored keyframe keeps its
        own mask (every revisit measures its own change).
        """
        if not self.cfg.keyframes.reuse_change_mask:
            return slot, 0.0
        from dynslam.loops import changed_pixels

        lc = self.cfg.loops
        changed = changed_pixels(slot.frame.depth, frame.depth, T_c_cur, self.intrinsics, lc.change_tolerance,
                                 lc.change_relative, mask)
        if lc.change_dilate_px > 0 and changed.any():
            changed = _dilate(changed, lc.change_dilate_px)
        old = np.zeros(changed.shape, bool) if slot.mask is None else np.asarray(slot.mask, dtype=bool)
        grown = old | changed
        added = int(np.count_nonzero(grown)) - int(np.count_nonzero(old))
        if added == 0:
            return slot, 0.0
        prepared = self.odometry.prepare(slot.frame, grown, slot.prepared.T_color_depth)
        return _KeyframeSlot(slot.id, slot.frame, grown, prepared), added / grown.size

    def _reuse_edge(self, kf_id, T_p_cur, info_p, T_c_cur, info_c) -> LoopConstraint | None:
        """The constraint between the reused keyframe c (i) and the current one p (j) through the frame.

        T_c_p = T_c_cur T_p_cur^-1. With right perturbations T_p_cur exp(a), T_c_cur exp(b):
        T_c_cur exp(b) exp(-a) T_p_cur^-1 = T_c_p exp(Ad(T_p_cur) (b - a)) to first order, so its
        covariance is Ad(T_p_cur) (Sigma_a + Sigma_b) Ad(T_p_cur)^T (the two estimates share the
        frame's pixels; treated as independent, as the chain of odometry edges does).
        """
        try:
            cov = np.linalg.inv(np.asarray(info_p, np.float64)) + np.linalg.inv(np.asarray(info_c, np.float64))
            A = adjoint(T_p_cur)
            info = np.linalg.inv(A @ cov @ A.T)
        except np.linalg.LinAlgError:
            return None
        info = 0.5 * (info + info.T)
        if not np.all(np.isfinite(info)):
            return None
        p = self._current
        return LoopConstraint(int(kf_id), int(p.id), _rigid(T_c_cur @ inverse(T_p_cur)), info, 0,
                              float(self._kf_frames[kf_id][1]), float(self._kf_frames[p.id][1]))

    def _switch(self, frame, slot: _KeyframeSlot, est: OdometryEstimate, edge: LoopConstraint) -> TrackStep:
        """Make the kept keyframe ``slot`` the current one; ``frame`` is tracked against it."""
        p = self._current
        self._keep(p)
        T_c_cur = _rigid(est.T_ref_cur)
        # The previous keyframe (fallback) is the one the frame came from, across the measured edge.
        self._previous = p
        self._T_prev_cur_kf = inverse(edge.T_i_j)
        n_local = self.cfg.keyframes.local_constraints
        self._recent = [s for s in [p] + self._recent if s.id != slot.id][:n_local] if n_local > 0 else []
        self._current = slot
        self._kf_mask_open = False
        T_world_cur = self._kf_poses[slot.id] @ T_c_cur
        self._T_kf_last = T_c_cur.copy()
        self._T_world_last = T_world_cur.copy()
        self._frames_since_kf = 1
        self._meas.append((int(frame.index), int(slot.id), T_c_cur.copy(),
                           np.asarray(est.information, dtype=np.float64).copy()))
        index, ts = self._kf_frames[slot.id]
        keyframe = Keyframe(slot.id, index, ts, slot.frame, self._kf_poses[slot.id].copy(), slot.mask)
        return TrackStep(frame.index, frame.timestamp, T_world_cur.copy(), T_c_cur.copy(), slot.id, None, None,
                         False, est, reused=keyframe, reuse_edge=edge)

    def symmetric_edge(self, step: TrackStep) -> KeyframeEdge | None:
        """``step.edge`` with its pose replaced by the midpoint of both directions of the alignment
        (keyframes.symmetric_edges, ``KeyframePolicy.symmetric``): the previous keyframe is also
        aligned against the new one. Reads only what the step holds (keyframe thread)."""
        edge = step.edge
        if edge is None or step.edge_ref is None or step.prepared is None:
            return edge
        T, _ = self._symmetric(step, edge.prev_id, step.edge_ref, edge.T_prev_new)
        return replace(edge, T_prev_new=T)

    def _symmetric(self, step: TrackStep, ref_id: int, ref_prepared: Prepared, T_ref_new: np.ndarray) -> tuple:
        """(midpoint pose, '' or why the reverse alignment was not used) for T_ref_new."""
        motion = self._motion(step.new_keyframe.id, None, step.new_keyframe.frame,
                              self._kf_velocity.get(int(ref_id), np.zeros(6)))
        rev = self.odometry.track(step.prepared, ref_prepared, inverse(T_ref_new), motion=motion)
        return self.policy.symmetric(T_ref_new, rev)

    def local_constraints(self, step: TrackStep) -> LocalConstraints:
        """Dense alignments of a new keyframe to the earlier keyframes in ``step.local_refs``.

        Kerl, Sturm, Cremers, "Dense Visual SLAM for RGB-D Cameras" (IROS 2013) Sec. IV-D: each
        new keyframe is also registered to nearby earlier keyframes, and every alignment that
        passes the health and entropy-ratio tests (``KeyframePolicy.reject_local``) becomes a
        pose-graph constraint: the frame-to-keyframe chain alone lets one bad edge (motion blur)
        shift everything after it, while a constraint that skips that edge pulls it back.
        Returns LoopConstraint(i = earlier keyframe, j = the new one, T_i_j) for the accepted
        ones. Reads only what the step holds, so the keyframe thread may call it while the
        main thread goes on tracking.
        """
        accepted, log = [], []
        if not step.local_refs or step.prepared is None or step.edge is None:
            return LocalConstraints(accepted, log)
        new_id = step.new_keyframe.id
        for ref_id, ref_ts, ref_prepared, T_guess in step.local_refs:
            motion = self._motion(ref_id, None, step.new_keyframe.frame,
                                  self._kf_velocity.get(int(new_id), np.zeros(6)))
            est = self.odometry.track(ref_prepared, step.prepared, T_guess, motion=motion)
            why = self.policy.reject_local(est, step.edge.information)
            corr_m, corr_deg = pose_difference(T_guess, est.T_ref_cur)
            entry = {"i": int(ref_id), "j": int(new_id), "accepted": not why, "reason": why,
                     "residual": float(est.residual), "valid_fraction": float(est.valid_fraction),
                     "correction_m": corr_m, "correction_deg": corr_deg}
            T = _rigid(est.T_ref_cur)
            if not why and self.cfg.keyframes.symmetric_edges:
                T, entry["reverse"] = self._symmetric(step, ref_id, ref_prepared, T)
            log.append(entry)
            if not why:
                accepted.append(LoopConstraint(int(ref_id), int(new_id), T,
                                               est.information.copy(), 0, float(ref_ts),
                                               float(step.new_keyframe.timestamp)))
        return LocalConstraints(accepted, log)

    # ---- checkpoints ----------------------------------------------------------------------

    def state_dict(self) -> dict:
        """The tracker state as a flat dict of numpy arrays, plain values and, for the keyframes kept
        for reuse, their raw images as ``bytes`` (or ``SpilledBytes``, which pickle as bytes): the
        pipeline's CheckpointStore writes each of those once."""
        ids = sorted(self._kf_poses)
        state = {
            "version": STATE_VERSION,
            "kf_ids": np.array(ids, dtype=np.int64),
            "kf_poses": np.array([self._kf_poses[i] for i in ids]).reshape(-1, 4, 4),
            "kf_frame_index": np.array([self._kf_frames[i][0] for i in ids], dtype=np.int64),
            "kf_timestamp": np.array([self._kf_frames[i][1] for i in ids], dtype=np.float64),
            "kf_velocity": np.array([self._kf_velocity.get(i, np.zeros(6)) for i in ids]).reshape(-1, 6),
            "T_kf_last": self._T_kf_last.copy(),
            "velocity": self._velocity.copy(),
            "T_world_last": self._T_world_last.copy(),
            "T_world_first": self._T_world_first.copy(),
            "T_prev_cur_kf": (self._T_prev_cur_kf.copy() if self._T_prev_cur_kf is not None
                              else np.zeros((0, 4, 4))),
            "lost_count": int(self._lost_count),
            "poor_count": int(self._poor_count),
            "frames_since_kf": int(self._frames_since_kf),
            "next_id": int(self._next_id),
            "last_timestamp": float(self._last_timestamp),
            "frame_dt": float(self._frame_dt),
            "kf_mask_open": bool(self._kf_mask_open),
        }
        meas = self.measurements()
        state.update(meas_index=meas.frame_index, meas_ref=meas.ref_keyframe, meas_T=meas.T_ref_cur,
                     meas_info=meas.information)
        kept = sorted(self._kf_meta)
        meta = [self._kf_meta[k] for k in kept]
        state.update(
            kept_ids=np.array(kept, dtype=np.int64),
            kept_images=[self._kf_store.state_entry(k) for k in kept],  # bytes / SpilledBytes (checkpoint blobs)
            kept_index=np.array([m[0] for m in meta], dtype=np.int64),
            kept_timestamp=np.array([m[1] for m in meta], dtype=np.float64),
            kept_depth_timestamp=np.array([m[2] for m in meta], dtype=np.float64),
            kept_rgb_path=[m[3] for m in meta], kept_depth_path=[m[4] for m in meta],
            kept_shape=np.array([(m[5], m[6]) for m in meta], dtype=np.int64).reshape(-1, 2),
            kept_T_color_depth=[np.zeros((0, 4, 4)) if m[7] is None else m[7].copy() for m in meta])
        state["recent_count"] = len(self._recent)
        named = [("current", self._current), ("previous", self._previous)]
        named += [(f"recent{k}", slot) for k, slot in enumerate(self._recent)]
        for name, slot in named:
            state[f"{name}_id"] = slot.id if slot is not None else -1
            if slot is not None:
                f = slot.frame
                state[f"{name}_index"] = int(f.index)
                state[f"{name}_timestamp"] = float(f.timestamp)
                state[f"{name}_rgb"] = f.rgb.copy()
                state[f"{name}_depth"] = f.depth.copy()
                state[f"{name}_rgb_path"] = f.rgb_path
                state[f"{name}_depth_path"] = f.depth_path
                state[f"{name}_depth_timestamp"] = float(f.depth_timestamp)
                state[f"{name}_mask"] = slot.mask.copy() if slot.mask is not None else np.zeros((0, 0), bool)
                T_cd = slot.prepared.T_color_depth
                state[f"{name}_T_color_depth"] = T_cd.copy() if T_cd is not None else np.zeros((0, 4, 4))
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a state_dict(); the keyframe images are prepared again (deterministically)."""
        try:
            version = int(state["version"])
            if version != STATE_VERSION:
                raise TrackingError(f"tracker checkpoint version {version}, expected {STATE_VERSION}")
            self._reset_state()
            ids = [int(i) for i in np.asarray(state["kf_ids"]).reshape(-1)]
            poses = np.asarray(state["kf_poses"], dtype=np.float64).reshape(-1, 4, 4)
            fidx = np.asarray(state["kf_frame_index"]).reshape(-1)
            fts = np.asarray(state["kf_timestamp"], dtype=np.float64).reshape(-1)
            vel = np.asarray(state.get("kf_velocity", np.zeros((len(ids), 6))), dtype=np.float64).reshape(-1, 6)
            for k, i in enumerate(ids):
                self._kf_poses[i] = poses[k].copy()
                self._kf_frames[i] = (int(fidx[k]), float(fts[k]))
                if self.cfg.odometry.rolling_shutter_ms > 0:
                    self._kf_velocity[i] = vel[k].copy()
            self._T_kf_last = np.asarray(state["T_kf_last"], dtype=np.float64).copy()
            self._velocity = np.asarray(state["velocity"], dtype=np.float64).copy()
            self._T_world_last = np.asarray(state["T_world_last"], dtype=np.float64).copy()
            self._T_world_first = np.asarray(state["T_world_first"], dtype=np.float64).copy()
            prev_edge = np.asarray(state["T_prev_cur_kf"], dtype=np.float64)
            self._T_prev_cur_kf = prev_edge.reshape(4, 4).copy() if prev_edge.size == 16 else None
            self._lost_count = int(state["lost_count"])
            self._poor_count = int(state.get("poor_count", 0))
            self._frames_since_kf = int(state["frames_since_kf"])
            self._next_id = int(state["next_id"])
            self._last_timestamp = float(state["last_timestamp"])
            self._frame_dt = float(state["frame_dt"])
            self._kf_mask_open = bool(state.get("kf_mask_open", False))
            if "meas_index" in state:
                T_m = np.asarray(state["meas_T"], dtype=np.float64).reshape(-1, 4, 4)
                I_m = np.asarray(state["meas_info"], dtype=np.float64).reshape(-1, 6, 6)
                self._meas = [(int(i), int(r), T_m[k].copy(), I_m[k].copy()) for k, (i, r) in
                              enumerate(zip(np.asarray(state["meas_index"]).reshape(-1),
                                            np.asarray(state["meas_ref"]).reshape(-1)))]
            for k, kf_id in enumerate(np.asarray(state["kept_ids"]).reshape(-1)):
                kf_id = int(kf_id)
                self._kf_store.put(kf_id, tuple(state["kept_images"][k]))
                T_cd = np.asarray(state["kept_T_color_depth"][k], dtype=np.float64)
                H, W = (int(x) for x in state["kept_shape"][k])
                self._kf_meta[kf_id] = (int(state["kept_index"][k]), float(state["kept_timestamp"][k]),
                                        float(state["kept_depth_timestamp"][k]), str(state["kept_rgb_path"][k]),
                                        str(state["kept_depth_path"][k]), H, W,
                                        T_cd.reshape(4, 4).copy() if T_cd.size == 16 else None)
            slots = {}
            recent = [f"recent{k}" for k in range(int(state.get("recent_count", 0)))]
            for name in ["current", "previous"] + recent:
                kf_id = int(state[f"{name}_id"])
                if kf_id < 0:
                    slots[name] = None
                    continue
                frame = RGBDFrame(int(state[f"{name}_index"]), float(state[f"{name}_timestamp"]),
                                  np.asarray(state[f"{name}_rgb"], dtype=np.uint8),
                                  np.asarray(state[f"{name}_depth"], dtype=np.float32),
                                  str(state[f"{name}_rgb_path"]), str(state[f"{name}_depth_path"]),
                                  float(state[f"{name}_depth_timestamp"]))
                m = np.asarray(state[f"{name}_mask"], dtype=bool)
                mask = m if m.size else None
                T_cd = np.asarray(state[f"{name}_T_color_depth"], dtype=np.float64)
                T_cd = T_cd.reshape(4, 4) if T_cd.size == 16 else None
                slots[name] = _KeyframeSlot(kf_id, frame, mask, self.odometry.prepare(frame, mask, T_cd))
            self._current, self._previous = slots["current"], slots["previous"]
            self._recent = [slots[name] for name in recent]
        except KeyError as exc:
            raise TrackingError(f"tracker checkpoint is missing {exc.args[0]!r}") from None
        self._pending = None
        self._last_estimate = None


def _same_mask(a: np.ndarray | None, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    b = np.asarray(b)
    return a.shape == b.shape and bool(np.array_equal(a, b.astype(bool, copy=False)))


def _grown(before: np.ndarray | None, after: np.ndarray | None) -> bool:
    """``after`` masks every pixel ``before`` does, and more (None = nothing masked)."""
    if after is None:
        return False
    if before is None:
        return bool(after.any())
    return before.shape == after.shape and not np.any(before & ~after) and bool(np.any(after & ~before))
