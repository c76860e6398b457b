"""Pose graph (dynslam.backend): incremental == batch, loops fix drift, false loops do not bend it,
resume is exact, g2o round trip."""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dynslam.backend import BackendError, PoseGraph
from dynslam.config import BackendConfig
from dynslam.errors import InputError
from dynslam.geometry import inverse, se3_exp
from dynslam.types import LoopConstraint

_spec = importlib.util.spec_from_file_location(
    "bench_backend", Path(__file__).resolve().parent.parent / "tools" / "bench_backend.py")
sim = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sim)


@pytest.fixture
def scene(rng):
    gt = sim.revisiting_trajectory(160)
    meas, info = sim.simulate_odometry(gt, rng)
    loops = sim.simulate_loops(gt, rng, every=4)
    return gt, meas, info, loops


def _max_diff(a: dict, b: dict) -> float:
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in a)


def test_isam2_equals_batch_levenberg_marquardt(scene):
    gt, meas, info, loops = scene
    cfg = BackendConfig(relinearize_threshold=0.0, loop_iterations=50, converge_tolerance=1e-12)
    graph, _ = sim.build_graph(cfg, gt, meas, info, loops)
    assert sum(l["active"] for l in graph.loops()) == len(loops) > 5
    incremental = graph.estimate()
    batch = graph.batch_solve()
    assert _max_diff(incremental, batch) < 1e-6


def test_isam2_default_threshold_close_to_batch(scene):
    gt, meas, info, loops = scene
    cfg = BackendConfig()
    graph, _ = sim.build_graph(cfg, gt, meas, info, loops)
    # iSAM2 never relinearises a variable whose update is below relinearize_threshold, so the
    # default solution is within a few thresholds of the batch optimum (well below the noise).
    assert _max_diff(graph.estimate(), graph.batch_solve()) < 3 * cfg.relinearize_threshold


def test_loops_remove_drift_and_false_loops_do_not_bend(scene, rng):
    gt, meas, info, loops = scene
    cfg = BackendConfig()
    _, odo = sim.build_graph(cfg, gt, meas, info, [])
    _, closed = sim.build_graph(cfg, gt, meas, info, loops)
    wrong = sim.false_loops(gt, rng, count=3)
    graph, with_false = sim.build_graph(cfg, gt, meas, info, loops + wrong)
    ate_odo, ate_closed, ate_false = (sim.position_ate(gt, e) for e in (odo, closed, with_false))
    assert ate_odo > 0.1  # the simulated odometry does drift
    assert ate_closed <= 0.5 * ate_odo
    assert ate_false <= 1.1 * ate_closed
    inactive = {(l["i"], l["j"]) for l in graph.loops() if not l["active"]}
    assert {(l.i, l.j) for l in wrong} <= inactive
    # Without any robustness the same false loops do bend the trajectory (the test can fail).
    naive = BackendConfig(robust_kernel="none", loop_gate_chi2=0.0, loop_outlier_chi2=0.0)
    _, bent = sim.build_graph(naive, gt, meas, info, loops + wrong)
    assert sim.position_ate(gt, bent) > 2.0 * ate_closed


def test_false_loop_before_any_true_loop_is_gated(scene):
    gt, meas, info, _ = scene
    # Keyframe 60 claims to be back at keyframe 5, about 2.5 m away, before any true loop.
    wrong = LoopConstraint(5, 60, np.eye(4), np.diag([1e5] * 3 + [1e4] * 3), 90)
    graph, est = sim.build_graph(BackendConfig(), gt, meas, info, [wrong])
    _, odo = sim.build_graph(BackendConfig(), gt, meas, info, [])
    assert not graph.loops()[0]["active"]
    assert _max_diff({k: est[k] for k in range(len(gt))}, {k: odo[k] for k in range(len(gt))}) < 1e-6


