"""dynslam.io: TUM list files, rgb-depth association, intrinsics, lazy sequences, trajectory
files and atomic writes.

The association is checked against a brute-force transcription of the rule in TUM's
associate.py (all pairs within max_difference, sorted by difference, taken greedily while both
ends are free), on random timestamps and on quantised ones that force ties.
"""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from dynslam.errors import BadFrameError, InputError, OutputError
from dynslam.geometry import se3_exp
from dynslam.io import files, tum
from dynslam.io.tum import (
    INTRINSICS_PRESETS,
    TumSequence,
    associate,
    read_associations,
    read_file_list,
    read_trajectory,
    write_associations,
    write_camera_yaml,
    write_file_list,
    write_trajectory,
)
from dynslam.types import CameraIntrinsics, Trajectory

FR1 = ("rgbd_dataset_freiburg1_rpy",)


# ---- helpers that build sequences in tmp_path --------------------------------------------------

def make_sequence(folder, n=4, size=(48, 64), dt=1.0 / 30, depth_shift=0.004, with_files=True,
                  associations=False, rng=None):
    """A tiny TUM-layout sequence: rgb.txt, depth.txt (depth stamped slightly later), images."""
    import cv2

    rng = rng or np.random.default_rng(0)
    os.makedirs(folder / "rgb", exist_ok=True)
    os.makedirs(folder / "depth", exist_ok=True)
    t = 1000.0 + np.arange(n) * dt
    rgb = [(ti, f"rgb/{ti:.6f}.png") for ti in t]
    depth = [(ti + depth_shift, f"depth/{ti + depth_shift:.6f}.png") for ti in t]
    write_file_list(str(folder / "rgb.txt"), rgb, "color images")
    write_file_list(str(folder / "depth.txt"), depth, "depth maps")
    if associations:
        write_associations(str(folder / "associations.txt"),
                           [(a[0], a[1], b[0], b[1]) for a, b in zip(rgb, depth)])
    if with_files:
        h, w = size
        for (_, r), (_, d) in zip(rgb, depth):
            cv2.imwrite(str(folder / r), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
            cv2.imwrite(str(folder / d), rng.integers(1, 20000, (h, w), dtype=np.uint16))
    cam = CameraIntrinsics(50.0, 50.0, size[1] / 2 - 0.5, size[0] / 2 - 0.5, size[1], size[0])
    write_camera_yaml(str(folder / "camera.yaml"), cam)
    return folder, rgb, depth


def random_trajectory(rng, n=50, decimals=6):
    t = np.round(np.sort(rng.uniform(0, 100, n)) + 1.3e9, decimals)
    poses = np.array([se3_exp(rng.normal(size=6) * [1, 1, 1, 3, 3, 3]) for _ in range(n)])
    return Trajectory(t, poses, "random")


# ---- list files ---------------------------------------------------------------------------------

def test_read_file_list_skips_comments_and_blank_lines_and_accepts_commas_tabs_crlf(tmp_path):
    path = tmp_path / "rgb.txt"
    path.write_bytes(b"\xef\xbb\xbf# color images\r\n# timestamp filename\r\n\r\n"
                     b"1.000000 rgb/1.png\r\n  \r\n2.5,rgb/2.png\r\n3.25\trgb/3.png extra columns\r\n")
    assert read_file_list(str(path)) == [(1.0, "rgb/1.png"), (2.5, "rgb/2.png"), (3.25, "rgb/3.png")]


def test_file_list_and_associations_round_trip(tmp_path, rng):
    t = np.sort(rng.uniform(1e9, 1e9 + 100, 30)).round(6)
    entries = [(float(x), f"rgb/{x:.6f}.png") for x in t]
    write_file_list(str(tmp_path / "l.txt"), entries, "header")
    assert read_file_list(str(tmp_path / "l.txt")) == entries
    rows = [(a, f, a + 0.01, f.replace("rgb", "depth")) for a, f in entries]
    write_associations(str(tmp_path / "a.txt"), rows)
    back = read_associations(str(tmp_path / "a.txt"))
    assert [(r[1], r[3]) for r in back] == [(r[1], r[3]) for r in rows]
    np.testing.assert_allclose([r[2] for r in back], [r[2] for r in rows], atol=1e-6)


# ---- association ----------------------------------------------------------------------------

def tum_associate_reference(first, second, max_difference, offset):
    """TUM associate.py's rule, written out over all pairs (O(n*m)), on timestamp values."""
    first_keys, second_keys = list(first), list(second)
    potential = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys
                 if abs(a - (b + offset)) < max_difference]
    potential.sort()
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


