"""`synth room`: a textured indoor scene rendered by ray casting, with exact ground truth.

World frame: z up, floor at z = 0 (as the TUM mocap world). The static scene is a room (or, for
paths that must never revisit a place, a long hall) made of axis-aligned quads and furniture-
like boxes; K movers (boxes, cylinders) move through it independently of the camera. Each
frame is rendered with Open3D's RaycastingScene (Embree BVH, CPU): one ray per pixel centre,
so depth is exact up to float32, and the colour comes from a procedural texture evaluated at
the hit point in the hit object's own frame (dynslam.synth.texture). The sensor model
(dynslam.synth.sensor) then adds Kinect-like depth noise, dropouts and exposure changes.

Camera paths are smooth analytic functions of time (a handheld-like walk at <= ~0.45 m/s,
<= ~35 deg/s): with ``loop=True`` an ellipse around the room centre, driven lap after lap, so
the camera comes back to where it was every lap; otherwise a walk along a hall that only moves
forward, so no place is seen twice.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import numpy as np

from dynslam.errors import DynSlamError
from dynslam.geometry import make_transform
from dynslam.io.files import write_json
from dynslam.synth.sensor import Exposure, SensorModel, apply_color_model, apply_depth_model
from dynslam.synth.texture import surface_rgb
from dynslam.synth.writer import SequenceWriter, prepare_output
from dynslam.types import CameraIntrinsics, Trajectory

# TUM's ROS default calibration for a 640x480 Kinect (dynslam.io.tum.INTRINSICS_PRESETS).
DEFAULT_INTRINSICS = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, 5000.0)
T0 = 1_700_000_000.0  # first timestamp (s): Unix-time-like, as real TUM sequences have

KIND_PLAIN, KIND_FLOOR, KIND_WALL = 0, 1, 2
TEXTURES = ("rich", "repeated")


# ---- geometry ------------------------------------------------------------------------------

def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8, 3) and outward-wound triangles (12, 3) of a box centred at the origin."""
    hx, hy, hz = half
    v = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    # vertex index = 4*(sx>0) + 2*(sy>0) + (sz>0)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    return v, np.array(f, dtype=np.int32)


def cylinder_mesh(radius: float, half_height: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism of ``segments`` facets approximating a z-axis cylinder at the origin."""
    ang = 2 * math.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], 1)
    bottom = np.column_stack([ring, np.full(segments, -half_height)])
    top = np.column_stack([ring, np.full(segments, half_height)])
    v = np.vstack([bottom, top, [[0, 0, -half_height], [0, 0, half_height]]])
    cb, ct = 2 * segments, 2 * segments + 1
    f = []
    for i in range(segments):
        j = (i + 1) % segments
        f += [(i, j, segments + j), (i, segments + j, segments + i), (cb, j, i), (ct, segments + i, segments + j)]
    return v, np.array(f, dtype=np.int32)


def quad_mesh(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


@dataclass
class SceneObject:
    """A rigid object: mesh in its body frame, pose T_world_body, texture seed and kind."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    T_world_body: np.ndarray
    seed: int
    kind: int = KIND_PLAIN

    def world_vertices(self, T_world_body: np.ndarray | None = None) -> np.ndarray:
        T = self.T_world_body if T_world_body is None else T_world_body
        return self.vertices @ T[:3, :3].T + T[:3, 3]


@dataclass
class Mover:
    """An object moving on its own: shape, and its pose as a function of time (see pose_at)."""

    obj: SceneObject
    shape: str
    size: tuple
    params: dict = field(default_factory=dict)


# ---- the static scene ----------------------------------------------------------------------

@dataclass
class Layout:
    """The static scene: room extent [0, L] x [0, W] x [0, H] and its objects (world frame)."""

    length: float
    width: float
    height: float
    objects: list[SceneObject]

    def static_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, triangles, triangle -> object index) of all static objects, world frame."""
        vs, fs, owner = [], [], []
        base = 0
        for k, o in enumerate(self.objects):
            vs.append(o.world_vertices())
            fs.append(o.triangles + base)
            owner.append(np.full(len(o.triangles), k, np.int32))
            base += len(o.vertices)
        return np.vstack(vs), np.vstack(fs).astype(np.int32), np.concatenate(owner)

    def boxes_xy(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(min, max) xyz corners of each furniture object's axis-aligned bounds."""
        out = []
        for o in self.objects:
            if o.name.startswith("furniture"):
                w = o.world_vertices()
                out.append((w.min(0), w.max(0)))
        return out


