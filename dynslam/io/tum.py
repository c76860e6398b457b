"""TUM RGB-D sequences and TUM trajectory files.

A sequence folder holds rgb.txt, depth.txt, optionally groundtruth.txt and associations.txt,
and the images they list. The Bonn RGB-D Dynamic dataset and the sequences dynslam generates
use the same layout (generated ones add camera.yaml and masks/).

Everything format-specific happens here: TUM's (x, y, z, w) quaternions, 16-bit depth with a
depth factor, BGR images from OpenCV. Frames are read lazily, one at a time.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from dynslam.errors import InputError
from dynslam.geometry import interpolate_poses, matrix_to_quat_xyzw, quat_xyzw_to_matrix
from dynslam.io.files import atomic_open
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
    if os.path.isfile(cam_yaml):
        return read_camera_yaml(cam_yaml), cam_yaml
    name = os.path.basename(os.path.normpath(folder)).lower()
    for key in ("freiburg1", "freiburg2", "freiburg3"):
        short = "fr" + key[-1]
        if key in name or f"{short}_" in name or name.startswith(short):
            return INTRINSICS_PRESETS[key], f"preset {key} (from the folder name)"
    if "bonn" in name or name.startswith("rgbd_bonn"):
        return INTRINSICS_PRESETS["bonn"], "preset bonn (from the folder name)"
    return INTRINSICS_PRESETS["ros_default"], "preset ros_default (folder name names no camera)"


def read_camera_yaml(path: str) -> CameraIntrinsics:
    import yaml

    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(path, "expected a mapping with fx, fy, cx, cy, width, height")
    required = ("fx", "fy", "cx", "cy", "width", "height")
    missing = [k for k in required if k not in data]
    if missing:
        raise InputError(path, f"missing keys {', '.join(missing)} (expected {', '.join(required)}, depth_factor)")
    unknown = sorted(set(data) - set(required) - {"depth_factor"})
    if unknown:
        raise InputError(path, f"unknown keys {', '.join(unknown)} (expected {', '.join(required)}, depth_factor)")
    try:
        cam = CameraIntrinsics(
            float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
            int(data["width"]), int(data["height"]), float(data.get("depth_factor", 5000.0)),
        )
    except (TypeError, ValueError):
        raise InputError(path, "fx, fy, cx, cy, depth_factor must be numbers and width, height integers") from None
    if cam.fx <= 0 or cam.fy <= 0 or cam.width <= 0 or cam.height <= 0 or cam.depth_factor <= 0:
        raise InputError(path, "fx, fy, width, height and depth_factor must be positive")
    return cam


def write_camera_yaml(path: str, cam: CameraIntrinsics) -> None:
    import yaml

    with atomic_open(path) as fh:
        yaml.safe_dump(cam.to_dict(), fh, sort_keys=False)


# ---- list files (rgb.txt, depth.txt) -------------------------------------------------------

def _data_lines(path: str):
    """Yield (line_number, fields) of the non-comment, non-empty lines of a text file."""
    try:
        with open(path, encoding="utf-8", errors="strict") as fh:
            lines = fh.readlines()
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, expected a text file") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        yield number, line.replace(",", " ").split()


def _parse_time(path: str, number: int, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"expected a timestamp in seconds, got {text!r}", number) from None
    if not math.isfinite(value):
        raise InputError(path, f"timestamp {text!r} is not a finite number", number)
    return value


def _check_increasing(path: str, times: list[float], numbers: list[int], allow_duplicates: bool = False) -> None:
    for k in range(1, len(times)):
        if times[k] == times[k - 1] and not allow_duplicates:
            raise InputError(path, f"duplicate timestamp {times[k]:.6f} (timestamps must increase)", numbers[k])
        if times[k] < times[k - 1]:
            raise InputError(
                path, f"timestamp {times[k]:.6f} is before the previous one {times[k - 1]:.6f} "
                "(timestamps must increase)", numbers[k])


def read_file_list(path: str) -> list[tuple[float, str]]:
    """Read a TUM list file ('timestamp filename' per line) into [(t, filename)].

    Timestamps must be strictly increasing; an empty list is an error.
    """
    entries, numbers = [], []
    for number, fields in _data_lines(path):
        if len(fields) < 2:
            raise InputError(path, f"expected 'timestamp filename', got {' '.join(fields)!r}", number)
        entries.append((_parse_time(path, number, fields[0]), fields[1]))
        numbers.append(number)
    if not entries:
        raise InputError(path, "no entries (expected lines 'timestamp filename')")
    _check_increasing(path, [t for t, _ in entries], numbers)
    return entries


def write_file_list(path: str, entries, header: str) -> None:
    with atomic_open(path) as fh:
        fh.write(f"# {header}\n# timestamp filename\n")
        for t, name in entries:
            fh.write(f"{t:.6f} {name}\n")


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = 0.02,
              offset: float = 0.0) -> list[tuple[int, int]]:
    """Greedy one-to-one association by smallest time difference, as TUM's associate.py.

    All pairs (a, b) with |a - (b + offset)| < max_difference are sorted by that difference and
    taken in order while both ends are free. Returns index pairs sorted by the first index.
    """
    first = np.asarray(first, dtype=np.float64)
    second = np.asarray(second, dtype=np.float64) + offset
    candidates = []
    order = np.argsort(second)
    second_sorted = second[order]
    for i, a in enumerate(first):
        lo = np.searchsorted(second_sorted, a - max_difference, side="left")
        hi = np.searchsorted(second_sorted, a + max_difference, side="right")
        for k in range(lo, hi):
            d = abs(a - second_sorted[k])
            if d < max_difference:
                candidates.append((d, i, int(order[k])))
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def read_associations(path: str) -> list[tuple[float, str, float, str]]:
    """Read associations.txt ('t_rgb rgb_file t_depth depth_file' per line)."""
    rows, numbers = [], []
    for number, fields in _data_lines(path):
        if len(fields) < 4:
            raise InputError(path, f"expected 't_rgb rgb_file t_depth depth_file', got {' '.join(fields)!r}", number)
        rows.append((_parse_time(path, number, fields[0]), fields[1], _parse_time(path, number, fields[2]), fields[3]))
        numbers.append(number)
    if not rows:
        raise InputError(path, "no entries (expected lines 't_rgb rgb_file t_depth depth_file')")
    _check_increasing(path, [r[0] for r in rows], numbers)
    return rows


def write_associations(path: str, rows) -> None:
    with atomic_open(path) as fh:
        for t_rgb, rgb, t_depth, depth in rows:
            fh.write(f"{t_rgb:.6f} {rgb} {t_depth:.6f} {depth}\n")


# ---- trajectories --------------------------------------------------------------------------

def read_trajectory(path: str, name: str | None = None, allow_duplicates: bool = True) -> Trajectory:
    """Read a TUM trajectory file ('timestamp tx ty tz qx qy qz qw' per line, '#' comments).

    Rows must have 8 finite numbers and a non-zero quaternion; timestamps must not decrease.
    Repeated timestamps are accepted by default because the published TUM ground truth has
    them (fr2_desk line 10863); evo reads such files too.
    """
    times, poses, numbers = [], [], []
    for number, fields in _data_lines(path):
        if len(fields) != 8:
            raise InputError(path, f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(fields)}", number)
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise InputError(path, f"expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {' '.join(fields)!r}",
                             number) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(path, "row has a NaN or infinite value (expected 8 finite numbers)", number)
        q = np.array(values[4:8])
        if np.linalg.norm(q) < 1e-9:
            raise InputError(path, "quaternion qx qy qz qw is zero (expected a rotation)", number)
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix(q)
        T[:3, 3] = values[1:4]
        times.append(values[0])
        poses.append(T)
        numbers.append(number)
    if not times:
        raise InputError(path, "no poses (expected lines 'timestamp tx ty tz qx qy qz qw')")
    _check_increasing(path, times, numbers, allow_duplicates)
    if name is None:
        name = os.path.splitext(os.path.basename(path))[0]
    return Trajectory(np.array(times), np.array(poses), name)


def format_trajectory(traj: Trajectory, header: str | None = None) -> str:
    lines = []
    if header:
        lines.extend(f"# {h}" for h in header.splitlines())
    lines.append("# timestamp tx ty tz qx qy qz qw")
    quats = matrix_to_quat_xyzw(traj.poses[:, :3, :3]) if len(traj) else np.zeros((0, 4))
    for t, T, q in zip(traj.timestamps, traj.poses, quats):
        p = T[:3, 3]
        lines.append(f"{t:.6f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    return "\n".join(lines) + "\n"


def write_trajectory(path: str, traj: Trajectory, header: str | None = None) -> None:
    """Write a TUM trajectory file atomically (evo and the TUM tools read it)."""
    with atomic_open(path) as fh:
        fh.write(format_trajectory(traj, header))


# ---- images ----------------------------------------------------------------------------------

def read_rgb(path: str, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a colour image as HxWx3 uint8 RGB."""
    import cv2

    if not os.path.isfile(path):
        raise InputError(path, "image file not found (listed in the sequence but missing)")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "corrupt or unreadable image (expected an 8-bit colour PNG/JPEG)")
    if img.dtype != np.uint8:
        raise InputError(path, f"colour image is {img.dtype}, expected 8-bit")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise InputError(path, f"image is {img.shape[1]}x{img.shape[0]}, expected "
                               f"{expected_shape[1]}x{expected_shape[0]}")
    return img