@pytest.mark.parametrize("trial", range(12))
def test_associate_matches_tums_rule_on_random_timestamps(rng, trial):
    n, m = rng.integers(1, 80, size=2)
    quantised = trial % 3 == 0  # multiples of 5 ms: many equal differences, ties must break as TUM's
    step = 0.005 if quantised else None
    first = np.unique(rng.uniform(0, 2, n) if not quantised else rng.integers(0, 400, n) * step)
    second = np.unique(rng.uniform(0, 2, m) if not quantised else rng.integers(0, 400, m) * step)
    max_difference = float(rng.choice([0.005, 0.01, 0.02, 0.05, 0.2]))
    offset = float(rng.choice([0.0, 0.0, 0.01, -0.03]))
    pairs = associate(first, second, max_difference, offset)
    got = [(first[i], second[j]) for i, j in pairs]
    assert got == tum_associate_reference(first, second, max_difference, offset)
    # One-to-one, sorted by the first index.
    assert len({i for i, _ in pairs}) == len(pairs) == len({j for _, j in pairs})
    assert [i for i, _ in pairs] == sorted(i for i, _ in pairs)


def test_associate_is_strict_at_max_difference_and_handles_empty_inputs():
    assert associate(np.array([0.0, 1.0]), np.array([0.02, 1.0]), 0.02) == [(1, 1)]
    assert associate(np.array([]), np.array([1.0]), 0.02) == []
    assert associate(np.array([1.0]), np.array([1.0]), 0.0) == []
    # The greedy rule: the closest pair wins even if it leaves another frame without a partner.
    assert associate(np.array([0.0, 0.012]), np.array([0.010]), 0.02) == [(1, 0)]


def test_sequence_without_associations_file_uses_tum_association(tmp_path):
    folder, rgb, depth = make_sequence(tmp_path / "seq", n=6, with_files=False)
    seq = TumSequence(str(folder))
    assert len(seq) == 6
    assert [r.rgb_file for r in seq.records] == [f for _, f in rgb]
    assert [r.depth_file for r in seq.records] == [f for _, f in depth]
    assert seq.records[2].rgb_listed == f"rgb.txt line {2 + 3}"  # two header lines, 1-based
    # A depth clock 30 ms late: no pairs at 0.02 s, all of them with the offset.
    folder, _, _ = make_sequence(tmp_path / "late", n=5, dt=0.1, depth_shift=0.03, with_files=False)
    with pytest.raises(InputError, match="no rgb/depth pairs within 0.02 s"):
        TumSequence(str(folder))
    assert len(TumSequence(str(folder), offset=-0.03)) == 5
    assert len(TumSequence(str(folder), max_difference=0.05)) == 5


def test_associations_file_is_preferred_when_present(tmp_path):
    folder, rgb, depth = make_sequence(tmp_path / "seq", n=5, with_files=False, associations=True)
    # Drop one row from associations.txt: the sequence must follow the file, not re-associate.
    lines = (folder / "associations.txt").read_text().splitlines()
    (folder / "associations.txt").write_text("\n".join(lines[:2] + lines[3:]) + "\n")
    assert len(TumSequence(str(folder))) == 4
    assert len(TumSequence(str(folder), use_associations=False)) == 5


def test_shared_tum_associations_agree_with_our_association(shared):
    folder = shared(*FR1)
    from_file = TumSequence(str(folder))
    recomputed = TumSequence(str(folder), use_associations=False)
    assert len(from_file) == len(recomputed) == 240
    assert [(r.rgb_file, r.depth_file) for r in from_file.records] == \
        [(r.rgb_file, r.depth_file) for r in recomputed.records]


# ---- intrinsics -----------------------------------------------------------------------------