def _furniture_along(rng, start: np.ndarray, direction: np.ndarray, inward: np.ndarray, length: float,
                     band: float, objects: list, seed_base: int) -> None:
    """Place boxes along one wall: from start, along direction, backs against the wall."""
    s = 0.9 + rng.uniform(0.0, 0.4)
    wall_yaw = math.atan2(direction[1], direction[0])
    while s < length - 0.9:
        w = rng.uniform(0.45, 1.5)
        if s + w > length - 0.9:
            break
        d = rng.uniform(0.35, band - 0.12)
        h = rng.choice([rng.uniform(0.4, 0.8), rng.uniform(0.7, 1.1), rng.uniform(1.4, 2.1)])
        tilt = math.radians(rng.uniform(-6, 6))
        yaw = wall_yaw + tilt
        # Turned boxes keep their back corners off the wall (not through it).
        gap = rng.uniform(0.03, 0.1) + 0.5 * w * abs(math.sin(tilt)) + 0.5 * d * (1 - math.cos(tilt))
        centre_xy = start + direction * (s + w / 2) + inward * (gap + d / 2)
        half = np.array([w / 2, d / 2, h / 2])
        v, f = box_mesh(half)
        T = make_transform(rot_z(yaw), np.array([centre_xy[0], centre_xy[1], h / 2]))
        objects.append(SceneObject(f"furniture{len(objects)}", v, f, T, seed_base + len(objects)))
        if h < 1.15 and rng.random() < 0.6:
            # Something on the table: a smaller box, turned, for more 3-D structure.
            sh = np.array([rng.uniform(0.08, min(0.3, w / 3)), rng.uniform(0.08, min(0.2, d / 2.5)),
                           rng.uniform(0.05, 0.25)])
            v2, f2 = box_mesh(sh)
            off = direction * rng.uniform(-w / 4, w / 4)
            T2 = make_transform(rot_z(yaw + rng.uniform(-0.6, 0.6)),
                                np.array([centre_xy[0] + off[0], centre_xy[1] + off[1], h + sh[2]]))
            objects.append(SceneObject(f"furniture{len(objects)}", v2, f2, T2, seed_base + len(objects)))
        s += w + rng.uniform(0.05, 0.9)


def build_layout(rng: np.random.Generator, length: float, width: float, height: float = 2.8,
                 band: float = 1.0) -> Layout:
    """Room shell (floor, ceiling, four walls) and furniture in a band ``band`` m deep along the walls."""
    L, W, H = length, width, height
    objects: list[SceneObject] = []
    seed_base = int(rng.integers(1, 2 ** 30))
    shell = {
        "floor": ([[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0]], KIND_FLOOR),
        "ceiling": ([[0, 0, H], [0, W, H], [L, W, H], [L, 0, H]], KIND_PLAIN),
        "wall_y0": ([[0, 0, 0], [0, 0, H], [L, 0, H], [L, 0, 0]], KIND_WALL),
        "wall_yW": ([[0, W, 0], [L, W, 0], [L, W, H], [0, W, H]], KIND_WALL),
        "wall_x0": ([[0, 0, 0], [0, W, 0], [0, W, H], [0, 0, H]], KIND_WALL),
        "wall_xL": ([[L, 0, 0], [L, 0, H], [L, W, H], [L, W, 0]], KIND_WALL),
    }
    for k, (name, (corners, kind)) in enumerate(shell.items()):
        v, f = quad_mesh(corners)
        objects.append(SceneObject(name, v, f, np.eye(4), seed_base + 1000 + k, kind))
    walls = [  # start point, direction along the wall, inward normal, wall length
        (np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), L),
        (np.array([L, W]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), L),
        (np.array([0.0, W]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), W),
        (np.array([L, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), W),
    ]
    for start, direction, inward, wl in walls:
        _furniture_along(rng, start, direction, inward, wl, band, objects, seed_base)
    return Layout(L, W, H, objects)


# ---- camera paths --------------------------------------------------------------------------

