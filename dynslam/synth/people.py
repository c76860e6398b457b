"""`synth people`: real person cut-outs walking through a real TUM sequence with ground truth.

Each person is an upright textured plane (a billboard, turned about the vertical to face the
camera) standing on the floor of the ground-truth world (TUM mocap: z up, floor near z = 0),
walking back and forth at 0.5-1.5 m/s on a straight path that crosses the camera's view.
For every frame it is rendered by exact ray-plane intersection with the ground-truth camera
pose (interpolated to the frame time) and the sequence's intrinsics; texture coordinates come
from the intersection point, so the colour, the plane depth and the mask agree per pixel. A
person pixel is kept where the person is in front of the real depth (or the real depth has no
reading), so a person behind the desk is hidden by it; there the person's depth, with the
Kinect-like noise of dynslam.synth.sensor, replaces the real depth.

Rules (checked on the chosen paths and written into people.json): a person counts as
*visible* in a frame when its visible pixels cover at least 5 % of the image; each person is
visible in at least half the frames and never covers more than 35 %. Paths are drawn at random
(seeded) and the first that meets the rules is kept (scored on a quarter-resolution pass).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from dynslam.errors import DynSlamError, InputError
from dynslam.io.files import write_json
from dynslam.io.tum import TumSequence
from dynslam.synth.sensor import SensorModel, apply_depth_model
from dynslam.synth.writer import SequenceWriter, prepare_output
from dynslam.types import CameraIntrinsics

MIN_COVERAGE = 0.05    # a person is "visible" in a frame from this image fraction on
MAX_COVERAGE = 0.35    # and never covers more than this
MIN_VISIBLE_FRACTION = 0.5
# Candidate paths are scored against slightly tighter bounds (visible fraction, coverage), so
# the full-resolution rendering (which differs from the reduced passes by pixel rounding and,
# for the coarse pass, by the frames it skips) still meets the rules.
COARSE_MARGIN = (0.06, 0.01)
FINE_MARGIN = (0.02, 0.004)
UP = np.array([0.0, 0.0, 1.0])


def load_cutout(path: str) -> np.ndarray:
    """A person cut-out as HxWx4 float32: RGB in 0..255 and alpha in 0..1."""
    import cv2

    try:  # read, then decode: cv2.imread prints its own warning for a missing file
        img = cv2.imdecode(np.fromfile(os.fspath(path), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except (OSError, cv2.error):
        img = None
    if img is None:
        raise InputError(path, "missing or unreadable cut-out (expected an RGBA PNG, alpha 255 = person)")
    if img.ndim != 3 or img.shape[2] != 4:
        raise InputError(path, "cut-out has no alpha channel (expected an RGBA PNG, alpha 255 = person)")
    if img.dtype != np.uint8:
        raise InputError(path, f"cut-out is {img.dtype}, expected 8-bit RGBA")
    rgba = np.empty(img.shape, np.float32)
    rgba[..., :3] = img[..., 2::-1]
    rgba[..., 3] = img[..., 3] / 255.0
    if (rgba[..., 3] > 0.5).mean() < 0.05:
        raise InputError(path, "cut-out alpha is almost empty (expected the person at alpha 255)")
    return rgba


@dataclass(frozen=True)
class Person:
    """One walking person: billboard size, appearance and a ping-pong path on the floor.

    a, b: path end points (3,) in the world frame (on the floor); the person starts at
    ``start`` (0..1 along a->b, moving towards b) and walks at ``speed`` m/s, turning at the ends.
    """

    id: int
    cutout: int
    height: float
    width: float
    flip: bool
    gain: tuple[float, float, float]
    a: np.ndarray
    b: np.ndarray
    speed: float
    start: float
    bob: float = 0.02

    def foot_position(self, t: float) -> np.ndarray:
        """World position of the centre between the feet at time t (s from the first frame)."""
        length = float(np.linalg.norm(self.b - self.a))
        s = (self.start * length + self.speed * t) % (2 * length)
        s = s if s <= length else 2 * length - s  # walking back
        p = self.a + (self.b - self.a) * (s / length)
        # Gait: the body rises twice per stride (~1.8 steps/s at walking pace).
        step_rate = 1.8 * self.speed / 1.1
        p = p.copy()
        p[2] += self.bob * abs(math.sin(math.pi * step_rate * t))
        return p

    def corners(self, t: float, camera_centre: np.ndarray) -> np.ndarray:
        """(4, 3) world corners: top-left, top-right, bottom-right, bottom-left as the camera sees it."""
        foot = self.foot_position(t)
        to_cam = camera_centre - foot
        to_cam[2] = 0.0
        n = np.linalg.norm(to_cam)
        normal = to_cam / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
        right = np.cross(UP, normal)  # the camera's right, seen from the front
        half = 0.5 * self.width * right
        top = UP * self.height
        return np.array([foot - half + top, foot + half + top, foot + half, foot - half])

    def to_json(self) -> dict:
        return {"id": self.id, "cutout": self.cutout, "height_m": self.height, "width_m": self.width,
                "flip": self.flip, "gain_rgb": list(self.gain), "path_a": self.a.tolist(), "path_b": self.b.tolist(),
                "speed_mps": self.speed, "start": self.start}


@dataclass
class PersonLayer:
    """One person rendered into one view: rgb HxWx3 float32, depth HxW float32 (inf = not
    on the billboard), alpha HxW bool (on the person's silhouette), cos_incidence HxW."""

    rgb: np.ndarray
    depth: np.ndarray
    alpha: np.ndarray
    cos_incidence: np.ndarray


def _pixel_rays(cam: CameraIntrinsics) -> np.ndarray:
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)


