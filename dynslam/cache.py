"""Bounded stores: a small most-recently-used cache, and a memory-bounded store that spills to disk."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import weakref
from collections import OrderedDict


class BoundedCache:
    """Keeps the ``size`` most recently used values; ``get(key, make)`` builds a missing one."""

    def __init__(self, size: int):
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()

    def get(self, key, make):
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = make()
        self._items[key] = value
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        self._items.clear()


class SpilledBytes:
    """A byte string a ``SpillStore`` keeps on disk: its length, a digest and how to read it back.

    The checkpoint writer (dynslam.io.checkpoint) recognises these: one whose digest it already
    wrote to ``blobs.bin`` is referenced, not read back and appended again, so the disk-resident
    entries of a long run cost nothing at each checkpoint. Pickled any other way, it becomes the
    plain ``bytes`` it stands for.
    """

    __slots__ = ("path", "offset", "length", "digest")

    def __init__(self, path: str, offset: int, length: int, digest: bytes):
        self.path, self.offset, self.length, self.digest = path, int(offset), int(length), digest

    def read(self) -> bytes:
        with open(self.path, "rb") as fh:
            fh.seek(self.offset)
            data = fh.read(self.length)
        if len(data) != self.length:
            raise OSError(f"{self.path}: ends before byte {self.offset + self.length}")
        return data

    def __len__(self) -> int:
        return self.length

    def __reduce__(self):
        return (bytes, (self.read(),))

    def __copy__(self):  # immutable: a copy of a state (the pipeline's checkpoint) keeps the reference
        return self

    def __deepcopy__(self, memo):
        return self


def blob_digest(data: bytes) -> bytes:
    """16 bytes of the blob's SHA-256: its identity across spill files and checkpoints.

    Computed on the tracking thread for every keyframe the tracker's store spills (~2 MB of raw
    images each): SHA-256 runs on the CPU's SHA extensions where it has them, 1.4 ms per 2 MB
    here against BLAKE2b's 2.7 ms. Digests are never stored (a checkpoint's are recomputed
    from its blobs when it is read), so older checkpoints resume as before.
    """
    return hashlib.sha256(data).digest()[:16]


def as_bytes(part) -> bytes | None:
    """``part`` as plain bytes (``SpilledBytes`` are read back; None stays None)."""
    return part.read() if isinstance(part, SpilledBytes) else part


class SpillStore:
    """Per-key tuples of compressed byte strings, in memory up to ``budget_bytes``, the rest on disk.

    Shared by the map (keyframe images for re-fusion) and the loop detector (keyframe images for
    dense refinement): a long run keeps every keyframe, so without a bound memory grows with the
    sequence. Entries beyond the budget are appended to one spill file in a temporary folder
    (removed by ``close`` or when the store is garbage-collected) and read back on demand; an
    entry stays where it was put (memory entries are the oldest, so no re-shuffling). Parts may
    be None (e.g. no mask).
    """

    def __init__(self, budget_bytes: float, prefix: str = "dynslam_store_"):
        self.budget = float(budget_bytes)
        self.prefix = prefix
        self.memory: dict = {}  # key -> tuple of bytes / None
        self.disk: dict = {}  # key -> tuple of SpilledBytes / None
        self.memory_bytes = 0
        self.disk_bytes = 0  # bytes of live disk entries (the spill file may hold discarded ones too)
        self.folder: str | None = None
        self._file = None
        self._end = 0
        self._finalizer = None

    def __contains__(self, key) -> bool:
        return key in self.memory or key in self.disk

    def __len__(self) -> int:
        return len(self.memory) + len(self.disk)

    def keys(self) -> list:
        return [*self.memory, *self.disk]

    @staticmethod
    def _size(parts) -> int:
        return sum(len(p) for p in parts if p is not None)

    def put(self, key, parts) -> None:
        """Store ``parts`` (bytes, None or SpilledBytes, which are read back) under ``key``."""
        parts = tuple(as_bytes(p) for p in parts)
        self.discard(key)
        size = self._size(parts)
        if self.memory_bytes + size <= self.budget:
            self.memory[key] = parts
            self.memory_bytes += size
            return
        self.disk[key] = tuple(None if p is None else self._append(p) for p in parts)
        self.disk_bytes += size

    def _append(self, data: bytes) -> SpilledBytes:
        if self._file is None:
            self.folder = tempfile.mkdtemp(prefix=self.prefix)
            path = os.path.join(self.folder, "spill.bin")
            self._file = open(path, "w+b")
            self._end = 0
            self._finalizer = weakref.finalize(self, _remove_spill, self._file, self.folder)
        self._file.seek(self._end)
        self._file.write(data)
        self._file.flush()  # read back through another handle
        ref = SpilledBytes(self._file.name, self._end, len(data), blob_digest(data))
        self._end += len(data)
        return ref

    def get(self, key) -> tuple:
        """The stored parts as bytes (read back from disk if spilled)."""
        if key in self.memory:
            return self.memory[key]
        return tuple(as_bytes(p) for p in self.disk[key])

    def state_entry(self, key) -> tuple:
        """The parts for a checkpoint: bytes in memory, ``SpilledBytes`` references for the rest."""
        return self.memory[key] if key in self.memory else self.disk[key]

    def discard(self, key) -> None:
        if key in self.memory:
            self.memory_bytes -= self._size(self.memory.pop(key))
        if key in self.disk:
            self.disk_bytes -= self._size(self.disk.pop(key))  # the spill file is not compacted

    def close(self) -> None:
        if self._finalizer is not None:
            self._finalizer()
            self._finalizer = None
        self._file = None
        self.folder = None
        self.memory.clear()
        self.disk.clear()
        self.memory_bytes = self.disk_bytes = 0


def _remove_spill(fh, folder: str) -> None:
    try:
        fh.close()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