def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """R_world_cam for an optical camera (x right, y down, z forward) in a z-up world.

    yaw: heading about world z (0 = looking along +x); pitch: up positive; roll about the
    optical axis.
    """
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.column_stack([right, down, f])
    c, s = math.cos(roll), math.sin(roll)
    return R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Wobble:
    """Smooth pseudo-random signal: a sum of sinusoids with seeded phases (handheld jitter)."""

    def __init__(self, rng, amplitude: float, freqs=(0.23, 0.61, 1.37, 2.11)):
        self.freqs = np.asarray(freqs) * rng.uniform(0.85, 1.15, len(freqs))
        self.phases = rng.uniform(0, 2 * math.pi, len(freqs))
        # 1/f amplitudes normalised so the peak is at most ``amplitude``.
        w = 1.0 / np.arange(1, len(freqs) + 1)
        self.amps = amplitude * w / w.sum()

    def __call__(self, t):
        t = np.asarray(t, float)[..., None]
        return np.sum(self.amps * np.sin(2 * math.pi * self.freqs * t + self.phases), axis=-1)


@dataclass
class CameraPath:
    """A camera path: poses(t) -> (N, 4, 4) T_world_cam, plus what the movers need to follow it."""

    kind: str
    params: dict
    wobbles: dict

    def state(self, t: np.ndarray) -> dict:
        """Position (N, 3) and yaw/pitch/roll (N,) at times t (s from the start)."""
        p = self.params
        t = np.asarray(t, float)
        w = self.wobbles
        if self.kind == "loop":
            phi = 2 * math.pi * t / p["lap"]
            cx, cy = p["centre"]
            a, b = p["radii"]
            x = cx + a * np.cos(phi) + 0.05 * np.sin(2 * math.pi * t / 37.3 + 0.4) + w["x"](t)
            y = cy + b * np.sin(phi) + 0.05 * np.sin(2 * math.pi * t / 41.9 + 1.1) + w["y"](t)
            z = 1.35 + 0.12 * np.sin(2 * phi + 0.7) + w["z"](t)
            if p["turning"]:
                yaw = phi + math.radians(10) * np.sin(3 * phi + 0.3) + w["yaw"](t)
            else:
                yaw = p["yaw0"] + math.radians(20) * np.sin(phi) + w["yaw"](t)
            pitch = math.radians(-9) + math.radians(6) * np.sin(2 * phi + 1.3) + w["pitch"](t)
            roll = math.radians(3) * np.sin(5 * phi + 0.2) + w["roll"](t)
        else:  # "walk": along +x only, looking at the wall y = W (never revisits)
            v = p["speed"]
            x = p["x0"] + v * t + 0.25 * (1 - np.cos(2 * math.pi * t / 17.0)) * 0.5 + w["x"](t)
            y = p["y0"] + 0.3 * np.sin(2 * math.pi * t / 23.0) + w["y"](t)
            z = 1.35 + 0.12 * np.sin(2 * math.pi * t / 13.0) + w["z"](t)
            yaw = math.radians(75) + math.radians(33) * np.sin(2 * math.pi * t / 21.0) + w["yaw"](t)
            pitch = math.radians(-10) + math.radians(6) * np.sin(2 * math.pi * t / 15.0 + 1.0) + w["pitch"](t)
            roll = math.radians(3) * np.sin(2 * math.pi * t / 9.0) + w["roll"](t)
        return {"position": np.stack([x, y, z], -1), "yaw": yaw, "pitch": pitch, "roll": roll}

    def poses(self, t: np.ndarray) -> np.ndarray:
        s = self.state(np.atleast_1d(t))
        out = np.tile(np.eye(4), (len(s["yaw"]), 1, 1))
        for i in range(len(s["yaw"])):
            out[i, :3, :3] = look_rotation(s["yaw"][i], s["pitch"][i], s["roll"][i])
            out[i, :3, 3] = s["position"][i]
        return out


def _wobbles(rng) -> dict:
    lin, ang = 0.006, math.radians(0.6)
    return {"x": _Wobble(rng, lin), "y": _Wobble(rng, lin), "z": _Wobble(rng, lin),
            "yaw": _Wobble(rng, ang), "pitch": _Wobble(rng, ang), "roll": _Wobble(rng, ang)}


NOMINAL_LAP_S = 26.0   # one lap of the full-size ellipse (~10.4 m) at ~0.4 m/s
MIN_TURNING_LAP_S = 12.0
MIN_LAP_S = 8.0  # a full turn in less would exceed ~30 deg/s
FULL_RADII = (2.0, 1.2)
MAX_SPEED = 0.45       # m/s, along the ellipse
WALK_SPEED = 0.3       # m/s, along the hall


