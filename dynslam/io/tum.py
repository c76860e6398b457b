"""TUM RGB-D sequences and TUM trajectory files.

A sequence folder holds rgb.txt, depth.txt, optionally groundtruth.txt and associations.txt,
and the images they list. The Bonn RGB-D Dynamic dataset and the sequences dynslam generates
use the same layout (generated ones add camera.yaml and masks/).

Everything format-specific happens here: TUM's (x, y, z, w) quaternions, 16-bit depth with a
depth factor, BGR images from OpenCV. Frames are read lazily, one at a time.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

import numpy as np

from dynslam.errors import BadFrameError, InputError
from dynslam.evaluation.association import TIME_UNITS, time_unit_hint
from dynslam.geometry import interpolate_poses, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from dynslam.io import png
from dynslam.io.files import atomic_open, load_yaml
from dynslam.types import CameraIntrinsics, RGBDFrame, Trajectory

# ---- camera calibrations -------------------------------------------------------------------

# Published TUM RGB-D calibrations (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)
# and the Bonn RGB-D Dynamic dataset's. The TUM images are distorted slightly; like the TUM
# benchmark's own tools we use the pinhole part only.
INTRINSICS_PRESETS: dict[str, CameraIntrinsics] = {
    "freiburg1": CameraIntrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, 5000.0),
    "freiburg2": CameraIntrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, 5000.0),
    "freiburg3": CameraIntrinsics(535.4, 539.2, 320.1, 247.6, 640, 480, 5000.0),
    "ros_default": CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, 5000.0),
    "bonn": CameraIntrinsics(542.822841, 542.576870, 315.593520, 237.756098, 640, 480, 5000.0),
}


def intrinsics_for_sequence(folder: str) -> tuple[CameraIntrinsics, str]:
    """Pick the calibration for a sequence folder: camera.yaml, else from the folder name.

    Returns (intrinsics, source) where source names where they came from.
    """
    cam_yaml = os.path.join(folder, "camera.yaml")
    if os.path.lexists(cam_yaml):  # a folder or a broken link of that name is an error, not ignored
        return read_camera_yaml(cam_yaml), cam_yaml
    given = os.path.basename(os.path.abspath(folder))
    # A symbolic link ('data/seq' -> '.../rgbd_dataset_freiburg1_rpy') keeps the camera's name in
    # its target: try that when the name given names no camera.
    real = os.path.basename(os.path.realpath(folder))
    for name in dict.fromkeys((given, real)):
        key = _preset_from_name(name.lower())
        if key is not None:
            via = f" {name!r}, the target of the link {given!r}" if name != given else ""
            return INTRINSICS_PRESETS[key], f"preset {key} (from the folder name{via})"
    return INTRINSICS_PRESETS["ros_default"], ROS_DEFAULT_GUESS


# The source text of a calibration guessed for want of anything better (validate_sequence warns).
ROS_DEFAULT_GUESS = "preset ros_default (folder name names no camera)"


def _preset_from_name(name: str) -> str | None:
    for key in ("freiburg1", "freiburg2", "freiburg3"):
        short = "fr" + key[-1]
        if key in name or f"{short}_" in name or name.startswith(short):
            return key
    if "bonn" in name or name.startswith("rgbd_bonn"):
        return "bonn"
    return None


def read_camera_yaml(path: str) -> CameraIntrinsics:
    """Read a camera.yaml (fx, fy, cx, cy, width, height, optional depth_factor)."""
    import yaml

    required = ("fx", "fy", "cx", "cy", "width", "height")
    expected = f"expected a mapping with {', '.join(required)} and optionally depth_factor"
    try:
        with open(path, encoding="utf-8-sig") as fh:
            data = load_yaml(fh)
    except IsADirectoryError:
        raise InputError(path, f"is a folder ({expected})") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror}; {expected})") from None
    except UnicodeDecodeError:
        raise InputError(path, f"not a text file ({expected})") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(path, expected)
    keys = {str(k) for k in data}
    missing = [k for k in required if k not in keys]
    if missing:
        raise InputError(path, f"missing keys {', '.join(missing)} ({expected})")
    unknown = sorted(keys - set(required) - {"depth_factor"})
    if unknown:
        raise InputError(path, f"unknown keys {', '.join(unknown)} ({expected})")

    def number(key, default=None, integer=False):
        value = data.get(key, default)
        if isinstance(value, str):  # a quoted number, as some hand-written files have
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(path, f"{key} is {value!r}, expected a number")
        if not math.isfinite(value) or value <= 0 and key not in ("cx", "cy"):
            raise InputError(path, f"{key} is {value!r}, expected a finite positive number")
        if integer:
            if float(value) != int(value):
                raise InputError(path, f"{key} is {value!r}, expected a whole number of pixels")
            return int(value)
        return float(value)

    width, height = number("width", integer=True), number("height", integer=True)
    cx, cy = number("cx"), number("cy")
    # A principal point off the image is a typo or another camera's values (cx = 5000 on a 320-wide
    # image tracked "fine" to a 1.36 m ATE, 250x the right calibration's): refuse it.
    for key, value, size in (("cx", cx, width), ("cy", cy, height)):
        if not 0 <= value <= size:
            raise InputError(path, f"{key} is {value!r}, expected a pixel position inside the image "
                                   f"(0..{size}, as {'width' if key == 'cx' else 'height'} is {size})")
    fx, fy = number("fx"), number("fy")
    # A focal length below 1/20 of the image size is a field of view over 169 degrees: normalised
    # intrinsics (fx ~ 0.8, some datasets give them so) or a typo, never an RGB-D camera.
    for key, value, size, side in (("fx", fx, width, "width"), ("fy", fy, height, "height")):
        if value < size / 20:
            raise InputError(path, f"{key} is {value!r}, expected a focal length in pixels (at least {size / 20:g} "
                                   f"for {side} {size}; normalised intrinsics must be multiplied by the image size)")
    return CameraIntrinsics(fx, fy, cx, cy, width, height, number("depth_factor", 5000.0))


def write_camera_yaml(path: str, cam: CameraIntrinsics) -> None:
    import yaml

    with atomic_open(path) as fh:
        yaml.safe_dump(cam.to_dict(), fh, sort_keys=False)


# ---- list files (rgb.txt, depth.txt) -------------------------------------------------------

def _data_lines(path: str):
    """Yield (line_number, fields) of the non-comment, non-empty lines of a text file.

    Fields are separated by spaces, tabs or commas (the TUM tools accept all three).
    """
    try:
        with open(path, encoding="utf-8-sig", errors="strict") as fh:
            # Text mode turns \r\n and \r into \n; split only there, so that line numbers
            # match an editor's (str.splitlines also splits at \x0c, \x85, \u2028...).
            lines = fh.read().split("\n")
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, expected a text file") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (expected UTF-8/ASCII lines)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "\x00" in line:
            raise InputError(path, "contains a NUL byte (expected a text file)", number)
        yield number, line.replace(",", " ").split()


def _parse_time(path: str, number: int, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"expected a timestamp in seconds, got {text[:40]!r}", number) from None
    if not math.isfinite(value):
        raise InputError(path, f"timestamp {text[:40]!r} is not a finite number", number)
    return value


def _check_increasing(path: str, times: list[float], numbers: list[int], allow_duplicates: bool = False,
                      what: str = "timestamp") -> None:
    for k in range(1, len(times)):
        if times[k] == times[k - 1] and not allow_duplicates:
            raise InputError(path, f"duplicate {what} {times[k]:.6f} (also on line {numbers[k - 1]}; "
                                   f"{what}s must increase)", numbers[k])
        if times[k] < times[k - 1]:
            raise InputError(
                path, f"{what} {times[k]:.6f} is before the previous one {times[k - 1]:.6f} on line "
                      f"{numbers[k - 1]} ({what}s must {'not decrease' if allow_duplicates else 'increase'})",
                numbers[k])


def _read_list(path: str) -> tuple[list[tuple[float, str]], list[int]]:
    entries, numbers, spaced = [], [], []
    for number, fields in _data_lines(path):
        if len(fields) < 2:
            raise InputError(path, f"expected 'timestamp filename', got {' '.join(fields)[:60]!r}", number)
        entries.append((_parse_time(path, number, fields[0]), fields[1]))
        numbers.append(number)
        if len(fields) > 2:
            spaced.append((number, fields[1], " ".join(fields[1:])))
    if not entries:
        raise InputError(path, "no entries (expected lines 'timestamp filename')")
    _check_seconds(path, [t for t, _ in entries], numbers[0])
    _check_increasing(path, [t for t, _ in entries], numbers)
    _check_no_spaced_names(path, spaced)
    return entries, numbers


# Frame timestamps are seconds (since 1970 for TUM and Bonn, or since the recording's start). Above
# 1e11 s (the year 5138) they are another unit, e.g. ROS nanoseconds: a run would take every frame
# interval as 10^3-10^9 s (the tracker's motion prior is per second) and track badly, exit 0.
_SECONDS_LIMIT = 1e11


def _check_seconds(path: str, times: list[float], number: int) -> None:
    """Raise if the list's timestamps are not seconds; the unit is named from the frame interval
    (the one that makes it nearest 1/30 s), else from the size of the first timestamp."""
    t = times[0]
    if abs(t) < _SECONDS_LIMIT:
        return
    steps = np.diff(np.asarray(times[:1000], dtype=np.float64))
    step = float(np.median(steps)) if steps.size else 0.0
    if step > 0:
        factor, unit, text = min(TIME_UNITS, key=lambda u: abs(math.log10(step / u[0] * 30)))
        why = f"its frames are {step:.3g} apart, so it looks like {unit}"
    else:
        factor, unit, text = next((u for u in TIME_UNITS[::-1] if abs(t) / u[0] < _SECONDS_LIMIT), TIME_UNITS[0])
        why = f"it looks like {unit}"
    raise InputError(path, f"timestamp {t:.0f} is not in seconds: {why} (expected seconds: divide the timestamps "
                           f"by {text})", number)


def _check_no_spaced_names(path: str, spaced: list[tuple[int, str, str]]) -> None:
    """Columns are separated by spaces (the TUM format, read so by the TUM tools and evo), so a file
    name with a space reads as its first word plus ignored extra columns. Where the whole rest of
    the line names an existing file and the first word does not, that is what happened: say so
    instead of reporting the image as missing."""
    folder = os.path.dirname(path)
    for number, first, rest in spaced:
        if os.path.isfile(os.path.join(folder, rest)) and not os.path.exists(os.path.join(folder, first)):
            raise InputError(path, f"file name {rest!r} has a space, but columns are separated by spaces, so it "
                                   f"reads as {first!r} (expected 'timestamp filename' with no space in the "
                                   "name: rename the file and its entry)", number)


def read_file_list(path: str) -> list[tuple[float, str]]:
    """Read a TUM list file ('timestamp filename' per line) into [(t, filename)].

    '#' lines and blank lines are skipped; extra columns are ignored (as TUM's associate.py).
    Timestamps must be strictly increasing; an empty list is an error.
    """
    return _read_list(path)[0]


def write_file_list(path: str, entries, header: str) -> None:
    with atomic_open(path) as fh:
        fh.write(f"# {header}\n# timestamp filename\n")
        for t, name in entries:
            fh.write(f"{t:.6f} {name}\n")


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = 0.02,
              offset: float = 0.0) -> list[tuple[int, int]]:
    """Greedy one-to-one association by smallest time difference, as TUM's associate.py.

    All pairs (a, b) with |a - (b + offset)| < max_difference are sorted by that difference
    (ties by a, then b, as associate.py's tuple sort) and taken in order while both ends are
    free. Returns index pairs sorted by the first index.
    """
    first = np.asarray(first, dtype=np.float64).reshape(-1)
    second = np.asarray(second, dtype=np.float64).reshape(-1) + offset
    if not (max_difference > 0) or first.size == 0 or second.size == 0:
        return []
    candidates = []
    order = np.argsort(second, kind="stable")
    second_sorted = second[order]
    # The search window is widened by a few ulps so that rounding in a -/+ max_difference can
    # never drop a pair; the exact test below decides.
    slack = 4.0 * np.spacing(np.maximum(np.abs(first), abs(max_difference)))
    lows = np.searchsorted(second_sorted, first - max_difference - slack, side="left")
    highs = np.searchsorted(second_sorted, first + max_difference + slack, side="right")
    for i, (a, lo, hi) in enumerate(zip(first, lows, highs)):
        for k in range(lo, hi):
            d = abs(a - second_sorted[k])
            if d < max_difference:
                candidates.append((d, a, second_sorted[k], i, int(order[k])))
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, _, _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def _read_associations(path: str) -> tuple[list[tuple[float, str, float, str]], list[int]]:
    rows, numbers = [], []
    for number, fields in _data_lines(path):
        if len(fields) < 4:
            raise InputError(path, f"expected 't_rgb rgb_file t_depth depth_file', got {' '.join(fields)[:60]!r}",
                             number)
        if len(fields) > 4:
            try:
                float(fields[2])
            except ValueError:
                raise InputError(path, f"expected 't_rgb rgb_file t_depth depth_file', got {len(fields)} columns "
                                       f"{' '.join(fields)[:80]!r}: a file name with a space? (columns are "
                                       "separated by spaces: rename the file)", number) from None
        rows.append((_parse_time(path, number, fields[0]), fields[1], _parse_time(path, number, fields[2]), fields[3]))
        numbers.append(number)
    if not rows:
        raise InputError(path, "no entries (expected lines 't_rgb rgb_file t_depth depth_file')")
    _check_seconds(path, [r[0] for r in rows], numbers[0])
    _check_seconds(path, [r[2] for r in rows], numbers[0])
    _check_increasing(path, [r[0] for r in rows], numbers, what="rgb timestamp")
    # A depth image may serve two colour images in associations made by other tools, but
    # depth time running backwards means the file is scrambled.
    _check_increasing(path, [r[2] for r in rows], numbers, allow_duplicates=True, what="depth timestamp")
    return rows, numbers


def read_associations(path: str) -> list[tuple[float, str, float, str]]:
    """Read associations.txt ('t_rgb rgb_file t_depth depth_file' per line)."""
    return _read_associations(path)[0]


def write_associations(path: str, rows) -> None:
    with atomic_open(path) as fh:
        for t_rgb, rgb, t_depth, depth in rows:
            fh.write(f"{t_rgb:.6f} {rgb} {t_depth:.6f} {depth}\n")


# ---- trajectories --------------------------------------------------------------------------

_TRAJ_COLUMNS = "'timestamp tx ty tz qx qy qz qw'"


def read_trajectory(path: str, name: str | None = None, allow_duplicates: bool = True) -> Trajectory:
    """Read a TUM trajectory file ('timestamp tx ty tz qx qy qz qw' per line, '#' comments).

    Rows must have 8 finite numbers and a non-zero quaternion (normalised here); timestamps
    must not decrease. Spaces, tabs or commas separate columns. Repeated timestamps are
    accepted by default because the published TUM ground truth has them (fr2_desk line
    10863); evo reads such files too.
    """
    rows, numbers = [], []
    for number, fields in _data_lines(path):
        if len(fields) != 8:
            raise InputError(path, f"expected 8 columns {_TRAJ_COLUMNS}, got {len(fields)}", number)
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise InputError(path, f"expected 8 numbers {_TRAJ_COLUMNS}, got {' '.join(fields)[:80]!r}",
                             number) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(path, "row has a NaN or infinite value (expected 8 finite numbers)", number)
        big = max(abs(v) for v in values[4:8])  # scaled so that 1e200 components do not overflow
        q_norm = big * math.sqrt(sum((v / big) ** 2 for v in values[4:8])) if big > 0 else 0.0
        if not 1e-9 < q_norm < math.inf:
            raise InputError(path, f"quaternion qx qy qz qw has length {q_norm:g} (expected a unit quaternion)",
                             number)
        rows.append(values)
        numbers.append(number)
    if not rows:
        raise InputError(path, f"no poses (expected lines {_TRAJ_COLUMNS})")
    data = np.array(rows)
    _check_increasing(path, data[:, 0].tolist(), numbers, allow_duplicates)
    q = data[:, 4:8] / np.max(np.abs(data[:, 4:8]), axis=1, keepdims=True)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quat_xyzw_to_matrix(q)
    poses[:, :3, 3] = data[:, 1:4]
    if name is None:
        name = os.path.splitext(os.path.basename(path))[0]
    return Trajectory(data[:, 0], poses, name)


def format_trajectory(traj: Trajectory, header: str | None = None) -> str:
    """TUM trajectory text.

    Timestamps have 6 decimals (microseconds), as in the TUM files and as write_file_list
    writes rgb.txt/depth.txt, so frame and ground-truth times written together stay equal.
    Positions and quaternions are written in Python's shortest round-trip form, so poses read
    back are the same to the last bit (up to quaternion normalisation).
    """
    lines = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    lines.append("# timestamp tx ty tz qx qy qz qw")
    quats = matrix_to_quat_xyzw(traj.poses[:, :3, :3]) if len(traj) else np.zeros((0, 4))
    for t, T, q in zip(traj.timestamps, traj.poses, quats):
        values = (T[0, 3], T[1, 3], T[2, 3], q[0], q[1], q[2], q[3])
        lines.append(f"{t:.6f} " + " ".join(repr(float(v)) for v in values))
    return "\n".join(lines) + "\n"


def write_trajectory(path: str, traj: Trajectory, header: str | None = None) -> None:
    """Write a TUM trajectory file atomically (evo and the TUM tools read it)."""
    with atomic_open(path) as fh:
        fh.write(format_trajectory(traj, header))


# ---- images ----------------------------------------------------------------------------------

def _decode_image(path: str, what: str, listed: str = "") -> np.ndarray:
    """Read and decode one image file as stored (channels in OpenCV's BGR order); every failure
    is a BadFrameError naming the file."""
    return _decode(path, what, listed, rgb8=False)[0]


def _decode(path: str, what: str, listed: str, rgb8: bool) -> tuple[np.ndarray, bool]:
    """(image, in RGB order): _decode_image, but with ``rgb8`` an 8-bit RGB PNG (IHDR bit depth 8,
    colour type 2) comes in RGB order straight from libpng, which saves OpenCV's BGR swap and the
    conversion back after it (0.4 ms of 7.9 for a 640x480 frame)."""
    import cv2

    where = f" (listed in {listed})" if listed else ""
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise BadFrameError(path, f"{what} file not found{where}", kind="missing") from None
    except IsADirectoryError:
        raise BadFrameError(path, f"is a folder, expected a {what} file{where}", kind="missing") from None
    except OSError as exc:
        raise BadFrameError(path, f"cannot read {what} ({exc.strerror}){where}", kind="missing") from None
    if buf.size == 0:
        raise BadFrameError(path, f"{what} file is empty{where}", kind="corrupt")
    # libjpeg decodes a truncated JPEG into a grey-filled image with only a warning, so check
    # its end-of-image marker. libpng rejects a damaged PNG itself but prints "libpng error"
    # to stderr first (past OpenCV's logging), so PNG chunks are checked here beforehand.
    if buf.size >= 2 and buf[0] == 0xFF and buf[1] == 0xD8 and not _jpeg_complete(buf):
        raise BadFrameError(path, f"truncated JPEG {what} (no end-of-image marker){where}", kind="corrupt")
    flags = cv2.IMREAD_UNCHANGED
    if buf.size >= 8 and bytes(buf[:8]) == _PNG_SIGNATURE:
        problem = _png_problem(buf)
        if problem:
            raise BadFrameError(path, f"corrupt or truncated {what} ({problem}){where}", kind="corrupt")
        # IHDR comes first (PNG specification 5.6): bit depth at byte 24, colour type at byte 25.
        if rgb8 and buf.size >= 26 and bytes(buf[12:16]) == b"IHDR" and buf[24] == 8 and buf[25] == 2:
            flags = cv2.IMREAD_COLOR_RGB | cv2.IMREAD_IGNORE_ORIENTATION
        # 8-bit RGB and grey PNGs: the same pixels as OpenCV's, ~1.7x faster (libdeflate);
        # anything else, or a stream that does not decode cleanly, goes to OpenCV below.
        img = png.decode(buf, rgb=flags != cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img, flags != cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error:
        img = None
    if img is None:
        raise BadFrameError(path, f"corrupt or truncated {what} (cannot decode it as PNG/JPEG){where}",
                            kind="corrupt")
    return img, flags != cv2.IMREAD_UNCHANGED


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(buf: np.ndarray) -> str:
    """'' if every chunk of the PNG is complete with a correct CRC up to IEND, else what is wrong.

    PNG chunks are length (4 bytes, big-endian), type (4), data, CRC-32 of type + data (4)
    (PNG specification, ISO/IEC 15948, section 5.3). ~1 ms for a 640x480 frame.
    """
    import struct
    import zlib

    data = memoryview(buf)
    n, pos = len(data), 8
    while True:
        if pos + 8 > n:
            return f"file ends after {pos} bytes without the IEND chunk"
        (length,) = struct.unpack_from(">I", data, pos)
        kind = bytes(data[pos + 4:pos + 8]).decode("latin-1")
        end = pos + 12 + length
        if end > n:
            return f"{kind!r} chunk at byte {pos} runs {end - n} bytes past the end of the file"
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(data[pos + 4:end - 4]) != crc:
            return f"CRC mismatch in the {kind!r} chunk at byte {pos}"
        if kind == "IEND":
            return ""
        pos = end


def _jpeg_complete(buf: np.ndarray) -> bool:
    tail = buf[-64:]
    hits = np.nonzero((tail[:-1] == 0xFF) & (tail[1:] == 0xD9))[0]
    return hits.size > 0


def _shape_text(shape) -> str:
    return f"{shape[1]}x{shape[0]}"


def read_rgb(path: str, expected_shape: tuple[int, int] | None = None, listed: str = "") -> np.ndarray:
    """Read a colour image as HxWx3 uint8 RGB (8-bit grey is expanded, alpha dropped).

    Raises BadFrameError (kind missing/corrupt/format/size) naming the file.
    """
    import cv2

    img, is_rgb = _decode(path, "colour image", listed, rgb8=True)
    if img.dtype != np.uint8:
        raise BadFrameError(path, f"colour image is {img.dtype}, expected 8-bit (uint8)", kind="format")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if is_rgb:  # an 8-bit RGB PNG, decoded in RGB order
        pass
    elif img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 2:  # grey + alpha
        img = cv2.cvtColor(np.ascontiguousarray(img[..., 0]), cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise BadFrameError(path, f"colour image has {img.shape[2]} channels, expected 3 (or grey)", kind="format")
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise BadFrameError(path, f"colour image is {_shape_text(img.shape)}, expected {_shape_text(expected_shape)}",
                            kind="size")
    return img


@functools.lru_cache(maxsize=8)
def _raw_depth_range(depth_factor: float, min_m: float, max_m: float) -> tuple[int, int]:
    """(lo, hi): the 16-bit readings r whose metres float32(r) / depth_factor lie in [min_m, max_m]
    are exactly lo..hi (the conversion is monotonic); (1, 0) when there are none."""
    metres = np.arange(65536, dtype=np.float32) / np.float32(depth_factor)
    ok = np.flatnonzero((metres >= min_m) & (metres <= max_m))
    return (int(ok[0]), int(ok[-1])) if ok.size else (1, 0)


def read_depth(path: str, depth_factor: float, expected_shape: tuple[int, int] | None = None,
               listed: str = "", valid_range: tuple[float, float] | None = None) -> np.ndarray:
    """Read a 16-bit depth PNG as HxW float32 metres (0 = no reading).

    valid_range (min, max metres): readings outside it become 0 too, in the same pass as the
    conversion (the same values as converting first and zeroing after, without the second array).
    Raises BadFrameError naming the file: kind 'format' for 8-bit, float or multi-channel
    depth, 'size' when it differs from ``expected_shape`` (the colour image's size).
    """
    img = _decode_image(path, "depth image", listed)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.dtype != np.uint16 or img.ndim != 2:
        kind = f"{img.dtype}" + ("" if img.ndim == 2 else f" with {img.shape[2]} channels")
        hint = ""
        if img.dtype == np.uint8:
            hint = " (8-bit depth cannot hold metres at mm resolution: was it saved as a picture?)"
        elif img.dtype.kind == "f":
            hint = " (float depth: convert to uint16 = metres * depth_factor)"
        raise BadFrameError(path, f"depth image is {kind}, expected single-channel 16-bit (uint16){hint}",
                            kind="format")
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise BadFrameError(path, f"depth image is {_shape_text(img.shape)}, expected {_shape_text(expected_shape)} "
                                  "(the colour image's size)", kind="size")
    if valid_range is not None:
        lo, hi = _raw_depth_range(float(depth_factor), float(valid_range[0]), float(valid_range[1]))
        if lo > 0 or hi < 65535:
            np.putmask(img, (img < lo) | (img > hi), 0)  # the decoded buffer is this function's own
    # One pass: the readings are cast to float32 and divided there (as astype(float32) / factor).
    return np.divide(img, np.float32(depth_factor), dtype=np.float32)


def read_mask(path: str, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask PNG (255 = dynamic) as HxW bool."""
    img = _decode_image(path, "mask", "")
    if img.ndim == 3:
        img = img[..., 0]
    if img.dtype not in (np.uint8, np.uint16):
        raise BadFrameError(path, f"mask is {img.dtype}, expected an 8-bit PNG (255 = dynamic)", kind="format")
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise BadFrameError(path, f"mask is {_shape_text(img.shape)}, expected {_shape_text(expected_shape)}",
                            kind="size")
    return img > (127 if img.dtype == np.uint8 else 32767)


# ---- sequences -------------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameRecord:
    """Where one associated frame lives (no pixels).

    rgb_listed / depth_listed say which list file and line named the image ('rgb.txt line 7'),
    for error messages.
    """

    index: int
    timestamp: float
    rgb_file: str
    depth_timestamp: float
    depth_file: str
    rgb_listed: str = ""
    depth_listed: str = ""


class TumSequence:
    """A TUM-layout RGB-D sequence; frames are read from disk when asked for.

    Parameters: folder; intrinsics (None = camera.yaml, else a preset from the folder name);
    depth_factor (None = from the intrinsics); max_difference / offset for rgb-depth association
    when there is no associations.txt (TUM's defaults: 0.02 s, 0).

    Problems of the whole sequence (missing folder or list file, malformed or empty lists,
    timestamps out of order, no rgb/depth pair) raise InputError when it is opened; problems of
    one frame raise BadFrameError when that frame is read, so the caller can skip it.
    """

    def __init__(self, folder: str, intrinsics: CameraIntrinsics | str | None = None,
                 depth_factor: float | None = None, max_difference: float = 0.02, offset: float = 0.0,
                 use_associations: bool = True):
        folder = os.fspath(folder)
        if not os.path.isdir(folder):
            what = "is not a folder" if os.path.exists(folder) else "sequence folder not found"
            raise InputError(folder, f"{what} (expected a folder with rgb.txt and depth.txt)")
        self.folder = folder
        self.name = os.path.basename(os.path.abspath(folder))
        if isinstance(intrinsics, str):
            if intrinsics not in INTRINSICS_PRESETS:
                raise InputError(folder, f"unknown camera preset {intrinsics!r} "
                                         f"(expected one of {', '.join(INTRINSICS_PRESETS)})")
            cam, self.intrinsics_source = INTRINSICS_PRESETS[intrinsics], f"preset {intrinsics}"
        elif intrinsics is None:
            cam, self.intrinsics_source = intrinsics_for_sequence(folder)
        else:
            cam, self.intrinsics_source = intrinsics, "given"
        if depth_factor is not None:
            from dataclasses import replace

            if not (math.isfinite(depth_factor) and depth_factor > 0):
                raise InputError(folder, f"depth factor {depth_factor!r}: expected a positive number")
            cam = replace(cam, depth_factor=float(depth_factor))
        self.intrinsics: CameraIntrinsics = cam
        self.max_difference = max_difference
        self.unpaired_rgb = 0  # colour images of rgb.txt that no depth image pairs with (set by _associate)
        self.association_notes: list[str] = []  # associations.txt against rgb.txt / depth.txt (warnings)
        self.records: list[FrameRecord] = self._associate(max_difference, offset, use_associations)
        self._groundtruth: Trajectory | None | bool = False  # False = not read yet

    def _associate(self, max_difference: float, offset: float, use_associations: bool) -> list[FrameRecord]:
        assoc_path = os.path.join(self.folder, "associations.txt")
        if use_associations and os.path.isfile(assoc_path):
            rows, numbers = _read_associations(assoc_path)
            self._check_associations(assoc_path, rows, numbers, max_difference)
            return [FrameRecord(i, r[0], r[1], r[2], r[3], f"associations.txt line {n}", f"associations.txt line {n}")
                    for i, (r, n) in enumerate(zip(rows, numbers))]
        rgb_path, depth_path = os.path.join(self.folder, "rgb.txt"), os.path.join(self.folder, "depth.txt")
        for path in (rgb_path, depth_path):
            if not os.path.exists(path):
                raise InputError(path, "file not found (a TUM sequence folder needs rgb.txt and depth.txt, "
                                       "or associations.txt)")
        rgb, rgb_lines = _read_list(rgb_path)
        depth, depth_lines = _read_list(depth_path)
        pairs = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), max_difference, offset)
        if not pairs:
            span = lambda entries: f"{entries[0][0]:.6f}..{entries[-1][0]:.6f}"  # noqa: E731
            raise InputError(rgb_path, f"no rgb/depth pairs within {max_difference} s of each other "
                                       f"(rgb.txt spans {span(rgb)}, depth.txt spans {span(depth)}"
                                       f"{f', offset {offset} s' if offset else ''})")
        self.unpaired_rgb = len(rgb) - len(pairs)
        return [FrameRecord(k, rgb[i][0], rgb[i][1], depth[j][0], depth[j][1],
                            f"rgb.txt line {rgb_lines[i]}", f"depth.txt line {depth_lines[j]}")
                for k, (i, j) in enumerate(pairs)]

    def _check_associations(self, path: str, rows, numbers, max_difference: float) -> None:
        """associations.txt against the rgb.txt / depth.txt beside it, when they are there.

        A file given another timestamp than its list gives it is an error: the frames' times (the
        trajectory's, matched against the ground truth) would silently be those of other lists (a
        stale file made before the lists were edited, or for another recording). Colour images
        that no row uses, and rows whose colour and depth are further apart than
        input.max_difference, are warnings (association_notes).
        """
        for column, list_name in ((0, "rgb.txt"), (2, "depth.txt")):
            list_path = os.path.join(self.folder, list_name)
            if not os.path.isfile(list_path):
                continue
            try:
                entries, list_numbers = _read_list(list_path)
            except InputError:
                continue  # the run uses associations.txt; a broken list beside it is not read
            # A file may be listed under several timestamps (a sequence that replays its frames):
            # a row is wrong only when its timestamp is none of them.
            listed: dict[str, list[tuple[float, int]]] = {}
            for (t, name), n in zip(entries, list_numbers):
                listed.setdefault(name, []).append((t, n))
            for row, number in zip(rows, numbers):
                t, name = row[column], row[column + 1]
                if name in listed and all(abs(t_list - t) > 1e-5 for t_list, _ in listed[name]):
                    t_list, n_list = min(listed[name], key=lambda e: abs(e[0] - t))
                    raise InputError(path, f"gives {name} the timestamp {t:.6f}, but {list_name} line {n_list} "
                                           f"gives it {t_list:.6f} (expected the same timestamps: associations.txt "
                                           "was made for other lists; make it again from rgb.txt and depth.txt, "
                                           "e.g. with TUM's associate.py, or delete it)", number)
            if column == 0:
                used = {row[1] for row in rows}
                unused = sum(1 for _, name in entries if name not in used)
                if unused:
                    self.association_notes.append(
                        f"{path}: pairs {len(entries) - unused} of the {len(entries)} colour images of rgb.txt "
                        f"({unused} not used: associations.txt is used as it is)")
        gaps = [(abs(r[2] - r[0]), n) for r, n in zip(rows, numbers) if abs(r[2] - r[0]) > max_difference]
        if gaps:
            worst, line = max(gaps)
            self.association_notes.append(
                f"{path}: {len(gaps)} of {len(rows)} rows pair colour and depth more than input.max_difference "
                f"({max_difference} s) apart (largest {worst:.3f} s, line {line}; expected pairs as TUM's "
                "associate.py makes them)")

    def __len__(self) -> int:
        return len(self.records)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([r.timestamp for r in self.records])

    @property
    def shape(self) -> tuple[int, int]:
        return (self.intrinsics.height, self.intrinsics.width)

    def frame(self, index: int, allow_empty_depth: bool = False,
              depth_range: tuple[float, float] | None = None) -> RGBDFrame:
        """Read frame ``index`` from disk (colour, depth), checking sizes and formats.

        depth_range (min, max metres): depth readings outside it are 0 (no reading) in the frame.

        Raises BadFrameError (with .index set) for a missing, corrupt, wrongly sized or wrongly
        typed image, and (kind 'empty_depth') for a depth image without a single reading,
        unless ``allow_empty_depth``; that error carries the decoded frame as ``.frame``, so a
        caller that treats such frames as tracking loss need not read them again.
        """
        r = self.records[index]
        rgb_path = os.path.join(self.folder, r.rgb_file)
        depth_path = os.path.join(self.folder, r.depth_file)
        try:
            rgb = read_rgb(rgb_path, None, r.rgb_listed)
            if rgb.shape[:2] != self.shape:
                raise BadFrameError(rgb_path, f"colour image is {_shape_text(rgb.shape)}, but the camera "
                                              f"({self.intrinsics_source}) is {_shape_text(self.shape)}", kind="size")
            depth = read_depth(depth_path, self.intrinsics.depth_factor, rgb.shape[:2], r.depth_listed, depth_range)
        except BadFrameError as exc:
            exc.index = r.index
            raise
        frame = RGBDFrame(r.index, r.timestamp, rgb, depth, rgb_path, depth_path, r.depth_timestamp)
        if not allow_empty_depth and not depth.any():  # depth is never negative
            what = "all zeros" if depth_range is None else f"all zeros or outside {depth_range[0]:g}..{depth_range[1]:g} m"
            exc = BadFrameError(depth_path, f"depth image has no valid reading ({what})", kind="empty_depth",
                                index=r.index)
            exc.frame = frame  # the caller may still use it (e.g. as a tracking-loss frame)
            raise exc
        return frame

    def __getitem__(self, index: int) -> RGBDFrame:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        return self.frame(index)

    def __iter__(self):
        for i in range(len(self)):
            yield self.frame(i)

    def frame_name(self, index: int) -> str:
        """Stem of the rgb file of frame ``index`` (per-frame outputs are named by it)."""
        return os.path.splitext(os.path.basename(self.records[index].rgb_file))[0]

    @property
    def groundtruth(self) -> Trajectory | None:
        """The sequence's groundtruth.txt as read (None if it has none)."""
        if self._groundtruth is False:
            path = os.path.join(self.folder, "groundtruth.txt")
            self._groundtruth = read_trajectory(path, "groundtruth") if os.path.isfile(path) else None
        return self._groundtruth

    def groundtruth_at(self, timestamps=None, max_gap: float = 0.1) -> tuple[np.ndarray, np.ndarray] | None:
        """Ground-truth T_world_cam at the given (default: frame) timestamps.

        Interpolated (linear + SLERP) between ground-truth samples at most ``max_gap`` s apart.
        Returns (poses (M, 4, 4), valid (M,) bool), or None without ground truth.
        """
        gt = self.groundtruth
        if gt is None:
            return None
        query = self.timestamps if timestamps is None else np.asarray(timestamps)
        return interpolate_poses(gt.timestamps, gt.poses, query, max_gap=max_gap)

    def mask_path(self, index: int) -> str:
        return os.path.join(self.folder, "masks", self.frame_name(index) + ".png")

    @property
    def has_true_masks(self) -> bool:
        return os.path.isdir(os.path.join(self.folder, "masks"))

    def true_mask(self, index: int) -> np.ndarray:
        """The true dynamic mask of frame ``index`` (generated sequences have masks/)."""
        try:
            return read_mask(self.mask_path(index), self.shape)
        except BadFrameError as exc:
            exc.index = index
            raise


# ---- checking a sequence before a run ------------------------------------------------------

@dataclass(frozen=True)
class SequenceCheck:
    """What validate_sequence found. Sequence-level problems raise instead of landing here.

    frames: number of associated frames; images_checked: frames whose images were decoded;
    bad_frames: per-frame problems (BadFrameError, .index and .kind set), in frame order;
    groundtruth_poses: rows in groundtruth.txt (0 = none); groundtruth_coverage: fraction of
    frames with an interpolated ground-truth pose (nan without ground truth); warnings: text.
    """

    folder: str
    frames: int
    images_checked: int
    bad_frames: tuple = ()
    groundtruth_poses: int = 0
    groundtruth_coverage: float = float("nan")
    warnings: tuple = ()

    @property
    def ok(self) -> bool:
        return not self.bad_frames

    @property
    def bad_indices(self) -> list[int]:
        return sorted({e.index for e in self.bad_frames if e.index is not None})

    def summary(self) -> str:
        text = f"{self.folder}: {self.frames} frames, {self.images_checked} decoded, {len(self.bad_frames)} bad"
        if self.groundtruth_poses:
            text += f", ground truth {self.groundtruth_poses} poses covering {self.groundtruth_coverage:.0%} of frames"
        return text


# Colour images whose pixels differ by at most this many grey levels count as blank (lens covered,
# colour stream failed): the photometric tracker has nothing to align.
_UNIFORM_COLOUR = 2


def _no_usable_frame(first: InputError, count: int, how: str) -> None:
    """Raise the InputError of a sequence none of whose frames can be used, named by its first bad file."""
    every = "it is the only frame" if count == 1 else f"all {count} {how} frames are unusable"
    raise InputError(first.path, f"{first.reason} ({every}: the sequence has no frame to run on)")


def validate_sequence(seq: TumSequence | str, check_images: bool | str = "first", on_bad_frame: str = "report",
                      max_gap: float = 0.1, depth_range: tuple[float, float] | None = None) -> SequenceCheck:
    """Check a sequence before a run, so that a bad input fails in a second, not after an hour.

    Always (cheap, no image decoding): the list files parse (done when the sequence opens), every
    listed image file exists, groundtruth.txt parses and covers the frames.
    check_images: False = no decoding; "first" (default) = decode the first frame whose files
    exist and check its sizes against each other and the camera; "all" = decode every frame.
    on_bad_frame: "report" (or "skip") collects per-frame problems in the result; "stop" raises
    the first one. depth_range (min, max metres): depth readings outside it do not count as
    readings (a run uses input.min_depth/max_depth). Raises InputError for problems of the whole
    sequence: images whose size is not the camera's (every frame would fail), and a sequence
    with no usable frame (every listed file missing, or, when the first frame is bad, every frame
    of a sample spread over the sequence bad too: a run would skip or lose every frame). A frame
    of uniform colour (lens covered, colour stream failed) counts as unusable for that rule but is
    not a bad frame (a run tracks it as lost).
    """
    if check_images not in (False, None, "first", "all"):
        raise ValueError(f"check_images must be False, 'first' or 'all', got {check_images!r}")
    if on_bad_frame not in ("report", "skip", "stop"):
        raise ValueError(f"on_bad_frame must be 'report', 'skip' or 'stop', got {on_bad_frame!r}")
    if not isinstance(seq, TumSequence):
        seq = TumSequence(seq)
    bad: dict[int, BadFrameError] = {}

    def found(exc: BadFrameError) -> None:
        if on_bad_frame == "stop":
            raise exc
        bad.setdefault(exc.index, exc)

    # 1. Every listed file exists (stat only).
    for r in seq.records:
        for name, listed in ((r.rgb_file, r.rgb_listed), (r.depth_file, r.depth_listed)):
            path = os.path.join(seq.folder, name)
            if not os.path.isfile(path):
                found(BadFrameError(path, f"image file not found (listed in {listed})", kind="missing", index=r.index))
                break

    if len(bad) == len(seq):
        _no_usable_frame(bad[0], len(seq), "listed")

    # 2. Decode the first frame (or all): sizes against each other and the camera. Colour
    #    images of another size than the camera's mean a wrong calibration, not a bad frame.
    decoded = 0
    if check_images:
        indices = [i for i in range(len(seq)) if i not in bad]
        if indices:
            first = seq.records[indices[0]]
            path = os.path.join(seq.folder, first.rgb_file)
            try:
                shape = read_rgb(path, None, first.rgb_listed).shape[:2]
            except BadFrameError:
                shape = seq.shape  # reported with its frame below
            if shape != seq.shape:
                raise InputError(path, f"colour image is {_shape_text(shape)}, but the camera "
                                       f"({seq.intrinsics_source}) is {_shape_text(seq.shape)}: the calibration "
                                       "does not fit this sequence (add a camera.yaml or choose input.camera)")
        usable = 0
        blank: dict[int, InputError] = {}  # frames of uniform colour: read fine, but nothing to track

        def use(i: int) -> bool:
            frame = seq.frame(i, depth_range=depth_range)
            low, high = int(frame.rgb.min()), int(frame.rgb.max())
            if high - low <= _UNIFORM_COLOUR:
                blank[i] = InputError(frame.rgb_path, f"colour image is uniform (every pixel {low}..{high}), "
                                                      "expected a picture with texture to track")
                return False
            return True

        for i in indices[:1] if check_images == "first" else indices:
            try:
                usable += use(i)
            except BadFrameError as exc:
                found(exc)
            decoded += 1
        if check_images == "first" and indices and not usable:
            # The first frame is bad: one bad frame, or all of them (depth saved as 8-bit, the
            # wrong depth factor, no depth at all)? A sample spread over the rest tells, so that a
            # run does not skip or lose every frame and call it complete.
            rest = indices[1:]
            sample = [rest[round(k * (len(rest) - 1) / 7)] for k in range(8)] if len(rest) > 8 else rest
            for i in dict.fromkeys(sample):
                decoded += 1
                try:
                    if use(i):
                        usable += 1
                        break
                except BadFrameError as exc:
                    found(exc)
        if indices and not usable:
            # e.g. a covered lens or a colour stream that failed (black for the whole run): every
            # frame would be tracked as lost and the run would still end 'complete'.
            _no_usable_frame(bad.get(indices[0]) or blank[indices[0]], decoded, "checked")

    # 3. Ground truth parses and overlaps the frames.
    warnings = []
    if seq.intrinsics_source == ROS_DEFAULT_GUESS:
        # A renamed TUM folder would run on the wrong calibration, and nothing else would say so.
        warnings.append(f"{seq.folder}: no camera.yaml and the folder name names no camera (TUM freiburg1/2/3, "
                        "Bonn): using the ROS default intrinsics 525/525/319.5/239.5 (expected a camera.yaml "
                        "or --set input.camera=PRESET when that is not the camera)")
    warnings.extend(seq.association_notes)
    if seq.unpaired_rgb:
        n_rgb = len(seq) + seq.unpaired_rgb
        warnings.append(f"{os.path.join(seq.folder, 'rgb.txt')}: {seq.unpaired_rgb} of {n_rgb} colour images have "
                        f"no depth image within {seq.max_difference} s and are not used")
    gt = seq.groundtruth
    coverage = float("nan")
    if gt is not None:
        _, valid = seq.groundtruth_at(max_gap=max_gap)
        coverage = float(np.mean(valid)) if len(valid) else 0.0
        if coverage == 0.0:
            hint = time_unit_hint(seq.timestamps, gt.timestamps, "rgb.txt", "groundtruth.txt") if len(seq) else ""
            warnings.append(f"{os.path.join(seq.folder, 'groundtruth.txt')}: no frame lies within the ground truth "
                            f"({gt.timestamps[0]:.6f}..{gt.timestamps[-1]:.6f}, gaps <= {max_gap} s){hint}")
        elif coverage < 1.0:
            warnings.append(f"{os.path.join(seq.folder, 'groundtruth.txt')}: {np.sum(~valid)} of {len(valid)} "
                            "frames have no ground-truth pose")
    return SequenceCheck(seq.folder, len(seq), decoded, tuple(bad[k] for k in sorted(bad)),
                         len(gt) if gt is not None else 0, coverage, tuple(warnings))
