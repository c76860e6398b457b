"""Resume checkpoints with an append-only blob file (dynslam.io.checkpoint)."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from dynslam.io.checkpoint import CheckpointStore


def _state(rng, n_blobs=4, size=40_000):
    blobs = {k: rng.integers(0, 256, size + k, dtype=np.uint8).tobytes() for k in range(n_blobs)}
    return {"keyframes": blobs, "small": b"tiny", "poses": rng.normal(size=(5, 4, 4)), "n": 7}


def _equal(a, b):
    assert a["keyframes"] == b["keyframes"] and a["small"] == b["small"] and a["n"] == b["n"]
    np.testing.assert_array_equal(a["poses"], b["poses"])


def test_round_trip_and_blobs_written_once(tmp_path, rng):
    store = CheckpointStore(str(tmp_path / "ck"))
    state = _state(rng)
    store.write(state)
    size_blobs = sum(len(v) for v in state["keyframes"].values())
    assert os.path.getsize(store.blobs_path) == size_blobs == store.last_new_bytes
    # The state pickle holds references, not the images.
    assert os.path.getsize(store.state_path) < 5_000
    _equal(CheckpointStore(store.folder).read(), state)
    # The same objects again: nothing appended. One new blob: only it is appended.
    state["n"] = 8
    store.write(state)
    assert store.last_new_bytes == 0 and os.path.getsize(store.blobs_path) == size_blobs
    state["keyframes"][9] = rng.integers(0, 256, 30_000, dtype=np.uint8).tobytes()
    store.write(state)
    assert store.last_new_bytes == 30_000
    _equal(CheckpointStore(store.folder).read(), state)


def test_equal_but_distinct_bytes_are_not_confused(tmp_path, rng):
    """Reuse is by identity: a new bytes object is written even if an old one was freed."""
    store = CheckpointStore(str(tmp_path / "ck"), min_blob=10)
    a = {"x": bytes(range(200)) * 100}
    store.write(a)
    b = {"x": bytes(reversed(range(200))) * 100}
    del a
    store.write(b)
    assert CheckpointStore(store.folder).read()["x"] == b["x"]


def test_resumed_store_reuses_the_blobs_it_read(tmp_path, rng):
    folder = str(tmp_path / "ck")
    state = _state(rng)
    CheckpointStore(folder).write(state)
    size = os.path.getsize(os.path.join(folder, "blobs.bin"))
    again = CheckpointStore(folder)
    loaded = again.read()
    loaded["n"] = 9
    again.write(loaded)  # a resumed run checkpoints its loaded state: no blob is rewritten
    assert again.last_new_bytes == 0 and os.path.getsize(again.blobs_path) == size
    assert CheckpointStore(folder).read()["n"] == 9


def test_release_after_resume_frees_the_blobs_nothing_kept(tmp_path, rng):
    """After resume, blobs the stages dropped (e.g. spilled to their own file) are no longer held
    by the store; those still held are still referenced, not appended, at the next checkpoint."""
    folder = str(tmp_path / "ck")
    CheckpointStore(folder).write(_state(rng))
    again = CheckpointStore(folder)
    loaded = again.read()
    kept = {k: v for k, v in loaded["keyframes"].items() if k < 2}  # what a stage kept in memory
    dropped = [v for k, v in loaded["keyframes"].items() if k >= 2]
    ids = {id(v) for v in dropped}
    del loaded, dropped
    assert again.release_unreferenced() == 2
    assert not ids & set(again._written)  # nothing of the dropped blobs is held any more
    again.write({"keyframes": kept, "small": b"tiny", "poses": np.eye(4), "n": 1})
    assert again.last_new_bytes == 0
    assert CheckpointStore(folder).read()["keyframes"] == kept


def test_failed_or_torn_write_leaves_the_last_checkpoint(tmp_path, rng):
    store = CheckpointStore(str(tmp_path / "ck"))
    state = _state(rng)
    store.write(state)
    # A write that fails half-way (an unpicklable object after new blobs were appended).
    bad = dict(state, extra=rng.integers(0, 256, 50_000, dtype=np.uint8).tobytes(), lock=threading.Lock())
    with pytest.raises(TypeError):
        store.write(bad)
    # A torn append (the process killed while appending): garbage at the end of the blob file.
    with open(store.blobs_path, "ab") as fh:
        fh.write(b"\x00" * 1234)
    _equal(CheckpointStore(store.folder).read(), state)
    assert not [f for f in os.listdir(store.folder) if f.endswith(".tmp")]
    store.write(dict(state, n=10))  # and writing goes on after the garbage
    assert CheckpointStore(store.folder).read()["n"] == 10


def test_missing_blob_file_is_an_error_and_remove_cleans_up(tmp_path, rng):
    store = CheckpointStore(str(tmp_path / "ck"))
    store.write(_state(rng))
    os.unlink(store.blobs_path)
    with pytest.raises(Exception):
        CheckpointStore(store.folder).read()
    store.remove()
    assert not os.path.exists(store.folder)


def test_background_checkpoint_writer_copies_shares_blobs_and_reports_errors(tmp_path, rng):
    """The pipeline writes scheduled checkpoints from a copy of its state in a thread of its own
    (pipeline._CheckpointWriter): the copy shares the blobs (bytes, SpilledBytes), so they are
    still written once, and a failed write surfaces in the thread that waits for it."""
    import copy

    from dynslam.cache import SpilledBytes
    from dynslam.pipeline import StageTimer, _CheckpointWriter

    spilled_file = tmp_path / "spill.bin"
    spilled_file.write_bytes(bytes(range(256)) * 200)
    spilled = SpilledBytes(str(spilled_file), 0, 51_200, b"d" * 16)
    state = _state(rng)
    state["spilled"] = spilled
    state_copy = copy.deepcopy(state)
    assert state_copy["spilled"] is spilled  # a reference, not read back
    assert all(state_copy["keyframes"][k] is state["keyframes"][k] for k in state["keyframes"])
    store = CheckpointStore(str(tmp_path / "ck"))
    timer = StageTimer()
    writer = _CheckpointWriter(store, state_copy, timer)
    writer.start()
    state["poses"][:] = 0  # the run goes on changing its own state meanwhile
    writer.join()
    writer.result()
    loaded = CheckpointStore(store.folder).read()
    assert loaded["spilled"] == spilled.read() and loaded["poses"].any()
    assert timer.summary()["checkpoint_write"]["count"] == 1
    # The same blobs in the next checkpoint's copy: nothing appended again.
    writer = _CheckpointWriter(store, copy.deepcopy(state), timer)
    writer.run()
    writer.result()
    assert store.last_new_bytes == 0

    class Full(CheckpointStore):
        def write(self, state):
            raise OSError(28, "No space left on device")

    writer = _CheckpointWriter(Full(str(tmp_path / "ck2")), {"n": 1}, timer)
    writer.start()
    writer.join()
    with pytest.raises(OSError, match="No space"):
        writer.result()
