"""Which pixels move: detector boxes -> pixel masks, a model-free motion check, masks over time.

The pipeline calls one ``Masker`` built from the whole config::

    masker = Masker(cfg, intrinsics)
    # 1. semantic part: pure and thread-safe, may run for frame k+1 in a worker thread
    sem = masker.semantic(frame)                       # SemanticResult(mask, detections, seconds)
    # 2. first pose with the semantic mask, then the motion check against the keyframe
    est = tracker.track(frame, mask=sem.mask)
    moving = masker.motion(kf.frame, kf.mask, frame, est.T_ref_cur, known_mask=sem.mask)
    if moving.any():                                    # 3. re-estimate without the movers
        est = tracker.track(frame, mask=sem.mask | moving)
    # 4. final mask (stateful, frame order): motion's confirmed regions, or the temporal carry
    mask = masker.combine(frame.index, sem.mask, moving, T_world_cam, depth=frame.depth)
    ... masker.state_dict() / masker.load_state_dict(d) for checkpoints

``masking.mode`` switches the parts: ``none`` (all masks empty), ``semantic`` (detector only),
``motion`` (no model at all), ``semantic+motion``. ``semantic`` returns an empty mask and ``motion``
returns an empty mask when their part is off, so the recipe above does not change with the mode.

Semantic masks (per dynamic box, ``_box_mask``). The detector costs ~5 ms per frame here and the
stage budget is 12 ms, so it runs on every ``detect_every``-th frame only (by frame index, so
``semantic`` stays pure; the motion check's tracks keep the movers masked in between), and GrabCut
(Rother et al., "GrabCut", SIGGRAPH 2004; ~4 ms even on a quarter-resolution crop) cannot run on
every box of every frame. Each box is segmented by depth instead: the object's depth is the nearest
clear peak of the box's depth histogram, the object is the region within ``depth_band`` of it inside
the box, connected without crossing a depth edge (``depth_region``; holes from missing depth
closed), which is what separates a person from the room behind (at half resolution, then cut at the
full-resolution depth: ~0.5 ms CPU per box). On every ``grabcut_every``-th frame (by frame index, so
``semantic`` stays pure), and whenever the box has too little valid depth, GrabCut refines it on a
``grabcut_scale`` crop, initialised with the depth prior: outside the box = background, far behind
the object = background, depth-consistent = probable foreground, rest of the box = probable
background; the full-resolution depth mask near GrabCut's result restores the detail the crop lost.
The result is dilated by ``margin_px``. Measured trade-off (BENCHMARKS.md): GrabCut on every frame
raises precision (it drops surfaces the person touches at the same depth, and the odd false box) but
loses recall (dark clothes on a dark floor, a white shirt on a white wall) and costs ~3 ms more per
frame, so by default it runs on every 10th frame only.

Motion check (``motion``). A static point seen in the current frame and inside an earlier view
is seen by that camera too, or hidden behind something nearer. So a current pixel whose
back-projected point, moved into the view, lies clearly IN FRONT of the view's depth at its
projection cannot be static: something moved there (the depth residual test of e.g. Sun et al.,
"Improving RGB-D SLAM in dynamic environments", RAS 2017, and Palazzolo et al., ReFusion, IROS
2019). The threshold grows with depth as the Kinect noise does (Nguyen et al., 3DIMPVT 2012:
sigma ~ z^2), and with the frame's robust residual scale. Where the depth residual is only half
as large, a large intensity residual also counts. A near person walking 2 cm per frame overlaps
its own place in the keyframe almost everywhere, so the residual alone finds only the edge that
left it; four things give the whole mover (all at ``motion_scale``):

1. several views: the keyframe and the frames ``motion_history`` frames back (placed by the poses
   ``combine`` recorded); a mover that overlaps its place in the keyframe has often left it in
   an older frame. A pixel that agrees in depth and intensity with a view that saw its place
   unmasked, and is flagged by none, is verified static (gaps closed, ``motion_static_close``).
   An older view whose share of agreeing depths is far below the keyframe's is misplaced (the
   world poses jumped in between) and is not used (``motion_view_fit``).
2. seeds: flagged components (sized, clearly above threshold, depth-consistent), the last frame's
   regions warped by the camera motion (the tracks), and the semantic mask, minus static pixels.
3. growth: each seed grows over connected pixels of its depth band that cross no depth edge, are
   coloured like the movers and are not verified static unless clearly mover-coloured. The
   movers' colour histogram (``motion_colour_bins``) is learnt from the pixels with evidence
   (flagged or detected) against the static pixels no track claims, a cheap form of GrabCut's
   colour models: it stops a person's region at the desk they stand at, at the same depth.
4. life: a region with evidence this frame is young; a track without evidence ages and dies after
   ``carry_frames``; a moving region that touches neither a detection nor a track is confirmed
   only when seen again within ``motion_pending_frames`` + 1 frames (``motion_confirm``; the residue
   of one bad pose does not persist). A region that no detection scoring ``release_score`` or more
   supported, that does not move and whose depth agrees with every view, their masked places
   included, for ``release_frames`` frames is released: a false detection on a static object is
   masked from its first frame, so the views only ever saw it masked and never verified it static
   (a person standing still is detected confidently and stays). With ``motion_park_frames`` (an
   option, off by default) a confirmed region's pixels that leave the image, those whose depth did
   not agree with every view, are parked as world points: where the camera looks back and they are
   in view at the current depth they are a track again (where no view saw that place unmasked
   nothing else flags a mover that no longer moves); where the place is seen empty they are
   dropped. Regions come back to full
   resolution with their boundary re-fitted to the full-resolution depth (``motion_refine_tolerance``).

Temporal carry (``combine``). After ``motion`` the confirmed regions are the final mask, and the
frame is remembered as a view and for tracking. On frames the motion check did not see (the first
frame, a failed pose, ``semantic`` mode) every observed region (semantic or motion) becomes a
track holding its 3-D points (from the frame's depth) and the camera pose: when a later frame's
observations do not cover a track's region warped into the current camera, the detector missed
it, and the warped region is added for up to ``carry_frames`` frames, dilated more each frame as
the object may move, and only where the current depth is not clearly behind it (if the wall
behind is visible now, the object has left that place).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import cv2
import numpy as np

from dynslam.errors import ConfigError, InputError
from dynslam.jit import LazyKernel
from dynslam.types import CameraIntrinsics, Detection, RGBDFrame

MODES = ("none", "semantic", "motion", "semantic+motion")
_RELEASE_SHARE = 0.9  # share of a region's pixels that must agree with every view for it to be released
_POSES_KEPT = 1000  # camera poses remembered (to place the keyframe in the motion check)
_PARK_KEYS = ("xyz", "age", "conf", "still", "since")  # a parked point (see Masker._track_prior)
_STILL_VIEWS = 2  # earlier views a semantic-seed pixel must agree with to be left out (motion_semantic_still)
_PENDING = 255  # age of a moving region not yet confirmed (seen once, supported by nothing else);
# 254, 253, ...: the same, carried that many frames without new evidence (motion_pending_frames)


@dataclass(frozen=True)
class _LazyTracks:
    """The tracks of a motion-checked frame, not yet split into regions (``Masker._track_list``)."""

    confirmed: np.ndarray
    z: np.ndarray
    T_world_cam: np.ndarray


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


@functools.lru_cache(maxsize=32)
def _disk(radius: int) -> np.ndarray:
    """The elliptic structuring element of ``radius`` (cached: read only, OpenCV never writes it)."""
    r = max(int(radius), 0)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _dilate(mask: np.ndarray, radius: int, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``mask`` dilated by the disk of ``radius``. window = (y0, y1, x0, x1): a box known to hold
    every set pixel; only it, grown by the radius, is dilated (the same pixels: outside it the
    result is empty; a full-resolution mask of one person is ~5x cheaper so)."""
    if radius <= 0:
        return mask
    if window is None:
        if not mask.any():
            return mask
        return cv2.dilate(mask.view(np.uint8), _disk(radius)).astype(bool)
    y0, y1, x0, x1 = window
    H, W = mask.shape
    y0, y1, x0, x1 = max(0, y0 - radius), min(H, y1 + radius), max(0, x0 - radius), min(W, x1 + radius)
    out = np.zeros(mask.shape, bool)
    if y1 > y0 and x1 > x0:
        out[y0:y1, x0:x1] = cv2.dilate(mask[y0:y1, x0:x1].view(np.uint8), _disk(radius)).view(bool)
    return out


