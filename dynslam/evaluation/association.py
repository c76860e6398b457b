"""Association of an estimated trajectory to ground truth by timestamp.

The rule is evo's nearest-timestamp synchronisation (evo 1.38.1, ``core/sync.py``,
``SyncMethod.nearest_time``), re-implemented here so that dynslam gives the same pairs, and
therefore the same ATE/RPE, as the tool the field reports with:

1. Start from the trajectory with FEWER poses (the estimate, when the lengths are equal), so
   that none of its poses is lost. ``offset`` is added to the estimate's timestamps; when the
   estimate is the shorter one, evo subtracts it from the ground truth's timestamps instead,
   and so do we (the floating-point results then agree bit for bit).
2. For each timestamp of the shorter trajectory, take the nearest timestamp of the longer one;
   the later neighbour wins a tie only if it is strictly nearer. Keep the pair if the
   difference is <= ``max_diff``.
3. This is NOT one-to-one: two poses of the shorter trajectory may share a partner. (TUM's
   associate.py, used for rgb/depth in dynslam.io.tum.associate, is one-to-one and greedy;
   the two give different pair counts on sparse estimates, and evo's is the one to match.)

When the longer trajectory's timestamps are not sorted, evo falls back to a linear search
(nearest by argmin, first index on ties); that is reproduced too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynslam.errors import EvaluationError
from dynslam.evaluation.options import DEFAULT_MAX_DIFF
from dynslam.types import Trajectory


def matching_time_indices(stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = DEFAULT_MAX_DIFF,
                          offset_2: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i1, i2) pairing each stamp of ``stamps_1`` with its nearest in ``stamps_2 + offset_2``.

    Stamps of ``stamps_1`` with no partner within ``max_diff`` seconds are left out. Returns two
    int arrays of equal length; ``i1`` is increasing, ``i2`` may repeat.
    """
    s1 = np.asarray(stamps_1, dtype=np.float64).reshape(-1)
    s2 = np.asarray(stamps_2, dtype=np.float64).reshape(-1) + offset_2
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if not np.all(np.diff(s2) >= 0):
        # Unsorted: nearest by linear search, as evo does (argmin takes the first on ties). In
        # blocks of rows so that two 20k-pose trajectories need ~10 MB, not 3 GB.
        block = max(1, 2**20 // s2.size)
        best = np.empty(s1.size, dtype=np.int64)
        keep = np.empty(s1.size, dtype=bool)
        for lo in range(0, s1.size, block):
            diffs = np.abs(s2[None, :] - s1[lo:lo + block, None])
            b = np.argmin(diffs, axis=1)
            best[lo:lo + block] = b
            keep[lo:lo + block] = diffs[np.arange(b.size), b] <= max_diff
        return np.nonzero(keep)[0].astype(np.int64), best[keep]
    in_range = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    upper = np.minimum(np.searchsorted(s2, s1, side="right"), s2.size - 1)
    diff_ub = s2[upper] - s1
    has_lower = upper > 0
    diff_lb = np.where(has_lower, s1 - s2[np.maximum(upper - 1, 0)], np.inf)
    take_upper = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lower = ~take_upper & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    keep = in_range & (take_upper | take_lower)
    best = np.where(take_upper, upper, upper - 1)
    return np.nonzero(keep)[0].astype(np.int64), best[keep].astype(np.int64)


@dataclass(frozen=True)
class Association:
    """Matched poses of ground truth and estimate, in the order of the shorter trajectory.

    gt_indices / est_indices: (M,) int indices into the input trajectories.
    gt / est: the matched poses as trajectories of M poses each (the estimate keeps its own
        timestamps, the ground truth its own).
    """

    gt_indices: np.ndarray
    est_indices: np.ndarray
    gt: Trajectory
    est: Trajectory

    def __len__(self) -> int:
        return int(self.gt_indices.shape[0])


def associate_trajectories(gt: Trajectory, est: Trajectory, max_diff: float = DEFAULT_MAX_DIFF,
                           offset: float = 0.0, *, labels: tuple[str, str] | None = None) -> Association:
    """Pair estimate poses with ground-truth poses by nearest timestamp (evo's rule, see module doc).

    ``offset`` (s) is added to the estimate's timestamps before matching. Raises EvaluationError
    when no timestamps match, naming both trajectories (``labels``, e.g. their file paths, else
    their names) and the tolerance.
    """
    gt_label, est_label = labels or (_label(gt, "ground truth"), _label(est, "estimate"))
    if not max_diff >= 0:  # also rejects NaN
        raise EvaluationError(f"max_diff must be >= 0 seconds, got {max_diff}")
    second_longer = len(est) > len(gt)
    if second_longer:
        i_gt, i_est = matching_time_indices(gt.timestamps, est.timestamps, max_diff, offset)
    else:
        i_est, i_gt = matching_time_indices(est.timestamps, gt.timestamps, max_diff, -offset)
    if i_gt.size == 0:
        hint = time_unit_hint(gt.timestamps, est.timestamps + offset, gt_label, est_label) if len(gt) and len(est) else ""
        raise EvaluationError(
            f"no matching timestamps between {gt_label} ({_span(gt)}) and {est_label} ({_span(est)}) "
            f"within max_diff {max_diff} s (offset {offset} s){hint}")
    return Association(i_gt, i_est, gt.subset(i_gt), est.subset(i_est))


# Finer units than seconds that timestamps come in (factor, name, the divisor as the user writes it);
# dynslam.io.tum names them for list files too.
TIME_UNITS = ((1e9, "nanoseconds", "1e9"), (1e6, "microseconds", "1e6"), (1e3, "milliseconds", "1e3"))


def time_unit_hint(stamps_a, stamps_b, label_a: str, label_b: str) -> str:
    """'; LABEL's timestamps look like nanoseconds (...)' when one side's timestamps, read as ns, us
    or ms, would span the same time as the other's (e.g. ROS stamps in ns); else ''."""
    a = (float(np.min(stamps_a)), float(np.max(stamps_a)))
    b = (float(np.min(stamps_b)), float(np.max(stamps_b)))
    for factor, unit, text in TIME_UNITS:
        for (big, label), small in ((((b, label_b)), a), ((a, label_a), b)):
            lo, hi = big[0] / factor, big[1] / factor
            if max(lo, small[0]) <= min(hi, small[1]) + 1.0:
                return f"; {label}'s timestamps look like {unit} (expected seconds: divide them by {text})"
    return ""


def _label(traj: Trajectory, fallback: str) -> str:
    return traj.name or fallback


def _span(traj: Trajectory) -> str:
    if len(traj) == 0:
        return "no poses"
    return f"{len(traj)} poses, {traj.timestamps[0]:.6f}..{traj.timestamps[-1]:.6f} s"