def make_path(rng, loop: bool, duration: float) -> tuple[CameraPath, tuple[float, float]]:
    """The camera path for a sequence of ``duration`` seconds and the room size (L, W) it needs."""
    wob = _wobbles(rng)
    if loop:
        laps = max(1, int(round(duration / NOMINAL_LAP_S)))
        # Below MIN_LAP_S the lap-periodic terms (height, pitch, roll) would move too fast:
        # such short sequences cover part of one lap and do not close.
        lap = max(duration / laps, MIN_LAP_S)
        perimeter = 2 * math.pi * math.sqrt((FULL_RADII[0] ** 2 + FULL_RADII[1] ** 2) / 2)
        scale = min(1.0, MAX_SPEED * lap / perimeter)
        L, W = 9.0, 7.0
        params = {"lap": lap, "laps": laps, "centre": (L / 2, W / 2),
                  "radii": (FULL_RADII[0] * scale, FULL_RADII[1] * scale),
                  "turning": lap >= MIN_TURNING_LAP_S, "yaw0": float(rng.uniform(0, 2 * math.pi))}
        return CameraPath("loop", params, wob), (L, W)
    W = 6.0
    L = max(9.0, WALK_SPEED * duration + 0.25 + 6.0)
    params = {"speed": WALK_SPEED, "x0": 3.0, "y0": W - 2.8}
    return CameraPath("walk", params, wob), (L, W)


# ---- movers --------------------------------------------------------------------------------

def make_movers(rng, count: int, path: CameraPath, layout: Layout, seed_base: int) -> list[Mover]:
    movers = []
    for k in range(count):
        shape = "box" if k % 2 == 0 else "cylinder"
        if shape == "box":
            half = rng.uniform([0.1, 0.1, 0.15], [0.22, 0.22, 0.35])
            v, f = box_mesh(half)
            size = tuple(float(x) for x in 2 * half)
            radius_xy = float(np.hypot(half[0], half[1]))
            hz = half[2]
        else:
            r, hz = rng.uniform(0.1, 0.2), rng.uniform(0.15, 0.35)
            v, f = cylinder_mesh(r, hz)
            size = (float(2 * r), float(2 * hz))
            radius_xy = float(r)
        params = {
            "offset": float(rng.uniform(-0.5, 0.5)),          # rad, around the camera's heading
            "amp": float(rng.uniform(0.3, 0.55)),             # rad
            "period": float(rng.uniform(11.0, 19.0)),         # s
            "phase": float(rng.uniform(0, 2 * math.pi)),
            "z": float(rng.uniform(max(0.6, hz + 0.15), 1.45)),
            "bob": float(rng.uniform(0.05, 0.15)),
            "spin": float(rng.uniform(0.3, 1.0) * rng.choice([-1, 1])),  # rad/s
            "tilt": float(rng.uniform(0.05, 0.25)),
            "radius_xy": radius_xy,
            "lateral": float(rng.uniform(-0.1, 0.1)),
        }
        obj = SceneObject(f"mover{k}", v, f, np.eye(4), seed_base + 5000 + k)
        movers.append(Mover(obj, shape, size, params))
    return movers


def mover_pose(m: Mover, path: CameraPath, t: float) -> np.ndarray:
    """T_world_body of mover m at time t: moves in the world on its own schedule, near the view."""
    p = m.params
    cam = path.state(np.array([t]))
    osc = p["amp"] * math.sin(2 * math.pi * t / p["period"] + p["phase"])
    if path.kind == "loop":
        # On an ellipse 0.9 m outside the camera's, at an angle near where the camera looks.
        cx, cy = path.params["centre"]
        a, b = path.params["radii"]
        ang = float(cam["yaw"][0]) + p["offset"] + osc if path.params["turning"] else \
            path.params["yaw0"] + p["offset"] + 1.4 * osc
        # (3.05, 2.1) keeps a mover (<= 0.3 m radius) clear of the furniture band (1 m from walls).
        ra, rb = 3.05 + p["lateral"], 2.1 + p["lateral"]
        if not path.params["turning"]:
            ra, rb = a + 1.3 + p["lateral"], b + 1.3 + p["lateral"]
        x, y = cx + ra * math.cos(ang), cy + rb * math.sin(ang)
    else:
        # In front of the wall the camera looks at, moving back and forth along the hall.
        x = float(cam["position"][0, 0]) + 1.0 + p["offset"] + 2.2 * osc
        # 1.2 m towards the wall the camera faces: >= 0.6 m from the camera centre, clear of
        # the furniture band (the hall is 6 m wide, the camera walks 2.8 m from the wall).
        y = path.params["y0"] + 1.2 + p["lateral"]
    z = p["z"] + p["bob"] * math.sin(2 * math.pi * t / (0.6 * p["period"]) + p["phase"])
    R = rot_z(p["spin"] * t + p["phase"]) @ rot_x(p["tilt"] * math.sin(2 * math.pi * t / p["period"]))
    return make_transform(R, np.array([x, y, z]))


