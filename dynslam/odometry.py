"""Masked dense RGB-D odometry: the current frame's pose relative to a reference (key)frame.

Method ``dvo`` (default) follows Kerl, Sturm, Cremers, "Robust Odometry Estimation for RGB-D
Cameras" (ICRA 2013) and its extension to depth, "Dense Visual SLAM for RGB-D Cameras"
(IROS 2013). For every selected reference pixel x with depth Z1(x):

    p   = pi^-1(x, Z1(x))                       back-projection (ICRA eq. 3)
    q   = T_cur_ref p                           the point in the current camera (ICRA eq. 4)
    x'  = pi(q)                                 the warp (ICRA eqs. 7-9)
    r_I = I2(x') - I1(x)                        photometric residual (ICRA eq. 10)
    r_Z = Z2(x') - [q]_z                        depth residual (IROS Sec. III-A)

The residual pair r = (r_I, r_Z) is modelled by a bivariate Student-t distribution with nu
degrees of freedom and scale matrix Sigma (IROS Sec. III-B). Iteratively re-weighted least
squares gives each pixel the weight

    w = (nu + 2) / (nu + r^T Sigma^-1 r)

and Sigma is re-estimated in every iteration by the fixed point
Sigma = 1/n sum_i w_i r_i r_i^T (for one residual this is ICRA's sigma^2 update with weight
(nu + 1) / (nu + r^2 / sigma^2)). The twist increment solves the normal equations

    (sum_i J_i^T w_i Sigma^-1 J_i + Lambda) delta = -(sum_i J_i^T w_i Sigma^-1 r_i + Lambda e_prior)

(the ICRA paper's normal equations with its motion prior added), applied as
T_cur_ref <- exp(delta) T_cur_ref, coarse to fine over image pyramids. A step that raises the
robust cost is undone and ends the level. Lambda is the information of the constant-velocity
motion prior around T_init (``odometry.prior_sigma_*``). The per-pixel work runs in one numba
kernel (``_dvo_linearize``; the plain-Python function is the reference the tests compare with),
and each level's iterations in a compiled loop around it (``_dvo_level``), so no Python runs
between iterations.

Options beyond the papers (off by default, see OdometryConfig): an affine brightness model
(``odometry.brightness``), depth noise growing with Z^2 (``odometry.depth_noise``: ``quadratic``, or
``quadratic-far``, Z^2 only beyond the median depth of the level's reference pixels), and a depth
camera captured at another instant than the colour one (``prepare(..., T_color_depth)``, set by
the Tracker when ``odometry.sync_depth``), and a rolling shutter (``odometry.rolling_shutter_ms``:
each image row is warped from its own pose, interpolated with the cameras' velocities that
``track(..., motion=CameraMotion(...))`` gives; the Tracker passes each keyframe's and the
frame's own motion since the previous frame).

Masked (dynamic) pixels never enter the cost: they are never selected as reference pixels,
and a warped point whose bilinear footprint, or the support of the gradients there, touches a
masked pixel of the current frame is dropped. Pyramids are built so that a coarse pixel is
masked when any fine pixel under it is. The per-pixel images (intensity, depth and their
gradients) do not depend on the mask: they are made once per frame, and a mask only adds a
byte map of the pixels its samples must not touch (see _Level).

API the pipeline calls::

    odo = make_odometry(cfg.odometry, intrinsics, depth_range=(cfg.input.min_depth, cfg.input.max_depth))
    ref = odo.prepare(keyframe_frame, keyframe_mask)      # cache: reused for every frame it tracks
    cur = odo.prepare(frame, mask)
    est = odo.track(ref, cur, T_init=T_ref_cur_predicted)   # -> dynslam.types.OdometryEstimate

``est.T_ref_cur`` is the current camera in the reference camera frame; ``est.information`` is
the 6x6 matrix of the final (finest level) normal equations, rotation first, for the right
perturbation T_ref_cur exp(eps) -- what gtsam's BetweenFactor<Pose3>(ref, cur) expects. Pixels
are treated as independent, so it is optimistic by a large factor (``odometry.information_scale``
scales it). ``est.residual`` is the robust photometric scale sqrt(Sigma_II) (intensity in
[0, 1]) of the final iteration; ``est.ok`` is False with a ``reason`` when too few pixels are
valid, the normal equations are degenerate, or the result is implausible.

Methods ``open3d-hybrid``, ``open3d-p2plane`` and ``open3d-intensity`` wrap Open3D's tensor
RGB-D odometry as baselines, with the mask applied by zeroing masked depth.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import cv2
import numpy as np

from dynslam.config import OdometryConfig
from dynslam.errors import ConfigError, InputError
from dynslam.geometry import adjoint, inverse, orthonormalize, rotation_angle
from dynslam.types import CameraIntrinsics, OdometryEstimate, RGBDFrame

__all__ = ["make_odometry", "Odometry", "Prepared", "CameraMotion", "DvoOdometry", "Open3DOdometry", "METHODS"]

METHODS = ("dvo", "open3d-hybrid", "open3d-p2plane", "open3d-intensity")


def make_odometry(cfg: OdometryConfig, intrinsics: CameraIntrinsics,
                  depth_range: tuple[float, float] = (0.1, 6.0)) -> "Odometry":
    """Build the odometry method ``cfg.method`` for images of ``intrinsics``.

    depth_range: (min, max) metres; depth readings outside it are invalid (the pipeline passes
    input.min_depth / input.max_depth). ``groundtruth`` is the pipeline's, not an odometry.
    """
    if cfg.method == "dvo":
        return DvoOdometry(cfg, intrinsics, depth_range)
    if cfg.method.startswith("open3d-"):
        return Open3DOdometry(cfg, intrinsics, depth_range)
    if cfg.method == "groundtruth":
        raise ConfigError("odometry.method groundtruth is handled by the pipeline (it reads the ground truth), "
                          "not by make_odometry")
    raise ConfigError(f"odometry.method {cfg.method!r}: expected one of {', '.join(METHODS)}")


class Prepared:
    """One frame made ready for tracking (pyramids, gradients, lazily the selected pixels).

    Build it with ``Odometry.prepare``; keep the keyframe's to reuse it for every frame
    tracked against that keyframe. ``valid_fraction`` is the fraction of full-resolution
    pixels with valid depth outside the mask.
    """

    def __init__(self, method: str, index: int, timestamp: float, levels: list, valid_fraction: float, data=None,
                 T_color_depth: np.ndarray | None = None):
        self.method = method
        # Pose of the depth camera at its capture time in the colour camera frame (None = same
        # instant); T_depth_color is its inverse.
        self.T_color_depth = T_color_depth
        self.T_depth_color = inverse(T_color_depth) if T_color_depth is not None else None
        self.index = index
        self.timestamp = timestamp
        self.levels = levels
        self.valid_fraction = valid_fraction
        self.data = data  # method-specific (Open3D images)


@dataclass(frozen=True)
class CameraMotion:
    """The cameras' velocities during their exposures, for the rolling-shutter model
    (odometry.rolling_shutter_ms): body twists per second (w rad/s, v m/s; rotation first), so the
    camera of image row v is at T_world_cam exp((v - cy) / H * readout * xi).

    ref_velocity (6,): the reference frame's. The current frame's is either fixed
    (cur_velocity (6,)) or, with T_ref_prev (4x4, the previous frame in the reference frame)
    and dt (seconds since it), its own motion since then at every iterate,
    log((T_ref_prev)^-1 T_ref_cur) / dt.
    """

    ref_velocity: np.ndarray
    cur_velocity: np.ndarray | None = None
    T_ref_prev: np.ndarray | None = None
    dt: float = 0.0


class Odometry:
    """Interface of every odometry method."""

    cfg: OdometryConfig
    intrinsics: CameraIntrinsics

    def prepare(self, frame: RGBDFrame, mask: np.ndarray | None = None,
                T_color_depth: np.ndarray | None = None) -> Prepared:
        """Pyramids etc. of ``frame``; ``mask`` HxW bool True = dynamic; ``T_color_depth`` the depth
        camera's pose (at the depth image's capture time) in the colour camera frame, for
        sensors whose depth and colour are not simultaneous (None = simultaneous)."""
        raise NotImplementedError

    def track(self, ref: Prepared, cur: Prepared, T_init: np.ndarray | None = None,
              T_start: np.ndarray | None = None, motion: CameraMotion | None = None) -> OdometryEstimate:
        """T_ref_cur of ``cur`` against ``ref``; ``T_init`` the prediction, ``T_start`` where the
        iterations start when that is not the prediction (None = ``T_init``); ``motion`` the
        cameras' velocities for a rolling-shutter model (None = both still)."""
        raise NotImplementedError


