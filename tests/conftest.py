"""Shared fixtures.

Shared data (real TUM frames, evo reference trajectories, models, people cut-outs) is read
from ONE path setting: the environment variable DYNSLAM_SHARED_DATA, default ../shared/data
beside the checkout. Under CI (CI=true) missing shared data fails the test; elsewhere it skips
with the reason.
"""

from __future__ import annotations

import contextlib
import os
import signal
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = Path(os.environ.get("DYNSLAM_SHARED_DATA", REPO.parent / "shared" / "data")).resolve()

# Two cores are easily oversubscribed: keep each test process single-threaded in numerics.
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def fail_or_skip(message: str) -> None:
    """Something a test needs is missing: a failure under CI, a skip with the reason elsewhere."""
    if _in_ci():
        pytest.fail(message)
    pytest.skip(message)


def shared_path(*parts: str) -> Path:
    """Path inside the shared data; missing data fails under CI and skips elsewhere."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        fail_or_skip(f"shared data not found: {path} (set DYNSLAM_SHARED_DATA)")
    return path


@pytest.fixture
def shared():
    """Callable fixture: shared('evo_tum_trajectories', 'fr2_desk_ORB.txt') -> Path."""
    return shared_path


@pytest.fixture
def rng():
    """A seeded random generator, so every test run draws the same numbers."""
    return np.random.default_rng(12345)


def interrupt_run(monkeypatch, calls: int, run) -> None:
    """Call ``run()`` with the pipeline's per-frame step interrupted at its call ``calls + 1``
    by a KeyboardInterrupt, as Ctrl-C would (the run must let it through); the step is restored
    afterwards, so the test can resume the run."""
    from dynslam.pipeline import Pipeline

    original = Pipeline._process
    count = {"n": 0}

    def dying(self, frame, semantic):
        count["n"] += 1
        if count["n"] == calls + 1:
            raise KeyboardInterrupt
        return original(self, frame, semantic)

    monkeypatch.setattr(Pipeline, "_process", dying)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.setattr(Pipeline, "_process", original)


@contextlib.contextmanager
def signal_at_frame(monkeypatch, index: int, signum: int):
    """Inside the block, the pipeline's per-frame step sends this process ``signum`` while frame
    ``index`` is being processed (a real signal, as from a terminal or a process manager), and
    SIGINT has Python's default handler, as a terminal gives (a test process started in the
    background has SIGINT ignored, and a run installs its Ctrl-C handler only over the default
    one). Both are restored afterwards, so the test can resume the run."""
    from dynslam.pipeline import Pipeline

    original = Pipeline._process

    def signalling(self, frame, semantic):
        if frame.index == index:
            os.kill(os.getpid(), signum)  # delivered while this frame is being processed
        return original(self, frame, semantic)

    monkeypatch.setattr(Pipeline, "_process", signalling)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        monkeypatch.setattr(Pipeline, "_process", original)