# ---- rendering -----------------------------------------------------------------------------

def pixel_rays(cam: CameraIntrinsics) -> np.ndarray:
    """(H*W, 3) camera-frame ray directions through pixel centres, with z = 1 (so t_hit = depth)."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1).reshape(-1, 3)


LIGHTS = (  # (direction towards the light, weight): a key light from above and a fill
    (np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8]), 0.45),
    (np.array([-0.6, -0.3, 0.4]) / np.linalg.norm([-0.6, -0.3, 0.4]), 0.2),
)
AMBIENT = 0.42


@dataclass
class RenderedView:
    """Exact rendering of one view. depth HxW float32 m (0 = nothing hit); radiance HxWx3 float32
    (0..255); mask HxW bool (True = a mover is the first surface); cos_incidence HxW float32;
    object HxW int32 (index into the scene's objects, static first then movers, -1 = none)."""

    depth: np.ndarray
    radiance: np.ndarray
    mask: np.ndarray
    cos_incidence: np.ndarray
    object: np.ndarray


def render_view(static: list[SceneObject], movers: list[tuple[SceneObject, np.ndarray]], T_world_cam: np.ndarray,
                cam: CameraIntrinsics, rays_cam: np.ndarray | None = None, repeated: bool = False,
                threads: int = 1) -> RenderedView:
    """Ray cast one view of the static objects and the movers (each with its T_world_body)."""
    import open3d as o3d

    if rays_cam is None:
        rays_cam = pixel_rays(cam)
    H, W = cam.height, cam.width
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    dirs = (rays_cam @ R.T).astype(np.float32)
    objs = list(static) + [o for o, _ in movers]
    poses = [o.T_world_body for o in static] + [T for _, T in movers]
    scene = o3d.t.geometry.RaycastingScene()
    # One geometry per object: geometry_ids then name the object hit (ids count up from 0).
    for o, T in zip(objs, poses):
        scene.add_triangles(o3d.core.Tensor(o.world_vertices(T).astype(np.float32)),
                            o3d.core.Tensor(o.triangles.astype(np.uint32)))
    rays = np.empty((dirs.shape[0], 6), np.float32)
    rays[:, :3] = t
    rays[:, 3:] = dirs
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    t_hit = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    normals_w = hit["primitive_normals"].numpy()
    ok = np.isfinite(t_hit) & (gid < len(objs))
    gid = np.where(ok, gid, -1)
    depth = np.where(ok, t_hit, np.float32(0.0))
    # Hit points relative to the camera centre (float32 stays exact to ~1e-6 m here; adding
    # the centre back per object keeps world coordinates of a 100 m hall precise).
    p_rel = dirs * depth[:, None]

    # Incidence: angle between the ray and the surface normal, normal turned towards the camera.
    dn = np.sqrt(np.einsum("ij,ij->i", dirs, dirs))
    cosang = -np.einsum("ij,ij->i", normals_w, dirs) / dn
    normals_w *= np.where(cosang < 0, np.float32(-1.0), np.float32(1.0))[:, None]
    cosang = np.abs(cosang)

    # Texture in each object's own frame, so moving objects carry their texture along.
    idx = np.flatnonzero(ok)
    g = gid[idx]
    Rs = np.stack([T[:3, :3] for T in poses]).astype(np.float32)
    ts = np.stack([T[:3, 3] - t for T in poses]).astype(np.float32)  # object origins relative to the camera
    # Row-vector form of R^T (p - t): x_local = (p - t) @ R, per pixel with its object's R.
    p_local = np.einsum("nj,nji->ni", p_rel[idx] - ts[g], Rs[g])
    n_local = np.einsum("nj,nji->ni", normals_w[idx], Rs[g])
    seeds = np.array([o.seed & 0xFFFFFFFF for o in objs], np.uint32)[g]
    kinds = np.array([o.kind for o in objs], np.int64)[g]
    # Pixel footprint on the surface (m): depth / focal, stretched at oblique incidence.
    footprint = depth[idx] * dn[idx] / cam.fx / np.maximum(cosang[idx], 0.25)
    albedo = surface_rgb(p_local, n_local, seeds, kinds, footprint, repeated=repeated)
    shade = np.full(len(idx), AMBIENT, np.float32)
    for direction, weight in LIGHTS:
        shade += np.float32(weight) * np.maximum(normals_w[idx] @ direction.astype(np.float32), 0.0)
    radiance = np.zeros((H * W, 3), np.float32)
    radiance[idx] = albedo * (shade * np.float32(235.0))[:, None]
    mask = gid >= len(static)
    return RenderedView(depth.reshape(H, W).astype(np.float32), radiance.reshape(H, W, 3), mask.reshape(H, W),
                        cosang.reshape(H, W).astype(np.float32), gid.reshape(H, W).astype(np.int32))


# ---- the generator -------------------------------------------------------------------------

@dataclass
class RoomScene:
    """Everything needed to render any frame of a room sequence (no pixels)."""

    layout: Layout
    path: CameraPath
    movers: list[Mover]
    timestamps: np.ndarray
    intrinsics: CameraIntrinsics
    texture: str
    seed: int

    def camera_poses(self) -> np.ndarray:
        return self.path.poses(self.timestamps - self.timestamps[0])

    def mover_poses(self, t_rel: float) -> list[np.ndarray]:
        return [mover_pose(m, self.path, t_rel) for m in self.movers]


def make_room_scene(frames: int, loop: bool = False, movers: int = 0, seed: int = 0, texture: str = "rich",
                    fps: float = 30.0, intrinsics: CameraIntrinsics | None = None) -> RoomScene:
    """Lay out the room, the camera path and the movers for a sequence (deterministic in seed)."""
    if frames < 1:
        raise DynSlamError(f"synth room: frames must be at least 1, got {frames}")
    if movers < 0:
        raise DynSlamError(f"synth room: movers must be 0 or more, got {movers}")
    if texture not in TEXTURES:
        raise DynSlamError(f"synth room: unknown texture {texture!r} (expected one of {', '.join(TEXTURES)})")
    if fps <= 0:
        raise DynSlamError(f"synth room: fps must be positive, got {fps}")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x500])
    duration = frames / fps
    path, (L, W) = make_path(rng, loop, duration)
    layout = build_layout(rng, L, W)
    mv = make_movers(rng, movers, path, layout, int(rng.integers(1, 2 ** 30)))
    # Timestamps rounded to the microseconds written in the files, so poses match them exactly.
    timestamps = np.round(T0 + np.arange(frames) / fps, 6)
    return RoomScene(layout, path, mv, timestamps, intrinsics or DEFAULT_INTRINSICS, texture, seed)


