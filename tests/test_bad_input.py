"""Bad input gets a one-line DynSlamError naming the file (and line) and what was expected.

Every case builds its broken input in tmp_path from a small valid sequence. Problems of the whole
sequence raise InputError when it is opened (or validated); problems of one frame raise
BadFrameError (an InputError) with .kind and .index, so the pipeline can skip or stop.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from dynslam.errors import BadFrameError, DynSlamError, InputError
from dynslam.io.tum import (
    TumSequence,
    read_camera_yaml,
    read_file_list,
    read_trajectory,
    validate_sequence,
    write_file_list,
)
try:  # the tiny-sequence builder lives with the io tests
    from tests.test_io import make_sequence
except ImportError:  # pragma: no cover - pytest run with tests/ (not the checkout) on sys.path
    from test_io import make_sequence

H, W = 48, 64


def check_message(exc: DynSlamError, path, *words, line: int | None = None):
    text = str(exc)
    assert "\n" not in text, text
    assert str(path) in text, text
    if line is not None:
        assert f"{path}:{line}:" in text, text
        assert exc.line == line
    for word in words:
        assert word in text, text


@pytest.fixture
def seq_dir(tmp_path):
    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    return folder


def image_path(folder, kind: str, index: int):
    return folder / TumSequence(str(folder)).records[index].__getattribute__(f"{kind}_file")


# ---- the sequence as a whole ----------------------------------------------------------------

def test_missing_sequence_folder(tmp_path):
    path = tmp_path / "nowhere"
    with pytest.raises(InputError) as err:
        TumSequence(str(path))
    check_message(err.value, path, "sequence folder not found", "expected a folder with rgb.txt and depth.txt")


def test_sequence_folder_that_is_a_file(tmp_path):
    path = tmp_path / "file.txt"
    path.write_text("x")
    with pytest.raises(InputError) as err:
        TumSequence(str(path))
    check_message(err.value, path, "is not a folder")


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
def test_missing_list_file(seq_dir, name):
    os.remove(seq_dir / name)
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, seq_dir / name, "file not found", "needs rgb.txt and depth.txt")


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
def test_empty_list(seq_dir, name):
    (seq_dir / name).write_text("# color images\n# timestamp filename\n\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, seq_dir / name, "no entries", "expected lines 'timestamp filename'")


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
@pytest.mark.parametrize("problem", ["duplicate", "decreasing"])
def test_non_monotonic_or_duplicate_timestamps(seq_dir, name, problem):
    entries = read_file_list(str(seq_dir / name))
    if problem == "duplicate":
        entries[2] = (entries[1][0], entries[2][1])
    else:
        entries[1], entries[2] = entries[2], entries[1]
    write_file_list(str(seq_dir / name), entries, "broken")  # 2 header lines: entry 2 is line 5
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    expected = "duplicate timestamp" if problem == "duplicate" else "before the previous one"
    check_message(err.value, seq_dir / name, expected, "timestamps must increase", line=5)


def test_malformed_list_rows(seq_dir):
    path = seq_dir / "rgb.txt"
    path.write_text("# header\n1000.0 rgb/a.png\nrgb/b.png\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "expected 'timestamp filename'", line=3)
    path.write_text("1000.0 rgb/a.png\nabc rgb/b.png\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "expected a timestamp in seconds", line=2)
    path.write_text("1000.0 rgb/a.png\nnan rgb/b.png\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "not a finite number", line=2)


def test_binary_list_file(seq_dir):
    (seq_dir / "depth.txt").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, seq_dir / "depth.txt", "not a text file")


def test_no_pairs_within_the_association_tolerance(tmp_path):
    folder, _, _ = make_sequence(tmp_path / "seq", n=4, dt=0.1, depth_shift=0.05, with_files=False)
    with pytest.raises(InputError) as err:
        TumSequence(str(folder))
    check_message(err.value, folder / "rgb.txt", "no rgb/depth pairs within 0.02 s", "depth.txt spans")


def test_colour_images_without_depth_are_counted_in_a_warning(tmp_path):
    folder, _, depth = make_sequence(tmp_path / "seq", n=6)
    write_file_list(str(folder / "depth.txt"), depth[:4], "depth maps")  # the last 2 colour images pair nothing
    seq = TumSequence(str(folder))
    assert len(seq) == 4 and seq.unpaired_rgb == 2
    check = validate_sequence(seq, check_images=False, on_bad_frame="report")
    assert check.warnings == (f"{folder / 'rgb.txt'}: 2 of 6 colour images have no depth image within 0.02 s "
                              "and are not used",)


def test_malformed_associations_file(seq_dir):
    path = seq_dir / "associations.txt"
    path.write_text("1000.0 rgb/a.png 1000.0\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "expected 't_rgb rgb_file t_depth depth_file'", line=1)
    path.write_text("1.0 rgb/a.png 1.0 depth/a.png\n2.0 rgb/b.png 0.5 depth/b.png\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "depth timestamp", line=2)


# ---- ground truth ---------------------------------------------------------------------------

GOOD_ROW = "1000.0 0.1 0.2 0.3 0 0 0 1"


@pytest.mark.parametrize("row, expected", [
    ("1000.1 0.1 nan 0.3 0 0 0 1", "NaN or infinite"),
    ("1000.1 0.1 0.2 0.3 0 0 inf 1", "NaN or infinite"),
    ("1000.1 0.1 0.2 0.3 0 0 1", "expected 8 columns"),
    ("1000.1 0.1 0.2 0.3 0 0 0 1 7", "expected 8 columns"),
    ("1000.1 0.1 0.2 0.3 0 0 zero 1", "expected 8 numbers"),
    ("1000.1 0.1 0.2 0.3 0 0 0 0", "quaternion qx qy qz qw has length 0"),
    ("999.0 0.1 0.2 0.3 0 0 0 1", "before the previous one"),
])
def test_bad_groundtruth_rows(seq_dir, row, expected):
    path = seq_dir / "groundtruth.txt"
    path.write_text(f"# ground truth\n{GOOD_ROW}\n\n{row}\n")
    seq = TumSequence(str(seq_dir))  # ground truth is read when first needed
    with pytest.raises(InputError) as err:
        seq.groundtruth
    check_message(err.value, path, expected, line=4)
    with pytest.raises(InputError):
        validate_sequence(seq, check_images=False)


def test_huge_but_finite_quaternion_is_normalised(seq_dir):
    path = seq_dir / "groundtruth.txt"
    path.write_text(f"{GOOD_ROW}\n1000.1 0 0 0 1e300 1e300 1e300 1e300\n")
    traj = read_trajectory(str(path))
    assert np.isfinite(traj.poses).all()
    np.testing.assert_allclose(traj.poses[1, :3, :3] @ traj.poses[1, :3, :3].T, np.eye(3), atol=1e-12)


def test_empty_groundtruth(seq_dir):
    (seq_dir / "groundtruth.txt").write_text("# nothing here\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir)).groundtruth
    check_message(err.value, seq_dir / "groundtruth.txt", "no poses")


def test_groundtruth_that_misses_the_frames_is_a_warning(seq_dir):
    (seq_dir / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n6.0 0 0 0 0 0 0 1\n")
    check = validate_sequence(str(seq_dir))
    assert check.groundtruth_poses == 2 and check.groundtruth_coverage == 0.0
    assert any("no frame lies within the ground truth" in w for w in check.warnings)


# ---- one bad frame ----------------------------------------------------------------------------

def frame_error(folder, index=1, **kwargs) -> BadFrameError:
    seq = TumSequence(str(folder))
    with pytest.raises(BadFrameError) as err:
        seq.frame(index, **kwargs)
    assert err.value.index == index
    # The other frames are still fine: a per-frame problem does not spoil the sequence.
    seq.frame(0)
    return err.value


@pytest.mark.parametrize("kind", ["rgb", "depth"])
def test_listed_image_missing(seq_dir, kind):
    path = image_path(seq_dir, kind, 1)
    os.remove(path)
    exc = frame_error(seq_dir)
    assert exc.kind == "missing"
    check_message(exc, path, "file not found", f"listed in {kind}.txt line 4")


@pytest.mark.parametrize("kind", ["rgb", "depth"])
@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "crc"])
def test_corrupt_or_truncated_png(seq_dir, kind, damage):
    path = image_path(seq_dir, kind, 1)
    data = path.read_bytes()
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "garbage":
        data = b"this is not a png" * 10
    elif damage == "empty":
        data = b""
    else:  # bytes flipped inside the compressed image data
        data = data[:100] + bytes(b ^ 0x5A for b in data[100:160]) + data[160:]
    path.write_bytes(data)
    exc = frame_error(seq_dir)
    assert exc.kind == "corrupt"
    check_message(exc, path, "empty" if damage == "empty" else "corrupt or truncated")


def test_truncated_jpeg_colour(seq_dir):
    import cv2

    seq = TumSequence(str(seq_dir))
    name = seq.records[1].rgb_file.replace(".png", ".jpg")
    ok, buf = cv2.imencode(".jpg", np.full((H, W, 3), 128, np.uint8))
    (seq_dir / name).write_bytes(buf.tobytes()[: len(buf) * 2 // 3])
    text = (seq_dir / "rgb.txt").read_text().replace(seq.records[1].rgb_file, name)
    (seq_dir / "rgb.txt").write_text(text)
    exc = frame_error(seq_dir)
    assert exc.kind == "corrupt"
    check_message(exc, seq_dir / name, "truncated JPEG")


def test_colour_and_depth_of_different_sizes(seq_dir):
    import cv2

    path = image_path(seq_dir, "depth", 1)
    cv2.imwrite(str(path), np.full((H // 2, W // 2), 5000, np.uint16))
    exc = frame_error(seq_dir)
    assert exc.kind == "size"
    check_message(exc, path, f"depth image is {W // 2}x{H // 2}", f"expected {W}x{H}", "colour image's size")


def test_colour_image_of_another_size_than_the_camera(seq_dir):
    import cv2

    for i in range(4):  # every frame: the calibration is wrong, not a frame
        cv2.imwrite(str(image_path(seq_dir, "rgb", i)), np.zeros((2 * H, 2 * W, 3), np.uint8))
        cv2.imwrite(str(image_path(seq_dir, "depth", i)), np.full((2 * H, 2 * W), 5000, np.uint16))
    seq = TumSequence(str(seq_dir))
    with pytest.raises(BadFrameError) as err:
        seq.frame(2)
    assert err.value.kind == "size"
    check_message(err.value, image_path(seq_dir, "rgb", 2), f"colour image is {2 * W}x{2 * H}", "camera")
    with pytest.raises(InputError) as err:
        validate_sequence(seq)
    assert not isinstance(err.value, BadFrameError)
    check_message(err.value, image_path(seq_dir, "rgb", 0), "calibration does not fit", "camera.yaml")


@pytest.mark.parametrize("depth, expected", [
    (np.full((H, W), 50, np.uint8), "depth image is uint8"),
    (np.full((H, W, 3), 5000, np.uint16), "uint16 with 3 channels"),
])
def test_8bit_or_multichannel_depth(seq_dir, depth, expected):
    import cv2

    path = image_path(seq_dir, "depth", 1)
    cv2.imwrite(str(path), depth)
    exc = frame_error(seq_dir)
    assert exc.kind == "format"
    check_message(exc, path, expected, "expected single-channel 16-bit")


def test_float_depth(seq_dir):
    import cv2

    seq = TumSequence(str(seq_dir))
    name = seq.records[1].depth_file.replace(".png", ".tiff")
    cv2.imwrite(str(seq_dir / name), np.full((H, W), 1.5, np.float32))
    (seq_dir / "depth.txt").write_text((seq_dir / "depth.txt").read_text().replace(seq.records[1].depth_file, name))
    exc = frame_error(seq_dir)
    assert exc.kind == "format"
    check_message(exc, seq_dir / name, "depth image is float32", "expected single-channel 16-bit", "float depth")


def test_16bit_colour(seq_dir):
    import cv2

    path = image_path(seq_dir, "rgb", 1)
    cv2.imwrite(str(path), np.full((H, W, 3), 1000, np.uint16))
    exc = frame_error(seq_dir)
    assert exc.kind == "format"
    check_message(exc, path, "colour image is uint16, expected 8-bit")


def test_all_zero_depth_is_a_bad_frame_unless_allowed(seq_dir):
    import cv2

    path = image_path(seq_dir, "depth", 1)
    cv2.imwrite(str(path), np.zeros((H, W), np.uint16))
    exc = frame_error(seq_dir)
    assert exc.kind == "empty_depth"
    check_message(exc, path, "no valid reading")
    assert exc.frame is not None and exc.frame.index == 1 and not exc.frame.depth.any()
    frame = TumSequence(str(seq_dir)).frame(1, allow_empty_depth=True)
    assert not frame.depth.any()


def test_grey_colour_is_accepted(seq_dir):
    import cv2

    cv2.imwrite(str(image_path(seq_dir, "rgb", 1)), np.full((H, W), 77, np.uint8))
    frame = TumSequence(str(seq_dir)).frame(1)
    assert frame.rgb.shape == (H, W, 3) and (frame.rgb == 77).all()


# ---- validate_sequence ----------------------------------------------------------------------

def test_validate_sequence_is_cheap_by_default_and_thorough_when_asked(seq_dir, monkeypatch):
    import cv2

    os.remove(image_path(seq_dir, "depth", 3))
    cv2.imwrite(str(image_path(seq_dir, "depth", 2)), np.zeros((H, W), np.uint16))
    image_path(seq_dir, "rgb", 1).write_bytes(b"garbage")

    check = validate_sequence(str(seq_dir))  # default: stat every file, decode the first frame
    assert check.frames == 4 and check.images_checked == 1
    assert check.bad_indices == [3] and check.bad_frames[0].kind == "missing"
    assert not check.ok

    check = validate_sequence(str(seq_dir), check_images="all")
    assert check.images_checked == 3  # frame 3 is already known to be missing
    assert check.bad_indices == [1, 2, 3]
    assert [e.kind for e in check.bad_frames] == ["corrupt", "empty_depth", "missing"]
    assert "4 frames, 3 decoded, 3 bad" in check.summary()

    with pytest.raises(BadFrameError) as err:
        validate_sequence(str(seq_dir), check_images="all", on_bad_frame="stop")
    assert err.value.index == 3  # the existence pass runs first

    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    validate_sequence(str(seq_dir), check_images=False)
    assert decoded == []


def test_validate_sequence_passes_a_good_sequence(seq_dir):
    rows = [f"{999.0 + 0.05 * k:.6f} {0.01 * k} 0 0 0 0 0 1" for k in range(41)]  # 20 Hz, 999..1001 s
    (seq_dir / "groundtruth.txt").write_text("\n".join(rows) + "\n")
    check = validate_sequence(str(seq_dir), check_images="all")
    assert check.ok and check.images_checked == 4 and check.groundtruth_coverage == 1.0
    assert check.warnings == ()


def test_validate_sequence_shared_sequence(shared):
    check = validate_sequence(str(shared("rgbd_dataset_freiburg1_rpy")))
    assert check.ok and check.frames == 240 and check.groundtruth_coverage == 1.0


# ---- camera.yaml ----------------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("fx: 500\nfy: 500\ncx: 320\n", "missing keys cy, width, height"),
    ("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\nfocal: 1\n", "unknown keys focal"),
    ("fx: .nan\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "fx is nan"),
    ("fx: -5\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "expected a finite positive number"),
    ("fx: five\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "fx is 'five', expected a number"),
    ("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640.5\nheight: 480\n", "whole number of pixels"),
    ("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: .inf\nheight: 480\n", "finite positive"),
    ("- 1\n- 2\n", "expected a mapping"),
    ("fx: [500\n", "not valid YAML"),
    ("1: 2\nfx: 1\n", "missing keys"),
    ("fx: 500\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\nfx: 250\n",
     "not valid YAML (duplicate key 'fx' on lines 1 and 7 (expected each key once per mapping))"),
    ("fx: 500\nfy: 500\ncx: 5000\ncy: 240\nwidth: 640\nheight: 480\n",
     "cx is 5000.0, expected a pixel position inside the image (0..640, as width is 640)"),
    ("fx: 500\nfy: 500\ncx: 320\ncy: -2\nwidth: 640\nheight: 480\n", "cy is -2.0, expected a pixel position inside"),
    ("fx: 0.81\nfy: 1.08\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n",
     "fx is 0.81, expected a focal length in pixels (at least 32 for width 640; normalised intrinsics must be "
     "multiplied by the image size)"),
])
def test_bad_camera_yaml(seq_dir, text, expected):
    path = seq_dir / "camera.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, expected)
    with pytest.raises(InputError):
        read_camera_yaml(str(path))


# ---- the command line: one line, exit 1, no traceback --------------------------------------

@pytest.mark.parametrize("args, expected", [
    (["config", "--set", "odometry.metod=dvo"], "did you mean 'odometry.method'"),
    (["config", "--set", "keyframes.max_frames=0"], "below the minimum 1"),
    (["config", "--config", "/nonexistent/cfg.yaml"], "config file not found"),
])
def test_cli_reports_config_errors_in_one_line(args, expected):
    proc = subprocess.run([sys.executable, "-m", "dynslam", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dynslam: error: ") and expected in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_cross_key_config_error_names_the_file(tmp_path):
    path = tmp_path / "depths.yaml"
    path.write_text("input:\n  min_depth: 5\n  max_depth: 1\n")
    code, lines, proc = _cli("config", "--config", path)
    assert code == 1
    _one_line_error(lines, proc, f"{path}: config keys input.min_depth (5.0) and input.max_depth (1.0)",
                    "min_depth must be below max_depth")
    code, lines, proc = _cli("config", "--config", path, "--set", "input.max_depth=4")
    assert code == 1
    _one_line_error(lines, proc, f"{path} and --set: config keys input.min_depth (5.0)")


def test_errors_survive_pickling_and_copying():
    import copy
    import pickle

    exc = BadFrameError("/seq/depth/1.png", "depth image is uint8", kind="format", index=7)
    for clone in (pickle.loads(pickle.dumps(exc)), copy.copy(exc)):
        assert type(clone) is BadFrameError and str(clone) == str(exc)
        assert (clone.path, clone.kind, clone.index, clone.reason) == (exc.path, "format", 7, exc.reason)
    line_error = pickle.loads(pickle.dumps(InputError("/seq/rgb.txt", "duplicate timestamp", 12)))
    assert line_error.line == 12 and str(line_error) == "/seq/rgb.txt:12: duplicate timestamp"


@pytest.mark.parametrize("damage, expected", [
    ("no_folder", "sequence folder not found"),
    ("no_rgb_list", "rgb.txt: file not found"),
    ("empty_depth_list", "depth.txt: no entries"),
    ("duplicate_timestamp", "rgb.txt:4: duplicate timestamp"),
    ("no_pairs", "no rgb/depth pairs within"),
])
def test_cli_run_reports_sequence_errors_in_one_line(tmp_path, damage, expected):
    folder, rgb, _ = make_sequence(tmp_path / "seq", n=3, dt=0.1, with_files=False)
    if damage == "no_folder":
        folder = tmp_path / "missing"
    elif damage == "no_rgb_list":
        os.remove(folder / "rgb.txt")
    elif damage == "empty_depth_list":
        (folder / "depth.txt").write_text("# nothing\n")
    elif damage == "duplicate_timestamp":
        write_file_list(str(folder / "rgb.txt"), [rgb[0], (rgb[0][0], rgb[1][1]), rgb[2]], "dup")
    else:
        (folder / "depth.txt").write_text("5.0 depth/x.png\n")
    proc = subprocess.run([sys.executable, "-m", "dynslam", "run", str(folder), "--out", str(tmp_path / "run"),
                           "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dynslam: error: ") and expected in lines[0], proc.stderr


@pytest.mark.parametrize("damage", ["truncated", "crc", "no_iend"])
def test_damaged_png_is_reported_without_decoder_noise(seq_dir, capfd, damage):
    # libpng prints "libpng error: ..." straight to stderr; the chunk check must catch the
    # damage first, so the one-line message is all the user sees.
    path = image_path(seq_dir, "rgb", 1)
    data = path.read_bytes()
    if damage == "truncated":
        data = data[: len(data) - 40]
    elif damage == "crc":
        data = data[:60] + bytes([data[60] ^ 0xFF]) + data[61:]
    else:
        data = data[:-12]  # the 12-byte IEND chunk
    path.write_bytes(data)
    capfd.readouterr()
    exc = frame_error(seq_dir)
    assert exc.kind == "corrupt"
    expected = {"truncated": "past the end of the file", "crc": "CRC mismatch", "no_iend": "without the IEND"}
    check_message(exc, path, "corrupt or truncated colour image", expected[damage])
    assert capfd.readouterr().err == ""


# ---- a sequence none of whose frames can be used -------------------------------------------

def _cli(*args, timeout=120):
    proc = subprocess.run([sys.executable, "-m", "dynslam", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    lines = proc.stderr.strip().splitlines()
    return proc.returncode, lines, proc


def _one_line_error(lines, proc, *words):
    assert len(lines) == 1 and lines[0].startswith("dynslam: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for word in words:
        assert str(word) in lines[0], lines[0]


@pytest.mark.parametrize("damage, expected", [
    ("depth_8bit", "depth image is uint8, expected single-channel 16-bit"),
    ("colour_16bit", "colour image is uint16, expected 8-bit"),
    ("depth_zero", "depth image has no valid reading (all zeros"),
    ("depth_saturated", "outside 0.1..6 m"),
])
def test_no_usable_frame_in_the_whole_sequence_is_an_error(tmp_path, damage, expected):
    """Every frame bad in the same way (depth saved as a picture, no depth at all) is a problem of
    the sequence: a run would skip or lose every frame and still say 'complete'."""
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=12, size=(H, W))
    for i in range(12):
        if damage == "colour_16bit":
            cv2.imwrite(str(image_path(folder, "rgb", i)), np.full((H, W, 3), 1000, np.uint16))
        else:
            value = {"depth_8bit": 50, "depth_zero": 0, "depth_saturated": 65535}[damage]
            cv2.imwrite(str(image_path(folder, "depth", i)),
                        np.full((H, W), value, np.uint8 if damage == "depth_8bit" else np.uint16))
    kind = "rgb" if damage == "colour_16bit" else "depth"
    with pytest.raises(InputError) as err:
        validate_sequence(str(folder), depth_range=(0.1, 6.0))
    assert not isinstance(err.value, BadFrameError)
    check_message(err.value, image_path(folder, kind, 0), expected, "all 9 checked frames are unusable",
                  "no frame to run on")
    code, lines, proc = _cli("run", folder, "--out", tmp_path / "run", "--quiet")
    assert code == 1
    _one_line_error(lines, proc, image_path(folder, kind, 0), expected, "no frame to run on")
    assert not (tmp_path / "run").exists()  # refused before the run folder was made


def test_bad_first_frame_alone_is_skipped_not_fatal(tmp_path):
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=12, size=(H, W))
    for i in range(11):  # only the last frame is good: the sample spread over the rest reaches it
        cv2.imwrite(str(image_path(folder, "depth", i)), np.full((H, W), 50, np.uint8))
    check = validate_sequence(str(folder))
    assert check.bad_indices[0] == 0 and 11 not in check.bad_indices
    assert check.images_checked == 9  # the first frame and the 8 spread over the rest


def test_every_listed_image_missing_is_an_error(tmp_path):
    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    os.rename(folder / "rgb", folder / "color")  # the images are in other folders than listed
    with pytest.raises(InputError) as err:
        validate_sequence(str(folder), check_images=False)
    check_message(err.value, image_path(folder, "rgb", 0), "image file not found", "listed in rgb.txt line 3",
                  "all 4 listed frames are unusable")


def test_run_that_skips_every_frame_it_processes_fails(tmp_path):
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    for i in range(3):
        cv2.imwrite(str(image_path(folder, "depth", i)), np.full((H, W), 50, np.uint8))
    # A validation warning comes first in the run's warnings; the message names the skipped frame.
    (folder / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n6.0 0 0 0 0 0 0 1\n")
    code, lines, proc = _cli("run", folder, "--out", tmp_path / "run", "--max-frames", 3, "--quiet")
    assert code == 1
    _one_line_error(lines, proc, folder, "no frame could be used, all 3 were skipped",
                    image_path(folder, "depth", 0), "expected single-channel 16-bit")


# ---- the run folder on the command line ------------------------------------------------------

def test_run_into_the_sequence_folder_is_refused_even_with_overwrite(tmp_path):
    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    (folder / "masks").mkdir()
    (folder / "masks" / "truth.png").write_bytes(b"the sequence's true masks")
    for extra in ([], ["--overwrite"], ["--overwrite", "--save-masks"]):
        code, lines, proc = _cli("run", folder, "--out", folder, "--quiet", *extra)
        assert code == 1
        _one_line_error(lines, proc, folder, "is the input sequence folder")
    assert (folder / "masks" / "truth.png").read_bytes() == b"the sequence's true masks"
    assert not (folder / "run.json").exists()


def test_resume_with_fewer_frames_than_already_done_is_refused(tmp_path):
    from dynslam.io.run_folder import write_marker

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    out = tmp_path / "run"
    out.mkdir()
    write_marker(str(out), "interrupted", frames=4, next_frame=3)
    code, lines, proc = _cli("run", folder, "--out", out, "--resume", "--max-frames", 2, "--quiet")
    assert code == 1
    _one_line_error(lines, proc, "--max-frames 2", out, "already processed 3 frames", "expected at least 3")
    write_marker(str(out), "complete", frames=4, next_frame=4)
    code, lines, proc = _cli("run", folder, "--out", out, "--resume", "--quiet")
    assert code == 1
    _one_line_error(lines, proc, out, "complete, nothing to resume")


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_output_that_cannot_be_written_is_one_line(tmp_path):
    from dynslam.io.tum import write_trajectory
    from dynslam.types import Trajectory

    traj = Trajectory(np.arange(5.0), np.tile(np.eye(4), (5, 1, 1)), "t")
    traj.poses[:, 0, 3] = np.arange(5.0) ** 2
    traj.poses[:, 1, 3] = np.arange(5.0)
    write_trajectory(str(tmp_path / "t.txt"), traj)
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "dynslam", "eval", "ate", str(tmp_path / "t.txt"),
                               str(tmp_path / "t.txt")], stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    assert proc.returncode == 1
    _one_line_error(proc.stderr.strip().splitlines(), proc, "cannot write the output", "No space left")


# ---- interruptions and reports of a real (tiny) run ----------------------------------------

@pytest.fixture(scope="module")
def tiny_room(tmp_path_factory):
    from dynslam.synth import generate_room

    out = tmp_path_factory.mktemp("seq") / "room"
    generate_room(str(out), frames=24, loop=True, movers=1, seed=5, scale=0.25)
    return out


RUN_FAST = ["--set", "mapping.enabled=false", "--set", "run.threads=1", "--set", "run.checkpoint_every=5", "--quiet"]


def test_sigterm_stops_a_run_like_ctrl_c_and_it_resumes_to_the_same_trajectory(tiny_room, tmp_path, monkeypatch):
    import json
    import signal

    from conftest import signal_at_frame
    from dynslam.cli import main

    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["run", str(tiny_room), "--out", str(full), *RUN_FAST]) == 0
    with signal_at_frame(monkeypatch, 12, signal.SIGTERM):
        assert main(["run", str(tiny_room), "--out", str(part), *RUN_FAST]) == 143
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handler restored
    marker = json.load(open(part / "run.json"))
    assert marker["status"] == "interrupted" and marker["next_frame"] == 13  # the frame in progress finished
    assert len(read_trajectory(str(part / "trajectory.txt"))) == 13
    assert main(["run", str(tiny_room), "--out", str(part), "--resume", *RUN_FAST]) == 0
    a, b = read_trajectory(str(full / "trajectory.txt")), read_trajectory(str(part / "trajectory.txt"))
    assert len(a) == len(b) == 24 and np.array_equal(a.timestamps, b.timestamps)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)



def test_a_stop_whose_checkpoint_fails_names_the_last_checkpoint_written(tiny_room, tmp_path, monkeypatch):
    """A full disk at the stop's own checkpoint: run.json's next_frame is where a resume starts (the
    scheduled checkpoint of frame 10), not the frame in progress (13), so --resume --max-frames 11 is
    not refused, and the resume reaches the uninterrupted result."""
    import json
    import signal

    from conftest import signal_at_frame
    from dynslam.cli import main
    from dynslam.cli.run_cmd import _check_resume_frames
    from dynslam.errors import ConfigError, OutputError
    from dynslam.io.checkpoint import CheckpointStore

    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["run", str(tiny_room), "--out", str(full), *RUN_FAST]) == 0
    write = CheckpointStore.write

    def full_disk_after_10(self, state):
        if state["next_index"] > 10:
            raise OutputError(f"{self.folder}: no space left on device")
        return write(self, state)

    monkeypatch.setattr(CheckpointStore, "write", full_disk_after_10)
    with signal_at_frame(monkeypatch, 12, signal.SIGTERM):
        assert main(["run", str(tiny_room), "--out", str(part), *RUN_FAST]) != 0
    marker = json.load(open(part / "run.json"))
    assert marker["status"] == "interrupted" and marker["next_frame"] == 10
    monkeypatch.setattr(CheckpointStore, "write", write)
    _check_resume_frames(str(part), 11)  # not refused: the resume starts at 10
    with pytest.raises(ConfigError):
        _check_resume_frames(str(part), 9)
    assert main(["run", str(tiny_room), "--out", str(part), "--resume", *RUN_FAST]) == 0
    a, b = read_trajectory(str(full / "trajectory.txt")), read_trajectory(str(part / "trajectory.txt"))
    assert len(a) == len(b) == 24 and np.array_equal(a.timestamps, b.timestamps)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9, rtol=0)

def test_report_says_why_there_is_no_ate(tiny_room, tmp_path):
    import json
    import shutil

    from dynslam.cli import main

    seq = tmp_path / "room"
    shutil.copytree(tiny_room, seq)
    rows = [line.split() for line in open(seq / "groundtruth.txt") if not line.startswith("#")]
    (seq / "groundtruth.txt").write_text("".join(f"{float(r[0]) - 100:.6f} {' '.join(r[1:])}\n" for r in rows))
    assert main(["run", str(seq), "--out", str(tmp_path / "run"), *RUN_FAST]) == 0
    assert not (tmp_path / "run" / "metrics.json").exists()
    report = (tmp_path / "run" / "report.md").read_text()
    assert "| ATE, RPE | not computed: no matching timestamps" in report
    warnings = json.load(open(tmp_path / "run" / "run.json"))["summary"]["warnings"]
    assert any("groundtruth.txt: no frame lies within the ground truth" in w for w in warnings)
    assert "no frame lies within the ground truth" in report


# ---- synth: the source sequence is never the output ------------------------------------------

def test_synth_never_writes_into_its_source_sequence(tmp_path):
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    (folder / "groundtruth.txt").write_text("".join(f"{999.9 + 0.1 * k:.6f} 0 0 0 0 0 0 1\n" for k in range(5)))
    cutout = np.zeros((40, 20, 4), np.uint8)
    cutout[..., 3] = 255
    cv2.imwrite(str(tmp_path / "person.png"), cutout)
    before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    for args in (["people", folder, folder, "--cutout", tmp_path / "person.png"],
                 ["damage", folder, tmp_path / "seq" / ".." / "seq", "--start", 1]):
        code, lines, proc = _cli("synth", *args, "--overwrite")
        assert code == 1
        _one_line_error(lines, proc, "is the source sequence folder", "expected a new output folder")
    assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before


def test_synth_people_missing_cutout_is_one_line_without_decoder_noise(tmp_path):
    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    (folder / "groundtruth.txt").write_text("".join(f"{999.9 + 0.1 * k:.6f} 0 0 0 0 0 0 1\n" for k in range(5)))
    code, lines, proc = _cli("synth", "people", folder, tmp_path / "out", "--cutout", tmp_path / "nobody.png")
    assert code == 1
    _one_line_error(lines, proc, tmp_path / "nobody.png", "missing or unreadable cut-out", "expected an RGBA PNG")


@pytest.mark.parametrize("model, expected", [("missing.onnx", "ONNX model file not found"),
                                             (".", "is a folder, expected an ONNX model file")])
def test_overwrite_keeps_the_earlier_run_when_the_new_one_cannot_start(tmp_path, model, expected):
    from dynslam.io.run_folder import write_marker

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    out = tmp_path / "run"
    out.mkdir()
    write_marker(str(out), "complete", frames=4)
    (out / "trajectory.txt").write_text("the earlier run's trajectory\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, lines, proc = _cli("run", folder, "--out", out, "--overwrite", "--quiet", "--set", "masking.mode=semantic",
                             "--set", f"detection.model={tmp_path / model}")
    assert code == 1
    _one_line_error(lines, proc, "detection.model", expected)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def _drop_list_rows(folder, keep):
    """Keep only the data rows ``keep`` (a slice or list of row numbers) of the sequence's list files."""
    for name in ("rgb.txt", "depth.txt", "associations.txt"):
        path = folder / name
        if not path.exists():
            continue
        lines = path.read_text().splitlines()
        head = [line for line in lines if line.startswith("#")]
        data = [line for line in lines if line and not line.startswith("#")]
        data = data[keep] if isinstance(keep, slice) else [data[k] for k in keep]
        path.write_text("\n".join(head + data) + "\n")


