"""Pose graph over keyframes, optimised incrementally with GTSAM's iSAM2.

One Pose3 per keyframe (key ``X(id)``), a prior on the first keyframe, a BetweenFactorPose3 per
odometry constraint and one per accepted loop behind a robust kernel. iSAM2 [Kaess et al.,
"iSAM2: Incremental smoothing and mapping using the Bayes tree", IJRR 31(2), 2012] receives
only the new factors and values of each update.

Conventions (as dynslam.types): a constraint ``T_i_j`` maps points of keyframe j into keyframe
i; its 6x6 information is rotation first in the right-perturbation tangent space, which is
exactly gtsam's BetweenFactorPose3 error ``Logmap(measured^-1 * (X_i^-1 X_j))``.

Robustness against wrong loops is two-fold: the loop factors sit behind a Cauchy (or Huber)
M-estimator, so a loop that disagrees with the rest of the graph is down-weighted while the
solver iterates (iteratively reweighted least squares), and after the solve any loop whose
squared whitened residual is still above ``loop_outlier_chi2`` is removed from iSAM2 (its
factor slot is deleted), so that it no longer bends the trajectory at all.

Checkpoint/resume: every public call is recorded in a log of plain numpy/python values. A
resumed graph replays the same sequence of iSAM2 updates, so it reaches bit-identical state
(iSAM2 is deterministic for a given call sequence); see ``state_dict``.

gtsam types never leave this module: the rest of dynslam sees 4x4 numpy arrays.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from dynslam.config import BackendConfig
from dynslam.errors import DynSlamError, InputError
from dynslam.geometry import inverse, matrix_to_quat_xyzw, orthonormalize, quat_xyzw_to_matrix, se3_log
from dynslam.jit import LazyKernel
from dynslam.types import LoopConstraint

STATE_VERSION = 1


class BackendError(DynSlamError):
    """The pose graph was given inconsistent keyframes or constraints."""


def _key(i: int) -> int:
    import gtsam

    return gtsam.symbol("x", int(i))


def _pose3(T: np.ndarray):
    import gtsam

    T = np.asarray(T, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(orthonormalize(T[:3, :3])), T[:3, 3].copy())


def _check_transform(T, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BackendError(f"{what}: expected a finite 4x4 transform, got shape {T.shape}")
    return T


class PoseGraph:
    """Keyframe pose graph. Call ``add_keyframe``/``add_loop``, then ``update()``.

    ``update()`` returns the optimised T_world_kf of every keyframe as 4x4 numpy arrays.
    """

    def __init__(self, cfg: BackendConfig | None = None):
        self.cfg = cfg if cfg is not None else BackendConfig()
        self._reset()

    # ---- state ---------------------------------------------------------------------------------

    def _reset(self) -> None:
        import gtsam

        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        params.relinearizeSkip = self.cfg.relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        # Every factor ever given, in order: the replayable description of the graph.
        # kind: 'prior' (i, T, sigma) | 'odometry' (i, j, T, cov) | 'loop' (i, j, T, cov, inliers)
        self._factors: list[dict] = []
        self._pending: list[int] = []  # indices into _factors not yet given to iSAM2
        self._slot: dict[int, int] = {}  # index into _factors -> iSAM2 factor slot
        self._guess: dict[int, np.ndarray] = {}  # keyframe id -> initial guess
        self._pending_ids: list[int] = []
        self._odometry_into: dict[int, int] = {}  # keyframe id -> its odometry factor
        self._removed: set[int] = set()  # indices into _factors of loops taken out as outliers
        self._log: list[tuple] = []  # public calls, for replay
        self._estimate: dict[int, np.ndarray] = {}
        self._estimate_array = np.zeros((0, 4, 4))
        # Incremental read-out of the estimate (_read_estimate): a growing buffer whose first N rows
        # are _estimate_array, the iSAM2 delta of the last read, the keys in id order, whether
        # an update relinearised since, and the read-only copies estimate() hands out.
        self._est_buf = np.zeros((0, 4, 4))
        self._est_rows = 0
        self._delta_last = np.zeros(0)
        self._key_vector = None
        self._keys_read: list[int] = []
        self._key_list: list[int] = []  # gtsam keys of _ids_sorted
        self._ids_array = np.zeros(0, np.int64)  # _ids_sorted as an array (first N rows) ...
        self._moved_rows = np.zeros(0, bool)  # ... and the rows read as changed since the outlier check
        self._relinearized = True
        self._published: dict[int, np.ndarray] = {}
        self.last_read: dict = {}  # of the last read-out: full or not, how many poses were recomputed
        self._ids_sorted: list[int] = []  # gtsam orders Values by key: X(i) sorts as i does
        self._loop_indices: list[int] = []
        self._active = _ActiveLoops()  # loops in iSAM2 and not removed, as arrays for the outlier check
        self.last_update: dict = {}
        self._counts = [0, 0]  # variables relinearised / re-eliminated by iSAM2 in this update

    @property
    def keyframe_ids(self) -> list[int]:
        return sorted(self._guess)

    def __len__(self) -> int:
        return len(self._guess)

    # ---- building ------------------------------------------------------------------------------

    def add_keyframe(self, id: int, T_world_kf_guess: np.ndarray, prev_id: int | None = None,
                     T_prev_cur: np.ndarray | None = None, information: np.ndarray | None = None,
                     measured: bool = True) -> None:
        """Add keyframe ``id`` with its initial pose and (optionally) the odometry from ``prev_id``.

        T_prev_cur: pose of this keyframe in keyframe ``prev_id``'s frame; information: its 6x6
        information (rotation first), scaled by ``odometry_information_scale``; None uses the
        default sigmas. measured=False: ``information`` is a designed placeholder, not the
        odometry's (the weak edge to a keyframe started after tracking loss,
        keyframes.reset_sigma_*): it is used as given, since the dense-information scale would turn
        its 30 deg into ~950 deg, and such a near-free edge made iSAM2 stop with "Indeterminate
        linear system" (synth damage on a looping room). The first keyframe is anchored by a tight
        prior; a later keyframe without odometry (a new segment after tracking loss) gets a weak
        prior at its guess.
        """
        id = int(id)
        if id in self._guess:
            raise BackendError(f"keyframe {id} was already added to the pose graph")
        T_world_kf_guess = _check_transform(T_world_kf_guess, f"keyframe {id} pose guess")
        if prev_id is not None:
            if int(prev_id) not in self._guess:
                raise BackendError(f"keyframe {id}: odometry from unknown keyframe {prev_id}")
            if T_prev_cur is None:
                raise BackendError(f"keyframe {id}: prev_id={prev_id} given without T_prev_cur")
            T_prev_cur = _check_transform(T_prev_cur, f"odometry {prev_id}->{id}")
        self._log.append(("keyframe", id, T_world_kf_guess.copy(), None if prev_id is None else int(prev_id),
                          None if T_prev_cur is None else T_prev_cur.copy(),
                          None if information is None else np.array(information, dtype=np.float64),
                          bool(measured)))
        self._guess[id] = T_world_kf_guess.copy()
        bisect.insort(self._ids_sorted, id)
        self._pending_ids.append(id)
        if prev_id is None:
            sigma = self.cfg.prior_sigma if not self._factors else self.cfg.segment_prior_sigma
            self._push({"kind": "prior", "i": id, "T": T_world_kf_guess.copy(), "sigma": float(sigma)})
        else:
            scale = self.cfg.odometry_information_scale if measured else 1.0
            cov = self._covariance(information, scale, f"odometry {prev_id}->{id}")
            self._push({"kind": "odometry", "i": int(prev_id), "j": id, "T": T_prev_cur.copy(), "cov": cov})

    def add_loop(self, loop: LoopConstraint) -> None:
        """Add a verified loop (i older, j newer) behind the robust kernel."""
        for k in (loop.i, loop.j):
            if int(k) not in self._guess:
                raise BackendError(f"loop {loop.i}-{loop.j}: keyframe {k} is not in the pose graph")
        T = _check_transform(loop.T_i_j, f"loop {loop.i}-{loop.j}")
        self._log.append(("loop", int(loop.i), int(loop.j), T.copy(),
                          None if loop.information is None else np.array(loop.information, dtype=np.float64),
                          int(loop.inliers), float(loop.timestamp_i), float(loop.timestamp_j)))
        cov = self._covariance(loop.information, self.cfg.loop_information_scale, f"loop {loop.i}-{loop.j}")
        self._push({"kind": "loop", "i": int(loop.i), "j": int(loop.j), "T": T.copy(), "cov": cov,
                    "inliers": int(loop.inliers)})

    def _push(self, factor: dict) -> None:
        if factor["kind"] == "loop":
            self._loop_indices.append(len(self._factors))
        if factor["kind"] == "odometry":
            self._odometry_into.setdefault(factor["j"], len(self._factors))
        self._factors.append(factor)
        self._pending.append(len(self._factors) - 1)

    def _covariance(self, information, scale: float, what: str) -> np.ndarray:
        """Covariance actually used: inverse of the scaled information plus the noise floor.

        Adding the floor to the covariance (rather than clipping the information) keeps the
        correlations the odometry reported while bounding how much any constraint is trusted.
        """
        cfg = self.cfg
        floor = np.diag([cfg.rotation_sigma_floor**2] * 3 + [cfg.translation_sigma_floor**2] * 3)
        default = np.diag([cfg.default_rotation_sigma**2] * 3 + [cfg.default_translation_sigma**2] * 3)
        if information is None or scale <= 0.0:
            return default + floor
        info = np.asarray(information, dtype=np.float64)
        if info.shape != (6, 6) or not np.all(np.isfinite(info)):
            raise BackendError(f"{what}: information must be a finite 6x6 matrix, got shape {info.shape}")
        info = 0.5 * (info + info.T) * scale
        w, V = np.linalg.eigh(info)
        if w.min() <= 1e-12 * max(w.max(), 1e-300):
            # Degenerate direction (e.g. a textureless wall): no information there, so fall back
            # to the default sigma along it instead of an infinite covariance.
            w_cov = np.where(w > 1e-12 * max(w.max(), 1e-300), 1.0 / np.maximum(w, 1e-300), 0.0)
            cov = V @ np.diag(w_cov) @ V.T
            weak = w <= 1e-12 * max(w.max(), 1e-300)
            cov += V[:, weak] @ V[:, weak].T * max(cfg.default_rotation_sigma, cfg.default_translation_sigma) ** 2
        else:
            cov = V @ np.diag(1.0 / w) @ V.T
        cov = 0.5 * (cov + cov.T) + floor
        return cov

    # ---- gtsam factors -------------------------------------------------------------------------

    def _make_factor(self, f: dict, robust: bool = True):
        import gtsam

        if f["kind"] == "prior":
            noise = gtsam.noiseModel.Isotropic.Sigma(6, f["sigma"])
            return gtsam.PriorFactorPose3(_key(f["i"]), _pose3(f["T"]), noise)
        noise = gtsam.noiseModel.Gaussian.Covariance(f["cov"])
        kernel, k = "none", 1.0
        if f["kind"] == "loop" and robust:
            kernel, k = self.cfg.robust_kernel, self.cfg.kernel_width
        elif f["kind"] == "odometry":
            # Odometry fails too (a mover filling the first frames, blur): one wrong edge then
            # shifts everything after it, and a later loop to the other side bends a whole lap
            # to absorb it. Behind a kernel, the edge that disagrees with the cycles through it
            # (local constraints, loops) loses its weight instead (BENCHMARKS.md, issue 6).
            kernel, k = self.cfg.odometry_kernel, self.cfg.odometry_kernel_width
        if kernel != "none":
            est = (gtsam.noiseModel.mEstimator.Cauchy.Create(k) if kernel == "cauchy"
                   else gtsam.noiseModel.mEstimator.Huber.Create(k))
            noise = gtsam.noiseModel.Robust.Create(est, noise)
        return gtsam.BetweenFactorPose3(_key(f["i"]), _key(f["j"]), _pose3(f["T"]), noise)

    def _initial_value(self, id: int):
        """Initial value of a new keyframe: chained from its odometry when its source is optimised.

        The guess the caller gives is in the drifting odometry world; once loops have moved the
        earlier keyframes, composing the optimised source pose with the odometry keeps the new
        keyframe next to its neighbour instead of where the drift put it.
        """
        n = self._odometry_into.get(id)
        if n is not None and self._factors[n]["i"] in self._estimate:
            f = self._factors[n]
            return _pose3(self._estimate[f["i"]] @ f["T"])
        return _pose3(self._guess[id])

    # ---- solving -------------------------------------------------------------------------------

    def update(self) -> dict[int, np.ndarray]:
        """Give iSAM2 the new factors and values, solve, and return every optimised T_world_kf."""
        self._log.append(("update",))
        return self._update()

    def finish(self, max_iterations: int = 100) -> dict[int, np.ndarray]:
        """Iterate (relinearising everything above the threshold) until the estimate is settled.

        For the end of a run: between loops, relinearize_skip lets iSAM2 postpone
        relinearisation to save time; this catches up. Returns every optimised T_world_kf.
        """
        self._log.append(("finish", int(max_iterations)))
        if self._pending or self._pending_ids:
            self._update()
        if self._guess:
            self._iterate(max_iterations)
            self._read_estimate()
        return self.estimate()

    def _update(self) -> dict[int, np.ndarray]:
        """One update, in the steps below (only new factors/values go to iSAM2 in each step).

        1. new keyframes and odometry;
        2. each new loop is checked against the current estimate with its own covariance. One
           that already agrees (chi2 <= warm_start_chi2, the usual case once a region is closed)
           goes straight in behind its robust kernel;
        3. the others are gated: a loop whose error is implausible given the graph's own
           uncertainty (Mahalanobis distance with the joint marginal of its two keyframes,
           chi2 > loop_gate_chi2) is not added;
        4. the surviving ones are added as plain Gaussian factors and iterated to convergence.
           An M-estimator judges a residual at the current linearisation point, where a TRUE
           loop after a long drift looks like an outlier too (its error is the drift); solving
           with full weight first is the first, convex step of graduated non-convexity
           [Yang et al., "Graduated non-convexity for robust spatial perception", RA-L 2020];
           then each is swapped for its robust (Cauchy/Huber) version and iterated again, so a
           loop that disagrees with the other loops loses its weight;
        5. every loop whose squared whitened residual is still above loop_outlier_chi2 is removed.
        """
        import gtsam

        if not self._guess:
            return {}
        self._counts = [0, 0]
        new = list(self._pending)
        loop_set = {n for n in new if self._factors[n]["kind"] == "loop"}
        loops = [n for n in new if n in loop_set]
        rest = [n for n in new if n not in loop_set]
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        poses = dict(self._estimate)
        for id in self._pending_ids:
            p = self._initial_value(id)
            values.insert(_key(id), p)
            poses[id] = p.matrix()
        # 2. a loop that already agrees with the estimate joins the first step.
        direct, hard = [], []
        for n, own in zip(loops, self._chi2_many(loops, poses)):
            f = self._factors[n]
            f["gate_chi2"] = own
            (direct if own <= self.cfg.warm_start_chi2 or not self.cfg.loop_warm_start else hard).append(n)
        for n in rest + direct:
            graph.add(self._make_factor(self._factors[n]))
        # 1.
        self._add(graph, values, rest + direct)
        self._pending, self._pending_ids = [], []
        iterations = 1
        gated, removed, warm = [], [], []
        if hard:
            # 3.
            est = self._isam.calculateEstimate() if self.cfg.loop_gate_chi2 > 0.0 else None
            for n in hard:
                if self.cfg.loop_gate_chi2 > 0.0:
                    chi2 = self._predicted_chi2(n, est)
                    self._factors[n]["gate_chi2"] = chi2
                    if chi2 > self.cfg.loop_gate_chi2:
                        gated.append(n)
                        continue
                warm.append(n)
            self._removed.update(gated)
        if warm:
            # 4.
            graph = gtsam.NonlinearFactorGraph()
            for n in warm:
                graph.add(self._make_factor(self._factors[n], robust=False))
            self._add(graph, gtsam.Values(), warm)
            iterations += 1 + self._iterate()
            if self.cfg.robust_kernel != "none":
                graph = gtsam.NonlinearFactorGraph()
                for n in warm:
                    graph.add(self._make_factor(self._factors[n]))
                old = [self._slot[n] for n in warm]
                self._add(graph, gtsam.Values(), warm, remove=old)
                iterations += 1 + self._iterate()
        fresh = False
        if loops:
            # 5.
            removed = self._remove_outlier_loops()
            fresh = not removed and self.cfg.loop_outlier_chi2 > 0.0  # its estimate is still current
            if removed:
                iterations += self._iterate()
        if not fresh:
            self._read_estimate()
        self.last_update = {"new_factors": len(new), "iterations": iterations, "gated_loops": gated,
                            "removed_loops": removed, "relinearized": self._counts[0],
                            "reeliminated": self._counts[1]}
        return self.estimate()

    def _isam_update(self, *args):
        """iSAM2 update; notes whether it relinearised (then _read_estimate reads every pose), and
        counts the variables relinearised and re-eliminated in this update() (last_update)."""
        result = self._isam.update(*args)
        relinearized = result.getVariablesRelinearized()
        if relinearized > 0:
            self._relinearized = True
        self._counts[0] += relinearized
        self._counts[1] += result.getVariablesReeliminated()
        return result

    def _add(self, graph, values, indices: list[int], remove: list[int] | None = None) -> None:
        result = self._isam_update(graph, values, remove or [])
        for n, slot in zip(indices, result.getNewFactorsIndices()):
            if n not in self._slot and self._factors[n]["kind"] == "loop":
                self._active.add(n, self._factors[n])
            self._slot[n] = int(slot)

    def _predicted_chi2(self, n: int, values) -> float:
        """Mahalanobis distance of loop ``n`` from the current estimate, with the loop's covariance
        plus the graph's covariance of the relative pose X_i^-1 X_j.

        With X = X_hat exp(d) (right perturbation), X_i^-1 X_j ~ T_ij exp(-Ad(T_ij^-1) d_i + d_j),
        so the relative covariance is J S J^T with J = [-Ad(T_ij^-1), I] and S the joint marginal.
        """
        f = self._factors[n]
        Ti = values.atPose3(_key(f["i"])).matrix()
        Tj = values.atPose3(_key(f["j"])).matrix()
        return self._relative_chi2(f["i"], f["j"], f["T"], f["cov"], Ti, Tj)

    def _relative_chi2(self, i: int, j: int, T_meas: np.ndarray, cov_meas: np.ndarray, Ti: np.ndarray,
                       Tj: np.ndarray) -> float:
        from dynslam.geometry import adjoint

        ki, kj = _key(i), _key(j)
        T_ij = inverse(Ti) @ Tj
        jm = self._isam.jointMarginalCovariance([ki, kj])
        S = np.block([[jm.at(ki, ki), jm.at(ki, kj)], [jm.at(kj, ki), jm.at(kj, kj)]])
        J = np.hstack([-adjoint(inverse(T_ij)), np.eye(6)])
        cov = cov_meas + J @ S @ J.T
        e = se3_log(inverse(T_meas) @ T_ij)
        return float(e @ np.linalg.solve(cov, e))

    def loop_prediction_chi2(self, loop: LoopConstraint) -> float:
        """Squared Mahalanobis distance of a loop that is not in the graph from the current estimate.

        The covariance is the loop's own (as ``add_loop`` would use it: scaled information plus the
        floors) plus the graph's covariance of the relative pose X_i^-1 X_j (the joint marginal of
        the two keyframes), as the gate of ``update`` uses it: how plausible the loop is given
        everything else the graph knows. Nothing is added or logged; both keyframes must have been
        optimised (given to ``update``).
        """
        i, j = int(loop.i), int(loop.j)
        for k in (i, j):
            if k not in self._estimate or k in self._pending_ids:
                raise BackendError(f"loop {i}-{j}: keyframe {k} has not been optimised yet")
        T = _check_transform(loop.T_i_j, f"loop {i}-{j}")
        cov = self._covariance(loop.information, self.cfg.loop_information_scale, f"loop {i}-{j}")
        return self._relative_chi2(i, j, T, cov, self._estimate[i], self._estimate[j])

    def _iterate(self, iterations: int | None = None) -> int:
        """Extra iSAM2 steps (no new factors) until they change nothing.

        A step that relinearises no variable leaves the estimate as it is (the linear system is
        unchanged), so that ends the loop. With relinearize_threshold = 0 every step relinearises;
        then the loop ends when no pose moves more than converge_tolerance.
        """
        done = 0
        exact = self.cfg.relinearize_threshold <= 0.0
        before = self._isam.calculateEstimate() if exact else None
        import gtsam

        for _ in range(self.cfg.loop_iterations if iterations is None else iterations):
            # force_relinearize: relinearise now, whatever relinearize_skip says.
            result = self._isam_update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True)
            done += 1
            if result.getVariablesRelinearized() == 0:
                break
            if exact:
                after = self._isam.calculateEstimate()
                if _max_change(before, after) <= self.cfg.converge_tolerance:
                    break
                before = after
        return done

    def _remove_outlier_loops(self) -> list[int]:
        """Take out of iSAM2 every active loop whose squared whitened residual exceeds the gate.

        Every active loop is checked after every loop update (a new loop can turn an old one
        into the outlier), so the residuals are computed for all of them at once
        (``_loop_chi2_batch``): per loop in python this was most of a loop update's cost at
        1,000 keyframes.
        """
        gate = self.cfg.loop_outlier_chi2
        if gate <= 0.0:
            return []
        self._read_estimate()
        if len(self._active) == 0:
            return []
        n = len(self._ids_sorted)
        chi2 = self._active.chi2(self._estimate_array, self._ids_array[:n], self._moved_rows[:n])
        self._moved_rows[:n] = False
        removed = [int(n) for n in self._active.n[chi2 > gate]]
        if removed:
            import gtsam

            self._isam_update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [self._slot[n] for n in removed])
            self._removed.update(removed)
            self._active.remove(removed)
        return removed

    def _active_loops(self) -> list[int]:
        return [n for n in self._loop_indices if n not in self._removed and n in self._slot]

    def loop_chi2(self, n: int, values=None) -> float:
        """Squared whitened (non-robust) residual of factor ``n`` at the current estimate."""
        f = self._factors[n]
        if values is None:
            Ti, Tj = self._estimate[f["i"]], self._estimate[f["j"]]
        else:
            Ti = values.atPose3(_key(f["i"])).matrix()
            Tj = values.atPose3(_key(f["j"])).matrix()
        return self._chi2(n, Ti, Tj)

    def _chi2_many(self, indices: list[int], poses: dict) -> list[float]:
        """``_chi2`` of the loops ``indices`` at ``poses`` (id -> T_world_kf), in one compiled pass
        (the tracker's local constraints bring three or more per keyframe: ~0.1 ms each in numpy)."""
        if not indices:
            return []
        m = len(indices)
        Minv, info = np.empty((m, 4, 4)), np.empty((m, 6, 6))
        P = np.empty((2 * m, 4, 4))
        for k, n in enumerate(indices):
            f = self._factors[n]
            Minv[k], info[k] = _loop_arrays(f)
            P[2 * k], P[2 * k + 1] = poses[f["i"]], poses[f["j"]]
        out = np.empty(m)
        rows = np.arange(2 * m, dtype=np.int64)
        _LOOP_CHI2(Minv, info, rows[0::2].copy(), rows[1::2].copy(), P, np.arange(m, dtype=np.int64), out)
        for k in np.flatnonzero(np.isnan(out)).tolist():
            n = indices[k]
            out[k] = self._chi2(n, P[2 * k], P[2 * k + 1])
        return out.tolist()

    def _chi2(self, n: int, Ti: np.ndarray, Tj: np.ndarray) -> float:
        f = self._factors[n]
        e = se3_log(inverse(f["T"]) @ inverse(Ti) @ Tj)
        return float(e @ np.linalg.solve(f["cov"], e))

    def _loop_chi2_batch(self, indices: list[int]) -> np.ndarray:
        """``loop_chi2`` of the factors ``indices`` at the current estimate, all at once."""
        loops = _ActiveLoops()
        for n in indices:
            loops.add(n, self._factors[n])
        return loops.chi2(self._estimate_array, np.asarray(self._ids_sorted))

    def _read_estimate(self) -> None:
        """Current iSAM2 estimate into self._estimate (id -> 4x4 view of one (N, 4, 4) array).

        iSAM2's estimate of a keyframe is its linearisation point retracted by its delta
        (theta_k + delta_k). An update that relinearises nothing leaves every theta as it was
        and back-substitutes only the cliques it touched (Kaess et al. 2012, Alg. 5), so a pose
        whose delta is bit for bit unchanged has exactly the same estimate: only the poses with
        a new delta (and new keyframes) are recomputed (calculateEstimatePose3, the same
        retraction calculateEstimate applies to all). At 1,000 keyframes reading every pose
        (calculateEstimate + extraction + the id map) cost ~3 ms, more than the update itself.
        After a relinearisation, or when most poses moved (a loop), everything is read. The rows
        that changed are marked in _moved_rows for the outlier check.
        """
        import gtsam

        n = len(self._ids_sorted)
        k = self._est_rows
        if self._keys_read != self._ids_sorted[:k]:
            # A keyframe id inserted among older ones: the rows shifted, start over.
            self._relinearized, self._key_vector, k = True, None, 0
            self._estimate, self._published = {}, {}
            self._key_list = []
            self._active.forget_rows()
        if self._key_vector is None:
            self._key_vector = gtsam.KeyVector([_key(i) for i in self._ids_sorted])
        else:
            self._key_vector.extend([_key(i) for i in self._ids_sorted[len(self._key_vector):]])
        self._key_list.extend(_key(i) for i in self._ids_sorted[len(self._key_list):])
        delta = self._isam.getDelta().vector(self._key_vector)
        if delta.shape[0] != 6 * n:
            raise BackendError(f"iSAM2 holds {delta.shape[0] // 6} poses but {n} keyframes were added")
        if n > self._est_buf.shape[0]:
            cap = max(64, 2 * n)
            buf = np.zeros((cap, 4, 4))
            buf[:k] = self._est_buf[:k]
            buf[:, 3, 3] = 1.0
            self._est_buf = buf
            self._estimate = {}  # views of the old buffer
            moved, ids = np.ones(cap, bool), np.zeros(cap, np.int64)
            moved[: self._moved_rows.shape[0]] = self._moved_rows
            ids[: self._ids_array.shape[0]] = self._ids_array
            self._moved_rows, self._ids_array = moved, ids
        self._ids_array[k:n] = self._ids_sorted[k:n]
        rows = None
        if not self._relinearized:
            moved = np.any((delta[: 6 * k] != self._delta_last[: 6 * k]).reshape(k, 6), axis=1)
            rows = np.concatenate([np.flatnonzero(moved), np.arange(k, n)])
            if rows.shape[0] > n // 4 + 16:
                rows = None  # most poses moved (a loop): one full read is cheaper
        self.last_read = {"full": rows is None, "recomputed": n if rows is None else int(rows.shape[0])}
        if rows is None:
            values = gtsam.utilities.extractPose3(self._isam.calculateEstimate())  # (N, 12), keys in order
            if values.shape[0] != n:
                raise BackendError(f"iSAM2 holds {values.shape[0]} poses but {n} keyframes were added")
            old = self._est_buf[:k].copy()
            self._est_buf[:n, :3, :3] = values[:, :9].reshape(-1, 3, 3)
            self._est_buf[:n, :3, 3] = values[:, 9:]
            moved = np.any(self._est_buf[:k] != old, axis=(1, 2))
            rows = np.concatenate([np.flatnonzero(moved), np.arange(k, n)])
        else:
            keys = self._key_list
            for r in rows.tolist():
                self._est_buf[r] = self._isam.calculateEstimatePose3(keys[r]).matrix()
        self._moved_rows[rows] = True
        self._estimate_array = self._est_buf[:n]
        if len(self._estimate) != k:
            self._estimate = dict(zip(self._ids_sorted, self._estimate_array))
        else:
            for r in range(k, n):
                self._estimate[self._ids_sorted[r]] = self._estimate_array[r]
        if rows.shape[0] > n // 4 + 16:
            # Most poses moved (a loop): one read-only copy of all, handed out as views (a python
            # copy per pose cost ~3 ms at 1,000 keyframes).
            block = self._estimate_array.copy()
            block.setflags(write=False)
            self._published = dict(zip(self._ids_sorted, block))
        elif rows.shape[0]:
            # One read-only copy of the changed poses, handed out as views: it lives while one of
            # them is still published or held (at most the changed rows of one update each).
            block = self._estimate_array[rows]
            block.setflags(write=False)
            self._published.update(zip(self._ids_array[rows].tolist(), block))
        self._delta_last = delta
        self._est_rows = n
        self._keys_read = list(self._ids_sorted)
        self._relinearized = False

    def estimate(self) -> dict[int, np.ndarray]:
        """The last optimised poses (as returned by the last ``update()``), id -> T_world_kf.

        The arrays are read-only copies that the graph never changes afterwards (a moved pose gets
        a new array), so the caller may keep them; one that wants to modify a pose copies it.
        """
        if not self._estimate:
            return {}
        return dict(self._published)

    # ---- inspection ----------------------------------------------------------------------------

    def loops(self) -> list[dict]:
        """Every loop given, with whether the back end kept it and its current chi2."""
        out = []
        for n, f in enumerate(self._factors):
            if f["kind"] != "loop":
                continue
            chi2 = self.loop_chi2(n) if f["i"] in self._estimate and f["j"] in self._estimate else float("nan")
            out.append({"i": f["i"], "j": f["j"], "inliers": f["inliers"], "active": n not in self._removed,
                        "chi2": chi2, "gate_chi2": f.get("gate_chi2", float("nan"))})
        return out

    def batch_solve(self, max_iterations: int = 200) -> dict[int, np.ndarray]:
        """Batch Levenberg-Marquardt of the same factors (minus removed loops), from the guesses.

        The reference the incremental solution is tested against; not used by the pipeline.
        """
        import gtsam

        graph = gtsam.NonlinearFactorGraph()
        for n, f in enumerate(self._factors):
            if n not in self._removed:
                graph.add(self._make_factor(f))
        values = gtsam.Values()
        start = self._estimate if self._estimate else self._guess
        for id in self._guess:
            values.insert(_key(id), _pose3(start.get(id, self._guess[id])))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-14)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return {id: result.atPose3(_key(id)).matrix() for id in self._guess}

    # ---- checkpoint / resume -------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Plain python/numpy description of the graph: the log of every call made.

        ``load_state_dict`` replays it into a fresh iSAM2, reproducing the same state exactly.
        """
        return {"version": STATE_VERSION, "log": [tuple(x.copy() if isinstance(x, np.ndarray) else x for x in e)
                                                   for e in self._log]}

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            raise BackendError(f"pose graph state version {state.get('version') if isinstance(state, dict) else None}"
                               f" (expected {STATE_VERSION})")
        self._reset()
        for entry in state["log"]:
            if entry[0] == "keyframe":
                # A state written before 'measured' existed has six fields: all edges measured.
                _, id, T, prev, T_prev, info, *rest = entry
                self.add_keyframe(id, T, prev_id=prev, T_prev_cur=T_prev, information=info,
                                  measured=bool(rest[0]) if rest else True)
            elif entry[0] == "loop":
                _, i, j, T, info, inliers, ti, tj = entry
                self.add_loop(LoopConstraint(i, j, T, info, inliers, ti, tj))
            elif entry[0] == "update":
                self.update()
            elif entry[0] == "finish":
                self.finish(entry[1])
            elif entry[0] in ("raw_keyframe", "raw_loop"):
                _replay_raw(self, entry)
            else:
                raise BackendError(f"pose graph state: unknown log entry {entry[0]!r}")

    # ---- g2o -----------------------------------------------------------------------------------

    def save_g2o(self, path) -> None:
        """Write the graph as g2o (VERTEX_SE3:QUAT / EDGE_SE3:QUAT, FIX on the first keyframe).

        Vertices hold the current estimate (the guess before the first update). g2o orders
        the information translation first, so the rotation-first blocks are swapped. Loop edges
        are preceded by a '# dynslam loop' comment; loops removed as outliers are written as
        comments only, so g2o tools do not see them.

        The vertices are iSAM2's incremental estimate, not a fixed point of a fresh batch solve
        of the written graph: re-optimising the reloaded file (here or in g2o) moves keyframes by
        a few millimetres (0.4 mm on fr1_rpy, 5.4 mm on a people sequence, measured 2026-12-18).
        """
        from dynslam.io.files import atomic_open

        poses = self._estimate if self._estimate else self._guess
        lines = ["# dynslam pose graph: T_world_kf vertices; information translation first (g2o)"]
        for id in sorted(self._guess):
            lines.append("VERTEX_SE3:QUAT " + str(id) + " " + _pose_text(poses.get(id, self._guess[id])))
        for f in self._factors:
            if f["kind"] == "prior":
                if f["sigma"] <= self.cfg.prior_sigma:
                    lines.append(f"FIX {f['i']}")
                else:
                    lines.append(f"# dynslam prior {f['i']} {f['sigma']!r}")
        for n, f in enumerate(self._factors):
            if f["kind"] == "prior":
                continue
            info = np.linalg.inv(f["cov"])
            P = np.r_[3:6, 0:3]
            info = info[np.ix_(P, P)]
            upper = " ".join(repr(float(info[r, c])) for r in range(6) for c in range(r, 6))
            edge = f"EDGE_SE3:QUAT {f['i']} {f['j']} {_pose_text(f['T'])} {upper}"
            if f["kind"] == "loop":
                if n in self._removed:
                    lines.append(f"# dynslam rejected-loop inliers={f['inliers']} {edge}")
                    continue
                lines.append(f"# dynslam loop inliers={f['inliers']}")
            lines.append(edge)
        with atomic_open(path, "w") as fh:
            fh.write("\n".join(lines) + "\n")

    @classmethod
    def load_g2o(cls, path, cfg: BackendConfig | None = None) -> "PoseGraph":
        """Build a graph from a g2o file (as save_g2o writes, or any SE3:QUAT graph).

        Edges marked '# dynslam loop' are loops; unmarked edges are odometry when they join
        consecutive vertex ids and loops otherwise. The information is used as written (no
        scaling, no floor). Call ``update()`` to optimise.
        """
        import os

        path = os.fspath(path)
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read().splitlines()
        except OSError as exc:
            raise InputError(path, f"cannot read g2o file ({exc.strerror})") from None
        vertices: dict[int, np.ndarray] = {}
        edges: list[tuple] = []
        fixed: set[int] = set()
        weak: dict[int, float] = {}
        mark_loop, mark_inliers = False, 0
        for number, line in enumerate(text, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "#":
                    if len(parts) >= 3 and parts[1] == "dynslam" and parts[2] == "loop":
                        mark_loop = True
                        mark_inliers = int(parts[3].split("=")[1]) if len(parts) > 3 else 0
                    elif len(parts) >= 5 and parts[1] == "dynslam" and parts[2] == "prior":
                        weak[int(parts[3])] = float(parts[4])
                    continue
                if parts[0].startswith("#"):
                    continue
                if parts[0] == "VERTEX_SE3:QUAT":
                    if len(parts) != 9:
                        raise ValueError("expected 'VERTEX_SE3:QUAT id x y z qx qy qz qw'")
                    vertices[int(parts[1])] = _pose_from_text(parts[2:9])
                elif parts[0] == "EDGE_SE3:QUAT":
                    if len(parts) != 31:
                        raise ValueError("expected 'EDGE_SE3:QUAT i j x y z qx qy qz qw' + 21 information values")
                    i, j = int(parts[1]), int(parts[2])
                    T = _pose_from_text(parts[3:10])
                    upper = np.array([float(v) for v in parts[10:31]])
                    info = np.zeros((6, 6))
                    info[np.triu_indices(6)] = upper
                    info = info + np.triu(info, 1).T
                    P = np.r_[3:6, 0:3]  # g2o translation first -> rotation first
                    info = info[np.ix_(P, P)]
                    is_loop = mark_loop or abs(j - i) != 1
                    edges.append((i, j, T, info, is_loop, mark_inliers if mark_loop else 0))
                    mark_loop, mark_inliers = False, 0
                elif parts[0] == "FIX":
                    fixed.update(int(p) for p in parts[1:])
                else:
                    raise ValueError(f"unsupported record {parts[0]!r} (only SE3:QUAT graphs)")
            except (ValueError, IndexError) as exc:
                raise InputError(path, str(exc), line=number) from None
        if not vertices:
            raise InputError(path, "no VERTEX_SE3:QUAT records")
        for i, j, *_ in edges:
            for k in (i, j):
                if k not in vertices:
                    raise InputError(path, f"edge {i}-{j} refers to missing vertex {k}")
        graph = cls(cfg)
        odo_in = {}
        loops = []
        for e in edges:
            i, j = e[0], e[1]
            if not e[4] and i < j and j not in odo_in:
                odo_in[j] = e
            else:
                loops.append(e)
        first = min(fixed) if fixed else min(vertices)
        order = [first] + [v for v in sorted(vertices) if v != first]
        for id in order:
            e = odo_in.get(id)
            if e is not None and e[0] in graph._guess:
                graph._add_raw_keyframe(id, vertices[id], e[0], e[2], np.linalg.inv(e[3]))
            else:
                if e is not None:
                    loops.append(e)
                graph._add_raw_keyframe(id, vertices[id], None, None, None,
                                        sigma=graph.cfg.prior_sigma if id == first else weak.get(
                                            id, graph.cfg.segment_prior_sigma))
        for i, j, T, info, _, inliers in loops:
            graph._log.append(("raw_loop", i, j, T.copy(), np.linalg.inv(info), inliers))
            graph._push({"kind": "loop", "i": i, "j": j, "T": T.copy(), "cov": np.linalg.inv(info),
                         "inliers": inliers})
        return graph

    def _add_raw_keyframe(self, id, T, prev, T_prev, cov, sigma=None) -> None:
        """A keyframe whose constraint covariance is already final (from a g2o file)."""
        self._log.append(("raw_keyframe", id, T.copy(), prev, None if T_prev is None else T_prev.copy(),
                          None if cov is None else cov.copy(), sigma))
        self._guess[id] = T.copy()
        bisect.insort(self._ids_sorted, id)
        self._pending_ids.append(id)
        if prev is None:
            self._push({"kind": "prior", "i": id, "T": T.copy(), "sigma": float(sigma)})
        else:
            self._push({"kind": "odometry", "i": prev, "j": id, "T": T_prev.copy(), "cov": cov.copy()})


def _replay_raw(graph: PoseGraph, entry) -> None:
    if entry[0] == "raw_keyframe":
        graph._add_raw_keyframe(*entry[1:])
    else:
        _, i, j, T, cov, inliers = entry
        graph._log.append(entry)
        graph._push({"kind": "loop", "i": i, "j": j, "T": T.copy(), "cov": cov.copy(), "inliers": inliers})


class _ActiveLoops:
    """The loops the outlier check looks at, kept as arrays (growing by doubling).

    Every loop update checks every active loop, and with the tracker's local constraints (a few
    per keyframe) there are thousands at 1,000 keyframes: stacking their matrices from python
    lists each time cost more than the iSAM2 update itself.
    """

    def __init__(self):
        self._size = 0
        self.n = np.zeros(0, np.int64)  # factor indices (views of the first _size rows below)
        self._buf = {"n": np.zeros(0, np.int64), "i": np.zeros(0, np.int64), "j": np.zeros(0, np.int64),
                     "ri": np.zeros(0, np.int64), "rj": np.zeros(0, np.int64),
                     "Minv": np.zeros((0, 4, 4)), "info": np.zeros((0, 6, 6)), "chi2": np.zeros(0),
                     "fresh": np.zeros(0, bool)}
        self._rows_n = 0  # the first _rows_n loops have ri / rj (their keyframes' rows) computed
        self._last_poses = np.zeros((0, 4, 4))  # the poses of the last check ...
        self._last_ids = np.zeros(0, np.int64)  # ... and their keyframe ids

    def __len__(self) -> int:
        return self._size

    def add(self, n: int, f: dict) -> None:
        if self._size == self._buf["n"].shape[0]:
            cap = max(64, 2 * self._size)
            for k, a in self._buf.items():
                grown = np.zeros((cap,) + a.shape[1:], a.dtype)
                grown[: self._size] = a[: self._size]
                self._buf[k] = grown
        k = self._size
        self._buf["n"][k], self._buf["i"][k], self._buf["j"][k] = n, f["i"], f["j"]
        self._buf["Minv"][k], self._buf["info"][k] = _loop_arrays(f)
        self._buf["fresh"][k] = False
        self._size += 1
        self.n = self._buf["n"][: self._size]

    def remove(self, ns) -> None:
        keep = ~np.isin(self.n, np.asarray(list(ns), np.int64))
        m = int(keep.sum())
        self._rows_n = int(keep[: self._rows_n].sum())
        for k, a in self._buf.items():
            a[:m] = a[: self._size][keep]
        self._size = m
        self.n = self._buf["n"][: self._size]

    def forget_rows(self) -> None:
        """A keyframe id was inserted among older ones: every keyframe's row may have shifted."""
        self._rows_n = 0

    def chi2(self, poses: np.ndarray, ids_sorted: np.ndarray, moved: np.ndarray | None = None) -> np.ndarray:
        """Squared whitened residual of every loop; poses (N, 4, 4) are T_world_kf of ids_sorted.

        A loop's residual depends on its two poses only, and iSAM2 leaves the poses outside the
        cliques an update touched exactly as they were (and below the wildfire threshold it does not
        propagate tiny changes), so only the loops with a pose that changed since the last check
        are recomputed; the others keep their value, which is then exactly what it would be.
        ``moved`` (N bools): the rows that changed since the last check, as the graph's read-out
        knows them; None compares the poses with those of the last check. Rows (positions in
        ids_sorted) are kept per loop: ids are appended, and the graph calls forget_rows when not.
        """
        m = self._size
        if self._rows_n < m:
            a = self._rows_n
            self._buf["ri"][a:m] = np.searchsorted(ids_sorted, self._buf["i"][a:m])
            self._buf["rj"][a:m] = np.searchsorted(ids_sorted, self._buf["j"][a:m])
            self._rows_n = m
        ri, rj = self._buf["ri"][:m], self._buf["rj"][:m]
        if moved is None:
            k = self._last_ids.shape[0]
            moved = np.ones(poses.shape[0], bool)
            if k <= ids_sorted.shape[0] and np.array_equal(ids_sorted[:k], self._last_ids):
                moved[:k] = np.any(poses[:k] != self._last_poses, axis=(1, 2))
            self._last_poses, self._last_ids = poses.copy(), ids_sorted.copy()
        todo = np.flatnonzero(~self._buf["fresh"][:m] | moved[ri] | moved[rj])
        if todo.shape[0]:
            # One compiled pass over the loops to redo (numpy's batch of small matrix products
            # cost ~1 ms per 1,000 loops, and an update without a loop still moves ~150 poses at
            # 1,000 keyframes, ~1,000 loops). Rotations near pi come back as NaN: the scalar path.
            chi2 = self._buf["chi2"]
            _LOOP_CHI2(self._buf["Minv"], self._buf["info"], ri, rj, poses, todo, chi2)
            for k in todo[np.isnan(chi2[todo])].tolist():
                e = se3_log(self._buf["Minv"][k] @ inverse(poses[ri[k]]) @ poses[rj[k]])
                chi2[k] = e @ self._buf["info"][k] @ e
            self._buf["fresh"][:m] = True
        return self._buf["chi2"][:m].copy()


