"""`dynslam synth`: make benchmark sequences with known truth (a thin layer over dynslam.synth)."""

from __future__ import annotations


def _progress(desc: str):
    from tqdm import tqdm

    bar = {"bar": None}

    def update(done: int, total: int) -> None:
        if bar["bar"] is None:
            bar["bar"] = tqdm(total=total, desc=desc, unit="frame", leave=False)
        bar["bar"].update(done - bar["bar"].n)
        if done >= total:
            bar["bar"].close()

    return update


def register(sub) -> None:
    p = sub.add_parser("synth", help="generate benchmark sequences with known ground truth",
                       description="Generate TUM-layout RGB-D sequences with exact ground truth for the camera "
                                   "and for what moves (masks/), for testing and benchmarking dynslam.")
    kinds = p.add_subparsers(dest="synth_kind", metavar="KIND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    r = kinds.add_parser("room", help="a ray-cast textured room with a known camera path and moving objects",
                         description="Render a textured indoor room (Open3D ray casting) along a handheld-like "
                                     "camera path, with a Kinect-like sensor model. Writes rgb/, depth/, masks/, "
                                     "the TUM list files, groundtruth.txt, camera.yaml, scene_mesh.ply, movers/.")
    r.add_argument("out", metavar="OUT", help="output folder (new or empty)")
    r.add_argument("--frames", type=int, default=300, help="number of frames at --fps (default 300)")
    r.add_argument("--loop", action="store_true",
                   help="a path that returns to where it was (every lap, ~26 s); default: never revisits")
    r.add_argument("--movers", type=int, default=0, help="number of independently moving boxes/cylinders")
    r.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    r.add_argument("--texture", choices=("rich", "repeated"), default="rich",
                   help="rich: non-repeating; repeated: periodic 1 m texture, to tempt false loop closures")
    r.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    r.add_argument("--scale", type=float, default=1.0, help="image size relative to 640x480 (default 1)")
    r.add_argument("--ideal", action="store_true", help="exact depth and colour: no sensor noise or dropouts")
    r.add_argument("--overwrite", action="store_true", help="allow a non-empty OUT (files are replaced)")
    r.add_argument("--threads", type=int, default=1, help="ray-casting threads (default 1)")
    r.set_defaults(func=run_room)


def run_room(args) -> int:
    from dynslam.synth import SensorModel, generate_room

    out = generate_room(args.out, frames=args.frames, loop=args.loop, movers=args.movers, seed=args.seed,
                        texture=args.texture, fps=args.fps, scale=args.scale,
                        sensor=SensorModel.ideal() if args.ideal else SensorModel(),
                        overwrite=args.overwrite, threads=args.threads, progress=_progress("synth room"))
    print(f"wrote {args.frames} frames to {out}")
    return 0