def test_resume_from_state_dict_is_exact(scene):
    gt, meas, info, loops = scene
    cfg = BackendConfig()
    full, final = sim.build_graph(cfg, gt, meas, info, loops)
    # Interrupt halfway: state after keyframe 100, then a fresh graph continues.
    half = PoseGraph(cfg)
    by_j = {}
    for loop in loops:
        by_j.setdefault(loop.j, []).append(loop)
    T = gt[0].copy()
    half.add_keyframe(0, T)
    half.update()
    for k in range(1, len(gt)):
        if k == 100:
            state = half.state_dict()
            half = PoseGraph(cfg)
            half.load_state_dict(state)
        T = T @ meas[k - 1]
        half.add_keyframe(k, T, prev_id=k - 1, T_prev_cur=meas[k - 1], information=info)
        for loop in by_j.get(k, []):
            half.add_loop(loop)
        est = half.update()
    est = half.finish()
    assert max(float(np.max(np.abs(est[k] - final[k]))) for k in range(len(gt))) < 1e-9


def test_g2o_round_trip(scene, tmp_path, rng):
    gt, meas, info, loops = scene
    wrong = sim.false_loops(gt, rng, count=1)
    graph, est = sim.build_graph(BackendConfig(), gt, meas, info, loops + wrong)
    path = tmp_path / "graph.g2o"
    graph.save_g2o(path)
    text = path.read_text()
    assert text.count("VERTEX_SE3:QUAT") == len(gt)
    assert "FIX 0" in text and "# dynslam rejected-loop" in text
    loaded = PoseGraph.load_g2o(path)
    # Same factors: the batch optimum of the loaded graph is the original's.
    assert _max_diff(loaded.batch_solve(), graph.batch_solve()) < 1e-6
    # The vertices hold the (incremental) optimum, so re-optimising stays next to it.
    again = loaded.update()
    assert _max_diff(again, graph.estimate()) < 1e-3
    kept = [l for l in graph.loops() if l["active"]]
    assert [(l["i"], l["j"]) for l in loaded.loops()] == [(l["i"], l["j"]) for l in kept]
    # A state_dict of a loaded graph replays too.
    other = PoseGraph()
    other.load_state_dict(loaded.state_dict())
    assert _max_diff(other.estimate(), again) < 1e-12


def test_g2o_malformed_names_line(tmp_path):
    path = tmp_path / "bad.g2o"
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n"
                    "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 1 0 0\n")
    with pytest.raises(InputError, match=r"bad.g2o:3"):
        PoseGraph.load_g2o(path)
    with pytest.raises(InputError, match="cannot read"):
        PoseGraph.load_g2o(tmp_path / "missing.g2o")


def test_information_is_used_rotation_first():
    # Two keyframes, one odometry constraint, and a loop that disagrees in x only. The x
    # translation must end weighted by the two translation variances (x is index 3, rotation first).
    cfg = BackendConfig(odometry_information_scale=1.0, loop_information_scale=1.0, rotation_sigma_floor=0.0,
                        translation_sigma_floor=0.0, robust_kernel="none", loop_gate_chi2=0.0,
                        loop_outlier_chi2=0.0)
    g = PoseGraph(cfg)
    g.add_keyframe(0, np.eye(4))
    T01 = se3_exp([0, 0, 0, 1.0, 0, 0])
    info_odo = np.diag([1e6, 1e6, 1e6, 1.0 / 0.1**2, 1e6, 1e6])
    g.add_keyframe(1, T01, prev_id=0, T_prev_cur=T01, information=info_odo)
    T_loop = se3_exp([0, 0, 0, 1.3, 0, 0])
    info_loop = np.diag([1e6, 1e6, 1e6, 1.0 / 0.2**2, 1e6, 1e6])
    g.add_loop(LoopConstraint(0, 1, T_loop, info_loop, 50))
    est = g.update()
    # Weighted mean of 1.0 (var 0.01) and 1.3 (var 0.04): (1.0/0.01 + 1.3/0.04) / (1/0.01 + 1/0.04) = 1.06
    assert est[1][0, 3] == pytest.approx(1.06, abs=1e-4)


def test_bad_input_raises():
    g = PoseGraph()
    g.add_keyframe(0, np.eye(4))
    with pytest.raises(BackendError, match="already"):
        g.add_keyframe(0, np.eye(4))
    with pytest.raises(BackendError, match="unknown keyframe 7"):
        g.add_keyframe(1, np.eye(4), prev_id=7, T_prev_cur=np.eye(4))
    with pytest.raises(BackendError, match="4x4"):
        g.add_keyframe(2, np.eye(3))
    with pytest.raises(BackendError, match="not in the pose graph"):
        g.add_loop(LoopConstraint(0, 9, np.eye(4), np.eye(6), 10))
    with pytest.raises(BackendError, match="6x6"):
        g.add_keyframe(3, np.eye(4), prev_id=0, T_prev_cur=np.eye(4), information=np.eye(3))