def read_depth(path: str, depth_factor: float, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a 16-bit depth PNG as HxW float32 metres (0 = no reading)."""
    import cv2

    if not os.path.isfile(path):
        raise InputError(path, "depth file not found (listed in the sequence but missing)")
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "corrupt or unreadable depth image (expected a 16-bit PNG)")
    if img.dtype != np.uint16 or img.ndim != 2:
        kind = f"{img.dtype}" + ("" if img.ndim == 2 else f" with {img.shape[2]} channels")
        raise InputError(path, f"depth image is {kind}, expected single-channel 16-bit (uint16)")
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise InputError(path, f"depth image is {img.shape[1]}x{img.shape[0]}, expected "
                               f"{expected_shape[1]}x{expected_shape[0]} (the colour image's size)")
    return img.astype(np.float32) / np.float32(depth_factor)


def read_mask(path: str, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a mask PNG (255 = dynamic) as HxW bool."""
    import cv2

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "missing or unreadable mask (expected an 8-bit PNG, 255 = dynamic)")
    if img.ndim == 3:
        img = img[..., 0]
    if expected_shape is not None and img.shape[:2] != tuple(expected_shape):
        raise InputError(path, f"mask is {img.shape[1]}x{img.shape[0]}, expected {expected_shape[1]}x{expected_shape[0]}")
    return img > 127


