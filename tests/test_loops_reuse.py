"""keyframes.reuse=auto follows loops.enabled: a reuse edge to a keyframe of an earlier pass closes a
cycle like a loop, so with loops off nothing ties a revisit to the first pass; explicit values win;
an old checkpoint (written when reuse was on in every run) still resumes."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from dynslam.config import DynSlamConfig, dump_config, keyframe_reuse, load_config, resolve_config
from dynslam.errors import ConfigError, InputError
from dynslam.io.tum import read_trajectory
from dynslam.pipeline import run_sequence

from conftest import interrupt_run

FAST = ["mapping.enabled=false", "run.threads=1", "masking.mode=motion", "run.checkpoint_every=20",
        "keyframes.reuse_skip_recent=2"]


def test_auto_follows_loops_and_explicit_values_win(tmp_path):
    cases = {(): True, ("loops.enabled=false",): False,
             ("loops.enabled=false", "keyframes.reuse=true"): True,
             ("keyframes.reuse=false",): False, ("keyframes.reuse=auto", "loops.enabled=off"): False}
    for sets, expected in cases.items():
        cfg = load_config(None, list(sets))
        assert keyframe_reuse(cfg) is expected, sets
        resolved = resolve_config(cfg)
        assert resolved.keyframes.reuse is expected and keyframe_reuse(resolved) is expected
        # The resolved config records the decision (config.yaml) and loads back to itself.
        path = tmp_path / "resolved.yaml"
        path.write_text(dump_config(resolved))
        again = load_config(str(path))
        assert again == resolved and dump_config(again) == dump_config(resolved)
    cfg = load_config(None, ["loops.enabled=false"])
    assert cfg.keyframes.reuse == "auto" and resolve_config(cfg) is not cfg  # the input stays auto
    assert DynSlamConfig().keyframes.reuse == "auto"
    with pytest.raises(ConfigError, match="keyframes.reuse: 'maybe' is not one of auto, True, False"):
        load_config(None, ["keyframes.reuse=maybe"])


@pytest.fixture(scope="module")
def pingpong(tmp_path_factory):
    """A small room played forward (frames 0-47) and back (48-99): the way back revisits every place."""
    from dynslam.synth import generate_room

    room = tmp_path_factory.mktemp("seq") / "room"
    generate_room(str(room), frames=48, loop=True, movers=1, seed=7, scale=0.25)
    path = Path(__file__).resolve().parent.parent / "tools" / "bench_long.py"
    spec = importlib.util.spec_from_file_location("bench_long_for_reuse_tests", path)
    bench_long = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_long)
    return bench_long.make_pingpong_sequence(str(room), str(tmp_path_factory.mktemp("seq") / "pingpong"), 100)


def _run(seq, out, sets):
    summary = run_sequence(seq, out, load_config(None, FAST + sets), overwrite=True)
    reuse_log = json.load(open(os.path.join(out, "loops.json"))).get("reuse", [])
    with open(os.path.join(out, "config.yaml")) as fh:
        recorded = fh.read()
    return summary, reuse_log, recorded, read_trajectory(os.path.join(out, "trajectory.txt")).poses


@pytest.fixture(scope="module")
def runs(pingpong, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    sets = {"off_auto": ["loops.enabled=false"],
            "off_explicit_true": ["loops.enabled=false", "keyframes.reuse=true"],
            "on_explicit_false": ["keyframes.reuse=false"]}
    return {name: _run(pingpong, str(root / name), s) for name, s in sets.items()}


def test_loops_off_means_no_reuse(runs):
    summary, log, recorded, _ = runs["off_auto"]
    # Not even tried: the way back makes keyframes of its own, and config.yaml says so.
    assert summary["keyframe_reuses"] == 0 and log == []
    assert "  reuse: false\n" in recorded and "  reuse: auto\n" not in recorded
    assert summary["ate_rmse"] < 0.01, summary["ate_rmse"]


def test_explicit_reuse_wins_over_loops(runs):
    summary_off, _, _, _ = runs["off_auto"]
    summary, log, recorded, _ = runs["off_explicit_true"]  # reuse without ORB loops
    assert summary["keyframe_reuses"] == sum(e["accepted"] for e in log) >= 3
    assert summary["keyframes"] <= summary_off["keyframes"] - 3
    assert "  reuse: true\n" in recorded and summary["ate_rmse"] < 0.01, summary["ate_rmse"]
    summary, log, recorded, _ = runs["on_explicit_false"]  # ORB loops without reuse
    assert summary["keyframe_reuses"] == 0 and log == [] and "  reuse: false\n" in recorded
    assert summary["keyframes"] == summary_off["keyframes"] and summary["ate_rmse"] < 0.01, summary["ate_rmse"]


def test_checkpoint_of_a_run_with_reuse_before_auto_resumes(pingpong, runs, tmp_path, monkeypatch):
    """A loops-off run checkpointed when reuse was on by default (its config says reuse: true)
    resumed with the same --set (now auto = off): it continues as it ran, to the same result."""
    summary_full, log_full, _, poses_full = runs["off_explicit_true"]
    first = min(e["frame"] for e in log_full if e["accepted"])
    stop = first + 7 if (first + 7) % 20 else first + 8
    part = str(tmp_path / "part")
    interrupt_run(monkeypatch, stop, lambda: run_sequence(
        pingpong, part, load_config(None, FAST + ["loops.enabled=false", "keyframes.reuse=true"]), overwrite=True))
    # An explicit value that differs from the checkpoint's is another config, as before.
    with pytest.raises(InputError, match="another config"):
        run_sequence(pingpong, part, load_config(None, FAST + ["loops.enabled=false", "keyframes.reuse=false"]),
                     resume=True)
    summary = run_sequence(pingpong, part, load_config(None, FAST + ["loops.enabled=false"]), resume=True)
    assert summary["keyframe_reuses"] == summary_full["keyframe_reuses"] >= 3
    np.testing.assert_array_equal(read_trajectory(os.path.join(part, "trajectory.txt")).poses, poses_full)
    assert "  reuse: true\n" in open(os.path.join(part, "config.yaml")).read()