def test_new_segment_gets_weak_prior():
    g = PoseGraph()
    g.add_keyframe(0, np.eye(4))
    g.add_keyframe(1, se3_exp([0, 0, 0, 0.1, 0, 0]), prev_id=0, T_prev_cur=se3_exp([0, 0, 0, 0.1, 0, 0]))
    T2 = se3_exp([0.1, 0, 0, 5.0, 0, 0])
    g.add_keyframe(2, T2)  # tracking was lost: no odometry
    est = g.update()
    assert np.allclose(est[2], T2, atol=1e-9)
    assert np.allclose(inverse(est[0]) @ est[1], se3_exp([0, 0, 0, 0.1, 0, 0]), atol=1e-9)


def test_batched_loop_residuals_equal_scalar(scene, rng):
    """The outlier check computes every loop's chi2 at once; it must equal the scalar se3_log path,
    including rotations near 0 and near pi."""
    from dynslam.backend import _se3_log_batch
    from dynslam.geometry import se3_log

    twists = []
    for scale in (1e-9, 1e-5, 1e-2, 1.0, 3.0, np.pi - 1e-6):
        for _ in range(10):
            w = rng.normal(size=3)
            twists.append(np.r_[w / np.linalg.norm(w) * scale, rng.normal(size=3)])
    T = np.stack([se3_exp(x) for x in twists])
    assert np.abs(_se3_log_batch(T) - np.stack([se3_log(t) for t in T])).max() < 1e-9
    gt, meas, info, loops = scene
    graph, _ = sim.build_graph(BackendConfig(), gt, meas, info, loops)
    active = graph._active_loops()
    assert len(active) > 5
    assert np.allclose(graph._loop_chi2_batch(active), [graph.loop_chi2(n) for n in active], rtol=1e-9, atol=1e-12)
    # The outlier check's own arrays, recomputed only where a pose moved, hold the same values.
    assert sorted(graph._active.n.tolist()) == sorted(active)
    cached = graph._active.chi2(graph._estimate_array, np.asarray(graph._ids_sorted))
    order = {int(n): k for k, n in enumerate(graph._active.n)}
    assert np.allclose([cached[order[n]] for n in active], [graph.loop_chi2(n) for n in active], rtol=1e-9, atol=1e-12)
    # The compiled residual pass equals the scalar chi2 for residuals T[k] (rotations from 1e-9 rad
    # to nearly pi, where it hands over to the scalar path), and so does _chi2_many (the warm-start
    # check).
    from dynslam.backend import _ActiveLoops

    poses = np.stack([se3_exp(np.r_[rng.normal(size=3), rng.normal(size=3)]) for _ in range(len(T) + 1)])
    loops_ = _ActiveLoops()
    cov = np.diag(rng.uniform(1e-5, 1e-3, 6))
    A = np.linalg.cholesky(np.linalg.inv(cov))
    info_ = A @ A.T
    factors = []
    for k, dT in enumerate(T):
        f = {"i": k + 1, "j": 0, "T": inverse(poses[k + 1]) @ poses[0] @ np.linalg.inv(dT), "cov": np.linalg.inv(info_)}
        factors.append(f)
        loops_.add(k, f)
    got = loops_.chi2(poses, np.arange(len(poses)))
    want = []
    for f in factors:
        e = se3_log(inverse(f["T"]) @ inverse(poses[f["i"]]) @ poses[f["j"]])
        want.append(e @ np.linalg.solve(f["cov"], e))
    assert np.allclose(got, want, rtol=1e-8, atol=1e-9)
    graph._factors.extend(dict(f, kind="loop") for f in factors)
    first = len(graph._factors) - len(factors)
    many = graph._chi2_many(list(range(first, len(graph._factors))), dict(enumerate(poses)))
    assert np.allclose(many, want, rtol=1e-8, atol=1e-9)