@pytest.mark.parametrize("edit, expected", [
    ("removed_early", "frame 5 is now at"),  # every later index shifts: the run would go on with other frames
    ("truncated", "now has 10 frames, but the interrupted run"),
])
def test_resume_refuses_a_sequence_whose_processed_frames_changed(tiny_room, tmp_path, monkeypatch, capsys, edit,
                                                                   expected):
    import shutil

    from conftest import interrupt_run
    from dynslam.cli import main
    from dynslam.config import load_config
    from dynslam.pipeline import run_sequence

    seq, out = tmp_path / "room", tmp_path / "run"
    shutil.copytree(tiny_room, seq)
    cfg = load_config(None, [v for v in RUN_FAST if "=" in v])
    interrupt_run(monkeypatch, 12, lambda: run_sequence(str(seq), str(out), cfg))
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    n = len(TumSequence(str(seq)))
    _drop_list_rows(seq, [k for k in range(n) if k != 5] if edit == "removed_early" else slice(0, 10))
    capsys.readouterr()
    assert main(["run", str(seq), "--out", str(out), "--resume", *RUN_FAST]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"dynslam: error: {seq}: {expected}"), lines
    assert "already processed 12" in lines[0] and "the sequence changed since" in lines[0]
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before  # left as it was


@pytest.mark.parametrize("text, expected", [
    # PyYAML keeps the last of two equal keys: the first section's keys would be dropped silently
    ("odometry:\n  method: dvo\nodometry:\n  levels: 3\n", "duplicate key 'odometry' on lines 1 and 3"),
    ("odometry:\n  levels: 3\n  levels: 4\n", "duplicate key 'levels' on lines 2 and 3"),
    ("odometry.method: dvo\n", "unknown config key 'odometry.method' (YAML sections are nested: write "
                               "'odometry:' and under it '  method: ...')"),
])
def test_config_yaml_with_duplicate_or_dotted_keys(tmp_path, text, expected):
    from dynslam.config import load_config
    from dynslam.errors import ConfigError

    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(str(path))
    assert str(err.value).startswith(f"{path}: ") and expected in str(err.value) and "\n" not in str(err.value)
    assert load_config(None, ["odometry.levels=3"]).odometry.levels == 3  # --set keys stay dotted


