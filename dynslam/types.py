"""Data passed between the stages of dynslam (numpy only).

Classes holding arrays compare by identity (``eq=False``): the generated ``==`` would compare
arrays elementwise and raise, which also breaks ``x in list``. Trajectory compares its arrays
exactly.

Conventions used everywhere:
- ``T_a_b`` is a 4x4 float64 homogeneous transform mapping points from frame b into frame a.
- Camera frame: x right, y down, z forward (optical frame), metres.
- Twists and 6x6 information matrices are ordered rotation first: ``(wx, wy, wz, vx, vy, vz)``,
  as gtsam's Pose3 local coordinates, with the right perturbation ``T = T_hat @ exp(xi)``.
- Images: ``rgb`` HxWx3 uint8 in RGB order, ``depth`` HxW float32 metres with 0 = invalid,
  masks HxW bool with True = dynamic pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``.

    ``depth_factor`` converts stored 16-bit depth values to metres (metres = value / factor).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    depth_factor: float = 5000.0

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, scale: float) -> "CameraIntrinsics":
        """Intrinsics for the image resized by ``scale`` (pixel-centre convention).

        A pixel centre u in the full image maps to (u + 0.5) * scale - 0.5 in the resized one.
        """
        return replace(
            self,
            fx=self.fx * scale,
            fy=self.fy * scale,
            cx=(self.cx + 0.5) * scale - 0.5,
            cy=(self.cy + 0.5) * scale - 0.5,
            width=int(round(self.width * scale)),
            height=int(round(self.height * scale)),
        )

    def backproject(self, u, v, z) -> np.ndarray:
        """(3, N) camera-frame points of the pixels (u, v) at depth z (metres)."""
        return np.stack([(u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z])

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v), unrounded, of camera-frame points P (3, N) with P[2] > 0."""
        return self.fx * P[0] / P[2] + self.cx, self.fy * P[1] / P[2] + self.cy

    def to_dict(self) -> dict:
        return {
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "width": self.width, "height": self.height, "depth_factor": self.depth_factor,
        }


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One associated colour + depth frame of a sequence.

    index: position of the frame in the sequence (0-based).
    timestamp: seconds (the colour image's timestamp).
    rgb: HxWx3 uint8, RGB order.
    depth: HxW float32, metres, 0 = no reading.
    rgb_path / depth_path: where the images were read from ('' for generated frames).
    depth_timestamp: seconds, when the depth image was taken (NaN = same as ``timestamp``);
        Kinect-style sensors capture depth and colour up to ~15 ms apart.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    rgb_path: str = ""
    depth_path: str = ""
    depth_timestamp: float = float("nan")

    @property
    def gray(self) -> np.ndarray:
        """HxW float32 intensity in [0, 1] (ITU-R BT.601 luma)."""
        rgb = self.rgb.astype(np.float32)
        return (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]) / 255.0

    @property
    def name(self) -> str:
        """File stem used to name per-frame outputs (masks), as the rgb file is named."""
        import os

        if self.rgb_path:
            return os.path.splitext(os.path.basename(self.rgb_path))[0]
        return f"{self.timestamp:.6f}"


@dataclass(frozen=True)
class Detection:
    """One detected object.

    box: (x0, y0, x1, y1) float pixels in the full input image, x0 < x1, y0 < y1.
    """

    class_id: int
    class_name: str
    score: float
    box: tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class OdometryEstimate:
    """Result of aligning a current frame to a reference frame.

    T_ref_cur: 4x4 pose of the current camera in the reference camera frame.
    information: 6x6 inverse covariance of T_ref_cur in the right-perturbation tangent
        space, rotation first (see module docstring).
    ok: the estimate passed the health checks and may be used.
    converged: the optimiser met its convergence criterion.
    residual: final robust mean residual (unitless, documented by the method).
    valid_fraction: fraction of reference pixels that took part in the final iteration.
    iterations: total iterations over all pyramid levels.
    """

    T_ref_cur: np.ndarray
    information: np.ndarray
    ok: bool
    converged: bool = True
    residual: float = 0.0
    valid_fraction: float = 1.0
    iterations: int = 0
    reason: str = ""


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A keyframe as the back end, loop closure and mapping consume it.

    id: 0-based keyframe number; frame_index: index of its frame in the sequence.
    T_world_cam: the keyframe pose as currently estimated.
    mask: HxW bool dynamic mask of the keyframe (True = dynamic), or None.
    """

    id: int
    frame_index: int
    timestamp: float
    frame: RGBDFrame
    T_world_cam: np.ndarray
    mask: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class LoopConstraint:
    """A verified loop between keyframes ``i`` (older) and ``j`` (newer).

    T_i_j: pose of keyframe j in keyframe i's camera frame.
    information: 6x6, rotation first, like OdometryEstimate.information.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    inliers: int
    timestamp_i: float = 0.0
    timestamp_j: float = 0.0


@dataclass(frozen=True)
class Trajectory:
    """Timestamped camera poses.

    timestamps: (N,) float64 seconds, non-decreasing (TUM ground truth repeats a few).
    poses: (N, 4, 4) float64, T_world_cam.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    name: str = field(default="", compare=False)

    def __post_init__(self):
        ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        ps = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if ts.shape[0] != ps.shape[0]:
            raise ValueError(f"{ts.shape[0]} timestamps but {ps.shape[0]} poses")
        object.__setattr__(self, "timestamps", ts)
        object.__setattr__(self, "poses", ps)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    def __eq__(self, other) -> bool:
        """Same timestamps and poses, exactly (the generated __eq__ would compare arrays with
        ``==`` and raise); the name does not count."""
        if not isinstance(other, Trajectory):
            return NotImplemented
        return bool(np.array_equal(self.timestamps, other.timestamps) and np.array_equal(self.poses, other.poses))

    __hash__ = None  # mutable arrays inside: not hashable

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self.poses[:, :3, 3].copy()

    def subset(self, indices) -> "Trajectory":
        idx = np.asarray(indices)
        return Trajectory(self.timestamps[idx], self.poses[idx], self.name)

    def transformed(self, T_new_world: np.ndarray, scale: float = 1.0) -> "Trajectory":
        """Return the trajectory expressed in another world frame (optionally scaled first).

        Each pose becomes T_new_world @ S(scale) @ T_world_cam, where S scales translation.
        """
        poses = self.poses.copy()
        poses[:, :3, 3] *= scale
        return Trajectory(self.timestamps.copy(), np.einsum("ij,njk->nik", T_new_world, poses), self.name)

    def with_name(self, name: str) -> "Trajectory":
        return Trajectory(self.timestamps, self.poses, name)