def test_robust_odometry_edge_gives_way_to_the_cycles_through_it():
    """One wrong odometry edge (the first, 3.4 deg / 5 cm off, as a mover in the first frames
    makes it) with local constraints over it and a loop to keyframe 0 at the end of the lap:
    with plain Gaussian odometry the loop bends the whole lap to absorb the edge's error; behind
    a Cauchy kernel the edge gives way and the ATE stays that of the graph without the error."""
    out = {}
    for kernel in ("none", "cauchy"):
        cfg = BackendConfig(odometry_kernel=kernel)
        rng = np.random.default_rng(3)
        n = 60
        gt = sim.revisiting_trajectory(n + 1, laps=1.0)[:n]
        meas, info = sim.simulate_odometry(gt, rng, rot_sigma=0.0005, trans_sigma=0.001, rot_bias=0.0)
        local = sim.simulate_local(gt, rng, count=2, rot_sigma=0.0005, trans_sigma=0.001)
        bad = list(meas)
        bad[0] = meas[0] @ se3_exp([0.0, 0.06, 0.0, 0.05, 0.0, 0.0])
        loop = LoopConstraint(0, n - 1, inverse(gt[0]) @ gt[n - 1], info, 100)
        _, good = sim.build_graph(cfg, gt, meas, info, local + [loop])
        _, broken = sim.build_graph(cfg, gt, bad, info, local + [loop])
        out[kernel] = (sim.position_ate(gt, good), sim.position_ate(gt, broken))
    good, broken = out["cauchy"]
    assert broken < 1.5 * good + 5e-4, out
    assert broken < 0.5 * out["none"][1], out
    # Without the error the kernel changes nothing that matters.
    assert abs(good - out["none"][0]) < 0.2 * out["none"][0] + 1e-4, out


def _chain_with_reset_edge(measured: bool) -> PoseGraph:
    """30 strongly measured keyframes, the weak edge of a restart after tracking loss (30 deg /
    1 m, keyframes.reset_sigma_*), then a strongly measured segment with local constraints,
    updated keyframe by keyframe as the pipeline does (synth damage on a looping room)."""
    g = PoseGraph(BackendConfig())
    info = np.diag([2e6, 3e6, 2e7, 9e7, 5e8, 7e8])  # a dense edge's information, unscaled
    step = se3_exp(np.array([0.0, 0.08, 0.0, -0.1, -0.02, 0.035]))
    T, poses = np.eye(4), {}
    for i in range(35):
        if i == 0:
            g.add_keyframe(0, T)
        elif i == 30:
            r = 1.0 / np.radians(30.0) ** 2
            g.add_keyframe(30, T, prev_id=29, T_prev_cur=np.eye(4), information=np.diag([r] * 3 + [1.0] * 3),
                           measured=measured)
        else:
            T = T @ step
            g.add_keyframe(i, T, prev_id=i - 1, T_prev_cur=step, information=info)
        poses[i] = T
        for j in range(max(30, i - 4), i - 1):
            g.add_loop(LoopConstraint(j, i, inverse(poses[j]) @ poses[i], info, 0, 0.0, 0.0))
        g.update()
    return g


def test_reset_edge_after_loss_keeps_its_designed_sigmas():
    # Scaled like dense information (x 0.001) the 30 deg / 1 m placeholder became ~950 deg /
    # 32 m, and iSAM2 stopped the run with "Indeterminate linear system".
    with pytest.raises(RuntimeError, match="Indeterminate"):
        _chain_with_reset_edge(measured=True)
    g = _chain_with_reset_edge(measured=False)
    n = g._odometry_into[30]
    sigmas = np.sqrt(np.diag(g._factors[n]["cov"]))
    cfg = BackendConfig()
    np.testing.assert_allclose(sigmas[:3], np.hypot(np.radians(30.0), cfg.rotation_sigma_floor), rtol=1e-9)
    np.testing.assert_allclose(sigmas[3:], np.hypot(1.0, cfg.translation_sigma_floor), rtol=1e-9)
    est = g.estimate()
    # The segment after the restart keeps its own measured shape.
    np.testing.assert_allclose(inverse(est[30]) @ est[34], np.linalg.matrix_power(se3_exp(
        np.array([0.0, 0.08, 0.0, -0.1, -0.02, 0.035])), 4), atol=1e-6)
    # ... and a state saved with it replays to the same estimate.
    g2 = PoseGraph(BackendConfig())
    g2.load_state_dict(g.state_dict())
    for k, T in est.items():
        np.testing.assert_allclose(g2.estimate()[k], T, atol=1e-12)


