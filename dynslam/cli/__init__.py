"""The `dynslam` command: a thin argparse layer over the library.

Each subcommand lives in its own module with ``register(subparsers)``; the module's run
function receives the parsed arguments. Known errors (DynSlamError) are one line on stderr and
exit status 1; usage errors exit 2 (argparse). Heavy libraries are imported by the commands
that need them, so `dynslam --help` starts fast.
"""

from __future__ import annotations

import argparse
import errno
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


class _Terminate:
    """SIGTERM (kill, timeout, a job scheduler, docker stop) is taken as Ctrl-C: a run stops after
    the frame in progress, checkpointed and marked interrupted, so --resume continues it (the
    default action would end the process at once, with the run folder still marked running).

    The handler passes the signal on to the SIGINT handler in place (a run's handler defers it to
    the next frame boundary; Python's default raises KeyboardInterrupt). Where SIGINT is ignored
    (a background job) there is no handler to defer it, and an exception in the middle of a frame
    could checkpoint a half-updated state: the default action is taken then (the process ends,
    the last checkpoint stays valid). Installed only in the main thread and only over the
    default SIGTERM action.
    """

    def __init__(self):
        self.received = False
        self._previous = None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
            self._previous = signal.signal(signal.SIGTERM, self._handler)
        return self

    def _handler(self, signum, frame):
        import signal

        handler = signal.getsignal(signal.SIGINT)
        if not callable(handler):
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        self.received = True
        handler(signal.SIGINT, frame)

    def __exit__(self, *exc):
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None
        return False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    with _Terminate() as terminate:
        try:
            code = int(args.func(args) or 0)
            if argv is None:  # the process's own command line (the `dynslam` script, python -m dynslam)
                _exit_at_once(code)
            return code
        except DynSlamError as exc:
            print(f"dynslam: error: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            print("dynslam: terminated" if terminate.received else "dynslam: interrupted", file=sys.stderr)
            return 143 if terminate.received else 130
        except BrokenPipeError:
            # Output piped into a closed reader (e.g. `| head`): not an error of ours.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return 0
        except OSError as exc:
            if exc.filename is None and exc.errno in _STDOUT_ERRNOS:  # printing failed, not a file of ours
                print(f"dynslam: error: cannot write the output ({exc.strerror})", file=sys.stderr)
                return 1
            raise


def _exit_at_once(code: int) -> None:
    """End the process now that the command is done, without the interpreter's teardown.

    Tearing down the modules a run imported (Open3D, numba, gtsam, onnxruntime, matplotlib) took
    0.3-0.8 s of CPU after every `dynslam run`, for nothing: the outputs are written and closed
    (atomically renamed) by then. stdout and stderr are flushed and the atexit handlers run
    (logging, the spill stores' temporary folders), as at a normal exit. Only when the command
    left no other thread running (a normal exit would wait for it); otherwise, or when
    flushing fails, the usual exit follows."""
    import atexit
    import threading

    if threading.active_count() > 1:
        return
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return  # let the usual exit report or ignore it as it does
    atexit._run_exitfuncs()
    os._exit(code)


# Errors of print() itself (stdout on a full disk, a vanished terminal), as opposed to a file's.
_STDOUT_ERRNOS = {errno.ENOSPC, errno.EIO, errno.EDQUOT, errno.EFBIG}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
