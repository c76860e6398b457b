"""`dynslam run`: the whole pipeline on one sequence, into one run folder."""

from __future__ import annotations

import argparse
import os
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "run", help="track, close loops and map one RGB-D sequence",
        description="Run dynslam on a TUM-layout RGB-D sequence (TUM, Bonn RGB-D Dynamic, or one made by "
                    "'dynslam synth'). Writes into DIR: trajectory.txt (TUM format, T_world_cam per frame; evo "
                    "reads it), trajectory_raw.txt (before the end-of-run smoothing), keyframes.txt (TUM "
                    "format), frames.csv, config.yaml (the resolved config), timings.json, run.json (the run's "
                    "status), loops.json, pose_graph.g2o, map_mesh.ply, map_points.ply, map.png, report.md with "
                    "trajectory.png and errors.png, and metrics.json (ATE/RPE) when the sequence has ground "
                    "truth.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  dynslam run rgbd_dataset_freiburg1_rpy --out runs/rpy\n"
               "  dynslam run SEQ --out runs/x --set masking.mode=none --set loops.enabled=false\n"
               "  dynslam run SEQ --out runs/x --config configs/semantic.yaml --save-masks\n"
               "  dynslam run SEQ --out runs/x --resume      # continue an interrupted run\n"
               "List every config key with 'dynslam config'.")
    p.add_argument("sequence", metavar="SEQUENCE", help="sequence folder (rgb.txt, depth.txt, ...)")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder to write")
    p.add_argument("--config", metavar="FILE", help="YAML file of config overrides")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one config key, e.g. --set odometry.method=open3d-p2plane (repeatable)")
    p.add_argument("--max-frames", type=int, metavar="N", help="process only the first N frames")
    p.add_argument("--save-masks", action="store_true", help="write each frame's final dynamic mask to DIR/masks/")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the dynslam outputs already in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from dynslam.cli.common import print_summary, setup_logging
    from dynslam.config import load_config
    from dynslam.errors import ConfigError
    from dynslam.pipeline import run_sequence

    if args.max_frames is not None and args.max_frames < 1:
        raise ConfigError(f"--max-frames {args.max_frames}: expected a positive number of frames")
    if args.resume and args.max_frames is not None:
        _check_resume_frames(args.out, args.max_frames)
    setup_logging(args.quiet)
    cfg = load_config(args.config, args.overrides)
    summary = run_sequence(args.sequence, args.out, cfg, max_frames=args.max_frames, save_masks=args.save_masks,
                           resume=args.resume, overwrite=args.overwrite,
                           progress=not args.quiet and sys.stderr.isatty())
    if not args.quiet:
        print_summary(args.out, summary)
    if summary["frames"] and summary["skipped"] == summary["frames"]:
        # Every frame was skipped (bad files; see the warnings in report.md): the run folder holds
        # an empty trajectory, which must not pass for a result.
        from dynslam.errors import InputError

        first = next((w for w in summary["warnings"] if w.startswith("skipped frame")), "see report.md")
        raise InputError(args.sequence, f"no frame could be used, all {summary['frames']} were skipped "
                                        f"(first: {first})")
    tracked = summary["frames"] - summary["skipped"] - summary["lost"]
    if summary["frames"] > 1 and tracked <= 1:
        # Tracking lost every frame after the first (depth in the wrong units, a blank colour
        # stream past the frames validation samples): the trajectory is no result, whatever
        # run.json says.
        from dynslam.errors import InputError

        skipped = f", {summary['skipped']} skipped" if summary["skipped"] else ""
        raise InputError(args.sequence, f"no frame could be tracked: {summary['lost']} of {summary['frames']} "
                                        f"frames lost{skipped} (expected textured colour and depth within "
                                        "input.min_depth..max_depth, in units of the depth factor; see "
                                        f"{os.path.join(args.out, 'frames.csv')})")
    return 0


def _check_resume_frames(out: str, max_frames: int) -> None:
    """--resume --max-frames N below the frames an interrupted run has done would 'complete' it
    at the frames already done, not at N: refuse that instead."""
    import os

    from dynslam.errors import ConfigError
    from dynslam.io.run_folder import is_run_folder, read_marker

    if not is_run_folder(os.path.abspath(out)):
        return  # prepare_run_folder says why there is nothing to resume
    marker = read_marker(os.path.abspath(out))
    done = marker.get("next_frame") if marker.get("status") == "interrupted" else None
    if isinstance(done, int) and max_frames < done:
        raise ConfigError(f"--max-frames {max_frames}: the run in {out} has already processed {done} frames "
                          f"(expected at least {done}; it was started for {marker.get('frames', '?')})")