# ---- sequences -------------------------------------------------------------------------------

@dataclass(frozen=True)
class FrameRecord:
    """Where one associated frame lives (no pixels)."""

    index: int
    timestamp: float
    rgb_file: str
    depth_timestamp: float
    depth_file: str


class TumSequence:
    """A TUM-layout RGB-D sequence; frames are read from disk when asked for.

    Parameters: folder; intrinsics (None = camera.yaml, else a preset from the folder name);
    depth_factor (None = from the intrinsics); max_difference / offset for rgb-depth association
    when there is no associations.txt (TUM's defaults: 0.02 s, 0).
    """

    def __init__(self, folder: str, intrinsics: CameraIntrinsics | str | None = None,
                 depth_factor: float | None = None, max_difference: float = 0.02, offset: float = 0.0,
                 use_associations: bool = True):
        folder = os.fspath(folder)
        if not os.path.isdir(folder):
            raise InputError(folder, "sequence folder not found (expected a folder with rgb.txt and depth.txt)")
        self.folder = folder
        self.name = os.path.basename(os.path.normpath(folder))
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

            cam = replace(cam, depth_factor=float(depth_factor))
        self.intrinsics: CameraIntrinsics = cam
        self.records: list[FrameRecord] = self._associate(max_difference, offset, use_associations)
        self._groundtruth: Trajectory | None | bool = False  # False = not read yet

    def _associate(self, max_difference: float, offset: float, use_associations: bool) -> list[FrameRecord]:
        assoc_path = os.path.join(self.folder, "associations.txt")
        if use_associations and os.path.isfile(assoc_path):
            rows = read_associations(assoc_path)
            return [FrameRecord(i, r[0], r[1], r[2], r[3]) for i, r in enumerate(rows)]
        rgb = read_file_list(os.path.join(self.folder, "rgb.txt"))
        depth = read_file_list(os.path.join(self.folder, "depth.txt"))
        pairs = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), max_difference, offset)
        if not pairs:
            raise InputError(os.path.join(self.folder, "rgb.txt"),
                             f"no rgb/depth pairs within {max_difference} s of each other "
                             f"(checked against {os.path.join(self.folder, 'depth.txt')})")
        return [FrameRecord(k, rgb[i][0], rgb[i][1], depth[j][0], depth[j][1]) for k, (i, j) in enumerate(pairs)]

    def __len__(self) -> int:
        return len(self.records)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([r.timestamp for r in self.records])

    @property
    def shape(self) -> tuple[int, int]:
        return (self.intrinsics.height, self.intrinsics.width)

    def frame(self, index: int) -> RGBDFrame:
        """Read frame ``index`` from disk (colour, depth), checking sizes and formats."""
        r = self.records[index]
        rgb_path = os.path.join(self.folder, r.rgb_file)
        depth_path = os.path.join(self.folder, r.depth_file)
        rgb = read_rgb(rgb_path, self.shape)
        depth = read_depth(depth_path, self.intrinsics.depth_factor, rgb.shape[:2])
        return RGBDFrame(r.index, r.timestamp, rgb, depth, rgb_path, depth_path)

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
        return read_mask(self.mask_path(index), self.shape)
