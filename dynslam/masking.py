"""Which pixels move: detector boxes -> pixel masks, a model-free motion check, masks over time.

The pipeline calls one ``Masker`` built from the whole config::

    masker = Masker(cfg, intrinsics)
    # 1. semantic part: pure and thread-safe, may run for frame k+1 in a worker thread
    sem = masker.semantic(frame)                       # SemanticResult(mask, detections, seconds)
    # 2. first pose with the semantic mask, then the motion check against the keyframe
    est = tracker.track(frame, mask=sem.mask)
    moving = masker.motion(kf.frame, kf.mask, frame, est.T_ref_cur, known_mask=sem.mask)
    if moving.any():                                    # 3. re-estimate without the new movers
        est = tracker.track(frame, mask=sem.mask | moving)
    # 4. temporal carry (stateful, frame order): masks survive short detector misses
    mask = masker.combine(frame.index, sem.mask, moving, T_world_cam, depth=frame.depth)
    ... masker.state_dict() / masker.load_state_dict(d) for checkpoints

``masking.mode`` switches the parts: ``none`` (all masks empty), ``semantic`` (detector only),
``motion`` (no model at all), ``semantic+motion``. ``semantic`` returns an empty mask and ``motion``
returns an empty mask when their part is off, so the recipe above does not change with the mode.

Semantic masks (per dynamic box, ``_box_mask``). The detector costs ~5 ms per frame here and the
stage budget is 12 ms, so GrabCut (Rother et al., "GrabCut", SIGGRAPH 2004; ~4 ms even on a
quarter-resolution crop) cannot run on every box of every frame. Each box is segmented by depth
instead: the object's depth is the mode of the depth histogram in the box centre, the object is
the region within ``depth_band`` of it that is connected to the centre without crossing a depth
edge (``depth_region``; holes from missing depth closed), which is what separates a person from
the room behind (~1.5 ms CPU per box). On every ``grabcut_every``-th frame (by frame index, so
``semantic`` stays pure), and whenever the box has too little valid depth, GrabCut refines it on a
``grabcut_scale`` crop, initialised with the depth prior: outside the box = background, far behind
the object = background, depth-consistent = probable foreground, rest of the box = probable
background; the full-resolution depth mask near GrabCut's result restores the detail the crop
lost. The result is dilated by ``margin_px``. Measured trade-off (BENCHMARKS.md): GrabCut on every
frame raises precision (it drops surfaces the person touches at the same depth, and the odd false
box) but loses recall (dark clothes on a dark floor, a white shirt on a white wall) and costs
~3 ms more per frame, so by default it runs on every 10th frame only.

Motion check (``motion``). A static point seen in the current frame and inside the reference view
is seen by the reference camera too, or hidden behind something nearer. So a current pixel whose
back-projected point, moved by T_ref_cur, lies clearly IN FRONT of the reference depth at its
projection cannot be static: something moved there (the depth residual test of e.g. Sun et al.,
"Improving RGB-D SLAM in dynamic environments", RAS 2017, and Palazzolo et al., ReFusion, IROS
2019). The threshold grows with depth as the Kinect noise does (Nguyen et al., 3DIMPVT 2012:
sigma ~ z^2). Where the depth residual is only half as large, a large intensity residual also
counts. Flags are computed at ``motion_scale``, opened (removes the thin bands that pose error
leaves at depth edges), split into connected components, and components smaller than
``motion_min_area`` of the image or without a consistent depth are dropped. The residual only
marks the part of a mover that left its old place; each kept component is therefore grown at full
resolution over the depth-band region it belongs to.

Temporal carry (``combine``). Every observed region (semantic or motion) becomes a track holding
its 3-D points (from the frame's depth) and the camera pose. When a later frame's observations do
not cover a track's region warped into the current camera, the detector missed it: the warped
region is added for up to ``carry_frames`` frames, dilated more each frame as the object may move,
and only where the current depth is not clearly behind it (if the wall behind is visible now, the
object has left that place).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from dynslam.errors import ConfigError, InputError
from dynslam.types import CameraIntrinsics, Detection, RGBDFrame

MODES = ("none", "semantic", "motion", "semantic+motion")


@dataclass(frozen=True)
class SemanticResult:
    """The semantic mask of one frame.

    mask: HxW bool, True = pixel of a dynamic-class object.
    detections: the dynamic-class detections the mask was made from (best score first).
    seconds: wall time of detection + masks for this frame.
    """

    mask: np.ndarray
    detections: tuple[Detection, ...]
    seconds: float = 0.0


def _disk(radius: int) -> np.ndarray:
    r = max(int(radius), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0 or not mask.any():
        return mask
    return cv2.dilate(mask.view(np.uint8), _disk(radius)).astype(bool)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the background regions that do not touch the border (holes of missing depth)."""
    m = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    m[1:-1, 1:-1] = mask
    flood = m.copy()
    cv2.floodFill(flood, None, (0, 0), 1)
    return (m | (1 - flood))[1:-1, 1:-1].astype(bool)