def test_colour_blank_for_the_whole_sequence_is_an_error(tmp_path):
    """A black colour stream (good depth) was 'complete' with every frame but the first lost."""
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=12, size=(H, W))
    for i in range(12):
        cv2.imwrite(str(image_path(folder, "rgb", i)), np.full((H, W, 3), 1 if i % 2 else 0, np.uint8))
    code, lines, proc = _cli("run", folder, "--out", tmp_path / "run", "--quiet")
    assert code == 1
    _one_line_error(lines, proc, image_path(folder, "rgb", 0), "colour image is uniform (every pixel 0..0)",
                    "expected a picture with texture", "all 9 checked frames are unusable")
    assert not (tmp_path / "run").exists()
    cv2.imwrite(str(image_path(folder, "rgb", 11)), np.random.default_rng(1).integers(0, 256, (H, W, 3), np.uint8))
    check = validate_sequence(str(folder))  # one textured frame: a run can start; blank frames are not 'bad'
    assert check.ok and check.images_checked == 9


def test_run_that_tracks_no_frame_fails(tmp_path):
    """Depth a run cannot use (here: on 5 % of the pixels, below the 10 % a keyframe needs; e.g. depth
    in other units than the depth factor) passes validation, but a run that loses every frame
    must not exit 0."""
    import cv2

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W))
    rng = np.random.default_rng(2)
    for i in range(4):
        depth = np.zeros((H, W), np.uint16)
        depth.flat[rng.choice(H * W, H * W // 20, replace=False)] = 5000
        cv2.imwrite(str(image_path(folder, "depth", i)), depth)
    code, lines, proc = _cli("run", folder, "--out", tmp_path / "run", "--quiet", "--set", "mapping.enabled=false")
    assert code == 1
    _one_line_error(lines, proc, f"{folder}: no frame could be tracked: 4 of 4 frames lost",
                    "input.min_depth..max_depth", tmp_path / "run" / "frames.csv")
    statuses = [line.split(",")[3] for line in (tmp_path / "run" / "frames.csv").read_text().splitlines()[1:]]
    assert statuses == ["lost"] * 4


def test_file_name_with_a_space_is_named_as_such(seq_dir):
    """TUM list columns are separated by spaces: 'rgb/first frame.png' reads as 'rgb/first' (an
    extra column is ignored, as the TUM tools do), which used to be reported as a missing image."""
    rgb = read_file_list(str(seq_dir / "rgb.txt"))
    os.rename(seq_dir / rgb[2][1], seq_dir / "rgb" / "third frame.png")
    rgb[2] = (rgb[2][0], "rgb/third frame.png")
    write_file_list(str(seq_dir / "rgb.txt"), rgb, "color images")  # 2 header lines: entry 2 is line 5
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, seq_dir / "rgb.txt", "file name 'rgb/third frame.png' has a space",
                  "reads as 'rgb/third'", "rename the file", line=5)
    (seq_dir / "rgb" / "third frame.png").rename(seq_dir / "rgb" / "third")  # the first word names a file:
    assert TumSequence(str(seq_dir)).records[2].rgb_file == "rgb/third"  # the extra column is ignored
    (seq_dir / "associations.txt").write_text("1000.0 rgb/a b.png 1000.004 depth/a.png\n")
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, seq_dir / "associations.txt", "got 5 columns", "a file name with a space?", line=1)


