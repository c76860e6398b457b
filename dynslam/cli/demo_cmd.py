"""`dynslam demo`: make a built-in dynamic sequence and run the whole pipeline on it (no downloads)."""

from __future__ import annotations

import os
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="generate a synthetic dynamic room and run the whole pipeline on it",
        description="Render a textured synthetic room with a camera path that loops and objects moving "
                    "through it (exact ground truth, no downloads), run dynslam on it with the model-free "
                    "motion masking, and print where the outputs are and the ATE.")
    p.add_argument("--out", default="dynslam_demo", metavar="DIR",
                   help="folder for the sequence (DIR/sequence) and the run (DIR/run); default ./dynslam_demo")
    p.add_argument("--frames", type=int, default=300, metavar="N", help="frames to generate (default 300)")
    p.add_argument("--movers", type=int, default=2, metavar="K", help="moving objects (default 2)")
    p.add_argument("--seed", type=int, default=1, metavar="S", help="random seed of the scene (default 1)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key of the run (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from dynslam.cli.common import print_summary, setup_logging
    from dynslam.config import load_config
    from dynslam.errors import ConfigError, OutputError
    from dynslam.pipeline import run_sequence
    from dynslam.synth import generate_room

    if args.frames < 30:
        raise ConfigError(f"--frames {args.frames}: the demo needs at least 30 frames")
    setup_logging()
    seq_dir = os.path.join(args.out, "sequence")
    run_dir = os.path.join(args.out, "run")
    if os.path.isdir(seq_dir) and os.listdir(seq_dir) and not args.overwrite:
        raise OutputError(f"{os.path.abspath(seq_dir)}: an earlier demo is there (pass --overwrite or another --out)")
    cfg = load_config(None, ["masking.mode=motion", *args.overrides])
    if os.path.isdir(run_dir) and os.listdir(run_dir) and not args.overwrite:
        raise OutputError(f"{os.path.abspath(run_dir)}: an earlier demo run is there (pass --overwrite or another --out)")
    print(f"generating {args.frames} frames of a synthetic room with {args.movers} moving objects ...", flush=True)
    generate_room(seq_dir, frames=args.frames, loop=True, movers=args.movers, seed=args.seed, overwrite=True)
    print(f"sequence: {os.path.abspath(seq_dir)}", flush=True)
    summary = run_sequence(seq_dir, run_dir, cfg, progress=sys.stderr.isatty(), overwrite=args.overwrite)
    print_summary(run_dir, summary)
    return 0