@pytest.mark.parametrize("name, preset", [
    ("rgbd_dataset_freiburg1_rpy", "freiburg1"),
    ("rgbd_dataset_freiburg2_desk_with_person", "freiburg2"),
    ("rgbd_dataset_freiburg3_walking_xyz", "freiburg3"),
    ("fr3_sitting_static", "freiburg3"),
    ("FR1_desk", "freiburg1"),
    ("rgbd_bonn_balloon", "bonn"),
    ("my_kitchen", "ros_default"),
])
def test_intrinsics_preset_from_the_folder_name(tmp_path, name, preset):
    folder = tmp_path / name
    folder.mkdir()
    cam, source = tum.intrinsics_for_sequence(str(folder))
    assert cam == INTRINSICS_PRESETS[preset]
    assert preset in source


def test_intrinsics_of_dot_use_the_real_folder_name(tmp_path, monkeypatch):
    folder = tmp_path / "rgbd_dataset_freiburg2_xyz"
    folder.mkdir()
    monkeypatch.chdir(folder)
    assert tum.intrinsics_for_sequence(".")[0] == INTRINSICS_PRESETS["freiburg2"]


def test_published_calibrations():
    fr1 = INTRINSICS_PRESETS["freiburg1"]
    assert (fr1.fx, fr1.fy, fr1.cx, fr1.cy, fr1.depth_factor) == (517.3, 516.5, 318.6, 255.3, 5000.0)
    ros = INTRINSICS_PRESETS["ros_default"]
    assert (ros.fx, ros.fy, ros.cx, ros.cy) == (525.0, 525.0, 319.5, 239.5)