def test_synth_room_threads_must_be_positive_and_no_progress_bar_off_a_terminal(tmp_path):
    for threads in (0, -3):
        code, lines, proc = _cli("synth", "room", tmp_path / "r", "--frames", 2, "--scale", 0.1, "--threads", threads)
        assert code == 1
        _one_line_error(lines, proc, f"synth room: threads must be a whole number of at least 1, got {threads}")
        assert not (tmp_path / "r").exists()
    code, lines, proc = _cli("synth", "room", tmp_path / "r", "--frames", 2, "--scale", 0.1)
    assert code == 0 and proc.stderr == ""  # stderr is a pipe here: no progress bar redraws in it
    assert proc.stdout.strip() == f"wrote 2 frames to {tmp_path / 'r'}"


def test_groundtruth_in_nanoseconds_is_named_in_the_warning(seq_dir):
    stamps = [t for t, _ in read_file_list(str(seq_dir / "rgb.txt"))]
    (seq_dir / "groundtruth.txt").write_text("".join(f"{round(t * 1e9)} 0 0 0 0 0 0 1\n" for t in stamps))
    check = validate_sequence(str(seq_dir))
    assert check.warnings == (f"{seq_dir / 'groundtruth.txt'}: no frame lies within the ground truth "
                              f"({round(stamps[0] * 1e9):.6f}..{round(stamps[-1] * 1e9):.6f}, gaps <= 0.1 s); "
                              "groundtruth.txt's timestamps look like nanoseconds (expected seconds: divide them "
                              "by 1e9)",)


