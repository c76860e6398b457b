"""`dynslam synth`: make benchmark sequences with known truth (a thin layer over dynslam.synth)."""

from __future__ import annotations


def _progress(desc: str):
    """A progress bar on a terminal; nothing when stderr is not one (a log file got every redraw)."""
    import sys

    from tqdm import tqdm

    if not sys.stderr.isatty():
        return None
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

    q = kinds.add_parser("people", help="real person cut-outs walking through a real TUM sequence",
                         description="Insert walking people (real cut-outs as upright planes on the floor, z up) "
                                     "into a TUM sequence with ground truth, occluded by and occluding the real "
                                     "depth. Writes the edited rgb/ and depth/, masks/, people.json, camera.yaml "
                                     "and the original groundtruth.txt.")
    q.add_argument("src", metavar="SRC", help="TUM sequence folder with groundtruth.txt")
    q.add_argument("out", metavar="OUT", help="output folder (new or empty)")
    q.add_argument("--people", type=int, default=1, help="number of people (default 1)")
    q.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    q.add_argument("--cutout", action="append", default=[], metavar="PNG",
                   help="RGBA person cut-out (repeatable; default: every PNG in the shared data's people/)")
    q.add_argument("--floor-z", type=float, default=0.0, help="floor height in the ground-truth world (m)")
    q.add_argument("--overwrite", action="store_true", help="allow a non-empty OUT (files are replaced)")
    q.set_defaults(func=run_people)

    d = kinds.add_parser("damage", help="a copy of a sequence with a stretch of blank frames (tracking loss)",
                         description="Copy a sequence; frames START..START+LENGTH-1 get black colour and zero "
                                     "depth. Ground truth, masks and side files are copied unchanged.")
    d.add_argument("src", metavar="SRC", help="sequence folder")
    d.add_argument("out", metavar="OUT", help="output folder (new or empty)")
    d.add_argument("--start", type=int, required=True, help="first blank frame (0-based)")
    d.add_argument("--length", type=int, default=30, help="number of blank frames (default 30)")
    d.add_argument("--overwrite", action="store_true", help="allow a non-empty OUT (files are replaced)")
    d.set_defaults(func=run_damage)


def default_cutouts() -> list[str]:
    """Every PNG in the shared data's people/ folder (DYNSLAM_SHARED_DATA, else ../shared/data)."""
    import glob
    import os

    root = os.environ.get("DYNSLAM_SHARED_DATA") or os.path.join(
        os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))),
        "shared", "data")
    return sorted(glob.glob(os.path.join(root, "people", "*.png")))


def run_people(args) -> int:
    from dynslam.errors import DynSlamError
    from dynslam.synth.people import insert_people

    cutouts = args.cutout or default_cutouts()
    if not cutouts:
        raise DynSlamError("synth people: no cut-outs found (give --cutout PNG or set DYNSLAM_SHARED_DATA)")
    out = insert_people(args.src, args.out, people=args.people, seed=args.seed, cutouts=cutouts,
                        floor_z=args.floor_z, overwrite=args.overwrite, progress=_progress("synth people"))
    import json
    import os

    with open(os.path.join(out, "people.json"), encoding="utf-8") as fh:
        info = json.load(fh)
    for p in info["people"]:
        state = "rules met" if p["rules_met"] else "RULES NOT MET"
        print(f"person {p['id']}: visible in {p['visible_frames']}/{info['frames_total']} frames, "
              f"max coverage {100 * p['max_coverage']:.1f}% ({state})")
    print(f"wrote {info['frames_total']} frames to {out}")
    return 0


def run_damage(args) -> int:
    from dynslam.synth.damage import damage_sequence

    out = damage_sequence(args.src, args.out, start=args.start, length=args.length, overwrite=args.overwrite,
                          progress=_progress("synth damage"))
    print(f"wrote {out} (frames {args.start}..{args.start + args.length - 1} blank)")
    return 0


def run_room(args) -> int:
    from dynslam.synth import SensorModel, generate_room

    out = generate_room(args.out, frames=args.frames, loop=args.loop, movers=args.movers, seed=args.seed,
                        texture=args.texture, fps=args.fps, scale=args.scale,
                        sensor=SensorModel.ideal() if args.ideal else SensorModel(),
                        overwrite=args.overwrite, threads=args.threads, progress=_progress("synth room"))
    print(f"wrote {args.frames} frames to {out}")
    return 0