def test_incremental_read_out_equals_the_full_estimate(scene, rng):
    """update() reads only the poses whose iSAM2 delta changed; after every update (odometry,
    loops, local constraints, outlier removal) that equals the full calculateEstimate bit for bit,
    and the returned arrays are read-only copies that later updates leave as they were."""
    import gtsam

    gt, meas, info, loops = scene
    local = sim.simulate_local(gt, rng, 2)
    wrong = sim.false_loops(gt, rng, 2)
    by_j = {}
    for loop in loops + local + wrong:
        by_j.setdefault(loop.j, []).append(loop)
    graph = PoseGraph(BackendConfig())
    graph.add_keyframe(0, gt[0])
    T = gt[0].copy()
    kept = {}
    partial = relinearized = 0
    for k in range(1, len(gt)):
        T = T @ meas[k - 1]
        graph.add_keyframe(k, T, prev_id=k - 1, T_prev_cur=meas[k - 1], information=info)
        for loop in by_j.get(k, []):
            graph.add_loop(loop)
        est = graph.update()
        values = gtsam.utilities.extractPose3(graph._isam.calculateEstimate())
        full = np.tile(np.eye(4), (len(values), 1, 1))
        full[:, :3, :3] = values[:, :9].reshape(-1, 3, 3)
        full[:, :3, 3] = values[:, 9:]
        assert list(est) == list(range(k + 1))
        assert np.array_equal(np.stack([est[i] for i in range(k + 1)]), full)
        assert np.array_equal(graph._estimate_array, full)
        assert not est[k].flags.writeable
        partial += not graph.last_read["full"]
        # Every update adds a keyframe, so iSAM2 re-eliminates at least it; the counts are this update's.
        assert graph.last_update["reeliminated"] >= 1
        relinearized += graph.last_update["relinearized"] > 0
        if k % 40 == 0:
            kept[k] = {i: (T_, T_.copy()) for i, T_ in est.items()}
    for snapshot in kept.values():
        assert all(np.array_equal(a, b) for a, b in snapshot.values())
    assert partial > 0.6 * len(gt), partial  # the rest: loops, relinearisation (every relinearize_skip)
    assert 1 <= relinearized < 0.4 * len(gt), relinearized
    final = graph.finish()
    assert _max_diff(final, graph.batch_solve()) < 3 * graph.cfg.relinearize_threshold


def test_loop_prediction_chi2_is_the_gates_value_and_changes_nothing(scene):
    """PoseGraph.loop_prediction_chi2 (the end-of-run test of a lone loop, LoopDetector.finish) is
    the Mahalanobis distance the gate of update() computes for the same loop, and leaves the graph
    as it was; a loop to a keyframe not optimised yet is an error."""
    gt, meas, info, _ = scene
    graph, est = sim.build_graph(BackendConfig(), gt, meas, info, [])
    wrong = LoopConstraint(5, 60, np.eye(4), np.diag([1e5] * 3 + [1e4] * 3), 90)
    true = LoopConstraint(3, 150, inverse(gt[3]) @ gt[150], np.diag([1e7] * 3 + [1e6] * 3), 200)
    n_log = len(graph.state_dict()["log"])
    chi2 = {id(c): graph.loop_prediction_chi2(c) for c in (wrong, true)}
    assert len(graph.state_dict()["log"]) == n_log and not graph.loops()
    assert _max_diff(graph.estimate(), {k: est[k] for k in range(len(gt))}) == 0.0
    # The wrong loop claims keyframe 60 is where keyframe 5 is, 3.5 m away; the true one corrects
    # 0.47 m of drift, well within what the graph's odometry allows over 147 keyframes.
    assert chi2[id(wrong)] > 20.0 and chi2[id(true)] < 0.2
    for c in (wrong, true):
        g, _ = sim.build_graph(BackendConfig(warm_start_chi2=0.0), gt, meas, info, [])
        g.add_loop(c)
        g.update()
        gate = g.loops()[0]["gate_chi2"]
        assert gate == pytest.approx(chi2[id(c)], rel=1e-6)
    graph.add_keyframe(160, gt[0])
    with pytest.raises(BackendError, match="not been optimised"):
        graph.loop_prediction_chi2(LoopConstraint(0, 160, np.eye(4), None, 50))