def _loop_arrays(f: dict) -> tuple[np.ndarray, np.ndarray]:
    """A loop factor's measured T^-1 and information (inverse covariance), made once per factor."""
    if "Minv" not in f:
        f["Minv"], f["info"] = inverse(f["T"]), np.linalg.inv(f["cov"])
    return f["Minv"], f["info"]


def _loop_chi2_kernel(Minv, info, ri, rj, poses, todo, out):
    """out[k] = e' info[k] e with e = log(Minv[k] poses[ri[k]]^-1 poses[rj[k]]) for k in todo.

    The same closed forms as _se3_log_batch; a rotation with cos theta <= -0.99 gets NaN (the
    caller takes the scalar se3_log there).
    """
    A = np.empty((3, 3))
    b = np.empty(3)
    e = np.empty(6)
    for k in todo:
        Pi, Pj, M = poses[ri[k]], poses[rj[k]], Minv[k]
        # A = Ri^T Rj, b = Ri^T (tj - ti): the relative pose X_i^-1 X_j
        for r in range(3):
            for c in range(3):
                A[r, c] = Pi[0, r] * Pj[0, c] + Pi[1, r] * Pj[1, c] + Pi[2, r] * Pj[2, c]
            b[r] = (Pi[0, r] * (Pj[0, 3] - Pi[0, 3]) + Pi[1, r] * (Pj[1, 3] - Pi[1, 3])
                    + Pi[2, r] * (Pj[2, 3] - Pi[2, 3]))
        # T = Minv X_i^-1 X_j
        R = np.empty((3, 3))
        t = np.empty(3)
        for r in range(3):
            for c in range(3):
                R[r, c] = M[r, 0] * A[0, c] + M[r, 1] * A[1, c] + M[r, 2] * A[2, c]
            t[r] = M[r, 0] * b[0] + M[r, 1] * b[1] + M[r, 2] * b[2] + M[r, 3]
        v0, v1, v2 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
        sin_t = 0.5 * math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        cos_t = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
        if cos_t <= -0.99:
            out[k] = np.nan
            continue
        theta = math.atan2(sin_t, cos_t)
        if theta < 1e-4:
            f = 0.5 * (1.0 + theta * theta / 6.0)
            c2 = 1.0 / 12.0 + theta * theta / 720.0
        else:
            f = theta / (2.0 * sin_t)
            c2 = 1.0 / (theta * theta) - (1.0 + cos_t) / (2.0 * theta * sin_t)
        w0, w1, w2 = f * v0, f * v1, f * v2
        # v = (I - W/2 + c2 W^2) t, W = [w]x
        Wt0, Wt1, Wt2 = w1 * t[2] - w2 * t[1], w2 * t[0] - w0 * t[2], w0 * t[1] - w1 * t[0]
        WWt0, WWt1, WWt2 = w1 * Wt2 - w2 * Wt1, w2 * Wt0 - w0 * Wt2, w0 * Wt1 - w1 * Wt0
        e[0], e[1], e[2] = w0, w1, w2
        e[3] = t[0] - 0.5 * Wt0 + c2 * WWt0
        e[4] = t[1] - 0.5 * Wt1 + c2 * WWt1
        e[5] = t[2] - 0.5 * Wt2 + c2 * WWt2
        H = info[k]
        acc = 0.0
        for r in range(6):
            s = 0.0
            for c in range(6):
                s += H[r, c] * e[c]
            acc += e[r] * s
        out[k] = acc