def depth_edges(depth: np.ndarray, d_obj: float) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood spans a depth jump (object boundaries), HxW bool.

    The jump threshold, 2 cm + 1.5 cm * z^2, stays above the Kinect's noise and disparity
    quantisation at the object's depth (Nguyen et al. 2012; Khoshelham & Oude Elberink 2012) but
    below the gap between a person and the wall or desk behind. Missing depth is no edge.
    """
    d = depth.astype(np.float32, copy=False)
    hi = cv2.dilate(d, _disk(1))
    lo = cv2.erode(np.where(d > 0, d, np.inf).astype(np.float32), _disk(1))
    return (d > 0) & ((hi - lo) > 0.02 + 0.015 * d_obj * d_obj)


def depth_region(depth: np.ndarray, seed: np.ndarray, d_obj: float, band: float,
                 allowed: np.ndarray | None = None) -> np.ndarray:
    """The object around ``seed``: pixels within ``band`` of ``d_obj``, connected to the seed
    without crossing a depth edge (and inside ``allowed``). Edge pixels are given back at the end,
    small gaps closed, holes of missing depth filled."""
    near = np.abs(depth - d_obj) < band
    cand = near & ~depth_edges(depth, d_obj)
    if allowed is not None:
        cand &= allowed
    cand |= seed
    n, labels = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
    hit = np.unique(labels[seed & cand])
    hit = hit[hit > 0]
    if hit.size == 0:
        return np.zeros(depth.shape, bool)
    region = np.isin(labels, hit).view(np.uint8)
    region = cv2.morphologyEx(region, cv2.MORPH_CLOSE, _disk(3))
    region = cv2.dilate(region, _disk(1)).astype(bool)
    # Never reach behind the object: the closing must not add the room seen through gaps.
    region &= near | (depth <= 0)
    if allowed is not None:
        region &= allowed | seed
    return _fill_holes(region) & ~(depth > d_obj + band)


class Masker:
    """Dynamic-pixel masks for a sequence (see the module docstring for the recipe)."""

    def __init__(self, cfg, intrinsics: CameraIntrinsics, detector=None):
        self.cfg = cfg.masking
        self.intrinsics = intrinsics
        mode = self.cfg.mode
        if mode not in MODES:
            raise ConfigError(f"config key masking.mode: {mode!r} is not one of {', '.join(MODES)}")
        self.use_semantic = mode in ("semantic", "semantic+motion")
        self.use_motion = mode in ("motion", "semantic+motion")
        self.detector = None
        if self.use_semantic:
            if detector is None:
                from dynslam.detection import Detector

                if not cfg.detection.model:
                    raise ConfigError(f"config key detection.model: masking.mode {mode} needs a YOLO ONNX "
                                      "model (or use masking.mode=motion)")
                detector = Detector(cfg.detection)
            self.detector = detector
        self._shape = (intrinsics.height, intrinsics.width)
        s = float(self.cfg.motion_scale)
        self._small_cam = intrinsics.scaled(s)
        self._small_shape = (self._small_cam.height, self._small_cam.width)
        # Pixel grid of the reduced resolution, as homogeneous normalised rays (for back-projection).
        v, u = np.mgrid[0:self._small_shape[0], 0:self._small_shape[1]].astype(np.float32)
        c = self._small_cam
        self._rays_small = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy], axis=-1)
        self._tracks: list[dict] = []
        self._last_index: int | None = None

    # ---- 1. semantic masks -----------------------------------------------------------------

    def _check_frame(self, frame: RGBDFrame) -> None:
        if frame.depth.shape != self._shape or frame.rgb.shape[:2] != self._shape:
            raise InputError(frame.rgb_path or f"frame {frame.index}",
                             f"frame is {frame.rgb.shape[1]}x{frame.rgb.shape[0]}, expected "
                             f"{self._shape[1]}x{self._shape[0]} (the camera's size)")

    def semantic(self, frame: RGBDFrame) -> SemanticResult:
        """Detect dynamic-class objects in ``frame`` and turn their boxes into one pixel mask.

        Pure: reads only the frame and the (immutable) config and detector, so it may run in a
        worker thread while another frame is tracked.
        """
        t0 = time.perf_counter()
        mask = np.zeros(self._shape, bool)
        if not self.use_semantic:
            return SemanticResult(mask, (), 0.0)
        self._check_frame(frame)
        dets = tuple(self.detector.dynamic(self.detector.detect(frame.rgb)))
        every = int(self.cfg.grabcut_every)
        refine = every > 0 and frame.index % every == 0
        for det in dets:
            mask |= self._box_mask(frame, det.box, refine)
        return SemanticResult(mask, dets, time.perf_counter() - t0)

    def _box_mask(self, frame: RGBDFrame, box, refine: bool) -> np.ndarray:
        """Pixel mask (full frame) of the object in one detector box."""
        cfg = self.cfg
        H, W = self._shape
        x0, y0, x1, y1 = box
        bw, bh = x1 - x0, y1 - y0
        ex, ey = cfg.box_expand * bw, cfg.box_expand * bh
        # Window = expanded box plus a margin of background around it for GrabCut.
        wx0, wy0 = int(max(0, np.floor(x0 - 2 * ex - 4))), int(max(0, np.floor(y0 - 2 * ey - 4)))
        wx1, wy1 = int(min(W, np.ceil(x1 + 2 * ex + 4))), int(min(H, np.ceil(y1 + 2 * ey + 4)))
        out = np.zeros(self._shape, bool)
        if wx1 - wx0 < 4 or wy1 - wy0 < 4:
            return out
        depth = frame.depth[wy0:wy1, wx0:wx1]
        in_box = np.zeros(depth.shape, bool)
        bx0, by0 = int(max(0, x0 - ex)) - wx0, int(max(0, y0 - ey)) - wy0
        bx1, by1 = int(min(W, x1 + ex)) - wx0, int(min(H, y1 + ey)) - wy0
        in_box[by0:by1, bx0:bx1] = True
        # Object depth: histogram mode (10 cm bins) of the valid depth in the box centre, where the
        # object, not the room around it, fills most pixels.
        cx0, cx1 = int(x0 + 0.3 * bw) - wx0, int(x1 - 0.3 * bw) - wx0
        cy0, cy1 = int(y0 + 0.2 * bh) - wy0, int(y1 - 0.3 * bh) - wy0
        centre = depth[max(cy0, 0):max(cy1, cy0 + 1), max(cx0, 0):max(cx1, cx0 + 1)]
        valid_c = centre[centre > 0]
        fg = None
        d_obj = None
        if valid_c.size >= max(10, 0.2 * centre.size):
            hist, edges = np.histogram(valid_c, bins=np.arange(0.0, float(valid_c.max()) + 0.2, 0.1))
            hist = np.convolve(hist, [1, 2, 1], mode="same")
            k = int(np.argmax(hist))
            near = valid_c[(valid_c >= edges[k] - 0.1) & (valid_c < edges[k + 1] + 0.1)]
            d_obj = float(np.median(near))
            cen = np.zeros(depth.shape, bool)
            cen[max(cy0, 0):max(cy1, cy0 + 1), max(cx0, 0):max(cx1, cx0 + 1)] = True
            seed = cen & (np.abs(depth - d_obj) < 0.5 * cfg.depth_band)
            fg = depth_region(depth, seed, d_obj, cfg.depth_band, allowed=in_box)
        if fg is None or refine:
            fg = self._grabcut(frame.rgb[wy0:wy1, wx0:wx1], depth, in_box, fg, d_obj)
        out[wy0:wy1, wx0:wx1] = fg
        return _dilate(out, cfg.margin_px)

    def _grabcut(self, rgb, depth, in_box, depth_fg, d_obj) -> np.ndarray:
        """GrabCut on a reduced crop, initialised from the box and the depth prior."""
        cfg = self.cfg
        s = float(cfg.grabcut_scale)
        h, w = depth.shape
        sw, sh = max(8, int(round(w * s))), max(8, int(round(h * s)))
        small = cv2.resize(rgb, (sw, sh), interpolation=cv2.INTER_AREA)[..., ::-1].copy()  # GrabCut wants BGR
        box_s = cv2.resize(in_box.view(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST).astype(bool)
        gc = np.where(box_s, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
        if depth_fg is not None and depth_fg.any():
            fg_s = cv2.resize(depth_fg.view(np.uint8), (sw, sh), interpolation=cv2.INTER_NEAREST).astype(bool)
            gc[fg_s & box_s] = cv2.GC_PR_FGD
        else:
            # No depth prior: the inner part of the box is probably the object.
            ys, xs = np.nonzero(box_s)
            if ys.size:
                iy0, iy1 = np.percentile(ys, [10, 90]).astype(int)
                ix0, ix1 = np.percentile(xs, [20, 80]).astype(int)
                gc[iy0:iy1 + 1, ix0:ix1 + 1] = cv2.GC_PR_FGD
        if d_obj is not None:
            d_s = cv2.resize(depth, (sw, sh), interpolation=cv2.INTER_NEAREST)
            gc[d_s > d_obj + cfg.depth_band] = cv2.GC_BGD
        fg_any = (gc == cv2.GC_PR_FGD).any()
        bg_any = (gc == cv2.GC_BGD).any() or (gc == cv2.GC_PR_BGD).any()
        if not (fg_any and bg_any):
            result_s = gc == cv2.GC_PR_FGD
        else:
            bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
            # GrabCut seeds its colour models by k-means with OpenCV's thread-local RNG: seed it so
            # the same frame always gives the same mask, whichever thread runs it.
            cv2.setRNGSeed(0x5EED)
            cv2.grabCut(small, gc, None, bgd, fgd, int(cfg.grabcut_iterations), cv2.GC_INIT_WITH_MASK)
            result_s = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        up = cv2.resize(result_s.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.5
        up &= in_box
        if depth_fg is not None:
            # GrabCut decides which depth-consistent parts belong to the object (colour splits the
            # person from the desk they touch); the full-resolution depth mask restores the thin
            # parts and the boundary detail the reduced crop lost.
            up |= depth_fg & _dilate(up, int(np.ceil(1.0 / s)) + 1)
        if d_obj is not None:
            up &= ~(depth > d_obj + cfg.depth_band)
        return up

    # ---- 2. model-free motion check ------------------------------------------------------------

    def _small(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        h, w = self._small_shape
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)

    def _front_residual(self, z: np.ndarray, z_dst: np.ndarray, T_dst_src: np.ndarray,
                        exclude_src: np.ndarray | None, exclude_dst: np.ndarray | None):
        """How far each source pixel's point lies in FRONT of the destination view's surface.

        z, z_dst: depth of the source and destination frames at the motion resolution. Returns
        (residual, threshold, valid, u, v): residual = destination depth - the point's depth there
        (positive = in front), the per-pixel threshold, which pixels could be compared, and where
        they land in the destination image.
        """
        cfg = self.cfg
        c = self._small_cam
        h, w = self._small_shape
        # Compare against the NEAREST destination depth in a small window: a pose error of a few
        # pixels then cannot make a thin static structure (a pole, a chair leg) look like it moved.
        z_near = np.where(z_dst > 0, z_dst, np.inf).astype(np.float32)
        if cfg.motion_search_px > 0:
            z_near = cv2.erode(z_near, _disk(cfg.motion_search_px))
        valid = z > 0
        if exclude_src is not None:
            valid &= ~exclude_src
        # Back-project, move into the destination camera, project (pinhole, K of this resolution).
        T = np.asarray(T_dst_src, dtype=np.float32)
        X = self._rays_small[..., 0] * z
        Y = self._rays_small[..., 1] * z
        Xr = T[0, 0] * X + T[0, 1] * Y + T[0, 2] * z + T[0, 3]
        Yr = T[1, 0] * X + T[1, 1] * Y + T[1, 2] * z + T[1, 3]
        Zr = T[2, 0] * X + T[2, 1] * Y + T[2, 2] * z + T[2, 3]
        valid &= Zr > 0.05
        Zs = np.where(valid, Zr, 1.0)
        u = np.rint(c.fx * Xr / Zs + c.cx).astype(np.int32)
        v = np.rint(c.fy * Yr / Zs + c.cy).astype(np.int32)
        valid &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u = np.where(valid, u, 0)
        v = np.where(valid, v, 0)
        d_meas = z_near[v, u]
        valid &= np.isfinite(d_meas)
        if exclude_dst is not None:
            valid &= ~exclude_dst[v, u]
        r = np.where(valid, np.where(valid, d_meas, 0.0) - Zr, 0.0)
        thr = cfg.motion_depth_threshold + cfg.motion_depth_quadratic * Zr * Zr
        if cfg.motion_mad_factor > 0 and np.count_nonzero(valid) > 100:
            # Residuals must stay large RELATIVE to the frame's: when the first pose estimate is
            # off, static pixels have large residuals too, and the threshold rises with them
            # (robust scale: 1.4826 x the median absolute residual, Hampel 1974).
            rv = r[valid]
            scale = 1.4826 * float(np.median(np.abs(rv - np.median(rv))))
            thr = np.maximum(thr, cfg.motion_mad_factor * scale)
        return r, thr, valid, u, v

    def motion(self, ref_frame: RGBDFrame, ref_mask: np.ndarray | None, cur_frame: RGBDFrame,
               T_ref_cur: np.ndarray, known_mask: np.ndarray | None = None) -> np.ndarray:
        """New moving pixels of ``cur_frame`` (HxW bool), given its first pose in ``ref_frame``.

        ref_mask: the reference frame's dynamic mask (its pixels are not compared against).
        known_mask: pixels already masked in the current frame; they are not returned again.
        """
        H, W = self._shape
        if not self.use_motion:
            return np.zeros((H, W), bool)
        self._check_frame(cur_frame)
        self._check_frame(ref_frame)
        cfg = self.cfg
        h, w = self._small_shape
        z = self._small(cur_frame.depth, nearest=True)
        z_ref = self._small(ref_frame.depth, nearest=True)
        ref_excl = np.zeros((h, w), bool)
        if ref_mask is not None:
            ref_excl |= self._small(ref_mask.view(np.uint8), nearest=True).astype(bool)
        known = None
        if known_mask is not None:
            known = self._small(known_mask.view(np.uint8), nearest=True).astype(bool)
        r, thr, valid, u, v = self._front_residual(z, z_ref, T_ref_cur, known, ref_excl)
        flags = r > thr
        # Intensity at the motion resolution (area-averaged colour, then BT.601 luma like RGBDFrame.gray).
        g = cv2.cvtColor(self._small(cur_frame.rgb, nearest=False), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        g_ref = cv2.cvtColor(self._small(ref_frame.rgb, nearest=False), cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        dI = np.abs(g - g_ref[v, u])
        if cfg.motion_intensity_threshold > 0:
            flags |= (r > 0.5 * thr) & (dI > cfg.motion_intensity_threshold) & valid
        # Verified static: compared, depth AND colour agree with the reference. A mover's region
        # never grows over these (a person's feet touch the floor at the same depth, but the
        # floor matches the reference view); it grows over pixels that could not be compared (the
        # reference's mask, missing depth), over flags the opening removed, and over the part of
        # the mover that overlaps its own old place (same depth there, but its texture moved).
        static = valid & (np.abs(r) < 0.5 * thr) & (dI < cfg.motion_static_intensity)
        flags = cv2.morphologyEx(flags.view(np.uint8), cv2.MORPH_OPEN, _disk(1))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(flags, connectivity=8)
        out = np.zeros((H, W), bool)
        min_area = cfg.motion_min_area * h * w
        scale = W / w
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < min_area:
                continue
            bw_k, bh_k = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT]
            if stats[k, cv2.CC_STAT_AREA] < 0.2 * bw_k * bh_k:
                continue  # a thin diagonal band: the trace of a pose error along a depth edge
            seed = labels == k
            # float64: residuals of unmatched pixels are huge and their float32 mean overflows
            if np.median(r[seed].astype(np.float64)) < 1.5 * np.median(thr[seed] if np.ndim(thr) else thr):
                continue  # barely above the threshold: noise or a small pose error
            zs = z[seed]
            d_med = float(np.median(zs))
            # Depth-consistent: one object, not a smear across depth edges.
            if np.mean(np.abs(zs - d_med) < cfg.depth_band) < 0.6:
                continue
            out |= self._grow(cur_frame.depth, seed, stats[k], d_med, scale, static)
        if known_mask is not None:
            out &= ~known_mask
        return _dilate(out, cfg.margin_px)

    def _grow(self, depth: np.ndarray, seed_small: np.ndarray, stat, d_med: float, scale: float,
              static: np.ndarray) -> np.ndarray:
        """The full-resolution depth-band region around a motion seed component (``seed_small`` and
        ``static`` at the motion resolution)."""
        H, W = self._shape
        band = self.cfg.depth_band
        x, y, bw, bh = (int(stat[i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                 cv2.CC_STAT_HEIGHT))
        # Window: the seed's box grown by half its size on each side, and at least by a third of
        # its length across (a mover's old and new places overlap, so the seed is often only the
        # thin leading edge of it).
        h, w = seed_small.shape
        gx, gy = max(bw // 2, bh // 3) + 2, max(bh // 2, bw // 3) + 2
        x0, y0, x1, y1 = max(0, x - gx), max(0, y - gy), min(w, x + bw + gx), min(h, y + bh + gy)
        X0, Y0 = int(round(x0 * scale)), int(round(y0 * scale))
        X1, Y1 = min(W, int(round(x1 * scale))), min(H, int(round(y1 * scale)))
        d = depth[Y0:Y1, X0:X1]
        seed = cv2.resize(seed_small[y0:y1, x0:x1].view(np.uint8), (X1 - X0, Y1 - Y0),
                          interpolation=cv2.INTER_NEAREST) > 0
        static_win = cv2.resize(static[y0:y1, x0:x1].view(np.uint8), (X1 - X0, Y1 - Y0),
                                interpolation=cv2.INTER_NEAREST) > 0
        region = depth_region(d, seed, d_med, band, allowed=~static_win)
        if region.sum() > self.cfg.motion_grow_max * max(int(seed.sum()), 1):
            region = seed  # grew into a floor or a wall at the same depth: trust the seed only
        out = np.zeros((H, W), bool)
        out[Y0:Y1, X0:X1] = region
        return out

    # ---- 3. temporal carry ------------------------------------------------------------------

    def combine(self, frame_index: int, semantic_mask: np.ndarray | None, motion_mask: np.ndarray | None,
                T_world_cam: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """The final mask of frame ``frame_index``: observations plus regions carried over misses.

        Call in frame order. ``depth`` (the frame's depth, metres) lets carried regions be warped
        by the camera motion in 3-D; without it they are carried unwarped. With
        ``masking.motion_confirm`` a moving region that neither touches the semantic mask nor a
        region of the previous frames is held back one frame: real movers persist, the residue
        of one bad pose estimate does not.
        """
        H, W = self._shape
        masks = []
        for m in (semantic_mask, motion_mask):
            if m is not None and m.shape != (H, W):
                raise InputError(f"frame {frame_index}", f"mask is {m.shape[1]}x{m.shape[0]}, expected {W}x{H}")
            masks.append(np.zeros((H, W), bool) if m is None else m)
        sem, mot = masks
        if self.cfg.mode == "none":
            return sem | mot
        cfg = self.cfg
        gap = 1 if self._last_index is None else max(1, int(frame_index) - self._last_index)
        self._last_index = int(frame_index)
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        sem_small = self._small(sem.view(np.uint8), nearest=True).astype(bool)
        mot_small = self._small(mot.view(np.uint8), nearest=True).astype(bool)
        z_small = self._small(depth, nearest=True) if depth is not None else None
        # 1. the earlier regions, warped into this camera
        warped_tracks = []
        for tr in self._tracks:
            age = tr["age"] + gap
            if age > (cfg.carry_frames if tr["confirmed"] else 2):
                continue
            warped, zbuf = self._warp_track(tr, T_world_cam)
            if warped.any():
                warped_tracks.append((tr, age, warped, zbuf))
        # 2. moving regions: confirmed by the semantic mask or by an earlier region
        mot_ok = mot_small
        if cfg.motion_confirm and mot_small.any():
            support = sem_small.copy()
            for _, age, warped, _ in warped_tracks:
                support |= _dilate(warped, 1 + age)
            n, labels = cv2.connectedComponents(mot_small.view(np.uint8), connectivity=8)
            good = np.unique(labels[support & mot_small])
            mot_ok = np.isin(labels, good[good > 0])
            up = cv2.resize(mot_ok.view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
            mot = mot & _dilate(up, int(np.ceil(W / mot_ok.shape[1])))
        obs = sem | mot
        obs_small = sem_small | mot_ok
        # 3. confirmed regions not observed again are carried
        carried = np.zeros((H, W), bool)
        kept = []
        for tr, age, warped, zbuf in warped_tracks:
            if not tr["confirmed"]:
                continue
            area = int(warped.sum())
            if (warped & obs_small).sum() >= cfg.carry_overlap * area:
                continue  # observed again this frame: a new track replaces it below
            if z_small is not None:
                # The object has left the places where the wall behind it is now visible.
                behind = (z_small > 0) & (z_small > zbuf + cfg.depth_band)
                warped = warped & ~behind
            grown = cv2.resize(warped.view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
            carried |= _dilate(grown, cfg.margin_px + cfg.carry_dilate_px * age)
            kept.append(dict(tr, age=age))
        # 4. this frame's regions become tracks; held-back moving regions wait for confirmation
        self._tracks = (kept + self._new_tracks(obs_small, z_small, T_world_cam, True)
                        + self._new_tracks(mot_small & ~mot_ok, z_small, T_world_cam, False))
        return obs | carried

    def _new_tracks(self, obs_small: np.ndarray, z_small: np.ndarray | None, T_world_cam: np.ndarray,
                    confirmed: bool) -> list[dict]:
        if not obs_small.any():
            return []
        n, labels = cv2.connectedComponents(obs_small.view(np.uint8), connectivity=8)
        tracks = []
        for k in range(1, n):
            sel = labels == k
            vs, us = np.nonzero(sel)
            if z_small is not None:
                zs = z_small[vs, us]
                good = zs > 0
                fill = float(np.median(zs[good])) if good.any() else 0.0
                zs = np.where(good, zs, fill)
            else:
                zs = np.zeros(vs.size, np.float32)
            tracks.append({"uv": np.stack([us, vs], axis=1).astype(np.int16), "z": zs.astype(np.float32),
                           "T_world_cam": T_world_cam.copy(), "age": 0, "confirmed": bool(confirmed)})
        return tracks

    def _warp_track(self, tr: dict, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A track's region in the current camera (small resolution) and its depth there."""
        h, w = self._small_shape
        uv, z = tr["uv"], tr["z"]
        out = np.zeros((h, w), bool)
        zbuf = np.full((h, w), np.inf, np.float32)
        if z.size == 0:
            return out, zbuf
        if not np.any(z > 0):
            out[uv[:, 1], uv[:, 0]] = True  # no depth: carry in place
        else:
            c = self._small_cam
            x = (uv[:, 0] - c.cx) / c.fx * z
            y = (uv[:, 1] - c.cy) / c.fy * z
            P = np.stack([x, y, z], axis=1)
            T = np.linalg.inv(T_world_cam) @ tr["T_world_cam"]  # T_cur_old
            Q = P @ T[:3, :3].T + T[:3, 3]
            ok = Q[:, 2] > 0.05
            Q = Q[ok]
            u = np.rint(c.fx * Q[:, 0] / Q[:, 2] + c.cx).astype(np.int64)
            v = np.rint(c.fy * Q[:, 1] / Q[:, 2] + c.cy).astype(np.int64)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            u, v, zq = u[inside], v[inside], Q[inside, 2].astype(np.float32)
            out[v, u] = True
            np.minimum.at(zbuf, (v, u), zq)
            # Close the holes forward splatting leaves when the region comes nearer.
            closed = cv2.morphologyEx(out.view(np.uint8), cv2.MORPH_CLOSE, _disk(1)).astype(bool)
            zmed = float(np.median(zq)) if zq.size else np.inf
            zbuf = np.where(closed & ~out, zmed, zbuf)
            out = closed
        return out, zbuf

    # ---- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """The temporal state (numpy arrays and ints) needed to resume ``combine``."""
        return {
            "last_index": -1 if self._last_index is None else int(self._last_index),
            "tracks": [{"uv": t["uv"].copy(), "z": t["z"].copy(), "T_world_cam": t["T_world_cam"].copy(),
                        "age": int(t["age"]), "confirmed": bool(t["confirmed"])} for t in self._tracks],
        }

    def load_state_dict(self, state: dict) -> None:
        try:
            last = int(state["last_index"])
            tracks = [{"uv": np.asarray(t["uv"], np.int16).reshape(-1, 2), "z": np.asarray(t["z"], np.float32),
                       "T_world_cam": np.asarray(t["T_world_cam"], np.float64).reshape(4, 4),
                       "age": int(t["age"]), "confirmed": bool(t["confirmed"])} for t in state["tracks"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("masker state", f"not a Masker.state_dict() ({exc})") from None
        self._last_index = None if last < 0 else last
        self._tracks = tracks
