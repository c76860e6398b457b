"""The `dynslam` command: a thin argparse layer over the library.

Each subcommand lives in its own module with ``register(subparsers)``; the module's run
function receives the parsed arguments. Known errors (DynSlamError) are one line on stderr and
exit status 1; usage errors exit 2 (argparse). Heavy libraries are imported by the commands
that need them, so `dynslam --help` starts fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from dynslam import __version__
from dynslam.errors import DynSlamError

# Subcommands are the modules dynslam/cli/NAME_cmd.py; --help lists them in this order.
ORDER = ["run", "demo", "eval", "compare", "synth", "config"]


def _command_modules() -> list[str]:
    import pkgutil

    names = [m.name[:-4] for m in pkgutil.iter_modules(__path__) if m.name.endswith("_cmd")]
    return sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dynslam",
        description="RGB-D SLAM for scenes where people and objects move: tracks the camera while "
                    "ignoring what moves, closes loops, and builds a static 3D map without the movers.",
        epilog="Run 'dynslam COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"dynslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        importlib.import_module(f"dynslam.cli.{name}_cmd").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except DynSlamError as exc:
        print(f"dynslam: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("dynslam: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # Output piped into a closed reader (e.g. `| head`): not an error of ours.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