def test_camera_yaml_overrides_the_name_and_a_preset_overrides_both(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg3_x"
    folder.mkdir()
    make_sequence(folder, n=2, with_files=False)
    cam = CameraIntrinsics(600.0, 601.0, 31.5, 23.5, 64, 48, 1000.0)
    write_camera_yaml(str(folder / "camera.yaml"), cam)
    seq = TumSequence(str(folder))
    assert seq.intrinsics == cam and "camera.yaml" in seq.intrinsics_source
    assert TumSequence(str(folder), intrinsics="freiburg1").intrinsics == INTRINSICS_PRESETS["freiburg1"]
    assert TumSequence(str(folder), depth_factor=5000).intrinsics.depth_factor == 5000.0
    with pytest.raises(InputError, match="unknown camera preset 'freiburg9'"):
        TumSequence(str(folder), intrinsics="freiburg9")


# ---- frames --------------------------------------------------------------------------------

def test_frames_are_read_lazily(tmp_path, monkeypatch):
    folder = tmp_path / "long"
    folder.mkdir()
    n = 20000
    t = 1.0 + np.arange(n) / 30.0
    write_file_list(str(folder / "rgb.txt"), [(x, f"rgb/{k}.png") for k, x in enumerate(t)], "rgb")
    write_file_list(str(folder / "depth.txt"), [(x + 0.001, f"depth/{k}.png") for k, x in enumerate(t)], "depth")
    reads = []
    real_fromfile = np.fromfile
    monkeypatch.setattr(np, "fromfile", lambda path, *a, **k: reads.append(path) or real_fromfile(path, *a, **k))
    seq = TumSequence(str(folder))
    assert len(seq) == n and reads == []
    assert seq.frame_name(12345) == "12345"
    with pytest.raises(BadFrameError) as err:
        seq.frame(12345)  # only now is an image file touched (and it is missing)
    assert err.value.index == 12345 and err.value.kind == "missing"
    assert reads == [os.path.join(str(folder), "rgb/12345.png")]


def test_frame_pixels_units_and_colour_order(tmp_path):
    import cv2

    folder, rgb, depth = make_sequence(tmp_path / "seq", n=3)
    seq = TumSequence(str(folder))
    f = seq[1]
    bgr = cv2.imread(str(folder / rgb[1][1]))
    raw = cv2.imread(str(folder / depth[1][1]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(f.rgb, bgr[..., ::-1])
    assert f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, raw / 5000.0, rtol=1e-7)
    assert f.index == 1 and f.timestamp == pytest.approx(rgb[1][0])
    assert seq[-1].index == 2
    with pytest.raises(IndexError):
        seq[3]
    assert [fr.index for fr in seq] == [0, 1, 2]


def test_shared_frame_and_groundtruth(shared):
    import cv2

    folder = shared(*FR1)
    seq = TumSequence(str(folder))
    assert seq.intrinsics == INTRINSICS_PRESETS["freiburg1"]
    f = seq.frame(0)
    assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    raw = cv2.imread(f.depth_path, cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(f.depth, raw.astype(np.float32) / np.float32(5000.0))
    gt = seq.groundtruth
    assert len(gt) == 2742
    # First ground-truth row, as published: 1305031225.9334 1.3357 0.6698 1.6180 ...
    assert gt.timestamps[0] == 1305031225.9334
    np.testing.assert_allclose(gt.poses[0, :3, 3], [1.3357, 0.6698, 1.6180])
    poses, valid = seq.groundtruth_at()
    assert valid.all() and poses.shape == (240, 4, 4)
    # At a ground-truth timestamp the interpolated pose is the sample itself.
    at, ok = seq.groundtruth_at(gt.timestamps[500:501])
    assert ok[0] and np.array_equal(at[0], gt.poses[500])


# ---- trajectories ---------------------------------------------------------------------------

def test_trajectory_round_trip_to_1e9(tmp_path, rng):
    traj = random_trajectory(rng)
    path = str(tmp_path / "traj.txt")
    write_trajectory(path, traj, header="estimated by dynslam\nsecond header line")
    text = open(path).read()
    assert text.startswith("# estimated by dynslam\n# second header line\n# timestamp tx ty tz qx qy qz qw\n")
    back = read_trajectory(path)
    assert back.name == "traj"
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)  # microsecond stamps, as TUM's
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-9)
    # Finer timestamps are written to the microsecond, like rgb.txt/depth.txt.
    fine = random_trajectory(rng, decimals=12)
    write_trajectory(path, fine)
    np.testing.assert_allclose(read_trajectory(path).timestamps, fine.timestamps, rtol=0, atol=5.1e-7)


def test_trajectory_reader_accepts_commas_tabs_blank_lines_and_unnormalised_quaternions(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# comment\n\n1.0,0,0,0,0,0,0,2\n   \n2.0\t1\t2\t3\t0\t0\t1\t1\n# trailing comment\n")
    traj = read_trajectory(str(path))
    assert len(traj) == 2
    np.testing.assert_allclose(traj.poses[0], np.eye(4))
    np.testing.assert_allclose(traj.poses[1, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(traj.poses[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_trajectory_repeated_timestamps_are_allowed_but_not_decreasing(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    assert len(read_trajectory(str(path))) == 3
    with pytest.raises(InputError, match="duplicate"):
        read_trajectory(str(path), allow_duplicates=False)
    path.write_text("1 0 0 0 0 0 0 1\n3 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError) as err:
        read_trajectory(str(path))
    assert err.value.line == 3 and "before the previous one" in str(err.value)


def test_shared_trajectory_files_round_trip(shared, tmp_path):
    folder = shared("evo_tum_trajectories")
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".txt"):
            continue
        traj = read_trajectory(str(folder / name))
        out = str(tmp_path / name)
        write_trajectory(out, traj)
        back = read_trajectory(out)
        np.testing.assert_array_equal(back.timestamps, traj.timestamps)
        np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-12)


# ---- atomic writes --------------------------------------------------------------------------

def test_atomic_write_keeps_the_old_file_when_interrupted(tmp_path):
    path = tmp_path / "out.txt"
    files.write_text(str(path), "old\n")
    with pytest.raises(RuntimeError):
        with files.atomic_open(str(path)) as fh:
            fh.write("half of the new")
            raise RuntimeError("killed")
    assert path.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["out.txt"]  # no temporary file left behind
    files.write_json(str(path), {"a": 1})
    assert path.read_text() == '{\n  "a": 1\n}\n'


def test_atomic_write_permissions_and_errors(tmp_path):
    path = tmp_path / "new" / "out.txt"  # the folder is created
    files.write_text(str(path), "x")
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask
    with pytest.raises(OutputError, match="is a folder"):
        files.write_text(str(tmp_path / "new"), "x")
    with pytest.raises(ValueError):
        with files.atomic_open(str(path), "a"):
            pass


def test_write_png_round_trip(tmp_path):
    import cv2

    img = (np.arange(48 * 64, dtype=np.uint32).reshape(48, 64) * 7 % 65536).astype(np.uint16)
    files.write_png(str(tmp_path / "d.png"), img)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED), img)
    with pytest.raises(OutputError, match="could not encode PNG"):
        files.write_png(str(tmp_path / "bad.png"), np.zeros((4, 4, 2), np.float64))


def test_camera_yaml_with_quoted_numbers_and_default_depth_factor(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text('fx: "600.5"\nfy: 601\ncx: 320\ncy: 240.5\nwidth: 640.0\nheight: "480"\n')
    cam = tum.read_camera_yaml(str(path))
    assert cam == CameraIntrinsics(600.5, 601.0, 320.0, 240.5, 640, 480, 5000.0)
    assert isinstance(cam.width, int) and isinstance(cam.height, int)


def test_frames_compare_by_identity_and_trajectories_by_value():
    from dynslam.types import RGBDFrame

    frame = RGBDFrame(0, 0.0, np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32))
    twin = RGBDFrame(0, 0.0, frame.rgb, frame.depth)
    assert frame in [frame] and twin not in [frame]  # the generated == would raise on arrays
    a = Trajectory(np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)), "a")
    b = Trajectory(np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)), "b")
    assert a == b and not (a != b)
    b.poses[1, 0, 3] = 1e-12
    assert a != b