def render_person(person: Person, cutout: np.ndarray, T_world_cam: np.ndarray, t: float, cam: CameraIntrinsics,
                  rays: np.ndarray | None = None) -> PersonLayer:
    """Ray-plane intersection of every pixel with the person's billboard, then texture lookup.

    Pixel ray r (camera frame, r_z = 1) meets the plane n . X = n . P0 at X = s r with
    s = (n . P0) / (n . r); s is the depth. The hit's plane coordinates give the texture
    coordinates (bilinear lookup, cv2.remap).
    """
    import cv2

    if rays is None:
        rays = _pixel_rays(cam)
    R_wc, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    corners = person.corners(t, c)
    tl, tr, br, bl = corners
    right = (br - bl) / person.width
    normal = np.cross(right, UP)  # towards the camera
    R_cw = R_wc.T
    H, W = cam.height, cam.width
    out_rgb = np.zeros((H, W, 3), np.float32)
    out_depth = np.full((H, W), np.inf, np.float32)
    out_alpha = np.zeros((H, W), bool)
    out_cos = np.ones((H, W), np.float32)
    # Only the pixels inside the projected quad can see the person: when all four corners are
    # in front of the camera, their bounding box (+2 px) bounds the work.
    corners_c = (corners - c) @ R_wc
    y0, y1, x0, x1 = 0, H, 0, W
    if np.all(corners_c[:, 2] > 0.05):
        u = cam.fx * corners_c[:, 0] / corners_c[:, 2] + cam.cx
        v = cam.fy * corners_c[:, 1] / corners_c[:, 2] + cam.cy
        x0, x1 = int(max(0, math.floor(u.min()) - 2)), int(min(W, math.ceil(u.max()) + 3))
        y0, y1 = int(max(0, math.floor(v.min()) - 2)), int(min(H, math.ceil(v.max()) + 3))
        if x0 >= x1 or y0 >= y1:
            return PersonLayer(out_rgb, out_depth, out_alpha, out_cos)
    elif np.all(corners_c[:, 2] <= 0.05):
        return PersonLayer(out_rgb, out_depth, out_alpha, out_cos)
    r = rays[y0:y1, x0:x1]
    n_c = R_cw @ normal
    p0_c = R_cw @ (bl - c)
    denom = r @ n_c
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n_c @ p0_c) / denom
    front = np.isfinite(s) & (s > 0.05)
    X_w = (r * s[..., None]) @ R_wc.T + c  # world points on the plane
    a = ((X_w - bl) @ right) / person.width
    b = ((bl[2] + person.height) - X_w[..., 2]) / person.height
    th, tw = cutout.shape[:2]
    ax = 1.0 - a if person.flip else a
    map_x = np.where(front, ax * tw - 0.5, -10.0).astype(np.float32)
    map_y = np.where(front, b * th - 0.5, -10.0).astype(np.float32)
    tex = cv2.remap(cutout, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    alpha = front & (tex[..., 3] >= 0.5)
    out_rgb[y0:y1, x0:x1] = tex[..., :3] * np.asarray(person.gain, np.float32)
    out_depth[y0:y1, x0:x1] = np.where(alpha, s, np.inf)
    out_alpha[y0:y1, x0:x1] = alpha
    out_cos[y0:y1, x0:x1] = np.abs(denom) / np.linalg.norm(r, axis=-1)
    return PersonLayer(out_rgb, out_depth, out_alpha, out_cos)


def occluder_depth(depth: np.ndarray) -> np.ndarray:
    """The real depth with its holes (0) filled by the depth of the nearest valid pixel.

    A sensor has no reading on black screens, glass and beyond its range; a person behind such
    a hole must still be hidden by the object around it, so every hole pixel takes the depth of
    the closest pixel that has a reading (a Voronoi fill from cv2's distance-transform labels;
    a black monitor screen takes the depth of its frame).
    """
    import cv2

    valid = depth > 0
    if valid.all() or not valid.any():
        return depth.astype(np.float32)
    _, labels = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    by_label = np.zeros(labels.max() + 1, np.float32)
    by_label[labels[valid]] = depth[valid]
    return np.where(valid, depth, by_label[labels]).astype(np.float32)


def _silhouette_area(corners: np.ndarray, T_world_cam: np.ndarray, cam: CameraIntrinsics,
                     fill: float) -> float | None:
    """Approximate image area (px) of the whole silhouette, inside the image or not: the area of
    the projected quad (shoelace formula) times the cut-out's silhouette share. None when a
    corner is behind the camera."""
    c = (corners - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    if np.any(c[:, 2] <= 0.05):
        return None
    u = cam.fx * c[:, 0] / c[:, 2] + cam.cx
    v = cam.fy * c[:, 1] / c[:, 2] + cam.cy
    area = 0.5 * abs(float(np.dot(u, np.roll(v, -1)) - np.dot(v, np.roll(u, -1))))
    return area * fill


def _visible(layer_depth: np.ndarray, occluder: np.ndarray) -> np.ndarray:
    """Person pixels in front of the real scene (``occluder`` = occluder_depth of the frame)."""
    return np.isfinite(layer_depth) & ((occluder <= 0) | (layer_depth < occluder))


def _horizontal(v: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


def _candidate(rng, pid: int, n_cutouts: int, aspect: float, centres: np.ndarray, forwards: np.ndarray) -> Person:
    """A random walking person whose path crosses where the camera looks.

    The path's midpoint lies 0.7-3.4 m (horizontally; nearer more often) in front of the camera
    of a random frame, so paths concentrate where the camera spends its time; its direction is
    random, and it spans 0.5-2 m to each side; the person walks back and forth along it.
    """
    height = float(rng.uniform(1.55, 1.9))
    width = float(height * aspect * rng.uniform(0.92, 1.08))
    j = int(rng.integers(len(centres)))
    dist = float(0.7 + 2.7 * rng.random() ** 1.5)
    mid = centres[j] + forwards[j] * dist
    mid[2] = 0.0
    heading = float(rng.uniform(0, 2 * math.pi))
    across = np.array([math.cos(heading), math.sin(heading), 0.0])
    half_len = float(rng.uniform(0.5, 2.0))
    g = float(rng.uniform(0.7, 1.15))
    tint = rng.uniform(0.92, 1.08, 3)
    return Person(pid, int(rng.integers(n_cutouts)), height, width, bool(rng.random() < 0.5),
                  tuple(float(x) for x in np.clip(g * tint, 0.5, 1.3)), mid - across * half_len,
                  mid + across * half_len, float(rng.uniform(0.5, 1.5)), float(rng.random()))


def _with_floor(p: Person, floor_z: float) -> Person:
    from dataclasses import replace

    a, b = p.a.copy(), p.b.copy()
    a[2] = b[2] = floor_z
    return replace(p, a=a, b=b)


def _score(coverages: np.ndarray, margin: tuple[float, float] = (0.0, 0.0)) -> tuple[bool, float]:
    """The rules on a person's per-frame coverages -> (ok, penalty; 0 when ok).

    margin = (visible fraction, coverage) by which the bounds are tightened (candidates are
    scored at reduced resolution). The penalty counts frames that break the rules, plus a
    small continuous term (how far below the visibility bound the frames are) that guides the
    local search across plateaus.
    """
    mv, mc = margin
    lo = MIN_COVERAGE + mc
    vis = np.mean(coverages >= lo)
    over = float(np.mean(coverages > MAX_COVERAGE - 3 * mc))
    ok = vis >= MIN_VISIBLE_FRACTION + mv and over == 0.0
    if ok:
        return True, 0.0
    shortfall = float(np.mean(np.clip(lo - coverages, 0.0, lo))) / lo
    return False, max(0.0, MIN_VISIBLE_FRACTION + mv - vis) + 3 * over + 0.02 * shortfall + 1e-9


class _Scorer:
    """Per-frame coverage of a candidate at a reduced resolution, against the real occluders and
    the people planned before it, and what the candidate leaves of those people's coverage."""

    def __init__(self, seq: TumSequence, poses: np.ndarray, frames: np.ndarray, scale: float, occluders: dict,
                 margin: tuple[float, float]):
        self.cam = seq.intrinsics.scaled(scale)
        self.rays = _pixel_rays(self.cam)
        self.frames = frames
        self.poses = poses
        self.times = seq.timestamps - seq.timestamps[0]
        self.margin = margin
        k = int(round(1 / scale))
        # Nearest full-resolution pixel to each reduced pixel centre ((u + 0.5) / scale - 0.5).
        off = k // 2
        self.occ = {i: occluders[i][off::k, off::k][: self.cam.height, : self.cam.width] for i in frames}
        self.planned: dict[int, dict] = {}  # person id -> (frame -> depth layer)

    def _layer(self, person: Person, cutout: np.ndarray, i: int) -> np.ndarray:
        return render_person(person, cutout, self.poses[i], self.times[i], self.cam, self.rays).depth

    def coverages(self, person: Person, cutout: np.ndarray) -> list[np.ndarray]:
        """[candidate's coverages, then each other planned person's coverages with the candidate]."""
        others = [layers for pid, layers in sorted(self.planned.items()) if pid != person.id]
        out = [np.zeros(len(self.frames)) for _ in range(1 + len(others))]
        for n, i in enumerate(self.frames):
            layers = [self._layer(person, cutout, i)] + [p[i] for p in others]
            for k, z in enumerate(layers):
                occ = self.occ[i]
                for m, other in enumerate(layers):
                    if m != k:
                        occ = np.where(np.isfinite(other) & ((occ <= 0) | (other < occ)), other, occ)
                out[k][n] = _visible(z, occ).mean()
        return out

    def penalty(self, person: Person, cutout: np.ndarray) -> tuple[bool, float]:
        scores = [_score(c, self.margin) for c in self.coverages(person, cutout)]
        return all(ok for ok, _ in scores), sum(p for _, p in scores)

    def set(self, person: Person, cutout: np.ndarray) -> None:
        """Plan (or re-plan) ``person``: it occludes, and must stay visible to, the others."""
        self.planned[person.id] = {i: self._layer(person, cutout, i) for i in self.frames}


def _perturb(rng, p: Person) -> Person:
    """A nearby path: midpoint, direction, length, speed and start phase jittered."""
    from dataclasses import replace

    mid = (p.a + p.b) / 2
    d = p.b - p.a
    half_len = float(np.linalg.norm(d)) / 2
    heading = math.atan2(d[1], d[0]) + rng.normal(0, 0.3)
    mid = mid + np.array([*rng.normal(0, 0.2, 2), 0.0])
    half_len = float(np.clip(half_len + rng.normal(0, 0.2), 0.4, 2.2))
    across = np.array([math.cos(heading), math.sin(heading), 0.0])
    return replace(p, a=mid - across * half_len, b=mid + across * half_len,
                   speed=float(np.clip(p.speed + rng.normal(0, 0.15), 0.5, 1.5)),
                   start=float((p.start + rng.normal(0, 0.1)) % 1.0))


FINE_FRAMES = 240    # frames (evenly spread) of the final check of a planned path, at 1/4 resolution
COARSE_FRAMES = 48   # frames of the search itself, at 1/8 resolution


def plan_people(seq: TumSequence, count: int, seed: int, cutouts: list[np.ndarray], poses: np.ndarray,
                valid: np.ndarray, floor_z: float = 0.0, candidates: int = 120, refine: int = 60,
                finalists: int = 4, replan_rounds: int = 2) -> tuple[list, list]:
    """Draw a path for each person that meets the rules. Returns (people, report per person).

    Random search, then local search, on a coarse scorer (1/8 resolution, <= 48 frames) that
    also scores the people planned before (a new person must not hide them too often):
    ``candidates`` random paths; each of the best ``finalists`` is improved by ``refine``
    accepted-if-better perturbations (where and when the person walks matters, as the camera
    looks at different places over time). The finalists are then checked at 1/4 resolution on
    <= 240 frames; the first (best first) meeting the rules with margin is kept, else the best
    (its report says planned_rules_met: false). Then up to ``replan_rounds`` rounds re-plan,
    against all the others, each person whose rules (or whose effect on others) still fail.
    """
    from dynslam.io.tum import read_depth

    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x9E0])
    frames = np.flatnonzero(valid)
    if len(frames) == 0:
        raise InputError(seq.folder, "no frame has ground truth within 0.1 s (people are placed with it)")
    fine_frames = frames[:: max(1, math.ceil(len(frames) / FINE_FRAMES))]
    occluders = {int(i): occluder_depth(read_depth(os.path.join(seq.folder, seq.records[i].depth_file),
                                                   seq.intrinsics.depth_factor, seq.shape)) for i in fine_frames}
    coarse = _Scorer(seq, poses, fine_frames[:: max(1, math.ceil(len(fine_frames) / COARSE_FRAMES))], 0.125,
                     occluders, COARSE_MARGIN)
    fine = _Scorer(seq, poses, fine_frames, 0.25, occluders, FINE_MARGIN)
    centres = poses[frames, :3, 3]
    forwards = np.array([_horizontal(f) for f in poses[frames, :3, 2]])

    def coarse_penalty(cand: Person) -> float:
        return coarse.penalty(cand, cutouts[cand.cutout])[1]

    def search(pid: int, start: Person | None) -> tuple[float, Person]:
        """Best path for person ``pid`` given the others planned so far (fine penalty, person)."""
        scored = [] if start is None else [(coarse_penalty(start), -1, start)]
        for _ in range(candidates):
            cut = int(rng.integers(len(cutouts)))
            cand = _with_floor(_candidate(rng, pid, len(cutouts), cutouts[cut].shape[1] / cutouts[cut].shape[0],
                                          centres, forwards), floor_z)
            scored.append((coarse_penalty(cand), len(scored), cand))
            if scored[-1][0] == 0.0 and sum(x[0] == 0.0 for x in scored) >= finalists:
                break
        scored.sort(key=lambda x: (x[0], x[1]))
        best = None
        for penalty, _, cand in scored[:finalists]:
            for _ in range(refine if penalty > 0 else 0):
                trial = _with_floor(_perturb(rng, cand), floor_z)
                tp = coarse_penalty(trial)
                if tp < penalty:
                    cand, penalty = trial, tp
                    if penalty == 0.0:
                        break
            ok, fine_penalty = fine.penalty(cand, cutouts[cand.cutout])
            if best is None or fine_penalty < best[0]:
                best = (fine_penalty, cand)
            if ok:
                break
        return best

    # People one after the other, each against those before; then, while someone (or their
    # effect on the others) breaks the rules, re-plan that person against all the others.
    plan: dict[int, Person] = {}
    penalties: dict[int, float] = {}
    for pid in range(count):
        penalties[pid], plan[pid] = search(pid, None)
        for scorer in (coarse, fine):
            scorer.set(plan[pid], cutouts[plan[pid].cutout])
    rounds = 0
    for _ in range(replan_rounds):
        bad = [pid for pid in range(count) if fine.penalty(plan[pid], cutouts[plan[pid].cutout])[1] > 0]
        if not bad:
            break
        rounds += 1
        for pid in bad:
            pen, cand = search(pid, plan[pid])
            plan[pid], penalties[pid] = cand, pen
            for scorer in (coarse, fine):
                scorer.set(cand, cutouts[cand.cutout])
    people = [plan[pid] for pid in range(count)]
    report = [{"id": pid, "planned_rules_met": bool(fine.penalty(plan[pid], cutouts[plan[pid].cutout])[1] == 0),
               "replan_rounds": rounds} for pid in range(count)]
    return people, report


def insert_people(src, out_dir, people: int = 1, seed: int = 0, cutouts: list[str] | None = None,
                  floor_z: float = 0.0, sensor: SensorModel | None = None, overwrite: bool = False,
                  progress=None, plan_options: dict | None = None) -> str:
    """Copy the TUM sequence ``src`` into ``out_dir`` with ``people`` walking people inserted.

    cutouts: RGBA PNGs of people (alpha 255 = person); each person uses one, chosen at random.
    floor_z: floor height in the ground-truth world (TUM mocap: 0). Writes rgb/ and depth/
    (edited), masks/ (255 = person pixel), the original groundtruth.txt, rgb.txt, depth.txt,
    associations.txt, camera.yaml and people.json (per frame, each person's four world-frame
    corners, its coverage and its visible box). plan_options: keyword arguments of plan_people
    (search effort). Returns the folder.
    """
    if people < 1:
        raise DynSlamError(f"synth people: people must be at least 1, got {people}")
    if not cutouts:
        raise DynSlamError("synth people: no person cut-outs given (expected RGBA PNGs)")
    seq = TumSequence(src)
    gt_path = os.path.join(seq.folder, "groundtruth.txt")
    at = seq.groundtruth_at()
    if at is None:
        raise InputError(gt_path, "missing: synth people needs the ground-truth camera poses")
    poses, valid = at
    images = [load_cutout(p) for p in cutouts]
    # Before the path search (seconds to minutes), so a wrong OUT is told at once.
    out_dir = prepare_output(out_dir, overwrite, source=seq.folder)
    sensor = sensor or SensorModel()
    plan, report = plan_people(seq, people, seed, images, poses, valid, floor_z, **(plan_options or {}))
    cam = seq.intrinsics
    writer = SequenceWriter(out_dir, cam, with_masks=True)
    rays = _pixel_rays(cam)
    t0 = seq.timestamps[0]
    fill = [float(np.mean(c[..., 3] >= 0.5)) for c in images]  # silhouette share of each cut-out
    frames_json = []
    visible_count = np.zeros(people, int)
    max_cov = np.zeros(people)
    n_px = cam.width * cam.height
    for i in range(len(seq)):
        frame = seq.frame(i)
        rec = seq.records[i]
        rgb = frame.rgb.astype(np.float32)
        depth = frame.depth.copy()
        mask = np.zeros(depth.shape, bool)
        entry = {"name": seq.frame_name(i), "timestamp": float(rec.timestamp), "people": []}
        if valid[i]:
            t = float(seq.timestamps[i] - t0)
            layers = [render_person(p, images[p.cutout], poses[i], t, cam, rays) for p in plan]
            # Nearest person per pixel, then against the real depth.
            stack = np.stack([ly.depth for ly in layers])
            nearest = np.argmin(stack, axis=0)
            zmin = np.take_along_axis(stack, nearest[None], 0)[0]
            vis = _visible(zmin, occluder_depth(frame.depth))
            for k, (p, ly) in enumerate(zip(plan, layers)):
                own = vis & (nearest == k)
                rgb[own] = ly.rgb[own]
                mask |= own
                cov = float(own.sum()) / n_px
                visible_count[k] += cov >= MIN_COVERAGE
                max_cov[k] = max(max_cov[k], cov)
                box = None
                if own.any():
                    ys, xs = np.nonzero(own)
                    box = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
                corners = p.corners(t, poses[i][:3, 3])
                silhouette = _silhouette_area(corners, poses[i], cam, fill[p.cutout])
                entry["people"].append({"id": p.id, "corners_world": corners.round(6).tolist(),
                                        "coverage": round(cov, 6), "visible_box": box,
                                        # visible share of the whole silhouette (in or out of the
                                        # image); null when the person is partly behind the camera
                                        "visible_part": (round(min(1.0, float(own.sum()) / silhouette), 4)
                                                         if silhouette else None)})
            if mask.any():
                # Sensor model on the people's box only (it is per pixel plus 4-neighbour edges).
                ys, xs = np.nonzero(mask)
                y0, y1, x0, x1 = max(ys.min() - 1, 0), ys.max() + 2, max(xs.min() - 1, 0), xs.max() + 2
                cos = np.take_along_axis(np.stack([ly.cos_incidence[y0:y1, x0:x1] for ly in layers]),
                                         nearest[None, y0:y1, x0:x1], 0)[0]
                m = mask[y0:y1, x0:x1]
                person_depth = apply_depth_model(np.where(m, zmin[y0:y1, x0:x1], 0.0), cos, sensor, seed, i)
                depth[y0:y1, x0:x1] = np.where(m, person_depth, depth[y0:y1, x0:x1])
        frames_json.append(entry)
        out_rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
        writer.add(float(rec.timestamp), out_rgb, depth, mask, name=seq.frame_name(i),
                   depth_timestamp=float(rec.depth_timestamp),
                   depth_name=os.path.splitext(os.path.basename(rec.depth_file))[0])
        if progress is not None:
            progress(i + 1, len(seq))
    writer.close(None, f"dynslam synth people from {seq.name}: people={people} seed={seed}", groundtruth_path=gt_path)
    n = len(seq)
    summary = []
    for k, p in enumerate(plan):
        d = p.to_json()
        d.update(report[k])
        d["visible_frames"] = int(visible_count[k])
        d["max_coverage"] = round(float(max_cov[k]), 6)
        d["rules_met"] = bool(visible_count[k] >= MIN_VISIBLE_FRACTION * n and max_cov[k] <= MAX_COVERAGE)
        summary.append(d)
    write_json(os.path.join(out_dir, "people.json"), {
        "generator": "dynslam synth people", "source": os.path.abspath(seq.folder), "seed": seed,
        "cutouts": [os.path.abspath(p) for p in cutouts], "floor_z": floor_z, "frames_total": n,
        "rules": {"visible_if_coverage_at_least": MIN_COVERAGE, "max_coverage": MAX_COVERAGE,
                  "min_visible_fraction": MIN_VISIBLE_FRACTION},
        "corner_order": "top-left, top-right, bottom-right, bottom-left (as the camera sees the person), world frame",
        "people": summary, "frames": frames_json})
    return out_dir