def _upsample(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``cv2.resize(img, size, interpolation=INTER_NEAREST)`` (size = (width, height)), the same
    pixels: for an integer factor in both directions the columns are resized and the rows
    repeated, 4-5x cheaper than OpenCV's nearest-neighbour upscaling of the whole image."""
    h, w = img.shape[:2]
    W, H = size
    if H % h == 0 and W % w == 0 and H >= h:
        return cv2.resize(img, (W, h), interpolation=cv2.INTER_NEAREST).repeat(H // h, axis=0)
    return cv2.resize(img, (W, H), interpolation=cv2.INTER_NEAREST)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the background regions that do not touch the border (holes of missing depth)."""
    m = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    m[1:-1, 1:-1] = mask
    flood = m.copy()
    cv2.floodFill(flood, None, (0, 0), 1)
    return (m | (1 - flood))[1:-1, 1:-1].astype(bool)


def _fill_small_holes(mask: np.ndarray, max_area: int) -> np.ndarray:
    """Fill the holes of ``mask`` (not touching the border) of at most ``max_area`` pixels; a large
    hole (a dark monitor without depth seen between two people) is not part of the object."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats((~mask).view(np.uint8), connectivity=4)
    if n <= 1:
        return mask
    h, w = mask.shape
    x, y = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    inner = (x > 0) & (y > 0) & (x + stats[:, cv2.CC_STAT_WIDTH] < w) & (y + stats[:, cv2.CC_STAT_HEIGHT] < h)
    fill = inner & (stats[:, cv2.CC_STAT_AREA] <= max_area)
    fill[0] = False
    return mask | (fill[labels] & ~mask)


def _labels_in(labels: np.ndarray, n: int, ids: np.ndarray) -> np.ndarray:
    """Pixels whose label is one of ``ids`` (labels of a connected-components pass with ``n``
    labels), by table look-up (np.isin sorts, which costs more than the components)."""
    lut = np.zeros(n, bool)
    lut[ids] = True
    return lut[labels]


def _median(a: np.ndarray):
    """np.median of a 1-D array (the same value), by partition: np.median's overhead dominates on
    the small arrays of the motion check."""
    k = a.size // 2
    if a.size % 2:
        return np.partition(a, k)[k]
    p = np.partition(a, (k - 1, k))
    return (p[k - 1] + p[k]) / 2


# ---- the motion check's per-view comparison (compiled with numba) --------------------------------
# One pass over the pixels per view instead of ~25 numpy passes (the 4 views cost 2.3 ms per frame
# in numpy). The same float32 operations in the same order as the numpy formulas they replaced:
# every result is rounded to float32 after each operation (a single +, -, *, / in float64 rounded
# to float32 is the float32 result), thresholds are float32 as NumPy makes a Python float against
# a float32 array; masks are bit-identical (BENCHMARKS.md).

def _view_project(Q, z, z_near, exclude, movers, w, c0, c2, r, thr, valid, masked, idx, rv):
    """Kernel of ``Masker._front_residual``: Q (3, n) = K [R | t] applied to the source points,
    z (n,) source depth, z_near (n,) the view's near depth, exclude / movers (n,) bool or empty;
    fills r, thr, valid, masked, idx (n,) and rv with the robust-scale sample (free pixels of
    every other row and column, row-major). Returns (free pixels, sample size)."""
    n = z.size
    h = n // w
    has_ex = exclude.size > 0
    has_mv = movers.size > 0
    zmin = np.float32(0.05)
    n_free = 0
    n_rv = 0
    for row in range(h):
        for col in range(w):
            i = row * w + col
            Z = Q[2, i]
            t = np.float32(c2 * Z)
            thr[i] = np.float32(c0 + np.float32(t * Z))
            r[i] = 0.0
            valid[i] = False
            masked[i] = False
            idx[i] = 0
            if not (z[i] > 0 and Z > zmin):
                continue
            x = np.rint(np.float32(Q[0, i] / Z))
            y = np.rint(np.float32(Q[1, i] / Z))
            if not (x >= 0 and x < w and y >= 0 and y < h):
                continue
            j = int(y) * w + int(x)
            d = z_near[j]
            if not d < np.inf:
                continue
            valid[i] = True
            idx[i] = j
            m = has_ex and exclude[j]
            masked[i] = m
            ri = np.float32(d - Z)
            r[i] = ri
            if m or (has_mv and movers[i]):
                continue
            n_free += 1
            if (row & 1) == 0 and (col & 1) == 0:
                rv[n_rv] = ri
                n_rv += 1
    return n_free, n_rv


def _view_fit(rv, n_rv, mad_factor, r, thr, valid, masked):
    """Kernel of ``Masker._front_residual`` after ``_view_project``: with mad_factor > 0, the
    threshold raised to at least mad_factor x the robust scale of the sample rv[:n_rv] (1.4826 x
    its median absolute deviation: ``_median`` twice, the same float32 values, by Hoare's
    quickselect (FIND, CACM 1961); then the float64 products of the NumPy formula it replaced);
    then (compared unmasked pixels, those of them whose depth agrees: |r| < thr / 2)."""
    if mad_factor > 0:
        a = rv[:n_rv].copy()
        k = n_rv // 2
        med = np.float32(0.0)
        for step in range(2):  # 0: the median of the sample, 1: of its absolute deviations
            lo, hi = 0, n_rv - 1
            while lo < hi:  # a[:k] <= a[k] <= a[k + 1:] once done
                pivot = a[(lo + hi) // 2]
                i, j = lo, hi
                while i <= j:
                    while a[i] < pivot:
                        i += 1
                    while a[j] > pivot:
                        j -= 1
                    if i <= j:
                        t = a[i]
                        a[i] = a[j]
                        a[j] = t
                        i += 1
                        j -= 1
                if k <= j:
                    hi = j
                elif k >= i:
                    lo = i
                else:
                    break
            m = a[k]
            if n_rv % 2 == 0:
                lower = a[0]
                for i in range(1, k):
                    if a[i] > lower:
                        lower = a[i]
                m = np.float32(np.float32(lower + m) / np.float32(2.0))
            if step == 0:
                med = m
                for i in range(n_rv):
                    a[i] = abs(np.float32(rv[i] - med))
        floor = np.float32(mad_factor * (1.4826 * np.float64(m)))
        for i in range(thr.size):
            if thr[i] < floor:
                thr[i] = floor
    n_free = 0
    n_close = 0
    for i in range(r.size):
        if valid[i] and not masked[i]:
            n_free += 1
            if abs(r[i]) < np.float32(0.5 * thr[i]):
                n_close += 1
    return n_free, n_close


def _view_accumulate(r, thr, valid, masked, idx, g, g_v, has_gray, t_int, t_static,
                     flagged, agree, score, n_still, n_cmp):
    """One view's flags (in front by more than thr, or by half of it with an intensity change
    above t_int > 0), verified-static pixels (depth and intensity, t_static, agree), the largest
    r / thr and the per-pixel counts of compared / depth-agreeing views, accumulated in place."""
    for i in range(r.size):
        if not valid[i]:
            continue
        ri = r[i]
        ti = thr[i]
        half = np.float32(0.5 * ti)
        near = abs(ri) < half
        free = not masked[i]
        hit = ri > ti
        if has_gray:
            dI = abs(np.float32(g[i] - g_v[idx[i]]))
            if t_int > 0 and ri > half and dI > t_int:
                hit = True
            if free and near and dI < t_static:
                agree[i] = True
        if near:
            n_still[i] += 1
        n_cmp[i] += 1
        if free:
            if hit:
                flagged[i] = True
            ratio = np.float32(ri / ti)
            if ratio > score[i]:
                score[i] = ratio


_VIEW_PROJECT = LazyKernel(_view_project)
_VIEW_FIT = LazyKernel(_view_fit)
_VIEW_ACCUMULATE = LazyKernel(_view_accumulate)


def _splat(Q, src, fx, fy, cx, cy, w, h, age_src, conf_src, still_src, has_conf, zbuf, age, conf, still, seed,
           landed):
    """Kernel of ``Masker._track_prior``: the last frame's region points Q (n, 3, float64, in the
    current camera) projected (pinhole fx fy cx cy, image w x h; the float64 operations of the
    NumPy formulas they replaced) and splatted forward onto the target pixels: per target the
    nearest depth (as float32), the youngest age, any confident support and the fewest still
    frames (age_src / conf_src / still_src at the source pixels src; conf and still when
    has_conf); seed marks the targets; landed[k] (when landed has a place for k) whether point k
    landed in the image."""
    n_landed = landed.size
    for k in range(Q.shape[0]):
        if k < n_landed:
            landed[k] = False
        Z = Q[k, 2]
        if not Z > 0.05:
            continue
        uf = np.rint(fx * Q[k, 0] / Z + cx)
        vf = np.rint(fy * Q[k, 1] / Z + cy)
        if not (uf >= 0 and uf < w and vf >= 0 and vf < h):
            continue
        if k < n_landed:
            landed[k] = True
        j = int(vf) * w + int(uf)
        zq = np.float32(Z)
        a = age_src[src[k]]
        if not seed[j]:
            seed[j] = True
            zbuf[j] = zq
            age[j] = a
            if has_conf:
                conf[j] = conf_src[src[k]]
                still[j] = still_src[src[k]]
        else:
            if zq < zbuf[j]:
                zbuf[j] = zq
            if a < age[j]:
                age[j] = a
            if has_conf:
                if conf_src[src[k]]:
                    conf[j] = True
                if still_src[src[k]] < still[j]:
                    still[j] = still_src[src[k]]


_SPLAT = LazyKernel(_splat)


def _refit(reg, ring, zloc, depth, Y0, X0, f, tol, out):
    """Kernel of ``Masker._to_full`` for an integer factor f: the small crop reg (uint8) at full
    resolution in out[Y0:, X0:], where ring (the boundary band) is set decided by the
    full-resolution depth: a pixel with depth belongs when it is within tol of the local depth
    zloc (> 0), one without keeps the small pixel's value."""
    h, w = reg.shape
    for y in range(h):
        for x in range(w):
            inside = reg[y, x] != 0
            if ring[y, x] != 0:
                zl = zloc[y, x]
                for oy in range(f):
                    for ox in range(f):
                        d = depth[Y0 + y * f + oy, X0 + x * f + ox]
                        if d <= 0:
                            out[Y0 + y * f + oy, X0 + x * f + ox] = inside
                        else:
                            out[Y0 + y * f + oy, X0 + x * f + ox] = zl > 0 and abs(np.float32(d - zl)) < tol
            elif inside:
                for oy in range(f):
                    for ox in range(f):
                        out[Y0 + y * f + oy, X0 + x * f + ox] = True


_REFIT = LazyKernel(_refit)


def _area_mean(flat, f, c, mul, shift, out):
    """Kernel of ``Masker._small``: the mean of each f x f block of an interleaved uint8 image
    (flat: H x W*c rows), rounded to nearest, into out (h x w*c). The f rows of a block are summed
    first (a contiguous pass), then each block's f columns; floor((sum + f*f // 2) / (f*f)) as a
    multiply and shift (``_divider``: exact for every possible sum), as OpenCV's INTER_AREA gives
    for an integer factor with f*f odd (no ties). 2.4x cheaper than the box filter it replaced."""
    h, wc = out.shape
    w = wc // c
    acc = np.zeros(flat.shape[1], np.int64)
    half = (f * f) // 2
    for i in range(h):
        r0 = flat[i * f]
        for k in range(acc.size):
            acc[k] = r0[k]
        for r in range(1, f):
            row = flat[i * f + r]
            for k in range(acc.size):
                acc[k] += row[k]
        orow = out[i]
        if c == 3:  # (the colour image: three running sums, 2x cheaper than the general loop)
            for j in range(w):
                b = j * f * 3
                s0 = half
                s1 = half
                s2 = half
                for q in range(f):
                    s0 += acc[b]
                    s1 += acc[b + 1]
                    s2 += acc[b + 2]
                    b += 3
                orow[3 * j] = (s0 * mul) >> shift
                orow[3 * j + 1] = (s1 * mul) >> shift
                orow[3 * j + 2] = (s2 * mul) >> shift
        else:
            for j in range(w):
                for ch in range(c):
                    s = half
                    for q in range(f):
                        s += acc[(j * f + q) * c + ch]
                    orow[j * c + ch] = (s * mul) >> shift


_AREA_MEAN = LazyKernel(_area_mean)


@functools.lru_cache(maxsize=8)
def _divider(d: int) -> tuple[int, int]:
    """(mul, shift) with floor(s / d) == (s * mul) >> shift for every 0 <= s < 256 * d (Granlund &
    Montgomery, "Division by invariant integers using multiplication", PLDI 1994, Thm. 4.2)."""
    n = (256 * d).bit_length()
    lg = (d - 1).bit_length()
    return -(-(1 << (n + lg)) // d), n + lg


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
                 allowed: np.ndarray | None = None, trim_seed: bool = False) -> np.ndarray:
    """The object around ``seed``: pixels within ``band`` of ``d_obj``, connected to the seed
    without crossing a depth edge (and inside ``allowed``). Edge pixels are given back at the end,
    small gaps closed, holes of missing depth filled. ``trim_seed``: the seed's own edge pixels
    (and those outside ``allowed``) do not connect either (for a seed spread over a whole box,
    which would otherwise bridge every depth edge it spans)."""
    near = np.abs(depth - d_obj) < band
    cand = near & ~depth_edges(depth, d_obj)
    if allowed is not None:
        cand &= allowed
    if trim_seed:
        seed = seed & cand
    cand |= seed
    n, labels = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
    hit = np.unique(labels[seed & cand])
    hit = hit[hit > 0]
    if hit.size == 0:
        return np.zeros(depth.shape, bool)
    region = _labels_in(labels, n, hit).view(np.uint8)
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
        self._K_small = c.K
        self._tracks: list[dict] | _LazyTracks = []
        self._dets: dict[int, tuple] = {}
        self._last_index: int | None = None
        # Motion-check state (frame order, see combine): earlier frames at the motion resolution
        # (index -> depth, gray, final mask, T_world_cam), camera poses by frame index, the last
        # frame's regions (the tracks) and what motion() found for the frame being processed.
        self._history: dict[int, dict] = {}
        self._ref_small: tuple | None = None  # (keyframe, its near depth, gray) when not in the history
        self._poses: dict[int, np.ndarray] = {}
        self._last: dict | None = None
        self._stash: dict | None = None
        self._colour: np.ndarray | None = None  # the movers' colour histogram (see _colour_gate)
        self._colour_before: tuple | None = None  # (frame index, the histogram before its motion check)
        self._parked: dict | None = None  # region points that left the view (see _track_prior)
        self._parkable: np.ndarray | None = None  # the last frame's region pixels that may be parked
        self._park_next: dict | None = None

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
        every = int(self.cfg.detect_every)
        if every > 1 and frame.index % every != 0:
            # Not a detection frame (by index, so this stays pure): the tracks carry the movers.
            return SemanticResult(mask, (), time.perf_counter() - t0)
        dets = tuple(self.detector.dynamic(self.detector.detect(frame.rgb)))
        if self.use_motion and self.cfg.release_frames > 0:
            # For motion(): which regions a confident detection supports. One dict entry per frame
            # (an atomic write, safe from the worker thread), dropped once the frame is combined.
            self._dets[int(frame.index)] = dets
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
        # Object depth: the NEAREST clear peak (>= 30 % of the highest) of the depth histogram (10 cm
        # bins) over the detector's box. A box holds its object and what is behind it, and a person
        # is often off-centre in it or cut by the border: the mode of the box centre picked the
        # room behind the person in 9-10 % of the boxes on a person of synth people (s1-s9), the
        # nearest peak in 3-4 %. The object is the depth region of that depth within the box
        # (pieces smaller than 30 % of the largest are other things at that depth).
        ib = np.zeros(depth.shape, bool)
        ib[max(0, int(y0) - wy0):max(0, int(np.ceil(y1)) - wy0), max(0, int(x0) - wx0):max(0, int(np.ceil(x1)) - wx0)] = True
        # The depth segmentation runs at half resolution (every 2nd row and column): the mask is a
        # seed for the motion check's regions (at motion_scale) and a mask for the first pose, and
        # is dilated anyway; back at full resolution it is cut by the full-resolution depth.
        dh, ibh, in_boxh = depth[::2, ::2], ib[::2, ::2], in_box[::2, ::2]
        vals = dh[ibh & (dh > 0)]
        fg = None
        d_obj = None
        if vals.size >= max(10, 0.2 * np.count_nonzero(ibh)):
            hist, edges = np.histogram(vals, bins=np.arange(0.0, float(vals.max()) + 0.2, 0.1))
            hist = np.convolve(hist, [1, 2, 1], mode="same")
            left, right = np.r_[0, hist[:-1]], np.r_[hist[1:], 0]
            k = int(np.nonzero((hist > 0) & (hist >= left) & (hist >= right) & (hist >= 0.3 * hist.max()))[0][0])
            near = vals[(vals >= edges[k] - 0.1) & (vals < edges[k + 1] + 0.1)]
            d_obj = float(_median(near))
            seed = ibh & (np.abs(dh - d_obj) < 0.5 * cfg.depth_band)
            fgh = depth_region(dh, seed, d_obj, cfg.depth_band, allowed=in_boxh, trim_seed=True)
            n, labels, stats, _ = cv2.connectedComponentsWithStats(fgh.view(np.uint8), connectivity=8)
            if n > 2:
                area = stats[1:, cv2.CC_STAT_AREA]
                fgh = _labels_in(labels, n, np.nonzero(area >= 0.3 * area.max())[0] + 1)
            h, w = depth.shape
            hh, wh = fgh.shape
            fg = _upsample(fgh.view(np.uint8), (2 * wh, 2 * hh))[:h, :w].view(bool)
            fg = fg & in_box & ~(depth > d_obj + cfg.depth_band)
        if fg is None or refine:
            fg = self._grabcut(frame.rgb[wy0:wy1, wx0:wx1], depth, in_box, fg, d_obj)
        out[wy0:wy1, wx0:wx1] = fg
        return _dilate(out, cfg.margin_px, (wy0, wy1, wx0, wx1))

    def _grabcut(self, rgb, depth, in_box, depth_fg, d_obj) -> np.ndarray:
        """GrabCut on a reduced crop, initialised from the box and the depth prior."""
        cfg = self.cfg
        s = float(cfg.grabcut_scale)
        h, w = depth.shape
        if cfg.grabcut_max_pixels > 0:
            # GrabCut costs 2-7 us CPU per crop pixel here (colour models, graph, max-flow): with a
            # budget, a large box (a person near the camera) is refined at a lower resolution, so
            # no box costs more than ~grabcut_max_pixels of them (off by default: 8000 saved 0.4
            # ms per frame on synth people but cost s1 1.8 points of recall, BENCHMARKS.md).
            s = min(s, (cfg.grabcut_max_pixels / float(h * w)) ** 0.5)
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
        H, W = img.shape[:2]
        f = W // w
        if W == f * w and H == f * h:
            # An integer factor: the same pixels as cv2.resize, cheaper. Nearest picks pixel f*i
            # (as OpenCV's nearest does); the area average of each f x f block is one compiled pass
            # (_area_mean; 0.19 against INTER_AREA's 0.44 ms on the 640x480 colour image).
            if nearest:
                return img[::f, ::f].copy()
            if img.dtype == np.uint8 and f % 2:  # (an even factor rounds ties differently)
                c = img.shape[2] if img.ndim == 3 else 1
                out = np.empty((h, w, c) if img.ndim == 3 else (h, w), np.uint8)
                mul, shift = _divider(f * f)
                _AREA_MEAN(np.ascontiguousarray(img).reshape(H, W * c), f, c, mul, shift, out.reshape(h, w * c))
                return out
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)

    def _near_depth(self, z: np.ndarray) -> np.ndarray:
        """A view's depth as compared against: the NEAREST depth within ``motion_search_px`` (so a
        pose error of a few pixels cannot make a thin static structure, a pole or a chair leg,
        look like it moved); inf where there is none."""
        z_near = np.where(z > 0, z, np.inf).astype(np.float32)
        if self.cfg.motion_search_px > 0:
            z_near = cv2.erode(z_near, _disk(self.cfg.motion_search_px))
        # OpenCV's erode turns the inf placeholder into FLT_MAX: no depth in the window.
        z_near[z_near > 1e30] = np.inf
        return z_near

    def _front_residual(self, z: np.ndarray, z_near: np.ndarray, T_dst_src: np.ndarray,
                        exclude_dst: np.ndarray | None, xyz: np.ndarray | None = None,
                        movers_src: np.ndarray | None = None):
        """How far each source pixel's point lies in FRONT of the destination view's surface.

        z: source depth, z_near: the destination's ``_near_depth``, both at the motion resolution;
        xyz: the source points (3, h*w) float32 (``_points``) when already computed; movers_src:
        source pixels already known to move (tracks, detections). Returns (residual, threshold,
        valid, masked, idx, fit): residual = destination depth - the point's depth there (positive
        = in front), the per-pixel threshold, which pixels could be compared, which of those land on
        ``exclude_dst`` (the view's own mask), where they land in the destination image (flat
        index, 0 where not valid), and (compared unmasked pixels, those of them whose depth agrees:
        |residual| < threshold / 2). The robust scale comes from the unmasked comparisons of pixels
        not known to move only.
        """
        cfg = self.cfg
        h, w = self._small_shape
        if xyz is None:
            xyz = self._points(z)
        # Move into the destination camera and project, in one product: K [R | t] applied to the
        # points gives (u Z, v Z, Z) (pinhole, K of this resolution).
        T = np.asarray(T_dst_src, dtype=np.float64)
        K = self._K_small
        A = (K @ T[:3, :3]).astype(np.float32)
        b = (K @ T[:3, 3]).astype(np.float32)
        Q = A @ xyz
        Q += b[:, None]
        n = h * w
        r = np.empty(n, np.float32)
        thr = np.empty(n, np.float32)
        valid = np.empty(n, bool)
        masked = np.empty(n, bool)
        idx = np.empty(n, np.int32)
        rv = np.empty(n, np.float32)
        none = np.zeros(0, bool)
        # The threshold grows with the point's depth there (c + q Z^2); which pixels can be
        # compared (in front of the camera, inside the image, a view depth nearby); which land on
        # the view's mask; the residual; and the robust-scale sample (see _view_project).
        n_free, n_rv = _VIEW_PROJECT(
            Q, z.ravel(), z_near.ravel(), none if exclude_dst is None else exclude_dst.ravel(),
            none if movers_src is None else movers_src.ravel(), w, np.float32(cfg.motion_depth_threshold),
            np.float32(cfg.motion_depth_quadratic), r, thr, valid, masked, idx, rv)
        # Residuals must stay large RELATIVE to the frame's: when the first pose estimate is off,
        # static pixels have large residuals too, and the threshold rises with them (robust
        # scale: 1.4826 x the median absolute residual, Hampel 1974; from every other row and
        # column, which is plenty for a median and 4x cheaper). The known movers are left out: a
        # person covering a fifth of the image, whose residuals are large by nature, raised the
        # threshold over the rest of him (synth people s4: the person was lost for 8 frames under
        # a first pose 3 mm / 0.4 deg off). Then the view's fit (one compiled pass, _view_fit).
        mad = float(cfg.motion_mad_factor) if cfg.motion_mad_factor > 0 and n_free > 100 and n_rv > 25 else 0.0
        fit = _VIEW_FIT(rv, n_rv, mad, r, thr, valid, masked)
        r, thr, valid, masked = r.reshape(h, w), thr.reshape(h, w), valid.reshape(h, w), masked.reshape(h, w)
        return r, thr, valid, masked, idx.reshape(h, w), fit

    def _points(self, z: np.ndarray) -> np.ndarray:
        """The pixels' 3-D points (3, h*w) float32 at the motion resolution (``_rays_small`` * z)."""
        h, w = z.shape
        P = np.empty((3, h * w), np.float32)
        P[0] = (self._rays_small[..., 0] * z).ravel()
        P[1] = (self._rays_small[..., 1] * z).ravel()
        P[2] = z.ravel()
        return P

    def _gray_small(self, rgb: np.ndarray, small: bool = False) -> np.ndarray:
        # Area-averaged colour, then BT.601 luma like RGBDFrame.gray, 0..1 (rgb already at the
        # motion resolution when ``small``).
        rgb_s = rgb if small else self._small(rgb, nearest=False)
        return cv2.cvtColor(rgb_s, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0

    def _views(self, ref_frame: RGBDFrame, ref_mask: np.ndarray | None, cur_index: int,
               T_ref_cur: np.ndarray) -> tuple[list, np.ndarray | None]:
        """The earlier views the current frame is compared against: the keyframe, then (when the
        keyframe's pose is known from ``combine``) the frames ``motion_history`` frames back.

        Each view is (depth, gray, mask, T_view_cur) at the motion resolution. A mover that overlaps
        its own place in the keyframe has often left that place in an older frame, so comparing
        against several views finds far more of it than the keyframe alone.
        """
        h, w = self._small_shape
        mask = np.zeros((h, w), bool) if ref_mask is None else self._small(ref_mask.view(np.uint8), True).astype(bool)
        e = self._history.get(int(ref_frame.index))
        if e is not None and e["gray"] is not None:
            z_near, gray = e["z_near"], e["gray"]  # the keyframe was remembered when it was processed
        elif self._ref_small is not None and self._ref_small[0] is ref_frame:
            z_near, gray = self._ref_small[1:]  # an older keyframe (a reused one), made small once
        else:
            z_near, gray = self._near_depth(self._small(ref_frame.depth, nearest=True)), self._gray_small(ref_frame.rgb)
            self._ref_small = (ref_frame, z_near, gray)
        views = [(z_near, gray, mask, np.asarray(T_ref_cur, np.float64))]
        T_world_ref = self._poses.get(int(ref_frame.index))
        if T_world_ref is None:
            return views, None
        T_world_cur = T_world_ref @ np.asarray(T_ref_cur, np.float64)
        used = {int(ref_frame.index)}
        for gap in self.cfg.motion_history:
            e = self._history_at(int(cur_index) - int(gap))
            if e is None or e["index"] in used:
                continue
            used.add(e["index"])
            views.append((e["z_near"], e["gray"], e["mask"], np.linalg.inv(e["T_world_cam"]) @ T_world_cur))
        return views, T_world_cur

    def _history_at(self, index: int) -> dict | None:
        """The stored frame nearest to ``index`` at or before it (within a few frames)."""
        for k in range(index, index - 4, -1):
            if k in self._history:
                return self._history[k]
        return None

    def motion(self, ref_frame: RGBDFrame, ref_mask: np.ndarray | None, cur_frame: RGBDFrame,
               T_ref_cur: np.ndarray, known_mask: np.ndarray | None = None) -> np.ndarray:
        """Moving pixels of ``cur_frame`` (HxW bool), given its first pose in ``ref_frame``.

        ref_mask: the reference frame's dynamic mask (its pixels are not compared against).
        known_mask: pixels already masked in the current frame (the semantic mask); they seed the
        regions too, but are not returned again.

        Steps (all at ``motion_scale``): 1. compare against the keyframe and earlier frames: a
        pixel in FRONT of an earlier view's surface moved there (flag), one that agrees in depth
        and intensity with an earlier view is verified static; 2. seeds = flagged components
        (sized, clearly above threshold, depth-consistent) + the last frame's final mask warped by
        the camera motion (the track) + the semantic mask, each without verified-static pixels;
        3. every seed grows over the depth-continuous, not-static pixels of its depth band, so a
        whole person, not only the edge that left its old place, becomes the region; 4. regions
        back at full resolution, the boundary re-fitted to the full-resolution depth.
        ``combine`` then takes the confirmed regions as the frame's final mask.
        """
        H, W = self._shape
        if not self.use_motion:
            return np.zeros((H, W), bool)
        self._check_frame(cur_frame)
        self._check_frame(ref_frame)
        cfg = self.cfg
        # A second check of the same frame (with a better pose, see the pipeline) replaces the
        # first one, its colour learning included.
        if self._colour_before is not None and self._colour_before[0] == int(cur_frame.index):
            self._colour = self._colour_before[1]
        else:
            self._colour_before = (int(cur_frame.index), self._colour)
        h, w = self._small_shape
        z = self._small(cur_frame.depth, nearest=True)
        rgb_s = self._small(cur_frame.rgb, nearest=False)
        g = self._gray_small(rgb_s, small=True)
        views, T_world_cur = self._views(ref_frame, ref_mask, cur_frame.index, T_ref_cur)
        # 1. flags and verified-static pixels over all views
        flagged = np.zeros((h, w), bool)
        agree = np.zeros((h, w), bool)
        score = np.zeros((h, w), np.float32)  # residual / threshold, the largest over the views
        xyz = self._points(z)
        track_seed, track_age, track_conf, track_still = self._track_prior(z, T_world_cur, int(cur_frame.index))
        known_small = None
        if known_mask is not None:
            known_small = self._small(known_mask.view(np.uint8), nearest=True).astype(bool)
        movers = track_seed if known_small is None else (track_seed | known_small)
        fit_keyframe = None
        n_cmp = np.zeros((h, w), np.uint8)
        n_still = np.zeros((h, w), np.uint8)
        view_accumulate = _VIEW_ACCUMULATE
        known_movers = movers if movers.any() else None
        t_int = np.float32(cfg.motion_intensity_threshold)
        t_static = np.float32(cfg.motion_static_intensity)
        g_flat = g.ravel()
        per_pixel = (flagged.ravel(), agree.ravel(), score.ravel(), n_still.ravel(), n_cmp.ravel())
        for z_v, g_v, mask_v, T_v_cur in views:
            r, thr, valid, masked, idx, (n_free, n_close) = self._front_residual(z, z_v, T_v_cur, mask_v, xyz,
                                                                                 known_movers)
            # A view is only as good as its placement. The keyframe comes with the tracker's own
            # estimate; an older view is placed through the world poses, which jump where the
            # estimate of a frame in between was off and later corrected (synth people s1, frame
            # 54: 12 cm, 3 deg). Then most static pixels of that view disagree (a bias along the
            # rays, which the robust scale does not see) and it flags the whole desk. Such a view
            # is left out: its share of depth-agreeing pixels (|r| < thr / 2) is far below the
            # keyframe's.
            fit = n_close / n_free if n_free else 0.0
            if fit_keyframe is None:
                fit_keyframe = fit
            elif fit < cfg.motion_view_fit * fit_keyframe:
                continue
            # Flags: in front of the view's surface by more than the threshold, or by half of it
            # with a large intensity change, on places the view saw unmasked. Verified static:
            # depth AND colour agree with an earlier view that saw this place unmasked. A region
            # does not grow over these (a person's feet touch the floor at the same depth, but the
            # floor matches the earlier views). Agreeing with a masked place proves nothing: a
            # mover overlapping its own old place agrees with itself. For releasing false
            # detections, n_still / n_cmp count the views whose depth agrees, masked places
            # included (intensity is too strict a test across all views in fast, blurred
            # rotations). score: the largest r / thr over the views.
            view_accumulate(r.ravel(), thr.ravel(), valid.ravel(), masked.ravel(), idx.ravel(), g_flat,
                            g_flat if g_v is None else g_v.ravel(), g_v is not None, t_int, t_static, *per_pixel)
        static = agree & ~flagged
        # Close the small gaps (blurred texture, depth noise) in the static surfaces: a region
        # grows over connected pixels, so it would leak through any gap into the desk behind.
        static = cv2.morphologyEx(static.view(np.uint8), cv2.MORPH_CLOSE, _disk(cfg.motion_static_close)).astype(bool) & ~flagged
        # 2. seeds
        flags = cv2.morphologyEx(flagged.view(np.uint8), cv2.MORPH_OPEN, _disk(1))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(flags, connectivity=8)
        motion_seed = np.zeros((h, w), bool)
        min_area = cfg.motion_min_area * h * w
        for k in range(1, n):
            area = stats[k, cv2.CC_STAT_AREA]
            if area < min_area:
                continue
            if area < 0.2 * stats[k, cv2.CC_STAT_WIDTH] * stats[k, cv2.CC_STAT_HEIGHT]:
                continue  # a thin diagonal band: the trace of a pose error along a depth edge
            sel = labels == k
            if _median(score[sel]) < 1.5:
                continue  # barely above the threshold: noise or a small pose error
            zs = z[sel]
            if np.count_nonzero(np.abs(zs - _median(zs)) < cfg.depth_band) < 0.6 * zs.size:
                continue  # not one object: a smear across depth edges
            motion_seed |= sel
        free = (z > 0) & ~static
        sem_seed = np.zeros((h, w), bool)
        if known_small is not None:
            sem_seed = known_small & free
        track_seed &= free
        # Colour: a track follows only pixels coloured like the movers, not like the static scene.
        colour = self._colour_gate(rgb_s, motion_seed | sem_seed, static)
        track_seed &= colour >= 1.0
        if cfg.motion_semantic_colour > 0:
            # A box's depth segment holds what touches the person at the same depth (the desk a
            # person leans over, the monitor behind, synth people s1/s8); the pixels coloured
            # clearly like the static scene are no seed (the detector vouches for the box, not
            # for every pixel in it, so the bar is lower than a track's). Off by default: it
            # also drops a person whose clothes look like the room (BENCHMARKS.md).
            sem_seed &= colour >= cfg.motion_semantic_colour
        # Consistent with a static scene in every view that saw it, its masked places included
        # (which the static test above leaves out): a false detection on a monitor, masked from its
        # first frame, agrees with its own masked self in every view, as a person standing still
        # does; the detector's confidence tells the two apart.
        still = (n_cmp > 0) & (n_still == n_cmp)
        if cfg.motion_semantic_still > 0 and known_small is not None:
            # The desk a detected person leans over lies in the box's depth segment on every frame,
            # so no view ever verifies it static; but it agrees in depth with every earlier view
            # (two or more), as no moving part does. Such pixels seed nothing unless coloured like
            # the movers (a person standing still keeps his seed); a region may still grow over
            # them from a moving seed.
            sem_seed &= ~((n_cmp >= _STILL_VIEWS) & (n_still == n_cmp) & (colour < cfg.motion_semantic_still))
        conf = track_conf
        if known_small is not None:
            conf = conf | (known_small & self._confident(self._dets.get(int(cur_frame.index), ())))
        # 3. regions
        region, age, confirmed, conf_out, still_out = self._regions(
            z, static, colour, motion_seed, sem_seed, track_seed, track_age, conf, still, track_still)
        # 4. full resolution
        full, window = self._to_full(region, z, cur_frame.depth)
        full = _dilate(full, cfg.margin_px, window)
        final = full
        if (region & ~confirmed).any():  # pending regions help this frame's pose, not its final mask
            final = full & _dilate(_upsample(confirmed.view(np.uint8), (W, H)).view(bool), cfg.margin_px, window)
        # For combine (the final mask, the frame as a later view, the tracks).
        self._stash = {"index": int(cur_frame.index), "z": z, "gray": g, "region": region, "age": age,
                       "confirmed": confirmed, "final": final, "conf": conf_out, "still": still_out,
                       "parked": self._park_next, "parkable": region & ~still}
        return full & ~known_mask if known_mask is not None else full.copy()

    def _confident(self, dets) -> np.ndarray:
        """The boxes of the detections scoring at least ``release_score`` (motion resolution)."""
        h, w = self._small_shape
        H, W = self._shape
        out = np.zeros((h, w), bool)
        for d in dets:
            if d.score >= self.cfg.release_score:
                x0, y0, x1, y1 = d.box
                out[int(y0 * h / H):int(np.ceil(y1 * h / H)), int(x0 * w / W):int(np.ceil(x1 * w / W))] = True
        return out

    def _colour_gate(self, rgb_small: np.ndarray, evidence: np.ndarray, static: np.ndarray) -> np.ndarray:
        """How much likelier each pixel's colour is under the movers' colour histogram than under the
        static scene's (HxW float32 at the motion resolution; all 1 when off or not yet learnt).

        A cheap stand-in for GrabCut's colour models (Rother et al. 2004): the movers' histogram
        (``motion_colour_bins`` per RGB channel) is learnt from the pixels with evidence (moving
        now, or detected), kept over frames with exponential forgetting, the static one from
        this frame's verified-static pixels. It stops a track from following a static surface
        that touches the mover at the same depth (a person standing at a desk)."""
        b = int(self.cfg.motion_colour_bins)
        if b <= 0:
            return np.ones(static.shape, np.float32)
        q = (rgb_small.astype(np.int32) * b) >> 8
        idx = (q[..., 0] * b + q[..., 1]) * b + q[..., 2]
        n_ev = int(np.count_nonzero(evidence))
        if n_ev >= 50:
            h_new = np.bincount(idx[evidence], minlength=b ** 3) / n_ev
            keep = self.cfg.motion_colour_memory
            self._colour = h_new if self._colour is None or self._colour.size != h_new.size else (
                keep * self._colour + (1.0 - keep) * h_new)
        n_bg = int(np.count_nonzero(static))
        if self._colour is None or n_bg < 50:
            return np.ones(static.shape, np.float32)
        h_bg = np.bincount(idx[static], minlength=b ** 3) / n_bg
        eps = 0.5 / max(n_bg, 1)  # half a sample: colours seen in neither stay at ratio ~1
        return ((self._colour + eps) / (h_bg + eps)).astype(np.float32)[idx]

    def _track_prior(self, z: np.ndarray, T_world_cur: np.ndarray | None,
                     index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The last frame's regions warped into the current camera (the tracks), with their age
        (frames since motion or a detection last supported them; ``_PENDING`` = not yet confirmed).
        Only where the current depth is not clearly behind the warped region: where the wall
        behind is visible now, the object has left.

        Parked points (``motion_park_frames``, off by default): the confirmed region points that
        left the image (or went behind the camera), but not those whose depth agreed with every
        view, are kept as world points with their age; where one comes back into view at the
        current depth it joins the tracks again with the age it left with, where the current depth
        is clearly behind it the place is seen empty and it is dropped. The camera that looks away
        and back finds the people it saw there (synth people: both re-enter at frames 210-219, where
        on 8 of 13 seeds recall is 0.12-0.65: no view has seen their place unmasked and nothing
        flags them). What the motion check changes is stashed for ``combine`` (frame order)."""
        h, w = self._small_shape
        seed = np.zeros((h, w), bool)
        age = np.full((h, w), _PENDING, np.uint8)
        conf = np.zeros((h, w), bool)
        still = np.zeros((h, w), np.uint8)
        self._park_next = self._parked  # unchanged unless parked below
        last = self._last
        if last is None or T_world_cur is None:
            return seed, age, conf, still
        park = int(self.cfg.motion_park_frames) > 0 and index is not None
        vs, us = np.nonzero(last["region"])
        zs = last["z"][vs, us]
        ok = zs > 0
        vs, us, zs = vs[ok], us[ok], zs[ok]
        parked = self._parked if park else None
        if zs.size == 0 and (parked is None or parked["xyz"].shape[0] == 0):
            return seed, age, conf, still
        c = self._small_cam
        T_cur_world = np.linalg.inv(T_world_cur)
        P = np.stack([(us - c.cx) / c.fx * zs, (vs - c.cy) / c.fy * zs, zs], axis=1)
        T = T_cur_world @ last["T_world_cam"]  # T_cur_last
        Q = P @ T[:3, :3].T + T[:3, 3]  # (the 3x3 product stays in NumPy: BLAS rounds differently)
        has_conf = "conf" in last
        none_b, none_u = np.zeros(0, bool), np.zeros(0, np.uint8)
        src = vs * w + us
        age_src = last["age"].ravel()
        conf_src = last["conf"].ravel() if has_conf else none_b
        still_src = last["still"].ravel() if has_conf else none_u
        n_last = Q.shape[0]
        if park:
            if not has_conf:
                conf_src, still_src = np.zeros(age_src.size, bool), np.zeros(age_src.size, np.uint8)
                has_conf = True
            kept, add = self._park_in(z, T_cur_world, int(index))
            if add is not None:
                Qb, ab, cb, sb = add
                k = Qb.shape[0]
                Q, src = np.concatenate([Q, Qb]), np.concatenate([src, age_src.size + np.arange(k)])
                age_src, conf_src, still_src = (np.concatenate([age_src, ab]), np.concatenate([conf_src, cb]),
                                                np.concatenate([still_src, sb]))
        landed = np.empty(n_last if park else 0, bool)
        zbuf = np.full((h, w), np.inf, np.float32)
        # Points in front of the camera, projected; several old pixels may land on one new pixel:
        # per new pixel the nearest depth, the youngest age, any confident support and the fewest
        # still frames (one compiled pass; the same values as np.minimum.at etc.).
        _SPLAT(np.ascontiguousarray(Q), src, float(c.fx), float(c.fy), float(c.cx), float(c.cy), w, h,
               age_src, conf_src, still_src, has_conf,
               zbuf.ravel(), age.ravel(), conf.ravel(), still.ravel(), seed.ravel(), landed)
        if park:
            # The last frame's confirmed points that left the view now are parked.
            # Not the pixels whose depth agreed with every view that saw them, masked places
            # included (a static surface a region swallowed, the desk under a person, agrees with
            # its own masked self, as no moving part does): back in view they would seed it again.
            out = ~landed
            out &= age_src[src[:n_last]] < _PENDING - int(self.cfg.motion_pending_frames)
            out &= self._parkable.ravel()[src[:n_last]] if self._parkable is not None else False
            if out.any():
                T_wl = last["T_world_cam"]
                so = src[:n_last][out]
                kept.append((P[out] @ T_wl[:3, :3].T + T_wl[:3, 3], age_src[so], conf_src[so], still_src[so],
                             np.full(so.size, int(index), np.int64)))
            self._park_next = None if not kept else {
                key: np.concatenate([part[i] for part in kept]) for i, key in enumerate(_PARK_KEYS)}
        # Forward splatting leaves holes when the region comes nearer: close them.
        closed = cv2.morphologyEx(seed.view(np.uint8), cv2.MORPH_CLOSE, _disk(1)).astype(bool)
        fill = closed & ~seed
        if fill.any():
            zbuf[fill] = cv2.erode(np.where(seed, zbuf, np.inf).astype(np.float32), _disk(1))[fill]
            age[fill] = cv2.erode(age, _disk(1))[fill]
            conf[fill] = cv2.dilate(conf.view(np.uint8), _disk(1)).view(bool)[fill]
            still[fill] = cv2.dilate(still, _disk(1))[fill]
        seed = closed & (np.abs(z - zbuf) < self.cfg.depth_band)
        return seed, age, conf, still

    def _park_in(self, z: np.ndarray, T_cur_world: np.ndarray, index: int) -> tuple[list, tuple | None]:
        """``_track_prior``'s parked points in the current camera: those back in view at the current
        depth (returned: their points in the camera, age, support, still frames) join the splat,
        those whose place is seen empty (the depth clearly behind) are dropped, the rest (out of
        view, hidden, no depth there) stay parked for ``motion_park_frames`` frames at most
        (returned: the list of kept parts, in _PARK_KEYS order)."""
        old = self._parked
        if old is None or old["xyz"].shape[0] == 0:
            return [], None
        h, w = self._small_shape
        c = self._small_cam
        live = index - old["since"] <= int(self.cfg.motion_park_frames)
        parts = [old[k][live] for k in _PARK_KEYS]
        Qp = parts[0] @ T_cur_world[:3, :3].T + T_cur_world[:3, 3]
        Zp = Qp[:, 2]
        front = Zp > 0.05
        Zs = np.where(front, Zp, 1.0)
        u = np.where(front, np.rint(c.fx * Qp[:, 0] / Zs + c.cx), -1.0)
        v = np.where(front, np.rint(c.fy * Qp[:, 1] / Zs + c.cy), -1.0)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        zc = np.zeros(Zp.shape, np.float32)
        zc[inside] = z[v[inside].astype(np.int64), u[inside].astype(np.int64)]
        band = self.cfg.depth_band
        seen = inside & (zc > 0)
        back = seen & (np.abs(zc - Zp) < band)  # in view again, at its depth
        stay = ~(back | (seen & (zc > Zp + band)))  # not: back, or its place seen empty
        kept = [tuple(p[stay] for p in parts)]
        add = (Qp[back], parts[1][back], parts[2][back], parts[3][back]) if back.any() else None
        return kept, add

    def _grow(self, z: np.ndarray, seed: np.ndarray, d_obj: float, passable: np.ndarray,
              edges: np.ndarray) -> np.ndarray:
        """The object around ``seed`` (one 8-connected component) at the motion resolution:
        connected to it over pixels within ``depth_band`` of its depth, with no depth edge and
        ``passable`` (coloured like the movers, and not verified static unless clearly
        mover-coloured: see _regions); then small gaps the colour test left (folds, shadows) and
        small holes of missing depth closed, never over static pixels or the room behind.

        Why mover colour may override 'static': a mover's part that still overlaps its own place
        in every earlier view (a person 70 cm wide walking 2 cm per frame) agrees with those views
        in depth, and in intensity too where its clothes have little texture; it is still the
        mover, connected to its moving part at the same depth and of the same colour."""
        band = self.cfg.depth_band
        near = np.abs(z - d_obj) < band
        cand = (near & ~edges & passable) | seed
        n, labels = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
        # The seed is one 8-connected component inside cand: all of it carries one label.
        region = labels == labels.ravel()[np.argmax(seed)]
        region = cv2.morphologyEx(region.view(np.uint8), cv2.MORPH_CLOSE, _disk(2)).astype(bool)
        region = (region & (near | (z <= 0)) & (passable | (z <= 0))) | seed
        x, y, bw, bh = cv2.boundingRect(region.view(np.uint8))
        sub = region[y:y + bh, x:x + bw]
        region[y:y + bh, x:x + bw] = _fill_small_holes(sub, max(20, int(0.1 * np.count_nonzero(sub))))
        return region & ~(z > d_obj + band)

    def _regions(self, z, static, colour, motion_seed, sem_seed, track_seed, track_age, conf=None, still=None,
                 track_still=None):
        """Grow every seed component over its depth band (module docstring); returns the region,
        its age map and which of it is confirmed (HxW at the motion resolution)."""
        cfg = self.cfg
        h, w = z.shape
        seeds = motion_seed | sem_seed | track_seed
        region = np.zeros((h, w), bool)
        age = np.full((h, w), _PENDING, np.uint8)
        confirmed = np.zeros((h, w), bool)
        conf_out = np.zeros((h, w), bool)
        still_out = np.zeros((h, w), np.uint8)
        if not seeds.any():
            return region, age, confirmed, conf_out, still_out
        n, labels, stats, _ = cv2.connectedComponentsWithStats(seeds.view(np.uint8), connectivity=8)
        min_area = max(4, int(cfg.motion_min_area * h * w))
        edges = depth_edges(z, z)  # the jump threshold at each pixel's own depth, once for all seeds
        # Where a region may grow (_grow), the same for every seed: mover-coloured, and not
        # verified static unless clearly mover-coloured.
        passable = (colour >= 1.0) & (~static | (colour >= cfg.motion_colour_strong))
        for k in np.argsort(-stats[:, cv2.CC_STAT_AREA]):
            if k == 0 or stats[k, cv2.CC_STAT_AREA] < min_area:
                continue  # the background, or a crumb a tracked region left (not worth a flood)
            seed = labels == k
            if region[seed].all():
                continue  # already inside a grown region
            d_med = float(_median(z[seed]))
            grown = self._grow(z, seed, d_med, passable, edges)
            if grown.sum() > cfg.motion_grow_max * max(int(seed.sum()), 1):
                grown = seed  # grew into a floor or a wall at the same depth: trust the seed only
            # Released: a region no confident detection ever supported, not moving now, whose pixels
            # agree with every view (masked places included) for release_frames frames in a row.
            # Only with a detector (motion mode has no confidence to keep a still person masked).
            n_still = 0
            if cfg.release_frames > 0 and self.use_semantic and still is not None \
                    and not (motion_seed & seed).any() and not (conf & grown).any():
                n_grown = np.count_nonzero(grown)
                if np.count_nonzero(still & grown) >= _RELEASE_SHARE * n_grown:
                    prior = track_still[seed & track_seed]
                    n_still = (int(prior.max()) if prior.size else 0) + 1
                    if n_still >= cfg.release_frames:
                        continue  # released: the region joins neither this frame's mask nor the tracks
            # Support: moving now or detected now -> age 0; else a track one frame older.
            evidence = (motion_seed & seed).any() or (sem_seed & seed).any()
            prior = track_age[seed & track_seed]
            prior_age = int(prior.min()) if prior.size else _PENDING
            pending_last = _PENDING - int(cfg.motion_pending_frames)  # oldest pending age
            if evidence:
                a = 0
            elif prior_age >= pending_last:
                if prior_age == pending_last:
                    continue  # a warped pending region not seen again
                # A pending region without new evidence waits (still pending) for a sighting:
                # the flags on a mover entering the view come and go from frame to frame.
                new = grown & ~region
                region |= grown
                age[new] = prior_age - 1
                still_out[new] = n_still
                if conf is not None:
                    conf_out[new] = conf[grown].any()
                continue
            else:
                a = prior_age + 1
                if a > cfg.carry_frames:
                    continue  # no evidence for too long: the track dies
            # Confirmed: detected, continuing a confirmed track, or a moving region seen twice.
            ok = (sem_seed & seed).any() or prior_age < pending_last
            if not ok and (motion_seed & seed).any():
                ok = (not cfg.motion_confirm) or (track_seed & seed).any()
            new = grown & ~region
            region |= grown
            age[new] = a if ok else _PENDING
            confirmed |= new if ok else np.zeros_like(new)
            still_out[new] = n_still
            if conf is not None:
                conf_out[new] = conf[grown].any()
        return region, age, confirmed, conf_out, still_out

    def _to_full(self, region: np.ndarray, z: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, tuple]:
        """A motion-resolution region at full resolution: upsampled, then its boundary band re-fitted
        to the full-resolution depth (a boundary pixel belongs to the region when its depth is
        within ``motion_refine_tolerance`` of the region's local depth). Returns (the mask, a box
        (y0, y1, x0, x1) holding it and the region's full-resolution pixels)."""
        H, W = self._shape
        full = np.zeros((H, W), bool)
        if not region.any():
            return full, (0, 0, 0, 0)
        h, w = region.shape
        s = W / w
        bx, by, bw, bh = cv2.boundingRect(region.view(np.uint8))
        m = 2
        y0, y1 = max(0, by - m), min(h, by + bh + m)
        x0, x1 = max(0, bx - m), min(w, bx + bw + m)
        Y0, Y1, X0, X1 = int(y0 * s), min(H, int(round(y1 * s))), int(x0 * s), min(W, int(round(x1 * s)))
        size = (X1 - X0, Y1 - Y0)
        reg = region[y0:y1, x0:x1].view(np.uint8)
        # The region's local depth: normalised convolution of its valid depth (3x3 at small scale).
        zc = z[y0:y1, x0:x1]
        wgt = (reg & (zc > 0)).astype(np.float32)
        num = cv2.blur(zc * wgt, (3, 3))
        den = cv2.blur(wgt, (3, 3))
        zloc = np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0).astype(np.float32)
        # The boundary band: one pixel either side of the boundary at the motion resolution,
        # decided pixel by pixel from the full-resolution depth (only there: it is ~10 % of the
        # box), against the local depth of the small pixel it came from (mapped as the band is).
        ring_s = cv2.dilate(reg, _disk(1)) & (1 - cv2.erode(reg, _disk(1)))
        tol = self.cfg.motion_refine_tolerance
        f = int(round(s))
        if f == s and size == (f * (x1 - x0), f * (y1 - y0)):
            # An integer factor: each small pixel becomes its f x f block, decided pixel by pixel
            # in the band only (one compiled pass; the same pixels as below).
            # (contiguous arguments: one compiled version of the kernel, not one per layout; a
            # second one compiled mid-run cost a pipeline run ~4 ms per frame)
            _REFIT(np.ascontiguousarray(reg), ring_s, zloc, np.ascontiguousarray(depth, np.float32),
                   Y0, X0, f, np.float32(tol), full)
            return full, (Y0, Y1, X0, X1)
        sub = _upsample(reg, size)
        ring = _upsample(ring_s, size).view(bool)
        zl = _upsample(zloc, size)
        d = depth[Y0:Y1, X0:X1]
        hole = d <= 0
        fits = ~hole & (zl > 0) & (np.abs(d - zl) < tol)
        sub = np.where(ring, fits | (hole & sub.view(bool)), sub.view(bool))
        full[Y0:Y1, X0:X1] = sub
        return full, (Y0, Y1, X0, X1)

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
        stash, self._stash = self._stash, None
        dets = self._dets.get(int(frame_index), ())
        for k in list(self._dets):  # list() is atomic against the worker thread's writes
            if k <= int(frame_index):
                self._dets.pop(k, None)
        if stash is not None and stash["index"] == int(frame_index):
            # motion() ran on this frame: its confirmed regions (semantic seeds, tracks, moving
            # regions, all re-fitted to this frame's depth) are the final mask.
            final = stash["final"]
            if self.cfg.motion_park_frames > 0:
                self._parked, self._parkable = stash["parked"], stash["parkable"]
            self._remember(int(frame_index), stash["z"], stash["gray"], stash["region"], stash["age"], T_world_cam,
                           stash["conf"], stash["still"])
            # Its tracks are only needed when a later frame is not motion-checked (_carry) or
            # for a checkpoint: built then, from what they are made of (read only from here on).
            self._tracks = _LazyTracks(stash["confirmed"], stash["z"], T_world_cam.copy())
            return final
        z_small = self._small(depth, nearest=True) if depth is not None else None
        out = self._carry(sem, mot, gap, T_world_cam, z_small)
        self._parkable = None  # (no motion check: nothing known to have moved)
        if z_small is not None:
            region = self._small(out.view(np.uint8), nearest=True).astype(bool)
            self._remember(int(frame_index), z_small, None, region, np.zeros(region.shape, np.uint8), T_world_cam,
                           region & self._confident(dets))
        return out

    def _remember(self, index: int, z: np.ndarray, gray: np.ndarray | None, region: np.ndarray, age: np.ndarray,
                  T_world_cam: np.ndarray, conf: np.ndarray | None = None, still: np.ndarray | None = None) -> None:
        """Keep a processed frame for later motion checks (as a view) and for tracking."""
        keep = max([int(g) for g in self.cfg.motion_history] or [0]) + 4
        self._history[index] = {"index": index, "z_near": self._near_depth(z), "gray": gray, "mask": region,
                                "T_world_cam": T_world_cam}
        for k in [k for k in self._history if k < index - keep]:
            del self._history[k]
        self._poses[index] = T_world_cam
        if len(self._poses) > _POSES_KEPT:
            for k in sorted(self._poses)[:len(self._poses) - _POSES_KEPT]:
                del self._poses[k]
        self._last = {"region": region, "age": age, "z": z, "T_world_cam": T_world_cam,
                      "conf": np.zeros(region.shape, bool) if conf is None else conf,
                      "still": np.zeros(region.shape, np.uint8) if still is None else still}

    def _carry(self, sem: np.ndarray, mot: np.ndarray, gap: int, T_world_cam: np.ndarray,
               z_small: np.ndarray | None) -> np.ndarray:
        """Observations plus earlier regions carried over misses (frames motion() did not see)."""
        cfg = self.cfg
        H, W = self._shape
        sem_small = self._small(sem.view(np.uint8), nearest=True).astype(bool)
        mot_small = self._small(mot.view(np.uint8), nearest=True).astype(bool)
        # 1. the earlier regions, warped into this camera
        warped_tracks = []
        for tr in self._track_list():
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
            mot_ok = _labels_in(labels, n, good[good > 0])
            up = _upsample(mot_ok.view(np.uint8), (W, H)).view(bool)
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
            grown = _upsample(warped.view(np.uint8), (W, H)).view(bool)
            carried |= _dilate(grown, cfg.margin_px + cfg.carry_dilate_px * age)
            kept.append(dict(tr, age=age))
        # 4. this frame's regions become tracks; held-back moving regions wait for confirmation
        self._tracks = (kept + self._new_tracks(obs_small, z_small, T_world_cam, True)
                        + self._new_tracks(mot_small & ~mot_ok, z_small, T_world_cam, False))
        return obs | carried

    def _track_list(self) -> list[dict]:
        if isinstance(self._tracks, _LazyTracks):
            lazy = self._tracks
            self._tracks = self._new_tracks(lazy.confirmed, lazy.z, lazy.T_world_cam, True)
        return self._tracks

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
                fill = float(_median(zs[good])) if good.any() else 0.0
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
            zmed = float(_median(zq)) if zq.size else np.inf
            zbuf = np.where(closed & ~out, zmed, zbuf)
            out = closed
        return out, zbuf

    # ---- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """The temporal state (numpy arrays and ints) needed to resume ``combine``."""
        return {
            "last_index": -1 if self._last_index is None else int(self._last_index),
            "tracks": [{"uv": t["uv"].copy(), "z": t["z"].copy(), "T_world_cam": t["T_world_cam"].copy(),
                        "age": int(t["age"]), "confirmed": bool(t["confirmed"])} for t in self._track_list()],
            "history": [{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in e.items()}
                        for e in self._history.values()],
            "poses": {int(k): v.copy() for k, v in self._poses.items()},
            "last": None if self._last is None else {k: v.copy() for k, v in self._last.items()},
            "colour": None if self._colour is None else self._colour.copy(),
            "parked": None if self._parked is None else {k: v.copy() for k, v in self._parked.items()},
            "parkable": None if self._parkable is None else self._parkable.copy(),
        }

    def load_state_dict(self, state: dict) -> None:
        try:
            last = int(state["last_index"])
            tracks = [{"uv": np.asarray(t["uv"], np.int16).reshape(-1, 2), "z": np.asarray(t["z"], np.float32),
                       "T_world_cam": np.asarray(t["T_world_cam"], np.float64).reshape(4, 4),
                       "age": int(t["age"]), "confirmed": bool(t["confirmed"])} for t in state["tracks"]]
            history = {}
            for e in state.get("history", []):
                history[int(e["index"])] = {
                    "index": int(e["index"]), "z_near": np.asarray(e["z_near"], np.float32),
                    "gray": None if e["gray"] is None else np.asarray(e["gray"], np.float32),
                    "mask": np.asarray(e["mask"], bool), "T_world_cam": np.asarray(e["T_world_cam"], np.float64)}
            poses = {int(k): np.asarray(v, np.float64).reshape(4, 4) for k, v in state.get("poses", {}).items()}
            lt = state.get("last")
            last_regions = None if lt is None else {
                "region": np.asarray(lt["region"], bool), "age": np.asarray(lt["age"], np.uint8),
                "z": np.asarray(lt["z"], np.float32), "T_world_cam": np.asarray(lt["T_world_cam"], np.float64),
                "conf": np.asarray(lt["conf"], bool) if "conf" in lt else np.zeros(np.shape(lt["region"]), bool),
                "still": np.asarray(lt["still"], np.uint8) if "still" in lt else np.zeros(np.shape(lt["region"]), np.uint8)}
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("masker state", f"not a Masker.state_dict() ({exc})") from None
        self._last_index = None if last < 0 else last
        self._tracks = tracks
        self._history, self._poses, self._last, self._stash = history, poses, last_regions, None
        self._colour_before = None
        pk = state.get("parked")
        try:
            self._parked = None if pk is None else {
                "xyz": np.asarray(pk["xyz"], np.float64).reshape(-1, 3), "age": np.asarray(pk["age"], np.uint8),
                "conf": np.asarray(pk["conf"], bool), "still": np.asarray(pk["still"], np.uint8),
                "since": np.asarray(pk["since"], np.int64)}
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("masker state", f"not a Masker.state_dict() ({exc})") from None
        self._park_next = None
        pb = state.get("parkable")
        self._parkable = None if pb is None else np.asarray(pb, bool)
        colour = state.get("colour")
        self._colour = None if colour is None else np.asarray(colour, np.float64)
