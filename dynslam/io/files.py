"""Writing files so that an interrupted run never leaves a half-written one.

Every output is written to a temporary file in the same folder and renamed over the target
(os.replace is atomic on POSIX), so a reader sees either the old file or the whole new one.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import tempfile
from contextlib import contextmanager

from dynslam.errors import OutputError

# mkstemp creates files readable by the owner only; outputs should get the usual permissions
# (0666 minus the umask), as open() would give them. The umask can only be read by setting it,
# so it is read once here, at import, before any worker threads exist.
_UMASK = os.umask(0o022)
os.umask(_UMASK)

# Errors of the disk rather than of the caller's code: reported as OutputError naming the file.
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG}


@contextmanager
def atomic_open(path, mode: str = "w", encoding: str | None = "utf-8"):
    """Open a temporary file beside ``path``; on success it replaces ``path``.

    mode is 'w' or 'wb' (appending cannot be atomic). If the body raises, ``path`` is left as
    it was and the temporary file is removed.
    """
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise OutputError(f"{path}: is a folder, cannot write a file there")
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as exc:
        # The nearest existing ancestor that is a file, not a folder, is the usual cause: name it.
        blocker = folder
        while blocker and not os.path.exists(blocker):
            blocker = os.path.dirname(blocker)
        if blocker and not os.path.isdir(blocker):
            raise OutputError(f"{blocker}: exists and is not a folder (cannot write {path} inside it)") from None
        raise OutputError(f"{folder}: cannot write here ({exc.strerror})") from None
    try:
        try:
            os.fchmod(fd, 0o666 & ~_UMASK)
        except OSError:  # pragma: no cover - e.g. file systems without permissions
            pass
        kwargs = {} if "b" in mode else {"encoding": encoding}
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno in _DISK_ERRNOS:
            raise OutputError(f"{path}: could not be written ({exc.strerror})") from None
        raise


def check_not_broken_link(path, what: str = "an output folder") -> None:
    """Raise OutputError naming ``path`` when it is a symbolic link that leads nowhere (its target
    is missing, or links loop): creating it would fail with a misleading 'File exists'."""
    path = os.fspath(path)
    if not os.path.islink(path):
        return
    try:
        os.stat(path)
    except FileNotFoundError:
        raise OutputError(f"{path}: is a symbolic link to {os.readlink(path)!r}, which does not exist (expected "
                          f"{what}: create the link's target first, or choose another path)") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OutputError(f"{path}: is a symbolic link that loops (expected {what})") from None
        raise OutputError(f"{path}: cannot be reached ({exc.strerror}; expected {what})") from None


def write_text(path, text: str) -> None:
    with atomic_open(path, "w") as fh:
        fh.write(text)


def write_json(path, obj) -> None:
    with atomic_open(path, "w") as fh:
        json.dump(obj, fh, indent=2, sort_keys=False)
        fh.write("\n")


def write_bytes(path, data: bytes) -> None:
    with atomic_open(path, "wb", encoding=None) as fh:
        fh.write(data)


def write_png(path, image) -> None:
    """Write an image (uint8 or uint16, gray or BGR as OpenCV expects) as PNG, atomically."""
    import cv2

    try:
        ok, buf = cv2.imencode(".png", image)
    except cv2.error:
        ok = False
    if not ok:
        raise OutputError(f"{path}: could not encode PNG (expected uint8/uint16, 1, 3 or 4 channels)")
    write_bytes(path, buf.tobytes())


def load_yaml(text):
    """yaml.safe_load, except that a key given twice in one mapping is an error: PyYAML keeps the
    last one silently, so a second ``odometry:`` section would drop the first one's keys. Raises
    yaml.YAMLError (its first line says 'duplicate key 'K' on lines A and B')."""
    import yaml

    return yaml.load(text, Loader=_unique_key_loader())


@functools.lru_cache(maxsize=1)
def _unique_key_loader():
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        pass

    def construct_mapping(loader, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # '<<: *anchor' keys may be overridden
                continue
            key = loader.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node.start_mark.line + 1)
            except TypeError:  # an unhashable key: SafeLoader's own error says so
                break
            if first != key_node.start_mark.line + 1:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} on lines {first} and {key_node.start_mark.line + 1} "
                                "(expected each key once per mapping)", key_node.start_mark)
        return yaml.SafeLoader.construct_mapping(loader, node, deep)

    UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, construct_mapping)
    return UniqueKeyLoader