def _check_inputs(frame: RGBDFrame, mask, cam: CameraIntrinsics) -> np.ndarray:
    """Validate shapes; return the mask as HxW bool (all False when None)."""
    where = frame.rgb_path or f"frame {frame.index}"
    shape = (cam.height, cam.width)
    if frame.rgb.shape[:2] != shape or frame.rgb.ndim != 3 or frame.rgb.shape[2] != 3:
        raise InputError(where, f"colour image is {frame.rgb.shape}, expected {shape + (3,)} for these intrinsics")
    if frame.depth.shape != shape:
        raise InputError(frame.depth_path or where, f"depth image is {frame.depth.shape}, expected {shape}")
    if mask is None:
        return np.zeros(shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise InputError(where, f"dynamic mask is {mask.shape}, expected {shape}")
    return mask.astype(bool, copy=False)


def _bilinear_intensity(level, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Intensity of a level's image where the (N, 3) points project, and which are usable (in
    the image, footprint clear of invalid or masked pixels, as the kernel's test)."""
    cam = level.cam
    h, w = level.gray.shape
    z = pts[:, 2]
    good = z > 1e-6
    zs = np.where(good, z, 1.0)
    u = cam.fx * pts[:, 0] / zs + cam.cx
    v = cam.fy * pts[:, 1] / zs + cam.cy
    good &= (u >= 0) & (v >= 0) & (u < w - 1.0) & (v < h - 1.0)
    u = np.where(good, u, 0.0)
    v = np.where(good, v, 0.0)
    x0 = u.astype(np.int64)
    y0 = v.astype(np.int64)
    ax, ay = u - x0, v - y0
    i00 = y0 * w + x0
    S = level.stack
    usable = level.usable.reshape(-1)
    out = np.zeros((u.size, 2))
    for idx, wt in ((i00, (1 - ax) * (1 - ay)), (i00 + 1, ax * (1 - ay)), (i00 + w, (1 - ax) * ay),
                    (i00 + w + 1, ax * ay)):
        out += S[idx, :2] * wt[:, None]
        good &= usable[idx]  # depth valid and clear of the mask at every pixel of the footprint
    return out[:, 0], good


def _rigid(T) -> np.ndarray:
    """T as float64 with its rotation re-orthonormalised: chained products drift off SO(3), and
    geometry.inverse (transpose-based) would amplify the drift frame after frame."""
    T = np.array(T, dtype=np.float64)
    T[:3, :3] = orthonormalize(T[:3, :3])
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def _clean_depth(depth: np.ndarray, depth_range: tuple[float, float]) -> np.ndarray:
    """A copy of ``depth`` (float32 metres) with 0 where it is not finite or outside lo..hi.

    The same bits as np.where(isfinite(d) & (d >= lo) & (d <= hi), d, 0) (test), in two OpenCV
    passes instead of five numpy ones (0.27 vs 0.51 ms at 640x480): inRange is false for NaN and
    +-inf, and copyTo copies the kept values bit for bit into zeros."""
    d = np.ascontiguousarray(depth, dtype=np.float32)
    lo, hi = depth_range
    if d.ndim != 2 or d.size == 0:
        ok = np.isfinite(d) & (d >= lo) & (d <= hi)
        return np.where(ok, d, np.float32(0.0)).astype(np.float32, copy=False)
    out = np.zeros_like(d)
    cv2.copyTo(d, cv2.inRange(d, float(lo), float(hi)), out)
    return out


# ---- dvo ------------------------------------------------------------------------------------

def _intensity_gradient(gray: np.ndarray, dx: int, dy: int) -> np.ndarray:
    return cv2.Sobel(gray, cv2.CV_32F, dx, dy, ksize=3, scale=0.125)


_NO_BLOCK = np.zeros(0, dtype=np.uint8)
_NO_BLOCK.setflags(write=False)


def _stack(gray: np.ndarray, depth: np.ndarray, valid: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """(H*W, 6) float32 rows (I, Z, dI/du, dI/dv, dZ/du, dZ/dv) of one level, NaN in Z where the
    depth is invalid. OpenCV's Sobel spreads a NaN to its 3x3 support (dZ/du: the pixel's row
    and the rows above and below at columns +-1; dZ/dv: columns -1..1 at rows +-1), so depth
    gradients next to holes are NaN and a bilinear sample touching one is dropped."""
    h, w = gray.shape
    zn = np.where(valid, depth, np.float32(np.nan))
    zx = cv2.Sobel(zn, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    zy = cv2.Sobel(zn, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    stack = cv2.merge([gray, zn, gx, gy, zx, zy]).reshape(h * w, 6)
    stack.setflags(write=False)
    return stack


class _Level:
    """One pyramid level of a prepared frame.

    gray HxW float32 intensity in [0, 1]; depth HxW float32 metres, 0 = invalid (the frame's,
    not masked: only ``usable`` pixels are read from it); usable HxW bool (depth valid, not
    within one pixel of the mask); stack (H*W, 6) float32 rows (I, Z, dI/du, dI/dv, dZ/du,
    dZ/dv) of the frame without the mask (``_stack``: NaN where the depth is invalid or its
    gradient's support holds invalid depth), shared by every preparation of the frame; blocked
    (H*W,) uint8, 1 where a sample must not touch because of the mask, or empty when nothing is
    masked. A bilinear sample is dropped when its footprint holds a NaN in Z, dZ/du or dZ/dv
    or a blocked pixel.

    blocked is what the mask would add to those NaN if it were NaN'd into the depth before the
    Sobel (as this code did before): the newly NaN'd pixels N (valid but within one pixel of
    the mask) make Z NaN at N, dZ/du NaN at column offsets +-1 of N and dZ/dv at row offsets +-1
    (see _stack), together exactly N's 3x3 neighbourhood; elsewhere the Sobel reads the same
    values, so every kept sample is the same bits. (Test: the old per-mask stack, pixel by pixel.)
    """

    def __init__(self, cam: CameraIntrinsics, gray: np.ndarray, depth: np.ndarray, usable: np.ndarray,
                 stack: np.ndarray, blocked: np.ndarray = _NO_BLOCK):
        self.cam = cam
        self.gray = gray
        self.depth = depth
        self.usable = usable
        self.stack = stack
        self.blocked = blocked
        self.selected: tuple[np.ndarray, np.ndarray] | None = None


class _Levels:
    """A preparation's pyramid levels, each built on first use: a second estimate of the same
    frame from a warm start reads only the finest one (odometry.warm_start_levels). A keyframe's
    preparation is read by the tracking and the keyframe thread, so building is locked."""

    def __init__(self, items: list, build):
        self._items = items
        self._build = build
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, lvl: int) -> _Level:
        lvl = range(len(self._items))[lvl]
        level = self._items[lvl]
        if level is None:
            with self._lock:
                level = self._items[lvl]
                if level is None:
                    level = self._items[lvl] = self._build(lvl)
        return level

    def __iter__(self):
        return (self[lvl] for lvl in range(len(self._items)))


class DvoOdometry(Odometry):
    """Dense robust photometric + depth odometry (see the module docstring)."""

    method = "dvo"

    def __init__(self, cfg: OdometryConfig, intrinsics: CameraIntrinsics, depth_range=(0.1, 6.0)):
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        if self.depth_range[0] >= self.depth_range[1]:
            raise ConfigError(f"odometry depth range {self.depth_range}: the minimum must be below the maximum")
        prior = np.zeros(6)
        if cfg.prior_sigma_rot_deg > 0:
            prior[:3] = 1.0 / math.radians(cfg.prior_sigma_rot_deg) ** 2
        if cfg.prior_sigma_trans > 0:
            prior[3:] = 1.0 / cfg.prior_sigma_trans ** 2
        self._prior_info = np.diag(prior)
        self._kernel = np.ones((3, 3), np.uint8)
        self._last_unmasked: tuple | None = None  # (frame, DvoOdometry._unmasked of it)

    # -- preparation --

    def prepare(self, frame: RGBDFrame, mask: np.ndarray | None = None,
                T_color_depth: np.ndarray | None = None) -> Prepared:
        mask = _check_inputs(frame, mask, self.intrinsics)
        parts = self._unmasked(frame)
        T_cd = None
        if T_color_depth is not None and not np.allclose(T_color_depth, np.eye(4), rtol=0, atol=1e-12):
            T_cd = _rigid(T_color_depth)
        masks = [mask.copy()]  # the mask pyramid, extended as coarser levels are built

        def masked_at(lvl: int) -> np.ndarray:
            while len(masks) <= lvl:
                # A coarse pixel is masked when any fine pixel under it is (2x2 box average > 0).
                prev = masks[-1]
                h2, w2 = parts[len(masks)][1].shape
                if prev.any():
                    masks.append(cv2.resize(prev[: 2 * h2, : 2 * w2].astype(np.float32), (w2, h2),
                                            interpolation=cv2.INTER_AREA) > 0.0)
                else:
                    masks.append(np.zeros((h2, w2), dtype=bool))
            return masks[lvl]

        def build(lvl: int) -> _Level:
            cam, gray, gx, gy, depth, valid, stack = parts[lvl]
            masked = masked_at(lvl)
            if not masked.any():
                # Nothing masked: the frame's arrays as they are (shared, read-only).
                return _Level(cam, gray, depth, valid, stack)
            # Dilate the mask by the 3x3 gradient support, so no gradient or bilinear sample
            # used in the cost reads a masked pixel.
            near = cv2.dilate(masked.view(np.uint8), self._kernel).view(bool)
            usable = valid & ~near
            lost = valid & near  # valid depth that the mask takes away
            if not lost.any():
                return _Level(cam, gray, depth, usable, stack)
            blocked = cv2.dilate(lost.view(np.uint8), self._kernel).reshape(-1)
            return _Level(cam, gray, depth, usable, stack, blocked)

        finest = build(0)
        levels = _Levels([finest] + [None] * (len(parts) - 1), build)
        valid_fraction = float(np.count_nonzero(finest.usable)) / finest.usable.size
        return Prepared(self.method, frame.index, frame.timestamp, levels, valid_fraction, T_color_depth=T_cd)

    def frame_part(self, frame: RGBDFrame) -> list[tuple]:
        """The mask-independent part of ``frame``'s preparation (see ``_unmasked``), e.g. made
        ahead in another thread by another DvoOdometry of the same config."""
        return self._unmasked(frame)

    def adopt_frame_part(self, frame: RGBDFrame, parts: list[tuple]) -> None:
        """Take ``parts`` (``frame_part(frame)`` of a DvoOdometry with the same config: the same
        arrays) as this object's cached part of ``frame``."""
        self._last_unmasked = (frame, parts)

    def _unmasked(self, frame: RGBDFrame) -> list[tuple]:
        """Per level (cam, gray, dI/du, dI/dv, depth, valid, stack) of ``frame``: everything of a
        preparation that does not depend on the mask (stack: ``_stack``).

        The pipeline prepares each frame twice (before and after the motion check grows the
        mask), so the last frame's part is kept and reused when the same frame object comes
        again; only the masked part is redone. The arrays are shared between preparations and
        made read-only. The cache is one tuple swapped whole, so a preparation from another
        thread only causes a miss.
        """
        cached = self._last_unmasked
        if cached is not None and cached[0] is frame:
            return cached[1]
        cam = self.intrinsics
        gray = cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(1 / 255)
        depth = _clean_depth(frame.depth, self.depth_range)
        valid = depth > 0
        out = []
        for lvl in range(self.cfg.levels):
            if lvl > 0:
                # 2x2 box averages (INTER_AREA at exactly half size) keep the pixel-centre
                # convention of CameraIntrinsics.scaled. A coarse pixel's depth is valid only
                # when all four fine ones are (no averaging across holes).
                h2, w2 = gray.shape[0] // 2, gray.shape[1] // 2
                half = (w2, h2)
                gray = cv2.resize(gray[: 2 * h2, : 2 * w2], half, interpolation=cv2.INTER_AREA)
                vf = cv2.resize(valid[: 2 * h2, : 2 * w2].astype(np.float32), half, interpolation=cv2.INTER_AREA)
                valid = vf > 0.999
                depth = np.where(valid, cv2.resize(depth[: 2 * h2, : 2 * w2], half, interpolation=cv2.INTER_AREA),
                                 np.float32(0.0))
                cam = cam.scaled(0.5)
            gx, gy = _intensity_gradient(gray, 1, 0), _intensity_gradient(gray, 0, 1)
            entry = (cam, gray, gx, gy, depth, valid, _stack(gray, depth, valid, gx, gy))
            for a in entry[1:]:
                a.setflags(write=False)
            out.append(entry)
        self._last_unmasked = (frame, out)
        return out

    def _selection(self, level: _Level, T_color_depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Reference pixels of a level: 3D points (N, 3) float64 and intensities (N,).

        Pixels with valid depth whose intensity gradient exceeds odometry.min_gradient; when
        there are more than odometry.max_points, odometry.selection picks which to keep.
        """
        if level.selected is not None:
            return level.selected
        cfg = self.cfg
        gx = level.stack[:, 2]
        gy = level.stack[:, 3]
        mag2 = gx * gx + gy * gy
        cand = level.usable.reshape(-1) & (mag2 >= np.float32(cfg.min_gradient ** 2))
        idx = np.flatnonzero(cand)
        if idx.size > cfg.max_points:
            if cfg.selection == "strongest":
                # the max_points strongest gradients (O(n) partition)
                keep = np.argpartition(mag2[idx], idx.size - cfg.max_points)[idx.size - cfg.max_points:]
                idx = np.sort(idx[keep])
            else:
                # an even raster-order subsample: keeps the spatial spread of all candidates
                idx = idx[np.linspace(0, idx.size - 1, cfg.max_points).astype(np.int64)]
        h, w = level.gray.shape
        v, u = np.divmod(idx, w)
        z = level.depth.reshape(-1)[idx].astype(np.float64)
        cam = level.cam
        pts = np.empty((idx.size, 3))
        pts[:, 0] = (u - cam.cx) / cam.fx * z
        pts[:, 1] = (v - cam.cy) / cam.fy * z
        pts[:, 2] = z
        intens = level.gray.reshape(-1)[idx].astype(np.float64)
        if T_color_depth is not None:
            # Points measured by the depth camera, moved into the colour camera; their intensity
            # is read where they project in the colour image.
            pts = pts @ T_color_depth[:3, :3].T + T_color_depth[:3, 3]
            intens, ok = _bilinear_intensity(level, pts)
            pts, intens = pts[ok], intens[ok]
        level.selected = (pts, intens)
        return level.selected

    # -- tracking --

    def track(self, ref: Prepared, cur: Prepared, T_init: np.ndarray | None = None,
              T_start: np.ndarray | None = None, motion: CameraMotion | None = None) -> OdometryEstimate:
        """``T_init`` is the prediction (T_ref_cur): the centre of the motion prior and what the
        plausibility check measures the correction from. ``T_start`` (default ``T_init``) is only
        where Gauss-Newton starts, e.g. an earlier estimate of the same frame; from there only the
        odometry.warm_start_levels finest levels run. ``motion``: with odometry.rolling_shutter_ms
        > 0, each image row is warped from its own pose (see CameraMotion and _dvo_linearize)."""
        if ref.method != self.method or cur.method != self.method:
            raise ConfigError(f"dvo odometry got frames prepared by {ref.method!r}/{cur.method!r}")
        cfg = self.cfg
        T_ref_cur0 = np.eye(4) if T_init is None else _rigid(T_init)
        T = inverse(T_ref_cur0)  # T_cur_ref, the variable of the warp
        T_prior_inv = inverse(T)  # constant-velocity prior (ICRA Sec. IV-C): e = log(T T_prior^-1)
        if T_start is not None:
            T = inverse(_rigid(T_start))
        use_prior = T_init is not None and np.any(self._prior_info > 0)
        Sigma = None
        total_iters = 0
        converged = False
        H = None
        n_valid = 0
        n_sel = 0
        finest = min(cfg.finest_level, cfg.levels - 1)
        coarsest = cfg.levels - 1
        if T_start is not None and cfg.warm_start_levels > 0:
            # A start from an earlier estimate of the same frame is already within the finest
            # level's basin: the coarse levels would only walk away from it and back.
            coarsest = min(coarsest, finest + cfg.warm_start_levels - 1)
        readout = cfg.rolling_shutter_ms * 1e-3 if motion is not None else 0.0
        rs_own = readout > 0 and motion.T_ref_prev is not None and motion.dt > 0
        T_ref_prev = _rigid(motion.T_ref_prev) if rs_own else np.eye(4)
        inv_dt = 1.0 / motion.dt if rs_own else 0.0
        for lvl in range(coarsest, finest - 1, -1):
            pts, intens = self._selection(ref.levels[lvl], ref.T_color_depth)
            n_sel = pts.shape[0]
            clevel = cur.levels[lvl]
            if n_sel < 6:
                continue
            # Gauss-Newton on this level, compiled (see _dvo_level); the residual scale differs
            # between levels, so each level re-estimates it from scratch.
            cam = clevel.cam
            h, w = clevel.gray.shape
            T_dc = cur.T_depth_color
            moved = T_dc is not None
            T_dc = T_dc if moved else np.eye(4)
            rs = np.zeros(7)
            if readout > 0:
                rs[0] = readout / h  # seconds per row of this level
                if motion.cur_velocity is not None:
                    rs[1:] = motion.cur_velocity
                # The reference point of row v was measured from exp(tau xi_ref) of its centre-row
                # pose: move it there (first order, as the kernel does for the current frame).
                w_ref, v_ref = np.asarray(motion.ref_velocity[:3], float), np.asarray(motion.ref_velocity[3:], float)
                tau = (cam.fy * readout / h) * pts[:, 1] / pts[:, 2]
                pts = pts + tau[:, None] * (np.cross(w_ref, pts) + v_ref)
            T, H_l, n_l, S_l, got, iters, converged = _level_kernel()(
                np.ascontiguousarray(T), T_prior_inv, self._prior_info, bool(use_prior), int(cfg.iterations),
                float(cfg.epsilon) * cfg.epsilon_level_scale ** lvl, pts, intens, cam.fx, cam.fy, cam.cx, cam.cy, w, h, clevel.stack,
                clevel.blocked, float(cfg.dof),
                int(cfg.scale_iterations), bool(cfg.use_depth), cfg.brightness == "affine", moved,
                T_dc[:3, :3].copy(), T_dc[:3, 3].copy(), _depth_floor(cfg.depth_noise, pts), rs, rs_own, T_ref_prev, inv_dt)
            total_iters += int(iters)
            if got:
                H, n_valid, Sigma = H_l, int(n_l), S_l
        T_ref_cur = inverse(T)
        return self._verdict(T_ref_cur, T_ref_cur0, H, n_valid, n_sel, Sigma, converged, total_iters, ref, cur)

    def _verdict(self, T_ref_cur, T_init, H, n_valid, n_sel, Sigma, converged, iters, ref, cur) -> OdometryEstimate:
        cfg = self.cfg
        info = np.zeros((6, 6))
        reason = ""
        residual = float("nan")
        frac = n_valid / n_sel if n_sel else 0.0
        if H is None or n_valid == 0:
            reason = (f"no valid pixels (reference {ref.valid_fraction:.1%}, current {cur.valid_fraction:.1%} "
                      f"of pixels with valid depth outside the mask)")
        else:
            residual = float(math.sqrt(max(Sigma[0, 0], 0.0)))
            # Right perturbation of T_ref_cur: T_cur_ref' = exp(d) T_cur_ref gives
            # T_ref_cur' = T_ref_cur exp(-d), so the normal matrix carries over unchanged.
            info = 0.5 * (H + H.T) * cfg.information_scale
            eig = np.linalg.eigvalsh(info)
            if n_valid < cfg.min_valid_points:
                reason = f"only {n_valid} valid pixels (need {cfg.min_valid_points})"
            elif frac < cfg.min_valid_fraction:
                reason = f"only {frac:.1%} of the reference pixels matched (need {cfg.min_valid_fraction:.0%})"
            elif not np.all(np.isfinite(T_ref_cur)) or eig[0] <= 0 or eig[0] < eig[-1] * 1e-12:
                reason = "degenerate normal equations (the scene constrains the motion in too few directions)"
            else:
                step = inverse(T_init) @ T_ref_cur
                dt = float(np.linalg.norm(step[:3, 3]))
                dr = math.degrees(rotation_angle(step[:3, :3]))
                if dt > cfg.max_step_translation or dr > cfg.max_step_rotation_deg:
                    reason = f"implausible correction of {dt:.3f} m / {dr:.1f} deg from the initial guess"
        ok = reason == ""
        if not np.all(np.isfinite(T_ref_cur)):
            T_ref_cur = np.asarray(T_init, dtype=np.float64).copy()
        return OdometryEstimate(T_ref_cur=T_ref_cur, information=info, ok=ok, converged=bool(converged),
                                residual=residual, valid_fraction=float(frac), iterations=int(iters), reason=reason)


def _depth_floor(depth_noise: str, pts: np.ndarray) -> float:
    """The kernel's z_floor for odometry.depth_noise: 0 (constant noise: no whitening), a floor
    below every valid depth (``quadratic``: 1/Z^2 everywhere), or the median depth of the level's
    reference points (``quadratic-far``).

    Why the floor: with 1/Z^2 whitening a point at 0.85 m carries (2.24 / 0.85)^4 ~ 48x the depth
    information of a wall point at 2.24 m, and the nearest surfaces in a frame are where movers
    are that the mask has not caught yet (a person entering, a box passing the camera). On the
    coarse levels, where the depth term holds most of the information, such a mover's 11 % of the
    points still held 36 % of the translation information at the true pose after the t-weights
    cut them to 0.1 (synth room loop_s6, frames 750-762, level 2), and the tracker followed it
    (BENCHMARKS.md issue 4, 2026-12-18).
    With the true masks the same frames track as well as with constant noise: the model is not
    wrong for static points, it only hands a mover more leverage. Beyond the median depth the
    far, noisier readings are still down-weighted as the sensor model says."""
    if depth_noise == "quadratic":
        return 1e-6  # the kernel drops points with Z <= 1e-6, so max(Z, 1e-6) = Z
    if depth_noise == "quadratic-far" and pts.shape[0]:
        return float(np.median(pts[:, 2]))
    return 0.0


# ---- Open3D baselines --------------------------------------------------------------------------

class Open3DOdometry(Odometry):
    """Open3D's tensor RGB-D odometry (multi-scale), masked by zeroing masked depth.

    Open3D aligns source = current onto target = reference, so its transformation is
    T_ref_cur. Its information matrix (point-to-point, Open3D's left perturbation in the
    target frame, rotation first) is moved to the right perturbation by the adjoint:
    T exp(eps) = exp(Ad_T eps) T, so info_right = Ad_T^T info_left Ad_T.
    """

    _METHOD_NAMES = {"open3d-hybrid": "Hybrid", "open3d-p2plane": "PointToPlane", "open3d-intensity": "Intensity"}

    def __init__(self, cfg: OdometryConfig, intrinsics: CameraIntrinsics, depth_range=(0.1, 6.0)):
        import open3d as o3d

        if cfg.method not in self._METHOD_NAMES:
            raise ConfigError(f"odometry.method {cfg.method!r}: expected one of {', '.join(METHODS)}")
        self.cfg = cfg
        self.method = cfg.method
        self.intrinsics = intrinsics
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self._o3d = o3d
        odo = o3d.t.pipelines.odometry
        self._method = getattr(odo.Method, self._METHOD_NAMES[cfg.method])
        self._K = o3d.core.Tensor(intrinsics.K, o3d.core.Dtype.Float64)
        self._criteria = [odo.OdometryConvergenceCriteria(n) for n in (10, 5, 3)]

    def prepare(self, frame: RGBDFrame, mask: np.ndarray | None = None,
                T_color_depth: np.ndarray | None = None) -> Prepared:
        # (Open3D's odometry has no notion of unsynchronised depth: T_color_depth is ignored.)
        o3d = self._o3d
        mask = _check_inputs(frame, mask, self.intrinsics)
        depth = _clean_depth(frame.depth, self.depth_range)
        depth[mask] = 0.0
        color = np.ascontiguousarray(frame.rgb.astype(np.float32) * np.float32(1 / 255))
        rgbd = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(color)),
                                        o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth))))
        valid_fraction = float(np.count_nonzero(depth > 0)) / depth.size
        return Prepared(self.method, frame.index, frame.timestamp, [], valid_fraction, data=rgbd)

    def track(self, ref: Prepared, cur: Prepared, T_init: np.ndarray | None = None,
              T_start: np.ndarray | None = None, motion: CameraMotion | None = None) -> OdometryEstimate:
        # (a global-shutter model: ``motion`` is ignored)
        o3d = self._o3d
        odo = o3d.t.pipelines.odometry
        T0 = np.eye(4) if T_init is None else _rigid(T_init)
        T_first = T0 if T_start is None else _rigid(T_start)  # Open3D has no prior: only the start
        if ref.valid_fraction == 0.0 or cur.valid_fraction == 0.0:
            return OdometryEstimate(T0.copy(), np.zeros((6, 6)), ok=False, converged=False, residual=float("nan"),
                                    valid_fraction=0.0, reason="no valid depth in the reference or current frame")
        try:
            result = odo.rgbd_odometry_multi_scale(
                cur.data, ref.data, self._K, o3d.core.Tensor(T_first), 1.0, self.depth_range[1],
                self._criteria, self._method)
            T = result.transformation.numpy().astype(np.float64)
            info_left = odo.compute_odometry_information_matrix(
                cur.data.depth, ref.data.depth, self._K, result.transformation, 0.07, 1.0,
                self.depth_range[1]).numpy().astype(np.float64)
        except RuntimeError as exc:  # Open3D raises RuntimeError when too few correspondences remain
            return OdometryEstimate(T0.copy(), np.zeros((6, 6)), ok=False, converged=False, residual=float("nan"),
                                    valid_fraction=0.0, reason=f"Open3D odometry failed ({str(exc).splitlines()[0]})")
        A = adjoint(T)
        info = A.T @ info_left @ A * self.cfg.information_scale
        info = 0.5 * (info + info.T)
        fitness = float(result.fitness)
        ok, reason = True, ""
        if not np.all(np.isfinite(T)):
            ok, reason, T = False, "non-finite transformation", T0.copy()
        elif fitness < self.cfg.min_valid_fraction:
            ok, reason = False, f"only {fitness:.1%} of the pixels matched (need {self.cfg.min_valid_fraction:.0%})"
        return OdometryEstimate(T, info, ok=ok, converged=True, residual=float(result.inlier_rmse),
                                valid_fraction=fitness, iterations=0, reason=reason)


# ---- the per-iteration kernel (compiled with numba) ---------------------------------------------

def _sample(stack, blocked, u, v, w, h):
    """Bilinear sample of the stack rows (I, Z, Ix, Iy, Zx, Zy) at (u, v); ok is False outside the
    image, when the footprint holds a NaN (invalid depth, or next to it) or a ``blocked`` pixel
    (next to the mask; ``blocked`` empty = none)."""
    if not (u >= 0.0 and v >= 0.0 and u < w - 1.0 and v < h - 1.0):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    x0 = int(u)
    y0 = int(v)
    ax = u - x0
    ay = v - y0
    i00 = y0 * w + x0
    i01 = i00 + 1
    i10 = i00 + w
    i11 = i10 + 1
    if blocked.size > 0 and (blocked[i00] | blocked[i01] | blocked[i10] | blocked[i11]) != 0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    w00 = (1.0 - ax) * (1.0 - ay)
    w01 = ax * (1.0 - ay)
    w10 = (1.0 - ax) * ay
    w11 = ax * ay
    s0 = w00 * stack[i00, 0] + w01 * stack[i01, 0] + w10 * stack[i10, 0] + w11 * stack[i11, 0]
    s1 = w00 * stack[i00, 1] + w01 * stack[i01, 1] + w10 * stack[i10, 1] + w11 * stack[i11, 1]
    s2 = w00 * stack[i00, 2] + w01 * stack[i01, 2] + w10 * stack[i10, 2] + w11 * stack[i11, 2]
    s3 = w00 * stack[i00, 3] + w01 * stack[i01, 3] + w10 * stack[i10, 3] + w11 * stack[i11, 3]
    s4 = w00 * stack[i00, 4] + w01 * stack[i01, 4] + w10 * stack[i10, 4] + w11 * stack[i11, 4]
    s5 = w00 * stack[i00, 5] + w01 * stack[i01, 5] + w10 * stack[i10, 5] + w11 * stack[i11, 5]
    ok = np.isfinite(s1) and np.isfinite(s4) and np.isfinite(s5)
    return ok, s0, s2, s3, s1, s4, s5


# The robust cost sum_i log(1 + m_i / nu) is taken as the log of the running product of the
# factors (each >= 1), folded into the sum whenever the product passes this bound (a factor is
# below 1e13 even for a 1 m residual at the 1e-12 scale floor, so the product stays finite):
# a few logs per call instead of one per point and pass (these logs were ~25 % of the kernel).
# The rounding error, ~1e-16 per factor, is far below the 1e-9 relative change that decides
# whether a step is kept (fr1_rpy and synth trajectories came out byte-identical).
_LOG_FOLD = 1e100


def _dvo_linearize(pts, intens, R, t, fx, fy, cx, cy, w, h, stack, blocked, Sigma_prev, have_prev, nu, scale_iters,
                   use_depth, affine, depth_moved, R_dc, t_dc, z_floor, rs):
    """One IRLS step of the dvo cost (see the module docstring), in three passes.

    1. warp each reference point (pts (N, 3) float64, ref camera) by (R, t) = T_cur_ref, sample
       the current level's stack bilinearly, form r = (r_I, r_Z) and its 2x6 Jacobian for the
       left perturbation q <- exp(delta) q (rotation first): with a = grad^T d pi/dq,
       dr/d delta = [q x a, a], and for r_Z the row a_Z gets -1 in z (it is minus [q]_z);
    2. re-estimate the Student-t scale Sigma by ``scale_iters`` fixed-point steps
       Sigma = 1/n sum w_i r_i r_i^T, w_i = (nu + 2) / (nu + r_i^T Sigma^-1 r_i) (IROS 2013 Sec. III-B);
    3. accumulate H = sum w J^T Sigma^-1 J and g = sum w J^T Sigma^-1 r.

    Rolling shutter (rs = (seconds per image row, current camera's body twist per second (w, v));
    rs[0] = 0: global shutter): the current image's row v was taken tau = (v - cy) rs[0] after its
    centre row, so the point m = T_cur_ref p is seen from exp(tau xi) and lands at
    q = exp(-tau xi) m ~ m - tau (w x m + v), with tau from where q projects (two fixed-point
    steps). The Jacobian is that of m (the left perturbation) with the row a of q mapped back by
    dq/dm = I - tau [w]x, i.e. a_m = a - tau (a x w); tau and xi are held fixed in it.

    z_floor > 0: the depth residual and its Jacobian row are divided by max(Z, z_floor)^2
    (depth noise growing with Z^2 beyond z_floor, the same nearer; see _depth_floor); 0: not.

    With ``affine`` the photometric residual is r_I = I2(x') - (a I1(x) + b), with gain a and
    bias b fitted to the warped samples by robust (t-weighted) least squares: auto-exposure
    changes brightness between frames and DVO's brightness constancy (ICRA eq. 1) does not
    hold. a and b do not depend on the pose, so the Jacobian is unchanged.

    Returns (H, g, cost under Sigma_prev, cost under the new Sigma, n valid, new Sigma); the
    cost is the mean of log(1 + r^T Sigma^-1 r / nu), the t-distribution's negative log-likelihood.
    A sample whose footprint holds a NaN (invalid depth) or a ``blocked`` pixel (near the mask) is dropped.
    """
    N = pts.shape[0]
    r = np.empty((N, 2))
    i1 = np.empty(N)
    J = np.empty((N, 2, 6))
    n = 0
    for k in range(N):
        X = R[0, 0] * pts[k, 0] + R[0, 1] * pts[k, 1] + R[0, 2] * pts[k, 2] + t[0]
        Y = R[1, 0] * pts[k, 0] + R[1, 1] * pts[k, 1] + R[1, 2] * pts[k, 2] + t[1]
        Z = R[2, 0] * pts[k, 0] + R[2, 1] * pts[k, 1] + R[2, 2] * pts[k, 2] + t[2]
        if Z <= 1e-6:
            continue
        # m = (Xm, Ym, Zm): the point at the current frame's centre-row pose; (X, Y, Z) where its
        # row saw it (the same without rolling shutter)
        Xm = X
        Ym = Y
        Zm = Z
        tau = 0.0
        if rs[0] != 0.0:
            for _ in range(2):
                tau = fy * Y / Z * rs[0]
                X = Xm - tau * (rs[2] * Zm - rs[3] * Ym + rs[4])
                Y = Ym - tau * (rs[3] * Xm - rs[1] * Zm + rs[5])
                Z = Zm - tau * (rs[1] * Ym - rs[2] * Xm + rs[6])
                if Z <= 1e-6:
                    break
            if Z <= 1e-6:
                continue
        zi = 1.0 / Z
        u = fx * X * zi + cx
        v = fy * Y * zi + cy
        ok, sI, sIx, sIy, sZ, sZx, sZy = _sample(stack, blocked, u, v, w, h)
        if not ok:
            continue
        # The depth image may have been taken at another instant than the colour image: its
        # camera is T_depth_color (R_dc, t_dc) away; identity for synchronised frames.
        if depth_moved:
            Xd = R_dc[0, 0] * X + R_dc[0, 1] * Y + R_dc[0, 2] * Z + t_dc[0]
            Yd = R_dc[1, 0] * X + R_dc[1, 1] * Y + R_dc[1, 2] * Z + t_dc[1]
            Zd = R_dc[2, 0] * X + R_dc[2, 1] * Y + R_dc[2, 2] * Z + t_dc[2]
            if Zd <= 1e-6:
                continue
            zdi = 1.0 / Zd
            ok, _, _, _, sZ, sZx, sZy = _sample(stack, blocked, fx * Xd * zdi + cx, fy * Yd * zdi + cy, w, h)
            if not ok:
                continue
        else:
            Xd = X
            Yd = Y
            Zd = Z
            zdi = zi
        r[n, 0] = sI - intens[k]
        i1[n] = intens[k]
        # photometric row: a = (gx fx / Z, gy fy / Z, -(gx fx X + gy fy Y) / Z^2)
        a0 = sIx * fx * zi
        a1 = sIy * fy * zi
        a2 = -(a0 * X + a1 * Y) * zi
        if tau != 0.0:
            a0, a1, a2 = (a0 - tau * (a1 * rs[3] - a2 * rs[2]), a1 - tau * (a2 * rs[1] - a0 * rs[3]),
                          a2 - tau * (a0 * rs[2] - a1 * rs[1]))
        J[n, 0, 0] = Ym * a2 - Zm * a1
        J[n, 0, 1] = Zm * a0 - Xm * a2
        J[n, 0, 2] = Xm * a1 - Ym * a0
        J[n, 0, 3] = a0
        J[n, 0, 4] = a1
        J[n, 0, 5] = a2
        if use_depth:
            r[n, 1] = sZ - Zd
            # d r_Z / d q_d = grad Z2^T d pi/dq_d - e_z^T, then d q_d / d q = R_dc
            d0 = sZx * fx * zdi
            d1 = sZy * fy * zdi
            d2 = -(d0 * Xd + d1 * Yd) * zdi - 1.0
            if depth_moved:
                b0 = R_dc[0, 0] * d0 + R_dc[1, 0] * d1 + R_dc[2, 0] * d2
                b1 = R_dc[0, 1] * d0 + R_dc[1, 1] * d1 + R_dc[2, 1] * d2
                b2 = R_dc[0, 2] * d0 + R_dc[1, 2] * d1 + R_dc[2, 2] * d2
            else:
                b0 = d0
                b1 = d1
                b2 = d2
            if z_floor > 0.0:
                # Kinect-type depth noise grows with Z^2 (Khoshelham & Elberink, Sensors 2012):
                # whiten the residual by it (relative to 1 m) before the common t-scale; no
                # closer than z_floor (odometry.depth_noise, _depth_floor).
                zz = max(Zd, z_floor)
                sc = 1.0 / (zz * zz)
                r[n, 1] *= sc
                b0 *= sc
                b1 *= sc
                b2 *= sc
            if tau != 0.0:
                b0, b1, b2 = (b0 - tau * (b1 * rs[3] - b2 * rs[2]), b1 - tau * (b2 * rs[1] - b0 * rs[3]),
                              b2 - tau * (b0 * rs[2] - b1 * rs[1]))
            J[n, 1, 0] = Ym * b2 - Zm * b1
            J[n, 1, 1] = Zm * b0 - Xm * b2
            J[n, 1, 2] = Xm * b1 - Ym * b0
            J[n, 1, 3] = b0
            J[n, 1, 4] = b1
            J[n, 1, 5] = b2
        else:
            r[n, 1] = 0.0
            for c in range(6):
                J[n, 1, c] = 0.0
        n += 1
    H = np.zeros((6, 6))
    g = np.zeros(6)
    Sigma = Sigma_prev.copy()
    if n < 6:
        return H, g, np.inf, np.inf, n, Sigma
    if affine:
        # I2 ~ a I1 + b: least squares, then once more with univariate t weights of its residuals.
        wts = np.ones(n)
        for rnd in range(2):
            sw = 0.0
            sx = 0.0
            sy = 0.0
            sxx = 0.0
            sxy = 0.0
            for k in range(n):
                y = r[k, 0] + i1[k]
                sw += wts[k]
                sx += wts[k] * i1[k]
                sy += wts[k] * y
                sxx += wts[k] * i1[k] * i1[k]
                sxy += wts[k] * i1[k] * y
            den = sw * sxx - sx * sx
            gain = (sw * sxy - sx * sy) / den if den > 1e-12 * sw * sw else 1.0
            gain = min(max(gain, 0.5), 2.0)
            bias = (sy - gain * sx) / sw
            if rnd == 0:
                var = 0.0
                for k in range(n):
                    e = r[k, 0] + i1[k] - gain * i1[k] - bias
                    var += e * e
                var = var / n + 1e-12
                for k in range(n):
                    e = r[k, 0] + i1[k] - gain * i1[k] - bias
                    wts[k] = (nu + 1.0) / (nu + e * e / var)
        for k in range(n):
            r[k, 0] = r[k, 0] + i1[k] - gain * i1[k] - bias
    # cost of this T under the previous scale (for step acceptance)
    cost_before = np.inf
    if have_prev:
        det = Sigma[0, 0] * Sigma[1, 1] - Sigma[0, 1] * Sigma[1, 0]
        ia, ib, ic = Sigma[1, 1] / det, -Sigma[0, 1] / det, Sigma[0, 0] / det
        acc = 0.0
        prod = 1.0
        for k in range(n):
            m = ia * r[k, 0] ** 2 + 2.0 * ib * r[k, 0] * r[k, 1] + ic * r[k, 1] ** 2
            prod *= 1.0 + m / nu
            if prod > _LOG_FOLD:
                acc += math.log(prod)
                prod = 1.0
        cost_before = (acc + math.log(prod)) / n
    else:
        s00 = 0.0
        s01 = 0.0
        s11 = 0.0
        for k in range(n):
            s00 += r[k, 0] * r[k, 0]
            s01 += r[k, 0] * r[k, 1]
            s11 += r[k, 1] * r[k, 1]
        Sigma[0, 0] = s00 / n + 1e-12
        Sigma[0, 1] = s01 / n
        Sigma[1, 0] = s01 / n
        Sigma[1, 1] = s11 / n + 1e-12
    if not use_depth:
        Sigma[0, 1] = 0.0
        Sigma[1, 0] = 0.0
        Sigma[1, 1] = 1.0
    for _ in range(scale_iters):
        det = Sigma[0, 0] * Sigma[1, 1] - Sigma[0, 1] * Sigma[1, 0]
        ia, ib, ic = Sigma[1, 1] / det, -Sigma[0, 1] / det, Sigma[0, 0] / det
        s00 = 0.0
        s01 = 0.0
        s11 = 0.0
        for k in range(n):
            m = ia * r[k, 0] ** 2 + 2.0 * ib * r[k, 0] * r[k, 1] + ic * r[k, 1] ** 2
            wk = (nu + 2.0) / (nu + m)
            s00 += wk * r[k, 0] * r[k, 0]
            s01 += wk * r[k, 0] * r[k, 1]
            s11 += wk * r[k, 1] * r[k, 1]
        Sigma[0, 0] = s00 / n + 1e-12
        Sigma[0, 1] = s01 / n
        Sigma[1, 0] = s01 / n
        Sigma[1, 1] = s11 / n + 1e-12
        if not use_depth:
            Sigma[0, 1] = 0.0
            Sigma[1, 0] = 0.0
            Sigma[1, 1] = 1.0
    det = Sigma[0, 0] * Sigma[1, 1] - Sigma[0, 1] * Sigma[1, 0]
    ia, ib, ic = Sigma[1, 1] / det, -Sigma[0, 1] / det, Sigma[0, 0] / det
    if not use_depth:
        ib = 0.0
        ic = 0.0
    acc = 0.0
    prod = 1.0
    for k in range(n):
        r0 = r[k, 0]
        r1 = r[k, 1]
        m = ia * r0 * r0 + 2.0 * ib * r0 * r1 + ic * r1 * r1
        prod *= 1.0 + m / nu
        if prod > _LOG_FOLD:
            acc += math.log(prod)
            prod = 1.0
        wk = (nu + 2.0) / (nu + m)
        # W = w Sigma^-1; H += J^T W J, g += J^T W r
        wa = wk * ia
        wb = wk * ib
        wc = wk * ic
        e0 = wa * r0 + wb * r1
        e1 = wb * r0 + wc * r1
        for i in range(6):
            ji0 = J[k, 0, i]
            ji1 = J[k, 1, i]
            p0 = wa * ji0 + wb * ji1
            p1 = wb * ji0 + wc * ji1
            g[i] += ji0 * e0 + ji1 * e1
            for j in range(i, 6):
                H[i, j] += p0 * J[k, 0, j] + p1 * J[k, 1, j]
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    return H, g, cost_before, (acc + math.log(prod)) / n, n, Sigma


# ---- one pyramid level of Gauss-Newton, compiled (no Python between iterations) ---------------
# The SE(3) helpers below are dynslam.geometry's se3_exp / se3_log written out for
# numba (same formulas and small-angle branches); the tests compare them.

def _nb_hat_sq(w0, w1, w2):
    """W and W @ W of the skew matrix of w, as 3x3 arrays."""
    W = np.zeros((3, 3))
    W[0, 1] = -w2
    W[0, 2] = w1
    W[1, 0] = w2
    W[1, 2] = -w0
    W[2, 0] = -w1
    W[2, 1] = w0
    return W, W @ W


def _nb_se3_exp(xi):
    w0, w1, w2 = xi[0], xi[1], xi[2]
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    W, W2 = _nb_hat_sq(w0, w1, w2)
    T = np.eye(4)
    if theta < 1e-8:
        R = np.eye(3) + W + 0.5 * W2
    else:
        R = np.eye(3) + math.sin(theta) / theta * W + (1.0 - math.cos(theta)) / theta ** 2 * W2
    if theta < 1e-4:
        t2 = theta * theta
        Jl = np.eye(3) + (0.5 - t2 / 24.0) * W + (1.0 / 6.0 - t2 / 120.0) * W2
    else:
        Jl = np.eye(3) + (1.0 - math.cos(theta)) / theta ** 2 * W + (theta - math.sin(theta)) / theta ** 3 * W2
    T[:3, :3] = R
    T[:3, 3] = Jl @ xi[3:].copy()
    return T


def _nb_so3_log(R):
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin_theta = 0.5 * math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    cos_theta = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    theta = math.atan2(sin_theta, cos_theta)
    if theta < 1e-6:
        return 0.5 * (1.0 + theta * theta / 6.0) * v
    if cos_theta > -0.99:
        return theta / (2.0 * sin_theta) * v
    M = (0.5 * (R + R.T) - cos_theta * np.eye(3)) / (1.0 - cos_theta)
    k = 0
    for i in range(1, 3):
        if M[i, i] > M[k, k]:
            k = i
    axis = M[k].copy() / math.sqrt(max(M[k, k], 1e-300))
    axis /= math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    if axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2] < 0:
        axis = -axis
    return axis * theta


def _nb_solve(A, b):
    """A x = b for a small dense A by Gaussian elimination with partial pivoting (as LAPACK's
    gesv); ok is False for an exactly singular A."""
    n = b.shape[0]
    M = A.copy()
    x = b.copy()
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(M[r, c]) > abs(M[p, c]):
                p = r
        if M[p, c] == 0.0:
            return x, False
        if p != c:
            for k in range(n):
                M[c, k], M[p, k] = M[p, k], M[c, k]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, n):
            f = M[r, c] / M[c, c]
            for k in range(c, n):
                M[r, k] -= f * M[c, k]
            x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        acc = x[c]
        for k in range(c + 1, n):
            acc -= M[c, k] * x[k]
        x[c] = acc / M[c, c]
    return x, True


def _nb_se3_log(T):
    w = _nb_so3_log(T[:3, :3].copy())
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    W, W2 = _nb_hat_sq(w[0], w[1], w[2])
    if theta < 1e-4:
        t2 = theta * theta
        Jl = np.eye(3) + (0.5 - t2 / 24.0) * W + (1.0 / 6.0 - t2 / 120.0) * W2
    else:
        Jl = np.eye(3) + (1.0 - math.cos(theta)) / theta ** 2 * W + (theta - math.sin(theta)) / theta ** 3 * W2
    v, _ = _nb_solve(Jl, T[:3, 3].copy())
    out = np.empty(6)
    out[:3] = w
    out[3:] = v
    return out


def _dvo_level(T, T_prior_inv, prior_info, use_prior, iterations, eps, pts, intens, fx, fy, cx, cy, w, h, stack,
               blocked, nu, scale_iters, use_depth, affine, depth_moved, R_dc, t_dc, z_floor, rs, rs_own, T_ref_prev,
               inv_dt):
    """Gauss-Newton / IRLS iterations on one pyramid level, as DvoOdometry.track describes them.

    T: T_cur_ref to start from; T_prior_inv: inverse of the motion prior's T_cur_ref. Each
    iteration linearises at T (``_dvo_linearize``), undoes the last step and stops when the
    robust cost under the previous scale went up (ICRA 2013 Sec. IV-D), adds the
    constant-velocity prior (e = log(T T_prior^-1), Sec. IV-C), solves for the increment and
    applies T <- exp(delta) T; the level has converged when |delta| < eps.
    rs: the kernel's rolling-shutter row (see _dvo_linearize); with ``rs_own`` the current camera's
    twist in it is the frame's own motion since the previous frame at every iterate,
    log(T_prev_cur) * inv_dt with T_prev_cur = (T T_ref_prev)^-1.
    Returns (T, H of the last accepted iterate, its valid count, its Sigma, whether there was
    one, iterations run, converged).
    """
    rs = rs.copy()
    Sigma = np.eye(2)
    have = False
    prev_cost = np.inf
    T_best = T.copy()
    H_best = np.zeros((6, 6))
    n_best = 0
    S_best = np.eye(2)
    got = False
    iters = 0
    converged = False
    for _ in range(iterations):
        if rs_own:
            xi = _nb_se3_log(T @ T_ref_prev)  # twist of T_cur_prev = -twist of T_prev_cur
            for i in range(6):
                rs[1 + i] = -xi[i] * inv_dt
        H, g, cost_before, cost, n, Sigma_new = _dvo_linearize_nb(
            pts, intens, T[:3, :3].copy(), T[:3, 3].copy(), fx, fy, cx, cy, w, h, stack, blocked, Sigma, have, nu,
            scale_iters, use_depth, affine, depth_moved, R_dc, t_dc, z_floor, rs)
        iters += 1
        if n < 6:
            break
        if not have:
            cost_before = np.inf
        if cost_before > prev_cost * (1.0 + 1e-9):
            T = T_best
            converged = True
            break
        prev_cost = cost
        T_best = T
        H_best = H
        n_best = n
        S_best = Sigma_new
        got = True
        Sigma = Sigma_new
        have = True
        A = H.copy()
        b = g.copy()
        if use_prior:
            e = _nb_se3_log(T @ T_prior_inv)
            A += prior_info
            b += prior_info @ e
        delta, ok = _nb_solve(A, b)
        if not ok:
            break
        delta = -delta
        finite = True
        for i in range(6):
            if not np.isfinite(delta[i]):
                finite = False
        if not finite:
            break
        T = _nb_se3_exp(delta) @ T
        if math.sqrt(np.sum(delta * delta)) < eps:
            converged = True
            break
    return T, H_best, n_best, S_best, got, iters, converged


# The level loop calls the kernel under this name: the plain-Python kernel until
# _level_kernel() rebinds it to the compiled one (then the loop itself is compiled).
_dvo_linearize_nb = _dvo_linearize
_KERNEL = None
_LEVEL = None
# The keyframe thread (local constraints, loop refinement) tracks too: compile only once.
_COMPILE_LOCK = threading.Lock()


def _kernels():
    """The compiled kernel; numba is imported and the kernel compiled (or loaded from the
    on-disk cache) on first use, so importing dynslam stays fast."""
    with _COMPILE_LOCK:
        return _compile_linearize()


def _compile_linearize():
    global _KERNEL
    if _KERNEL is None:
        import numba

        global _sample
        # the kernel calls _sample: compile it first so the kernel sees the compiled one
        _sample = numba.njit(cache=True, nogil=True)(_sample)
        _KERNEL = numba.njit(cache=True, fastmath=False, nogil=True)(_dvo_linearize)
    return _KERNEL


def _level_kernel():
    """The compiled per-level loop (``_dvo_level``) with its compiled helpers."""
    if _LEVEL is not None:
        return _LEVEL
    with _COMPILE_LOCK:
        return _compile_level()


def _compile_level():
    global _LEVEL
    if _LEVEL is None:
        import numba

        _compile_linearize()
        g = globals()
        jit = numba.njit(cache=True, fastmath=False, nogil=True)
        # the helpers are rebound to their compiled versions, which the compiled loop calls
        for name in ("_nb_hat_sq", "_nb_se3_exp", "_nb_so3_log", "_nb_solve", "_nb_se3_log"):
            if not isinstance(g[name], numba.core.dispatcher.Dispatcher):
                g[name] = jit(g[name])
        g["_dvo_linearize_nb"] = _KERNEL
        _LEVEL = jit(_dvo_level)
    return _LEVEL
