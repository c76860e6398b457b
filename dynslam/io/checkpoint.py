"""Resume checkpoints whose cost does not grow with the run.

A long run keeps per-keyframe data that never changes once made (the loop detector's and the map's
compressed keyframe images: ~0.4 MB per keyframe). Pickling the whole state every few hundred
frames rewrote all of it each time, so checkpoints got slower and slower (2.7 s on average, 6.7 s
at most, over a 10,000-frame run). Here large ``bytes`` objects (immutable) go into an append-only
side file, each written once, and the state pickle holds only (offset, length) references to them
(pickle's persistent ids, PEP 307 / the pickle module's "persistence of external objects").

Crash safety: blobs are appended and fsync'ed BEFORE the state pickle that refers to them replaces
the previous one atomically, and the side file is never truncated, so the state on disk always
refers to complete blobs. An interrupted append leaves unreferenced bytes at the end, nothing more.

Entries a ``dynslam.cache.SpillStore`` keeps on disk come as ``SpilledBytes`` (a fresh read of
them would be a new object every time, so identity cannot tell they were written before): they
are matched by their content digest, computed once when spilled, and read back only if new. The
blobs read on resume are digested too, so the first checkpoint after a resume appends nothing old.
"""

from __future__ import annotations

import os
import pickle
import sys

from dynslam.cache import SpilledBytes, blob_digest
from dynslam.errors import InputError
from dynslam.io.files import atomic_open

STATE_NAME = "state.pkl"
BLOBS_NAME = "blobs.bin"
_TAG = "dynslam-blob"


class CheckpointStore:
    """Writes and reads one checkpoint folder (``state.pkl`` + ``blobs.bin``).

    min_blob: bytes objects at least this long are stored once in the side file; smaller ones are
    pickled inline. The store remembers which objects it has written (by identity, holding a
    reference so the identity stays valid) and forgets those a later checkpoint no longer holds.
    """

    def __init__(self, folder: str, min_blob: int = 16 * 1024):
        self.folder = folder
        self.min_blob = int(min_blob)
        self._written: dict[int, tuple[bytes, int, int]] = {}  # id -> (object, offset, length)
        self._digests: dict[bytes, tuple[int, int]] = {}  # digest -> (offset, length), for SpilledBytes
        self.last_new_bytes = 0  # blob bytes appended by the last write()

    @property
    def state_path(self) -> str:
        return os.path.join(self.folder, STATE_NAME)

    @property
    def blobs_path(self) -> str:
        return os.path.join(self.folder, BLOBS_NAME)

    def write(self, state) -> None:
        """Write ``state`` (any picklable object); on return the checkpoint on disk is ``state``."""
        os.makedirs(self.folder, exist_ok=True)
        seen: dict[int, tuple[bytes, int, int]] = {}
        seen_digests: dict[bytes, tuple[int, int]] = {}
        new_bytes = 0
        with open(self.blobs_path, "ab") as blobs:
            end = blobs.seek(0, os.SEEK_END)

            def persistent_id(obj):
                nonlocal end, new_bytes
                if type(obj) is SpilledBytes:
                    place = self._digests.get(obj.digest) or seen_digests.get(obj.digest)
                    if place is None:
                        data = obj.read()
                        blobs.write(data)
                        place = (end, len(data))
                        end += len(data)
                        new_bytes += len(data)
                    seen_digests[obj.digest] = place
                    return (_TAG, place[0], place[1])
                if type(obj) is not bytes or len(obj) < self.min_blob:
                    return None
                key = id(obj)
                entry = self._written.get(key)
                if entry is None or entry[0] is not obj:
                    blobs.write(obj)
                    entry = (obj, end, len(obj))
                    end += len(obj)
                    new_bytes += len(obj)
                seen[key] = entry
                return (_TAG, entry[1], entry[2])

            with atomic_open(self.state_path, "wb", encoding=None) as fh:
                pickler = pickle.Pickler(fh, protocol=pickle.HIGHEST_PROTOCOL)
                pickler.persistent_id = persistent_id
                pickler.dump(state)
                # The blobs must be on disk before the state that names them replaces the old one.
                blobs.flush()
                os.fsync(blobs.fileno())
        self._written = seen
        self._digests = seen_digests
        self.last_new_bytes = new_bytes

    def read(self):
        """The state of the last complete write(); later writes reuse the blobs it refers to."""
        path = self.state_path
        if not os.path.isfile(path):
            raise FileNotFoundError(path)
        seen: dict[int, tuple[bytes, int, int]] = {}
        digests: dict[bytes, tuple[int, int]] = {}
        try:
            blobs = open(self.blobs_path, "rb") if os.path.isfile(self.blobs_path) else None
        except OSError as exc:
            raise InputError(self.blobs_path, f"cannot read ({exc.strerror})") from None
        try:
            with open(path, "rb") as fh:
                unpickler = pickle.Unpickler(fh)

                def persistent_load(pid):
                    if not (isinstance(pid, tuple) and len(pid) == 3 and pid[0] == _TAG):
                        raise pickle.UnpicklingError(f"unknown reference {pid!r}")
                    if blobs is None:
                        raise InputError(self.blobs_path, f"missing, but {STATE_NAME} refers to it (the checkpoint "
                                                          "is incomplete)")
                    _, offset, length = pid
                    blobs.seek(offset)
                    data = blobs.read(length)
                    if len(data) != length:
                        size = os.fstat(blobs.fileno()).st_size
                        raise InputError(self.blobs_path, f"is {size} bytes long, but {STATE_NAME} refers to bytes "
                                                          f"up to {offset + length} (the file was truncated: the "
                                                          "checkpoint is damaged)")
                    seen[id(data)] = (data, offset, length)
                    # After resume, these may be spilled again (SpillStore) and come back as
                    # SpilledBytes with this digest: they are then referenced, not appended.
                    digests[blob_digest(data)] = (offset, length)
                    return data

                unpickler.persistent_load = persistent_load
                state = unpickler.load()
        finally:
            if blobs is not None:
                blobs.close()
        self._written = seen
        self._digests = digests
        return state

    def release_unreferenced(self) -> int:
        """Forget the blobs read by ``read`` that nothing else holds any more; returns how many.

        ``read`` remembers every blob it loaded (by identity, so the next ``write`` references
        instead of appending them), which keeps them all in memory. Once the stages have taken
        their state, the ones they did not keep (e.g. images a SpillStore moved to its own file,
        which come back as SpilledBytes matched by digest) would stay in RAM until the next
        checkpoint: hundreds of MB after resuming a long run. Call this after loading.
        """
        keep = {}
        for key, entry in self._written.items():
            # References: the entry tuple and getrefcount's own argument; more = held elsewhere.
            if sys.getrefcount(entry[0]) > 2:
                keep[key] = entry
        released = len(self._written) - len(keep)
        self._written = keep
        return released

    def remove(self) -> None:
        """Delete the checkpoint files (and the folder if it is then empty)."""
        for path in (self.state_path, self.blobs_path):
            try:
                os.unlink(path)
            except OSError:
                pass
        try:
            os.rmdir(self.folder)
        except OSError:
            pass
        self._written = {}
        self._digests = {}
