"""Absolute trajectory error (ATE) and relative pose error (RPE), numerics only (no files, no plots).

Definitions follow J. Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems",
IROS 2012 (ATE eq. 2-3 with the Horn/Umeyama alignment S; RPE eq. 1-2), computed the way evo
1.38.1 computes them (``evo_ape`` / ``evo_rpe`` with the translation part, and ``-r angle_deg``
for the rotational RPE), so the numbers agree with evo to ~1e-12 relative:

- The estimate is associated to the ground truth by nearest timestamp (association.py).
- Alignment (optional) is Umeyama's least-squares fit of the matched estimated positions to the
  ground-truth positions: SE(3), or Sim(3) for monocular estimates of unknown scale. The
  estimate is scaled first, then moved: p' = s R p + t.
- ATE per pair is |p'_est - p_gt| (metres).
- RPE per pair (i, j) is E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q ground truth and P the
  (aligned) estimate; translational error |trans(E)| in metres, rotational error the angle of
  rot(E) in degrees. Pairs are consecutive: (0, d), (d, 2d), ... for a delta d in frames.

Statistics are evo's: rmse = sqrt(mean(e^2)), mean, median, std (population, ddof 0), min, max.

Inputs are dynslam.types.Trajectory objects or paths of TUM trajectory files; nothing is
modified in place (the aligned estimate is a new Trajectory in the result).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from dynslam.errors import EvaluationError
from dynslam.evaluation.association import Association, associate_trajectories
from dynslam.evaluation.options import ALIGN_CHOICES, DEFAULT_MAX_DIFF, DELTA_UNITS
from dynslam.geometry import umeyama
from dynslam.types import Trajectory
#: Fewest poses a trajectory, and fewest matched pairs, that can be evaluated: Umeyama's
#: alignment in 3-D needs at least three points that are not on one line.
MIN_POSES = 3
#: For --delta-unit seconds: a pair is kept when its time span is within this fraction of the
#: delta (evo's default relative delta tolerance for its metric/angle deltas, rel_delta_tol).
SECONDS_DELTA_TOLERANCE = 0.1


# ---- results -------------------------------------------------------------------------------

@dataclass(frozen=True)
class ErrorStatistics:
    """Summary of a vector of errors, as evo reports it."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, errors: np.ndarray) -> "ErrorStatistics":
        e = np.asarray(errors, dtype=np.float64)
        return cls(float(np.sqrt(np.mean(e * e))), float(np.mean(e)), float(np.median(e)), float(np.std(e)),
                   float(np.min(e)), float(np.max(e)))


@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error of one estimate against ground truth.

    rmse, mean, median, std, min, max: statistics of ``errors`` in metres.
    pairs: number of matched poses.
    errors: (M,) float64 translational error of each matched pose, metres.
    timestamps: (M,) float64 the estimate's timestamps of the matched poses, seconds.
    reference: the matched ground-truth poses (M poses, T_world_cam, ground-truth timestamps).
    aligned: the matched estimated poses after alignment (M poses, in the ground-truth world).
    T_gt_est: 4x4 rigid part of the alignment; a matched estimated pose P became
        T_gt_est @ S(scale) @ P, where S(scale) scales the translation.
    scale: Sim(3) scale (1.0 for se3 and none).
    align: "se3", "sim3" or "none".
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    pairs: int
    errors: np.ndarray
    timestamps: np.ndarray
    reference: Trajectory
    aligned: Trajectory
    T_gt_est: np.ndarray
    scale: float
    align: str

    def to_dict(self) -> dict:
        """The JSON summary printed by `dynslam eval ate --json` (keys fixed; other tools parse them)."""
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
                "min": self.min, "max": self.max, "pairs": self.pairs}


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error at a fixed delta, consecutive pairs.

    trans_*: statistics of ``trans_errors`` (metres); rot_*_deg: of ``rot_errors_deg`` (degrees).
    pairs: number of pose pairs (i, j) compared.
    trans_errors, rot_errors_deg: (K,) float64 per pair.
    timestamps: (K,) float64 the estimate's timestamp of the second pose j of each pair, seconds.
    index_pairs: (K, 2) int indices (i, j) into the matched poses (see ``matched``).
    matched: number of matched poses the pairs were drawn from.
    delta, delta_unit, align: the settings used.
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_std: float
    trans_min: float
    trans_max: float
    rot_rmse_deg: float
    rot_mean_deg: float
    rot_median_deg: float
    rot_std_deg: float
    rot_min_deg: float
    rot_max_deg: float
    pairs: int
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray
    timestamps: np.ndarray
    index_pairs: np.ndarray
    matched: int
    delta: float
    delta_unit: str
    align: str

    def to_dict(self) -> dict:
        """The JSON summary printed by `dynslam eval rpe --json` (keys fixed; other tools parse them)."""
        return {"trans_rmse": self.trans_rmse, "trans_mean": self.trans_mean, "trans_median": self.trans_median,
                "trans_max": self.trans_max, "rot_rmse_deg": self.rot_rmse_deg, "rot_mean_deg": self.rot_mean_deg,
                "rot_median_deg": self.rot_median_deg, "rot_max_deg": self.rot_max_deg, "pairs": self.pairs}


