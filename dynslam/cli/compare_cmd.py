"""`dynslam compare GT EST [EST ...] --out DIR`: ATE/RPE table and plots of several estimates."""

from __future__ import annotations

import sys

from dynslam.cli.eval_cmd import add_common_options, add_delta_options, check_delta


def register(sub) -> None:
    from dynslam.evaluation.options import PLANES

    p = sub.add_parser(
        "compare", help="compare estimated trajectories against ground truth: table and plots",
        description="Evaluate each estimate against the ground truth (ATE and RPE, as `dynslam eval`) and write "
                    "table.md and table.csv (one row per estimate) and three PNG plots into --out: paths.png "
                    "(top-down paths of the aligned estimates over the ground truth), xyz.png (x, y, z over "
                    "time), ate_error.png (ATE of each matched pose over time). Legend names come from the "
                    "file names. An estimate that cannot be evaluated (unreadable, too few poses, no matching "
                    "timestamps) is listed in the tables with the reason and is one error line on stderr; the "
                    "others are still compared, and the exit status is 1.",
        epilog="example: dynslam compare groundtruth.txt orb.txt dynslam.txt --out cmp/")
    p.add_argument("gt", metavar="GT", help="ground truth TUM trajectory file")
    p.add_argument("estimates", metavar="EST", nargs="+", help="estimated TUM trajectory files (one or more)")
    p.add_argument("--out", metavar="DIR", required=True, help="folder for table.md, table.csv and the PNGs "
                                                               "(created if missing; these files are replaced)")
    add_common_options(p, "se3")
    add_delta_options(p)
    p.add_argument("--plane", choices=tuple(PLANES), default="xy",
                   help="plane of the top-down plot (default: xy; TUM and Bonn ground truth has z up)")
    p.set_defaults(func=run, _parser=p)


def run(args) -> int:
    from dynslam.evaluation.comparison import compare, format_markdown, write_comparison

    check_delta(args._parser, args)
    failures = []
    gt, rows = compare(args.gt, args.estimates, align=args.align, max_diff=args.max_diff, offset=args.offset,
                       delta=args.delta, delta_unit=args.delta_unit, failures=failures)
    if not rows:  # nothing to compare: nothing is written
        for failure in failures[1:]:
            print(f"dynslam: error: {failure.error}", file=sys.stderr)
        raise failures[0].error
    paths = write_comparison(args.out, gt, rows, max_diff=args.max_diff, gt_name=args.gt, plane=args.plane,
                             failures=failures)
    print(format_markdown(rows, args.gt, args.max_diff, failures), end="")
    print()
    print("wrote " + ", ".join(paths.values()))
    # The good estimates are compared; each bad one is one error line, and the exit status says
    # that the table is not complete.
    for failure in failures:
        print(f"dynslam: error: {failure.error}", file=sys.stderr)
    return 1 if failures else 0