_LOOP_CHI2 = LazyKernel(_loop_chi2_kernel)


def _se3_log_batch(T: np.ndarray) -> np.ndarray:
    """(N, 6) twists (w, v) of (N, 4, 4) transforms: dynslam.geometry.se3_log for many at once.

    w = theta / (2 sin theta) vee(R - R^T) and v = J_l(w)^-1 t with the closed-form inverse
    left Jacobian J_l^-1 = I - W/2 + (1/theta^2 - (1 + cos theta) / (2 theta sin theta)) W^2
    [Barfoot, "State Estimation for Robotics", 2017, ch. 7]. Small angles use the
    series (theta / (2 sin theta) ~ (1 + theta^2/6) / 2, the W^2 coefficient ~ 1/12); rotations
    near pi, where the antisymmetric part vanishes, go through the scalar se3_log.
    """
    R, t = T[:, :3, :3], T[:, :3, 3]
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin_t = 0.5 * np.linalg.norm(v, axis=1)
    cos_t = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    ss = np.where(small, 1.0, sin_t)
    w = np.where(small, 0.5 * (1.0 + theta**2 / 6.0), ts / (2.0 * ss))[:, None] * v
    c2 = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / ts**2 - (1.0 + cos_t) / (2.0 * ts * ss))
    W = np.zeros((T.shape[0], 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    Jinv = np.eye(3) - 0.5 * W + c2[:, None, None] * (W @ W)
    out = np.concatenate([w, np.einsum("nij,nj->ni", Jinv, t)], axis=1)
    for k in np.nonzero(cos_t <= -0.99)[0]:
        out[k] = se3_log(T[k])
    return out


def _max_change(a, b) -> float:
    """Largest rotation (rad) or translation (m) change of any pose between two gtsam Values."""
    import gtsam

    ra = gtsam.utilities.extractPose3(a)
    rb = gtsam.utilities.extractPose3(b)
    if ra.shape != rb.shape:
        return math.inf
    return float(np.max(np.abs(ra - rb))) if ra.size else 0.0


def _pose_text(T: np.ndarray) -> str:
    q = matrix_to_quat_xyzw(T[:3, :3])
    return " ".join(repr(float(v)) for v in (*T[:3, 3], *q))


def _pose_from_text(parts) -> np.ndarray:
    vals = [float(v) for v in parts]
    T = np.eye(4)
    q = np.array(vals[3:7])
    if not np.all(np.isfinite(vals)) or np.linalg.norm(q) < 1e-9:
        raise ValueError("pose with a non-finite value or a zero quaternion")
    T[:3, :3] = quat_xyzw_to_matrix(q)
    T[:3, 3] = vals[:3]
    return T