# ---- inputs --------------------------------------------------------------------------------

def as_trajectory(obj, role: str) -> tuple[Trajectory, str]:
    """A Trajectory and the label errors use for it (the file path when read from a file)."""
    if isinstance(obj, Trajectory):
        return obj, obj.name or role
    if isinstance(obj, (str, os.PathLike)):
        from dynslam.io.tum import read_trajectory

        path = os.fspath(obj)
        return read_trajectory(path), path
    raise TypeError(f"{role}: expected a Trajectory or a TUM trajectory file path, got {type(obj).__name__}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise EvaluationError(f"{name} must be one of {', '.join(choices)}, got {value!r}")


def _check_trajectory(traj: Trajectory, label: str) -> None:
    if len(traj) < MIN_POSES:
        raise EvaluationError(f"{label}: {len(traj)} poses, at least {MIN_POSES} are needed to evaluate")
    # Files cannot hold these (read_trajectory rejects them), trajectories built in memory can.
    bad = ~(np.isfinite(traj.timestamps) & np.isfinite(traj.poses).all(axis=(1, 2)))
    if bad.any():
        k = int(np.argmax(bad))
        raise EvaluationError(f"{label}: pose {k} (of {len(traj)}) has a NaN or infinite value")


def _associate(gt, est, max_diff: float, offset: float,
               labels: tuple[str, str] | None) -> tuple[Association, str, str]:
    gt, gt_label = as_trajectory(gt, "ground truth")
    est, est_label = as_trajectory(est, "estimate")
    if labels is not None:
        gt_label, est_label = labels
    _check_trajectory(gt, gt_label)
    _check_trajectory(est, est_label)
    assoc = associate_trajectories(gt, est, max_diff, offset, labels=(gt_label, est_label))
    if len(assoc) < MIN_POSES:
        raise EvaluationError(
            f"{est_label}: only {len(assoc)} poses match {gt_label} within max_diff {max_diff} s, "
            f"at least {MIN_POSES} are needed to evaluate")
    return assoc, gt_label, est_label


# ---- alignment -----------------------------------------------------------------------------

def alignment(gt_positions: np.ndarray, est_positions: np.ndarray, align: str = "se3",
              label: str = "estimate") -> tuple[np.ndarray, float]:
    """Transform (T_gt_est 4x4 rigid, scale) that best maps matched estimated positions onto ground truth.

    ``align``: "se3" (Umeyama without scale), "sim3" (with scale) or "none" (identity, 1).
    Raises EvaluationError when the positions do not determine a rotation (all on one point or
    line: fewer than two non-zero singular values of the cross-covariance, evo's test).
    """
    _check_choice("align", align, ALIGN_CHOICES)
    if align == "none":
        return np.eye(4), 1.0
    src = np.asarray(est_positions, dtype=np.float64)
    dst = np.asarray(gt_positions, dtype=np.float64)
    # Umeyama 1991 eq. 38; its rank decides whether R is unique (text after eq. 39).
    cov = (dst - dst.mean(axis=0)).T @ (src - src.mean(axis=0)) / src.shape[0]
    singular = np.linalg.svd(cov, compute_uv=False)
    if np.count_nonzero(singular > np.finfo(np.float64).eps) < 2:
        raise EvaluationError(
            f"{label}: cannot align ({align}): the matched positions are all on one point or one line, "
            "so the rotation is undetermined (use --align none)")
    R, t, s = umeyama(src, dst, with_scale=(align == "sim3"))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T, float(s)


# ---- ATE -----------------------------------------------------------------------------------

def ate(gt, est, align: str = "se3", max_diff: float = DEFAULT_MAX_DIFF, offset: float = 0.0, *,
        labels: tuple[str, str] | None = None) -> AteResult:
    """Absolute trajectory error (translation, metres) of ``est`` against ``gt``.

    gt, est: Trajectory or TUM file path. align: "se3" | "sim3" | "none". max_diff (s): timestamp
    tolerance of the association (0.02 s as the TUM tools; evo's default is 0.01). offset (s):
    added to the estimate's timestamps. labels: (gt, est) names for error messages (default:
    the file paths, or the trajectories' names). Raises EvaluationError for fewer than 3 poses,
    no (or fewer than 3) matching timestamps, or a degenerate alignment; InputError for bad files.
    """
    _check_choice("align", align, ALIGN_CHOICES)
    assoc, _, est_label = _associate(gt, est, max_diff, offset, labels)
    ref, matched = assoc.gt, assoc.est
    T, s = alignment(ref.positions, matched.positions, align, est_label)
    aligned = matched.transformed(T, s) if align != "none" else matched
    errors = np.linalg.norm(aligned.positions - ref.positions, axis=1)
    st = ErrorStatistics.of(errors)
    return AteResult(st.rmse, st.mean, st.median, st.std, st.min, st.max, len(assoc), errors,
                     matched.timestamps.copy(), ref, aligned, T, s, align)


# ---- RPE -----------------------------------------------------------------------------------

def delta_pairs(timestamps: np.ndarray, delta: float, delta_unit: str = "frames",
                tolerance: float = SECONDS_DELTA_TOLERANCE) -> np.ndarray:
    """(K, 2) index pairs (i, j) of consecutive poses ``delta`` apart.

    frames: i = 0, d, 2d, ... and j = i + d (evo's consecutive pairs, filter_pairs_by_index).
    seconds: a chain from pose 0; j is the later pose whose time after t_i is nearest to delta
    (the earlier on a tie); the pair is kept when |t_j - t_i - delta| <= tolerance * delta, and
    the chain continues from j either way (so a gap in the poses is skipped, not bridged).
    """
    _check_choice("delta_unit", delta_unit, DELTA_UNITS)
    t = np.asarray(timestamps, dtype=np.float64)
    n = t.shape[0]
    if delta_unit == "frames":
        if delta != int(delta) or delta < 1:
            raise EvaluationError(f"delta must be a whole number of frames >= 1, got {delta}")
        ids = np.arange(0, n, int(delta))
        return np.stack([ids[:-1], ids[1:]], axis=1).astype(np.int64)
    if not delta > 0:
        raise EvaluationError(f"delta must be > 0 seconds, got {delta}")
    pairs = []
    i = 0
    while i < n - 1:
        k = int(np.searchsorted(t, t[i] + delta, side="left"))
        # Candidates k-1 and k, both after i.
        cands = [c for c in (k - 1, k) if i < c < n]
        j = min(cands, key=lambda c: (abs(t[c] - t[i] - delta), c))
        if abs(t[j] - t[i] - delta) <= tolerance * delta:
            pairs.append((i, j))
        i = j
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _relative(poses: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Batched T_i^-1 T_j for rigid 4x4 poses (rotation parts orthonormal)."""
    Ri, ti = poses[i, :3, :3], poses[i, :3, 3]
    Rj, tj = poses[j, :3, :3], poses[j, :3, 3]
    RiT = np.transpose(Ri, (0, 2, 1))
    out = np.zeros((i.shape[0], 4, 4))
    out[:, :3, :3] = RiT @ Rj
    out[:, :3, 3] = np.einsum("nab,nb->na", RiT, tj - ti)
    out[:, 3, 3] = 1.0
    return out


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """(K,) rotation angles (radians) of (K, 3, 3) rotation matrices.

    atan2(|axis part|, cos part) instead of arccos((trace - 1) / 2): arccos loses about half the
    digits for the small angles RPE measures.
    """
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    sin_theta = 0.5 * np.linalg.norm(v, axis=1)
    cos_theta = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    return np.arctan2(sin_theta, cos_theta)


def rpe(gt, est, delta: float = 1, delta_unit: str = "frames", align: str = "none",
        max_diff: float = DEFAULT_MAX_DIFF, offset: float = 0.0, *,
        labels: tuple[str, str] | None = None) -> RpeResult:
    """Relative pose error of ``est`` against ``gt`` over consecutive pairs ``delta`` apart.

    The pairs are taken over the matched poses (after association, as evo does). ``align``
    "se3" does not change RPE (a rigid motion of the whole estimate cancels in P_i^-1 P_j);
    "sim3" rescales the estimate, which does. Raises EvaluationError for fewer than 3 poses, no
    matching timestamps, or a delta that leaves no pair. Other arguments as ate().
    """
    _check_choice("align", align, ALIGN_CHOICES)
    _check_choice("delta_unit", delta_unit, DELTA_UNITS)
    assoc, _, est_label = _associate(gt, est, max_diff, offset, labels)
    ref, matched = assoc.gt, assoc.est
    T, s = alignment(ref.positions, matched.positions, align, est_label)
    aligned = matched.transformed(T, s) if align != "none" else matched
    pairs = delta_pairs(matched.timestamps, delta, delta_unit)
    if pairs.shape[0] == 0:
        t = matched.timestamps
        span = (t[-1] - t[0]) if delta_unit == "seconds" else len(t) - 1
        step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        hint = ("use a smaller delta" if delta > span else
                f"use a larger delta: the matched poses are {step:.3g} s apart (median)")
        raise EvaluationError(
            f"{est_label}: delta {delta} {delta_unit} leaves no pose pair among its {len(assoc)} matched poses "
            f"({hint})")
    i, j = pairs[:, 0], pairs[:, 1]
    Q_rel = _relative(ref.poses, i, j)
    P_rel = _relative(aligned.poses, i, j)
    E = _relative(np.concatenate([Q_rel, P_rel]), np.arange(len(i)), np.arange(len(i), 2 * len(i)))
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angles(E[:, :3, :3]))
    st, sr = ErrorStatistics.of(trans), ErrorStatistics.of(rot)
    return RpeResult(st.rmse, st.mean, st.median, st.std, st.min, st.max,
                     sr.rmse, sr.mean, sr.median, sr.std, sr.min, sr.max,
                     int(pairs.shape[0]), trans, rot, matched.timestamps[j].copy(), pairs, len(assoc),
                     float(delta), delta_unit, align)
