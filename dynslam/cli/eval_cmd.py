"""`dynslam eval ate|rpe GT EST`: absolute trajectory error and relative pose error, as evo computes them.

Other tools parse the --json output: one JSON object per call, keys fixed (see AteResult.to_dict
and RpeResult.to_dict in dynslam.evaluation.metrics).
"""

from __future__ import annotations

import argparse
import json

_TRAJ_HELP = "TUM trajectory file: 'timestamp tx ty tz qx qy qz qw' per line, '#' comments"


def non_negative_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds (a number >= 0), got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0, got {text!r}")
    return value


def finite_seconds(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds (a number), got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds, got {text!r}")
    return value


def positive_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def add_common_options(p: argparse.ArgumentParser, default_align: str) -> None:
    """GT/EST positionals and the association/alignment options shared with `dynslam compare`."""
    from dynslam.evaluation.options import ALIGN_CHOICES, DEFAULT_MAX_DIFF

    p.add_argument("--align", choices=ALIGN_CHOICES, default=default_align,
                   help="align the estimate to the ground truth first (Umeyama least squares): se3 = rotation "
                        "+ translation, sim3 = also scale (monocular estimates), none = compare as given "
                        f"(default: {default_align})")
    p.add_argument("--max-diff", type=non_negative_seconds, default=DEFAULT_MAX_DIFF, metavar="S",
                   help="largest timestamp difference (s) for an estimate pose to match a ground-truth pose; "
                        f"nearest timestamp, as evo (default: {DEFAULT_MAX_DIFF}, the TUM tools' value; "
                        "evo's default is 0.01)")
    p.add_argument("--offset", type=finite_seconds, default=0.0, metavar="S",
                   help="seconds added to the estimate's timestamps before matching (default: 0)")


def add_delta_options(p: argparse.ArgumentParser) -> None:
    from dynslam.evaluation.options import DELTA_UNITS

    p.add_argument("--delta", type=positive_number, default=1, metavar="N",
                   help="distance between the two poses of each RPE pair, in --delta-unit (default: 1)")
    p.add_argument("--delta-unit", choices=DELTA_UNITS, default="frames",
                   help="frames: pairs (0, N), (N, 2N), ... of matched poses, as evo_rpe --delta_unit f; "
                        "seconds: consecutive pairs about N s apart (within 10%%) (default: frames)")


def check_delta(p: argparse.ArgumentParser, args) -> None:
    if args.delta_unit == "frames" and args.delta != int(args.delta):
        p.error(f"argument --delta: a whole number of frames is needed with --delta-unit frames, got {args.delta:g}")


def register(sub) -> None:
    p = sub.add_parser("eval", help="ATE or RPE of an estimated trajectory against ground truth",
                       description="Evaluate an estimated camera trajectory against ground truth. The numbers "
                                   "reproduce evo 1.38.1 (evo_ape / evo_rpe) for the same settings.")
    kinds = p.add_subparsers(dest="metric", metavar="METRIC")
    kinds.required = True

    a = kinds.add_parser("ate", help="absolute trajectory error (translation, m)",
                         description="Absolute trajectory error: match poses by timestamp, align the estimate "
                                     "(SE(3) by default), then statistics of the position errors in metres. "
                                     "Same as `evo_ape tum GT EST -a --t_max_diff 0.02`.",
                         epilog="example: dynslam eval ate groundtruth.txt estimate.txt --json")
    a.add_argument("gt", metavar="GT", help="ground truth, " + _TRAJ_HELP)
    a.add_argument("est", metavar="EST", help="estimate, " + _TRAJ_HELP)
    add_common_options(a, "se3")
    a.add_argument("--json", action="store_true",
                   help="print one JSON object with rmse, mean, median, std, min, max (m) and pairs")
    a.set_defaults(func=run_ate, _parser=a)

    r = kinds.add_parser("rpe", help="relative pose error (translation m, rotation deg)",
                         description="Relative pose error over consecutive pose pairs DELTA apart: the error of "
                                     "the estimated motion between the two poses, translation (m) and rotation "
                                     "(deg). Same as `evo_rpe tum GT EST --delta N --delta_unit f` (translation) "
                                     "and with `-r angle_deg` (rotation). SE(3) alignment does not change RPE; "
                                     "sim3 rescales the estimate.",
                         epilog="example: dynslam eval rpe groundtruth.txt estimate.txt --delta 30 --json")
    r.add_argument("gt", metavar="GT", help="ground truth, " + _TRAJ_HELP)
    r.add_argument("est", metavar="EST", help="estimate, " + _TRAJ_HELP)
    add_delta_options(r)
    add_common_options(r, "none")
    r.add_argument("--json", action="store_true",
                   help="print one JSON object with trans_rmse, trans_mean, trans_median, trans_max (m), "
                        "rot_rmse_deg, rot_mean_deg, rot_median_deg, rot_max_deg and pairs")
    r.set_defaults(func=run_rpe, _parser=r)


def run_ate(args) -> int:
    from dynslam.evaluation.metrics import ate

    res = ate(args.gt, args.est, align=args.align, max_diff=args.max_diff, offset=args.offset)
    if args.json:
        print(json.dumps(res.to_dict()))
        return 0
    print(f"ATE of {args.est}")
    print(f"against {args.gt}")
    scale = f", scale {res.scale:.6f}" if args.align == "sim3" else ""
    print(f"(align {args.align}{scale}, max_diff {args.max_diff:g} s, offset {args.offset:g} s)")
    print(f"  {'pairs':<8}{res.pairs:>12d}{_unmatched_note(args, res.pairs)}")
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        print(f"  {key:<8}{getattr(res, key):>12.6f} m")
    return 0


def _unmatched_note(args, matched: int) -> str:
    """' (M of the estimate's N poses ...)' when some of the estimate's poses have no ground-truth pose
    within --max-diff (ground truth covering only part of the run): the numbers describe the
    matched part only, which the pair count alone does not say."""
    from dynslam.io.tum import read_trajectory

    total = len(read_trajectory(args.est, "estimate"))
    if matched >= total:
        return ""
    return (f"  ({matched} of the estimate's {total} poses have a ground-truth pose within {args.max_diff:g} s; "
            f"the other {total - matched} are not evaluated)")


def run_rpe(args) -> int:
    from dynslam.evaluation.metrics import rpe

    check_delta(args._parser, args)
    res = rpe(args.gt, args.est, delta=args.delta, delta_unit=args.delta_unit, align=args.align,
              max_diff=args.max_diff, offset=args.offset)
    if args.json:
        print(json.dumps(res.to_dict()))
        return 0
    delta = f"{int(args.delta)} frames" if args.delta_unit == "frames" else f"{args.delta:g} s"
    print(f"RPE of {args.est}")
    print(f"against {args.gt}")
    print(f"(delta {delta}, consecutive pairs, align {args.align}, max_diff {args.max_diff:g} s, "
          f"offset {args.offset:g} s)")
    print(f"  {'pairs':<8}{res.pairs:>12d}{_unmatched_note(args, res.matched)}")
    print(f"  {'':<8}{'trans (m)':>12}{'rot (deg)':>12}")
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        print(f"  {key:<8}{getattr(res, 'trans_' + key):>12.6f}{getattr(res, f'rot_{key}_deg'):>12.6f}")
    return 0
