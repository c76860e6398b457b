"""The run folder: what `dynslam run` writes, and the rules for reusing a folder.

A run folder is marked by ``run.json`` (status running / interrupted / complete). dynslam refuses
to write into an existing folder that holds other files unless told ``--overwrite``, and never
deletes anything it did not write. Every file is written atomically (dynslam.io.files).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time

from dynslam import __version__
from dynslam.errors import OutputError
from dynslam.io.files import check_not_broken_link, write_json

MARKER = "run.json"

# Files and folders a run writes; --overwrite removes only these.
RUN_OUTPUTS = (
    MARKER, "trajectory.txt", "trajectory_raw.txt", "keyframes.txt", "frames.csv", "config.yaml", "timings.json",
    "metrics.json", "loops.json", "map_mesh.ply", "map_points.ply", "map.png", "report.md", "trajectory.png",
    "errors.png", "pose_graph.g2o", "masks", "checkpoint",
)


def is_run_folder(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MARKER))


def read_marker(path: str) -> dict:
    try:
        with open(os.path.join(path, MARKER), encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise OutputError(f"{os.path.join(path, MARKER)}: unreadable run marker ({exc})") from None


def prepare_run_folder(path: str, overwrite: bool = False, resume: bool = False,
                       input_folder: str | None = None) -> None:
    """Make ``path`` ready for a run, or refuse with a one-line reason.

    - missing or empty folder: created;
    - a dynslam run folder: resume continues it (unless it is complete), overwrite clears the
      run's own outputs, otherwise refuse (the earlier run's results are not to be lost by accident);
    - any other non-empty folder: refuse unless overwrite (and then only dynslam's files are
      replaced; other files are left alone);
    - the input sequence's own folder (``input_folder``): always refused, as overwriting would
      replace or delete the sequence's files of the same names (a generated sequence's masks/);
    - a folder another run is writing into (its lock, see lock_run_folder): refused. The caller
      releases the lock with release_run_folder when its run ends.
    """
    path = os.path.abspath(path)
    check_not_broken_link(path)
    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"{path}: exists and is not a folder (expected an output folder)")
    if input_folder is not None and os.path.isdir(path) and os.path.samefile(path, input_folder):
        raise OutputError(f"{path}: is the input sequence folder (expected a separate output folder, "
                          "e.g. a subfolder of it)")
    if resume and not (os.path.isdir(path) and os.listdir(path)):
        raise OutputError(f"{path}: nothing to resume (folder missing or empty)")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: output folder is not writable ({exc.strerror})") from None
    # Locked before anything is read or removed, so that a second run into the same folder (at
    # the same time, or with --overwrite while the first runs) is refused instead of mixing or
    # deleting the first run's files.
    lock_run_folder(path)
    try:
        _check_and_clear(path, overwrite, resume)
    except BaseException:
        release_run_folder(path)
        raise


def _check_and_clear(path: str, overwrite: bool, resume: bool) -> None:
    if os.listdir(path):
        if resume:
            if not is_run_folder(path):
                raise OutputError(f"{path}: nothing to resume (no {MARKER}; expected a folder written by dynslam run)")
            if read_marker(path).get("status") == "complete":
                raise OutputError(f"{path}: the run there is complete, nothing to resume (use --overwrite to "
                                  "run it again, or another --out)")
            return
        if not overwrite:
            if is_run_folder(path):
                raise OutputError(f"{path}: holds an earlier dynslam run (use --resume to continue it or "
                                  "--overwrite to replace it)")
            raise OutputError(f"{path}: folder exists and is not a dynslam run (choose another --out or "
                              "pass --overwrite)")
        for name in RUN_OUTPUTS:
            target = os.path.join(path, name)
            if os.path.isdir(target):
                shutil.rmtree(target)
            elif os.path.exists(target):
                os.unlink(target)
    try:
        probe = os.path.join(path, ".dynslam_write_test")
        with open(probe, "w") as fh:
            fh.write("")
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{path}: output folder is not writable ({exc.strerror})") from None


# Run folders this process holds locked: path -> open descriptor of the folder (flock is per open
# file description; the kernel drops the lock when the process ends, so a killed run leaves none).
_LOCKS: dict[str, int] = {}


def lock_run_folder(path: str) -> None:
    """Take the run folder's exclusive lock for this process (until release_run_folder), or refuse
    with a one-line OutputError when another run holds it. Where the file system has no locks
    (some network mounts, non-POSIX systems), the run goes on unlocked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    path = os.path.abspath(path)
    if path in _LOCKS:
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise OutputError(f"{path}: another dynslam run is writing into this folder now (expected a folder "
                              "no other run uses: wait for that run to end, or choose another --out)") from None
        return
    _LOCKS[path] = fd


def release_run_folder(path: str) -> None:
    fd = _LOCKS.pop(os.path.abspath(path), None)
    if fd is not None:
        os.close(fd)


def write_marker(path: str, status: str, **info) -> None:
    data = {}
    if is_run_folder(path):
        try:
            data = read_marker(path)
        except OutputError:
            data = {}
    data.update(info)
    data.update({"dynslam_version": __version__, "status": status, "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    write_json(os.path.join(path, MARKER), data)
