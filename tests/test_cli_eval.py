"""`dynslam eval ate|rpe` and `dynslam compare`: output other tools parse, exit codes, written files."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dynslam.cli import main
from dynslam.evaluation import ate, rpe
from dynslam.evaluation.comparison import legend_names
from dynslam.geometry import make_transform, se3_exp, so3_exp
from dynslam.io.tum import write_trajectory
from dynslam.types import Trajectory

EVO = "evo_tum_trajectories"


def _trajectory(rng, n=120, t0=500.0, name="") -> Trajectory:
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ se3_exp(np.concatenate([rng.normal(0, 0.02, 3), rng.normal(0, 0.02, 3)])))
    return Trajectory(t0 + np.arange(n) / 30.0, np.array(poses), name)


@pytest.fixture
def files(rng, tmp_path):
    """gt.txt and two estimates (noisy + moved, and scaled) in tmp_path."""
    gt = _trajectory(rng)
    est = gt.transformed(make_transform(so3_exp([0.3, -0.2, 1.0]), [1.0, 2.0, -0.5]))
    est.poses[:, :3, 3] += rng.normal(0, 0.01, (len(gt), 3))
    mono = gt.transformed(np.eye(4), scale=0.4)
    paths = {}
    for name, traj in (("gt", gt), ("orb", est), ("mono", mono)):
        paths[name] = str(tmp_path / f"{name}.txt")
        write_trajectory(paths[name], traj)
    return paths


def _run(capsys, *argv):
    """(exit code, stdout, stderr) of the dynslam CLI called in-process."""
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse usage errors and --help
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_ate_json_is_one_object_with_the_fixed_keys(files, capsys):
    code, out, err = _run(capsys, "eval", "ate", files["gt"], files["orb"], "--json")
    assert code == 0, err
    data = json.loads(out)
    assert out.count("\n") == 1
    assert list(data) == ["rmse", "mean", "median", "std", "min", "max", "pairs"]
    expected = ate(files["gt"], files["orb"], align="se3", max_diff=0.02)
    assert data["rmse"] == expected.rmse  # full precision survives JSON
    assert data["pairs"] == 120
    assert 0.01 < data["rmse"] < 0.03  # the 1 cm noise per axis, after SE(3) alignment


def test_ate_options_reach_the_library(files, capsys):
    code, out, _ = _run(capsys, "eval", "ate", files["gt"], files["mono"], "--align", "sim3", "--json")
    assert code == 0
    assert json.loads(out)["rmse"] < 1e-6
    code, out, _ = _run(capsys, "eval", "ate", files["gt"], files["mono"], "--align", "none", "--json")
    assert json.loads(out)["rmse"] > 0.01
    # --offset shifts the estimate's stamps by a whole frame: poses are then compared with the
    # next ground-truth pose, and one pair is lost at the end.
    code, out, _ = _run(capsys, "eval", "ate", files["gt"], files["mono"], "--offset", str(1 / 30), "--json")
    assert json.loads(out)["pairs"] == 119
    code, out, _ = _run(capsys, "eval", "ate", files["gt"], files["mono"], "--max-diff", "0", "--json")
    assert json.loads(out)["pairs"] == 120


def test_rpe_json_keys_and_values(files, capsys):
    code, out, err = _run(capsys, "eval", "rpe", files["gt"], files["mono"], "--delta", "10", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert list(data) == ["trans_rmse", "trans_mean", "trans_median", "trans_max", "rot_rmse_deg", "rot_mean_deg",
                          "rot_median_deg", "rot_max_deg", "pairs"]
    expected = rpe(files["gt"], files["mono"], delta=10)
    assert data == expected.to_dict()
    assert data["pairs"] == 11
    assert data["rot_max_deg"] < 1e-6  # scaling changes no rotation
    code, out, _ = _run(capsys, "eval", "rpe", files["gt"], files["mono"], "--align", "sim3", "--json")
    assert json.loads(out)["trans_rmse"] < 1e-6
    code, out, _ = _run(capsys, "eval", "rpe", files["gt"], files["mono"], "--delta", str(10 / 30),
                        "--delta-unit", "seconds", "--json")
    assert json.loads(out)["pairs"] == 11


def test_human_readable_tables(files, capsys):
    code, out, _ = _run(capsys, "eval", "ate", files["gt"], files["orb"])
    assert code == 0
    rmse = ate(files["gt"], files["orb"]).rmse
    assert f"{rmse:.6f} m" in out and "pairs" in out and "align se3" in out
    code, out, _ = _run(capsys, "eval", "rpe", files["gt"], files["orb"])
    assert code == 0
    assert "trans (m)" in out and "rot (deg)" in out and "119" in out


def test_evo_reference_value_through_the_cli(shared, capsys):
    gt = str(shared(EVO, "fr2_desk_groundtruth.txt"))
    est = str(shared(EVO, "fr2_desk_ORB.txt"))
    code, out, _ = _run(capsys, "eval", "ate", gt, est, "--max-diff", "0.01", "--json")
    data = json.loads(out)
    assert data["pairs"] == 2174
    assert data["rmse"] == pytest.approx(0.008119, abs=5e-7)
    code, out, _ = _run(capsys, "eval", "rpe", gt, est, "--delta", "30", "--max-diff", "0.01", "--json")
    data = json.loads(out)
    assert data["pairs"] == 72
    assert data["trans_rmse"] == pytest.approx(0.007844, abs=5e-7)


def test_bad_input_is_one_line_and_exit_1(files, rng, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 x 0 0 1\n")
    two = tmp_path / "two.txt"
    write_trajectory(str(two), _trajectory(rng, 2))
    late = tmp_path / "late.txt"
    write_trajectory(str(late), _trajectory(rng, 50, t0=9000.0))
    cases = [
        (["eval", "ate", str(tmp_path / "missing.txt"), files["orb"]], "file not found"),
        (["eval", "ate", files["gt"], str(bad)], f"{bad}:2"),
        (["eval", "rpe", files["gt"], str(two)], "at least 3"),
        (["eval", "ate", files["gt"], str(late)], "no matching timestamps"),
        (["eval", "rpe", files["gt"], files["orb"], "--delta", "500"], "leaves no pose pair among its 120 matched "
                                                                           "poses (use a smaller delta)"),
        # Too small in seconds: no two poses ~1 ms apart, the poses are 1/30 s apart.
        (["eval", "rpe", files["gt"], files["orb"], "--delta", "0.001", "--delta-unit", "seconds"],
         "(use a larger delta: the matched poses are 0.0333 s apart (median))"),
        # A bad ground truth stops the comparison (bad estimates do not: see the test below).
        (["compare", str(bad), files["orb"], "--out", str(tmp_path / "c")], f"{bad}:2"),
    ]
    for argv, fragment in cases:
        code, out, err = _run(capsys, *argv)
        assert code == 1, argv
        assert err.count("\n") == 1 and err.startswith("dynslam: error: "), err
        assert fragment in err, (fragment, err)
        assert "Traceback" not in err and out == ""


def test_usage_errors_exit_2(files, capsys):
    for argv in (["eval"], ["eval", "ate", files["gt"]], ["eval", "ate", files["gt"], files["orb"], "--align", "x"],
                 ["eval", "ate", files["gt"], files["orb"], "--max-diff", "-1"],
                 ["eval", "ate", files["gt"], files["orb"], "--offset", "nan"],
                 ["eval", "rpe", files["gt"], files["orb"], "--delta", "1.5"],
                 ["eval", "rpe", files["gt"], files["orb"], "--delta", "0"],
                 ["compare", files["gt"], files["orb"]]):
        code, _, err = _run(capsys, *argv)
        assert code == 2, argv
        assert "usage:" in err


def test_help_texts(capsys):
    for argv, words in ((["eval", "--help"], "evo"), (["eval", "ate", "--help"], "--max-diff"),
                        (["eval", "rpe", "--help"], "--delta-unit"), (["compare", "--help"], "ate_error.png")):
        code, out, _ = _run(capsys, *argv)
        assert code == 0 and words in out


def test_compare_writes_tables_and_plots(files, tmp_path, capsys):
    out_dir = tmp_path / "cmp"
    code, out, err = _run(capsys, "compare", files["gt"], files["orb"], files["mono"], "--out", str(out_dir),
                          "--align", "sim3")
    assert code == 0, err
    assert sorted(os.listdir(out_dir)) == ["ate_error.png", "paths.png", "table.csv", "table.md", "xyz.png"]
    with open(out_dir / "table.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == ["orb", "mono"]
    for row, name in zip(rows, ("orb", "mono")):
        a = ate(files["gt"], files[name], align="sim3")
        r = rpe(files["gt"], files[name], align="sim3")
        assert float(row["ate_rmse"]) == a.rmse
        assert int(row["ate_pairs"]) == a.pairs
        assert float(row["rpe_trans_rmse"]) == r.trans_rmse
        assert float(row["rpe_rot_rmse_deg"]) == r.rot_rmse_deg
        assert row["file"] == files[name]
    assert float(rows[1]["scale"]) == pytest.approx(2.5, rel=1e-9)
    md = (out_dir / "table.md").read_text()
    assert "| orb |" in md and "| mono |" in md and "alignment sim3" in md
    assert md in out  # the table is printed too
    for png in ("paths.png", "xyz.png", "ate_error.png"):
        data = (out_dir / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        _check_png_has_content(out_dir / png)


def _check_png_has_content(path):
    import cv2

    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 500
    # Not a blank canvas: lines of several colours (ground truth grey, tab10 blue/orange).
    colourful = np.abs(img.astype(int) - img.mean(axis=2, keepdims=True)).max(axis=2) > 40
    assert colourful.sum() > 500


def test_legend_names_from_file_names():
    assert legend_names(["/a/orb.txt", "/b/dvo.txt"]) == ["orb", "dvo"]
    assert legend_names(["/x/run1/traj.txt", "/x/run2/traj.txt"]) == ["run1/traj", "run2/traj"]
    assert legend_names(["/x/t.txt", "/x/t.txt"]) == ["t #1", "t #2"]
    assert legend_names(["a/t.txt", "b/t.txt", "b/t.txt"]) == ["a/t", "b/t #1", "b/t #2"]


def test_plot_functions_write_pngs(files, tmp_path):
    from dynslam.evaluation import plot_errors, plot_trajectories, plot_xyz
    from dynslam.io.tum import read_trajectory

    gt = read_trajectory(files["gt"])
    res = ate(gt, read_trajectory(files["orb"]))
    for fn, args in ((plot_trajectories, (gt, [res, read_trajectory(files["mono"])])),
                     (plot_xyz, (gt, [res])), (plot_errors, (res,))):
        path = tmp_path / f"{fn.__name__}.png"
        assert fn(*args, path) == str(path)
        _check_png_has_content(path)
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())  # written atomically


def test_console_script_exit_codes(files):
    """The installed entry point (python -m dynslam), not only main()."""
    ok = subprocess.run([sys.executable, "-m", "dynslam", "eval", "ate", files["gt"], files["orb"], "--json"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and json.loads(ok.stdout)["pairs"] == 120
    bad = subprocess.run([sys.executable, "-m", "dynslam", "eval", "ate", files["gt"], "/nonexistent.txt"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1


def test_compare_with_bad_estimates_compares_the_others_and_names_each_bad_one(files, tmp_path, capsys):
    """Comparing five runs, one unreadable and one too short: the good ones are in the table and the
    plots, each bad one is listed with its reason and is one error line; the exit status is 1."""
    broken, short = tmp_path / "broken.txt", tmp_path / "short.txt"
    broken.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 nan 0 0 0 1\n")
    short.write_text("1.0 0 0 0 0 0 0 1\n")
    out_dir = tmp_path / "cmp"
    code, out, err = _run(capsys, "compare", files["gt"], files["orb"], str(broken), files["mono"], str(short),
                          "--out", str(out_dir))
    assert code == 1
    lines = err.strip().splitlines()
    assert lines == [f"dynslam: error: {broken}:2: row has a NaN or infinite value (expected 8 finite numbers)",
                     f"dynslam: error: {short}: 1 poses, at least 3 are needed to evaluate"], err
    with open(out_dir / "table.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == ["orb", "mono", "broken", "short"]
    assert float(rows[0]["ate_rmse"]) == ate(files["gt"], files["orb"]).rmse and rows[0]["error"] == ""
    assert rows[2]["ate_rmse"] == "" and rows[2]["file"] == str(broken) and "row has a NaN" in rows[2]["error"]
    md = (out_dir / "table.md").read_text()
    assert "| orb |" in md and "| mono |" in md and "Not evaluated (2 of 4 estimates):" in md
    assert f"- short: {short}: 1 poses" in md and md in out
    _check_png_has_content(out_dir / "paths.png")
    # Every estimate bad: nothing to compare, nothing written, one line per estimate.
    code, out, err = _run(capsys, "compare", files["gt"], str(short), str(broken), "--out", str(tmp_path / "none"))
    assert code == 1 and not (tmp_path / "none").exists()
    assert err.strip().splitlines() == [f"dynslam: error: {broken}:2: row has a NaN or infinite value (expected 8 "
                                        "finite numbers)", f"dynslam: error: {short}: 1 poses, at least 3 are "
                                        "needed to evaluate"]


@pytest.mark.parametrize("factor, unit", [(1e9, "nanoseconds"), (1e6, "microseconds"), (1e3, "milliseconds")])
def test_no_matching_timestamps_names_a_trajectory_in_other_time_units(files, tmp_path, capsys, factor, unit):
    from dynslam.io.tum import read_trajectory

    traj = read_trajectory(files["orb"])
    ns = tmp_path / "ns.txt"
    write_trajectory(str(ns), Trajectory(np.round(traj.timestamps * factor), traj.poses, "ns"))
    for argv in ([files["gt"], str(ns)], [str(ns), files["gt"]]):
        code, out, err = _run(capsys, "eval", "ate", *argv)
        assert code == 1 and err.count("\n") == 1
        assert err.rstrip().endswith(f"; {ns}'s timestamps look like {unit} (expected seconds: divide them by "
                                     f"1e{int(np.log10(factor))})"), err
    late = tmp_path / "late.txt"  # merely another time: no hint
    write_trajectory(str(late), Trajectory(traj.timestamps + 5000.0, traj.poses, "late"))
    code, out, err = _run(capsys, "eval", "ate", files["gt"], str(late))
    assert code == 1 and "look like" not in err and err.rstrip().endswith("(offset 0.0 s)")


def test_ground_truth_that_covers_part_of_the_estimate_is_said(rng, tmp_path, capsys):
    """Ground truth over the first half only: the numbers are evo's (the matched half, aligned on
    itself), and the table says how many of the estimate's poses that is (the pair count alone did
    not say that half of the run was not evaluated). --json keeps its fixed keys."""
    gt = _trajectory(rng, n=120)
    half = Trajectory(gt.timestamps[:60], gt.poses[:60], "half")
    est = gt.transformed(make_transform(so3_exp([0.1, 0.2, -0.3]), [0.5, 0.0, 1.0]))
    est.poses[:, :3, 3] += rng.normal(0, 0.01, (len(gt), 3))
    paths = {name: str(tmp_path / f"{name}.txt") for name in ("half", "est", "gt")}
    for name, traj in (("half", half), ("est", est), ("gt", gt)):
        write_trajectory(paths[name], traj)
    first = Trajectory(est.timestamps[:60], est.poses[:60], "first")
    code, out, _ = _run(capsys, "eval", "ate", paths["half"], paths["est"])
    assert code == 0 and f"{ate(half, first).rmse:.6f} m" in out
    assert ("60  (60 of the estimate's 120 poses have a ground-truth pose within 0.02 s; the other 60 are not "
            "evaluated)") in out
    code, out, _ = _run(capsys, "eval", "rpe", paths["half"], paths["est"])
    assert code == 0 and "59  (60 of the estimate's 120 poses have a ground-truth pose" in out
    code, out, _ = _run(capsys, "eval", "ate", paths["half"], paths["est"], "--json")
    assert set(json.loads(out)) == {"rmse", "mean", "median", "std", "min", "max", "pairs"}
    code, out, _ = _run(capsys, "eval", "ate", paths["gt"], paths["est"])  # full cover: no note
    assert code == 0 and "not evaluated" not in out