def test_trajectory_of_another_size_than_the_ground_truth_is_named(tiny_room, tmp_path):
    """Depth in other units than the depth factor (millimetres read at TUM's 5000: a 640x480 room run
    so came out 9.3x too large, ATE 1.0 m, exit 0, no word) or ground truth in other units: the
    Sim(3) scale against the ground truth tells (good runs: 0.60-1.03). Here: ground truth in 0.2 m."""
    import json
    import shutil

    from dynslam.cli import main

    seq = tmp_path / "room"
    shutil.copytree(tiny_room, seq)
    rows = [line.split() for line in open(seq / "groundtruth.txt") if not line.startswith("#")]
    (seq / "groundtruth.txt").write_text("".join(
        f"{r[0]} {' '.join(repr(5 * float(v)) for v in r[1:4])} {' '.join(r[4:])}\n" for r in rows))
    out = tmp_path / "run"
    assert main(["run", str(seq), "--out", str(out), *RUN_FAST]) == 0
    warnings = json.load(open(out / "run.json"))["summary"]["warnings"]
    found = [w for w in warnings if "times the size of the ground truth" in w]
    assert found and found[0].startswith("the trajectory is 0.199 times the size of the ground truth (Sim(3) scale "
                                         "5.03)"), warnings
    assert "depth factor 5000 (millimetres need input.depth_factor=1000), and the ground truth in metres?" in found[0]
    assert found[0] in (out / "report.md").read_text()


