"""Streaming writer of a TUM-layout sequence folder (what every generator here produces).

Images go to disk as each frame is added (nothing is kept but the file names), so sequences of
any length run in constant memory. The list files, ground truth and camera.yaml are written at
the end, atomically: a folder with an rgb.txt is complete.
"""

from __future__ import annotations

import os

import numpy as np

from dynslam.errors import OutputError
from dynslam.io.files import check_not_broken_link, write_png
from dynslam.io.tum import write_associations, write_camera_yaml, write_file_list, write_trajectory
from dynslam.types import CameraIntrinsics, Trajectory


def prepare_output(out_dir, overwrite: bool = False, source: str | None = None) -> str:
    """Create ``out_dir`` (must be new or empty unless ``overwrite``) and return it as str.

    ``source``: the folder the sequence is made from, which is never the output (overwrite
    would replace its frames with the edited ones)."""
    out_dir = os.fspath(out_dir)
    check_not_broken_link(out_dir, "a new output folder")
    if os.path.exists(out_dir):
        if not os.path.isdir(out_dir):
            raise OutputError(f"{out_dir}: exists and is not a folder (expected a new output folder)")
        if source is not None and os.path.samefile(out_dir, source):
            raise OutputError(f"{out_dir}: is the source sequence folder (expected a new output folder)")
        if os.listdir(out_dir) and not overwrite:
            raise OutputError(f"{out_dir}: folder is not empty (choose a new folder, or overwrite)")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot create folder ({exc.strerror})") from None
    return out_dir


def frame_name(timestamp: float) -> str:
    """TUM names frames by their timestamp with 6 decimals."""
    return f"{timestamp:.6f}"


class SequenceWriter:
    """Write frames of one sequence: rgb/, depth/, masks/ and, at ``close``, the list files."""

    def __init__(self, out_dir: str, intrinsics: CameraIntrinsics, with_masks: bool = True):
        self.out_dir = out_dir
        self.intrinsics = intrinsics
        self.with_masks = with_masks
        for sub in ("rgb", "depth") + (("masks",) if with_masks else ()):
            os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
        self.rows: list[tuple[float, str, float, str]] = []

    def add(self, timestamp: float, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray | None = None,
            name: str | None = None, depth_timestamp: float | None = None, depth_name: str | None = None) -> str:
        """Write one frame. rgb HxWx3 uint8 RGB; depth HxW float metres (0 = none); mask HxW bool.

        Returns the frame's file stem (masks/ uses the rgb file's stem).
        """
        import cv2

        name = name or frame_name(timestamp)
        depth_timestamp = timestamp if depth_timestamp is None else depth_timestamp
        depth_name = depth_name or name
        h, w = self.intrinsics.height, self.intrinsics.width
        if rgb.shape != (h, w, 3) or depth.shape != (h, w):
            raise ValueError(f"frame is {rgb.shape}/{depth.shape}, expected ({h}, {w}, 3)/({h}, {w})")
        rgb_rel, depth_rel = f"rgb/{name}.png", f"depth/{depth_name}.png"
        write_png(os.path.join(self.out_dir, rgb_rel), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        write_png(os.path.join(self.out_dir, depth_rel), depth_to_u16(depth, self.intrinsics.depth_factor))
        if self.with_masks:
            if mask is None:
                mask = np.zeros((h, w), bool)
            write_png(os.path.join(self.out_dir, "masks", name + ".png"), np.where(mask, 255, 0).astype(np.uint8))
        self.rows.append((timestamp, rgb_rel, depth_timestamp, depth_rel))
        return name

    def copy(self, src_dir: str, timestamp: float, rgb_file: str, depth_timestamp: float, depth_file: str,
             mask_file: str | None = None) -> None:
        """Copy one frame's files unchanged from ``src_dir`` (same relative names)."""
        for rel in (rgb_file, depth_file):
            copy_atomic(os.path.join(src_dir, rel), os.path.join(self.out_dir, rel))
        if self.with_masks and mask_file is not None:
            name = os.path.splitext(os.path.basename(rgb_file))[0]
            copy_atomic(mask_file, os.path.join(self.out_dir, "masks", name + ".png"))
        self.rows.append((timestamp, rgb_file, depth_timestamp, depth_file))

    def close(self, groundtruth: Trajectory | None, header: str, groundtruth_path: str | None = None) -> None:
        """Write rgb.txt, depth.txt, associations.txt, groundtruth.txt and camera.yaml.

        groundtruth_path: copy this file verbatim instead of writing ``groundtruth``.
        """
        out = self.out_dir
        write_file_list(os.path.join(out, "rgb.txt"), [(r[0], r[1]) for r in self.rows], f"color images ({header})")
        write_file_list(os.path.join(out, "depth.txt"), [(r[2], r[3]) for r in self.rows], f"depth maps ({header})")
        write_associations(os.path.join(out, "associations.txt"), self.rows)
        if groundtruth_path is not None:
            copy_atomic(groundtruth_path, os.path.join(out, "groundtruth.txt"))
        elif groundtruth is not None:
            write_trajectory(os.path.join(out, "groundtruth.txt"), groundtruth,
                             f"ground truth T_world_cam (camera optical frame: x right, y down, z forward)\n{header}")
        write_camera_yaml(os.path.join(out, "camera.yaml"), self.intrinsics)


def copy_atomic(src: str, dst: str) -> None:
    """Copy a file so that ``dst`` is either absent or complete (temporary file, then rename)."""
    import shutil

    from dynslam.errors import InputError

    os.makedirs(os.path.dirname(dst) or ".", exist_ok=True)
    tmp = os.path.join(os.path.dirname(dst), "." + os.path.basename(dst) + ".tmp")
    try:
        shutil.copyfile(src, tmp)
    except FileNotFoundError:
        raise InputError(src, "file not found (listed in the sequence but missing)") from None
    except OSError as exc:
        raise OutputError(f"{dst}: cannot copy {src} ({exc.strerror})") from None
    os.replace(tmp, dst)


def depth_to_u16(depth: np.ndarray, depth_factor: float) -> np.ndarray:
    """Metres -> 16-bit depth image (value = metres * factor, 0 = no reading, clipped at 65535)."""
    d = np.asarray(depth, dtype=np.float64) * depth_factor
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    return np.clip(np.rint(d), 0, 65535).astype(np.uint16)