def test_true_masks(tmp_path):
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=2, size=(48, 64))
    seq = TumSequence(str(folder))
    assert not seq.has_true_masks
    os.makedirs(folder / "masks")
    mask = np.zeros((48, 64), np.uint8)
    mask[10:20, 5:30] = 255
    cv2.imwrite(seq.mask_path(0), mask)
    assert seq.has_true_masks
    np.testing.assert_array_equal(seq.true_mask(0), mask > 0)
    with pytest.raises(BadFrameError) as err:
        seq.true_mask(1)
    assert err.value.kind == "missing" and err.value.index == 1
    cv2.imwrite(seq.mask_path(1), np.zeros((24, 32), np.uint8))
    with pytest.raises(BadFrameError, match="mask is 32x24, expected 64x48"):
        seq.true_mask(1)


def test_line_numbers_count_newlines_only(tmp_path):
    # A form feed or U+2028 inside a line must not shift the line numbers in messages.
    path = tmp_path / "rgb.txt"
    path.write_text("# header \x0c with a form feed\n1.0 rgb/a\u2028b.png\nbad\n", encoding="utf-8")
    with pytest.raises(InputError) as err:
        read_file_list(str(path))
    assert err.value.line == 3


def test_colour_images_of_every_layout_read_as_rgb(tmp_path, rng):
    """8-bit RGB PNGs (decoded in RGB order by libpng), grey, RGBA, JPEG: the same HxWx3 RGB as
    OpenCV's own decode + conversion; 16-bit colour is refused."""
    import cv2

    bgr = rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
    rgb = bgr[..., ::-1]
    cases = {"rgb.png": (bgr, rgb), "grey.png": (bgr[..., 0], np.repeat(bgr[..., :1], 3, axis=2)),
             "rgba.png": (np.dstack([bgr, bgr[..., :1]]), rgb)}
    for name, (img, expected) in cases.items():
        path = str(tmp_path / name)
        assert cv2.imwrite(path, img)
        out = tum.read_rgb(path, (24, 32))
        assert out.dtype == np.uint8 and out.shape == (24, 32, 3) and out.flags.c_contiguous
        np.testing.assert_array_equal(out, expected)
    jpg = str(tmp_path / "c.jpg")
    cv2.imwrite(jpg, bgr)
    np.testing.assert_array_equal(tum.read_rgb(jpg), cv2.cvtColor(cv2.imread(jpg), cv2.COLOR_BGR2RGB))
    wide = str(tmp_path / "c16.png")
    cv2.imwrite(wide, bgr.astype(np.uint16) * 257)
    with pytest.raises(BadFrameError, match="colour image is uint16, expected 8-bit") as err:
        tum.read_rgb(wide)
    assert err.value.kind == "format"