@pytest.mark.parametrize("damage, expected", [
    ("truncated", "blobs.bin: is 70000 bytes long, but state.pkl refers to bytes up to 100000 (the file was "
                  "truncated: the checkpoint is damaged)"),
    ("missing", "blobs.bin: missing, but state.pkl refers to it (the checkpoint is incomplete)"),
])
def test_damaged_checkpoint_blobs_name_blobs_bin(tmp_path, damage, expected):
    from dynslam.io.checkpoint import CheckpointStore

    store = CheckpointStore(str(tmp_path / "checkpoint"))
    store.write({"image": bytes(60000), "other": b"\x01" * 40000})
    path = tmp_path / "checkpoint" / "blobs.bin"
    assert path.stat().st_size == 100000
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:70000])
    else:
        path.unlink()
    with pytest.raises(InputError) as err:
        CheckpointStore(str(tmp_path / "checkpoint")).read()
    assert str(err.value) == f"{tmp_path / 'checkpoint'}/{expected}"


@pytest.mark.parametrize("factor, unit", [(1e9, "nanoseconds"), (1e6, "microseconds"), (1e3, "milliseconds")])
@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt", "associations.txt"])
def test_list_timestamps_in_another_unit_than_seconds(tmp_path, factor, unit, name):
    EPOCH = 1.3e9 - 1000  # make_sequence starts at 1000 s
    """A synth room with every stamp in ns paired frame to frame and ran to exit 0 with ATE 0.60 m
    (0.0054 in seconds): the tracker's motion prior took each frame interval as 3.3e7 s."""
    from dynslam.io.tum import read_associations, write_associations

    folder, _, _ = make_sequence(tmp_path / "seq", n=4, size=(H, W), associations=name == "associations.txt")
    path = folder / name
    if name == "associations.txt":
        rows = read_associations(str(path))
        # seconds since 1970 (as TUM's and ROS's) in the finer unit
        write_associations(str(path), [(round((a + EPOCH) * factor), r, round((b + EPOCH) * factor), d)
                                       for a, r, b, d in rows])
        line = 1
    else:
        write_file_list(str(path), [(round((t + EPOCH) * factor), f) for t, f in read_file_list(str(path))], "x")
        line = 3
    with pytest.raises(InputError) as err:
        TumSequence(str(folder))
    first = f"{float(path.read_text().splitlines()[line - 1].split()[0]):.0f}"
    check_message(err.value, path, f"timestamp {first} is not in seconds: its frames are ",
                  f" apart, so it looks like {unit} (expected seconds: divide the timestamps by "
                  f"1e{int(np.log10(factor))})", line=line)