def render_room_frame(scene: RoomScene, index: int, rays_cam: np.ndarray | None = None,
                      threads: int = 1) -> RenderedView:
    """The exact (noise-free) rendering of frame ``index``."""
    t_rel = float(scene.timestamps[index] - scene.timestamps[0])
    T_wc = scene.path.poses(np.array([t_rel]))[0]
    movers = [(m.obj, T) for m, T in zip(scene.movers, scene.mover_poses(t_rel))]
    return render_view(scene.layout.objects, movers, T_wc, scene.intrinsics, rays_cam,
                       repeated=scene.texture == "repeated", threads=threads)


def write_scene_mesh(path: str, layout: Layout) -> None:
    """The static geometry (world frame) as a binary PLY, written atomically."""
    v, f, owner = layout.static_mesh()
    header = ("ply\nformat binary_little_endian 1.0\ncomment dynslam synth room: static scene, world frame, metres\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nproperty int object\nend_header\n")
    face_dtype = np.dtype([("n", "u1"), ("idx", "<i4", (3,)), ("obj", "<i4")])
    faces = np.empty(len(f), face_dtype)
    faces["n"], faces["idx"], faces["obj"] = 3, f, owner
    from dynslam.io.files import write_bytes

    write_bytes(path, header.encode("ascii") + v.astype("<f4").tobytes() + faces.tobytes())


