"""The shared SpillStore (dynslam.cache): memory up to a budget, the rest on disk, and checkpoints
that reference disk-resident entries instead of appending them again (dynslam.io.checkpoint)."""

from __future__ import annotations

import os
import pickle

import numpy as np

from dynslam.cache import SpillStore, SpilledBytes
from dynslam.io.checkpoint import CheckpointStore


def _parts(rng, k):
    return (rng.integers(0, 256, 30_000 + k, dtype=np.uint8).tobytes(),
            rng.integers(0, 256, 20_000 + 3 * k, dtype=np.uint8).tobytes(), None if k % 2 else b"mask %d" % k)


def test_budget_splits_memory_and_disk_and_reads_back(rng):
    data = {k: _parts(rng, k) for k in range(6)}
    size = 50_000 + 4 * 2  # parts of keys 0..1 fit in the budget below, no more
    store = SpillStore(2 * size + 100)
    for k, p in data.items():
        store.put(k, p)
    assert sorted(store.memory) == [0, 1] and sorted(store.disk) == [2, 3, 4, 5]
    assert store.memory_bytes == sum(len(x) for k in (0, 1) for x in data[k] if x is not None)
    assert store.disk_bytes == sum(len(x) for k in (2, 3, 4, 5) for x in data[k] if x is not None)
    for k, p in data.items():
        assert store.get(k) == p
    # Spilled entries pickle (outside a CheckpointStore) as the bytes they stand for.
    ref = store.state_entry(3)
    assert isinstance(ref[0], SpilledBytes)
    assert pickle.loads(pickle.dumps(ref)) == data[3]
    store.discard(3)
    assert 3 not in store and store.get(4) == data[4]
    folder = store.folder
    assert os.path.isdir(folder)
    store.close()
    assert not os.path.exists(folder)


def test_spilled_entries_are_not_appended_again_nor_after_resume(tmp_path, rng):
    data = {k: _parts(rng, k) for k in range(5)}
    store = SpillStore(0.0)  # everything on disk
    for k, p in data.items():
        store.put(k, p)
    total = sum(len(x) for p in data.values() for x in p if x is not None)
    ck = CheckpointStore(str(tmp_path / "ck"))

    def state(s):
        return {"images": {k: s.state_entry(k) for k in s.keys()}, "n": len(s)}

    ck.write(state(store))
    assert ck.last_new_bytes == total
    ck.write(state(store))
    assert ck.last_new_bytes == 0  # the spilled entries are referenced, not read back and appended
    data[7] = _parts(rng, 7)
    store.put(7, data[7])
    ck.write(state(store))
    assert ck.last_new_bytes == 30_007 + 20_021  # only the new entry
    size = os.path.getsize(ck.blobs_path)
    # Resume: the read blobs go into a new store (on disk again); its first checkpoint appends nothing.
    again = CheckpointStore(ck.folder)
    loaded = again.read()
    assert {k: tuple(v) for k, v in loaded["images"].items()} == data
    resumed = SpillStore(0.0)
    for k, p in loaded["images"].items():
        resumed.put(k, p)
    again.write(state(resumed))
    assert again.last_new_bytes == 0 and os.path.getsize(ck.blobs_path) == size
    assert {k: tuple(v) for k, v in CheckpointStore(ck.folder).read()["images"].items()} == data
    store.close()
    resumed.close()