# ---- audit 9: associations.txt against its lists, the camera guessed, broken links, eval coverage ---------

def test_associations_that_give_a_frame_another_timestamp_than_rgb_txt_are_refused(tmp_path):
    from dynslam.io.tum import write_associations

    folder, rgb, depth = make_sequence(tmp_path / "seq", n=4, size=(H, W), with_files=False)
    # A stale associations.txt (made for other lists): the same files, stamps 100 s later. Used as it
    # was, every frame and the trajectory carried its times, no frame matched the ground truth, exit 0.
    write_associations(str(folder / "associations.txt"),
                       [(a[0] + 100, a[1], b[0] + 100, b[1]) for a, b in zip(rgb, depth)])
    with pytest.raises(InputError) as err:
        TumSequence(str(folder))
    check_message(err.value, folder / "associations.txt", f"gives {rgb[0][1]} the timestamp 1100.000000",
                  "rgb.txt line 3 gives it 1000.000000", "expected the same timestamps", "delete it", line=1)
    # A sequence that replays its frames (the same files under later timestamps, as tools/bench_long.py's
    # ping-pong) is consistent: every row's timestamp is one its list gives the file.
    t_end = rgb[-1][0] + 1.0 / 30
    replay_rgb = rgb + [(t_end + k / 30, a[1]) for k, a in enumerate(rgb[::-1])]
    replay_depth = depth + [(t_end + k / 30 + 0.004, b[1]) for k, b in enumerate(depth[::-1])]
    write_file_list(str(folder / "rgb.txt"), replay_rgb, "color images")
    write_file_list(str(folder / "depth.txt"), replay_depth, "depth maps")
    write_associations(str(folder / "associations.txt"),
                       [(a[0], a[1], b[0], b[1]) for a, b in zip(replay_rgb, replay_depth)])
    seq = TumSequence(str(folder))
    assert len(seq) == 8 and seq.association_notes == []