def generate_room(out_dir, frames: int = 300, loop: bool = False, movers: int = 0, seed: int = 0,
                  texture: str = "rich", fps: float = 30.0, scale: float = 1.0,
                  sensor: SensorModel | None = None, overwrite: bool = False, threads: int = 1,
                  progress=None) -> str:
    """Render a synthetic room sequence into ``out_dir`` (TUM layout) and return the folder.

    frames: number of frames at ``fps``; loop: revisit (every lap) or never revisit;
    movers: number of independently moving objects; seed: everything random derives from it
    (same seed, same bytes); texture: 'rich' (non-repeating) or 'repeated' (periodic, to tempt
    false loop closures); scale: image size relative to 640x480 (intrinsics scaled to match);
    sensor: the sensor model (default Kinect-like, SensorModel.ideal() = exact images);
    progress: optional callable(done, total).

    Writes rgb/, depth/ (16-bit, factor 5000), masks/ (255 = mover), rgb.txt, depth.txt,
    associations.txt, groundtruth.txt (T_world_cam at the frame times), camera.yaml,
    scene_mesh.ply (static geometry, world frame), movers.json and movers/NAME.txt (each
    mover's T_world_body as a TUM trajectory), synth.json (the parameters).
    """
    if scale <= 0 or scale > 4:
        raise DynSlamError(f"synth room: scale must be in (0, 4], got {scale}")
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise DynSlamError(f"synth room: threads must be a whole number of at least 1, got {threads!r}")
    cam = DEFAULT_INTRINSICS if scale == 1.0 else DEFAULT_INTRINSICS.scaled(scale)
    scene = make_room_scene(frames, loop, movers, seed, texture, fps, cam)
    sensor = sensor or SensorModel()
    out_dir = prepare_output(out_dir, overwrite)
    writer = SequenceWriter(out_dir, cam, with_masks=True)
    rays_cam = pixel_rays(cam)
    exposure = Exposure(sensor, seed)
    poses = scene.camera_poses()
    mover_traj = np.zeros((len(scene.movers), frames, 4, 4))
    for i in range(frames):
        view = render_room_frame(scene, i, rays_cam, threads)
        t_rel = float(scene.timestamps[i] - scene.timestamps[0])
        for k, T in enumerate(scene.mover_poses(t_rel)):
            mover_traj[k, i] = T
        depth = apply_depth_model(view.depth, view.cos_incidence, sensor, seed, i)
        rgb = apply_color_model(view.radiance, exposure.gain(i), sensor, seed, i)
        writer.add(float(scene.timestamps[i]), rgb, depth, view.mask)
        if progress is not None:
            progress(i + 1, frames)
    header = (f"dynslam synth room frames={frames} loop={loop} movers={movers} seed={seed} texture={texture}")
    writer.close(Trajectory(scene.timestamps, poses, "groundtruth"), header)
    write_scene_mesh(os.path.join(out_dir, "scene_mesh.ply"), scene.layout)
    _write_movers(out_dir, scene, mover_traj)
    write_json(os.path.join(out_dir, "synth.json"), {
        "generator": "dynslam synth room", "frames": frames, "loop": loop, "movers": movers, "seed": seed,
        "texture": texture, "fps": fps, "scale": scale, "path": scene.path.kind,
        "path_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in scene.path.params.items()},
        "room_size_m": [scene.layout.length, scene.layout.width, scene.layout.height],
        "sensor": {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
                   for k, v in dataclasses.asdict(sensor).items()},
        "world_frame": "z up, floor at z = 0",
    })
    return out_dir


def _write_movers(out_dir: str, scene: RoomScene, traj: np.ndarray) -> None:
    from dynslam.io.tum import write_trajectory

    info = []
    for k, m in enumerate(scene.movers):
        rel = f"movers/{m.obj.name}.txt"
        write_trajectory(os.path.join(out_dir, rel), Trajectory(scene.timestamps, traj[k], m.obj.name),
                         f"T_world_body of {m.obj.name} ({m.shape}, size {m.size} m)")
        info.append({"name": m.obj.name, "shape": m.shape, "size_m": list(m.size), "trajectory": rel,
                     "body_frame": "centred; box: axis-aligned extents size_m; cylinder: (diameter, height), axis z"})
    if not scene.movers:
        os.makedirs(os.path.join(out_dir, "movers"), exist_ok=True)
    write_json(os.path.join(out_dir, "movers.json"), {"movers": info})