def test_associations_that_leave_out_frames_or_pair_far_apart_are_warned_about(tmp_path):
    from dynslam.io.tum import write_associations

    folder, rgb, depth = make_sequence(tmp_path / "seq", n=6, size=(H, W))
    # Colour k with depth k+1 (33 ms later: another tolerance, or shifted by a line), for 3 of 6 frames.
    write_associations(str(folder / "associations.txt"), [(rgb[k][0], rgb[k][1], depth[k + 1][0], depth[k + 1][1])
                                                          for k in range(3)])
    seq = TumSequence(str(folder))
    assert len(seq) == 3
    check = validate_sequence(seq, check_images=False)
    path = folder / "associations.txt"
    assert check.warnings[0] == (f"{path}: pairs 3 of the 6 colour images of rgb.txt (3 not used: associations.txt "
                                 "is used as it is)")
    assert check.warnings[1].startswith(f"{path}: 3 of 3 rows pair colour and depth more than input.max_difference "
                                        "(0.02 s) apart (largest 0.037 s, line ")
    assert check.warnings[1].endswith("; expected pairs as TUM's associate.py makes them)") and len(check.warnings) == 2
    # The lists' own association (and a matching associations.txt) says nothing.
    write_associations(str(path), [(a[0], a[1], b[0], b[1]) for a, b in zip(rgb, depth)])
    assert validate_sequence(str(folder), check_images=False).warnings == ()


def test_a_folder_name_without_a_camera_is_warned_about_and_a_link_uses_its_targets_name(tmp_path):
    from dynslam.io.tum import INTRINSICS_PRESETS

    folder, _, _ = make_sequence(tmp_path / "rgbd_dataset_freiburg2_xyz", n=2, size=(480, 640))
    os.unlink(folder / "camera.yaml")
    link = tmp_path / "mydata"
    os.symlink(folder, link)
    seq = TumSequence(str(link))  # was the ROS default: the link's name names no camera
    assert seq.intrinsics == INTRINSICS_PRESETS["freiburg2"]
    assert seq.intrinsics_source == ("preset freiburg2 (from the folder name 'rgbd_dataset_freiburg2_xyz', the "
                                     "target of the link 'mydata')")
    assert validate_sequence(seq, check_images=False).warnings == ()
    plain = tmp_path / "recording_7"
    os.rename(folder, plain)
    seq = TumSequence(str(plain))
    assert seq.intrinsics == INTRINSICS_PRESETS["ros_default"]
    (warning,) = validate_sequence(seq, check_images=False).warnings
    assert warning.startswith(f"{plain}: no camera.yaml and the folder name names no camera")
    assert "using the ROS default intrinsics" in warning and "--set input.camera=PRESET" in warning
    # Chosen on purpose: no warning.
    assert validate_sequence(TumSequence(str(plain), intrinsics="ros_default"), check_images=False).warnings == ()


@pytest.mark.parametrize("kind", ["dangling", "loop"])
def test_an_output_path_that_is_a_broken_link_is_named_as_such(tmp_path, kind):
    from dynslam.errors import OutputError
    from dynslam.evaluation.comparison import write_comparison
    from dynslam.io.run_folder import prepare_run_folder
    from dynslam.synth.writer import prepare_output

    out = tmp_path / "out"
    if kind == "dangling":
        os.symlink(tmp_path / "gone" / "x", out)  # was: 'output folder is not writable (File exists)'
        words = ("is a symbolic link to", "which does not exist", "create the link's target first")
    else:
        os.symlink(out, out)
        words = ("is a symbolic link that loops",)
    for make in (prepare_run_folder, prepare_output, lambda p: write_comparison(p, None, [])):
        with pytest.raises(OutputError) as err:
            make(str(out))
        check_message(err.value, out, *words)
    assert os.path.islink(out) and not os.path.exists(tmp_path / "gone")


@pytest.mark.parametrize("kind", ["folder", "dangling link"])
def test_a_camera_yaml_that_is_not_a_file_is_an_error_not_ignored(seq_dir, kind):
    path = seq_dir / "camera.yaml"
    os.unlink(path)
    if kind == "folder":
        os.mkdir(path)  # was ignored: the preset from the folder name ran instead, exit 0
    else:
        os.symlink(seq_dir / "gone.yaml", path)
    with pytest.raises(InputError) as err:
        TumSequence(str(seq_dir))
    check_message(err.value, path, "is a folder" if kind == "folder" else "cannot read (No such file",
                  "expected a mapping with fx, fy, cx, cy, width, height")
