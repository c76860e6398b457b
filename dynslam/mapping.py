"""The static map: TSDF fusion of keyframes with their dynamic pixels removed.

Each keyframe's depth is cleaned (dynamic mask dilated by ``mapping.mask_margin`` pixels and
removed, depth outside the range dropped) and fused into a truncated signed distance field
(Curless & Levoy, "A volumetric method for building complex models from range images",
SIGGRAPH 1996: running weighted average of the truncated SDF, eq. 1-2, with unit weights as in
KinectFusion, Newcombe et al. ISMAR 2011, eq. 11-12). Open3D's ``VoxelBlockGrid`` holds the
field in 8^3-voxel blocks allocated only where surfaces are seen (hash map, Niessner et al.,
"Real-time 3D reconstruction at scale using voxel hashing", SIGGRAPH Asia 2013), so memory
grows with the observed surface, not with the scene's bounding box. Open3D 0.19's
VoxelBlockGrid is about as fast as its legacy ScalableTSDFVolume (the peer in
tools/bench_mapping.py: 0.84-1.3x our time) and, unlike it, exposes the block list and the
voxel buffers, which the free-space carving, the grid growth and the checkpoints below need.

Free-space carving (``mapping.carve``): each keyframe also integrates the already mapped
blocks it sees through, so a surface left by something that moved away without being masked
is averaged towards free space and disappears once it has been seen free more often than
occupied (see ``_with_free_space_blocks``).

Loop closures move keyframe poses after they were fused. A TSDF cannot be moved after the
fact, and Open3D has no de-integration, so the map keeps every keyframe's cleaned images
(compressed; in memory up to ``mapping.store_memory_mb``, then in a temporary folder) and
re-fuses all keyframes from the corrected poses when any pose moved more than
``mapping.refuse_translation`` / ``refuse_rotation_deg`` from the pose it was fused with.
By default (``mapping.refuse: deferred``) that happens once, when the map is next read
(``finalize``, ``save``, ``stats``); keyframes added while the map is out of date are only
stored. So every keyframe is fused at most twice per read of the map.

Use (the pipeline)::

    smap = StaticMap(cfg.mapping, intrinsics, (cfg.input.min_depth, cfg.input.max_depth))
    for each new keyframe:        smap.add_keyframe(keyframe)          # Keyframe.mask True = dynamic
    after each back-end update:   smap.update_poses({kf_id: T_world_kf, ...})
    at the end:                   smap.finalize(); smap.save(run_dir); smap.stats()

Resume: ``state_dict()`` / ``load_state_dict()`` (compressed images, poses, integration order).
Open3D types never leave this module: ``points()`` and ``mesh()`` return numpy arrays.
"""

from __future__ import annotations

import math
import os
import time
import zlib
from dataclasses import dataclass

import cv2
import numpy as np

try:  # libdeflate for the stored keyframe depth (optional: zlib otherwise)
    import deflate as _deflate
except ImportError:  # pragma: no cover - deflate is a dependency
    _deflate = None

from dynslam.cache import SpillStore
from dynslam.config import MappingConfig
from dynslam.deferred_import import import_deferring
from dynslam.errors import DynSlamError, OutputError
from dynslam.geometry import inverse, pose_moved
from dynslam.io.files import atomic_open, write_png
from dynslam.types import CameraIntrinsics, Keyframe

# Voxels per block edge. 8 is Open3D's and voxel hashing's choice: small enough that thin
# surfaces do not allocate much empty space, large enough to keep the hash map small.
_BLOCK_RESOLUTION = 8
# Blocks allocated up front (Open3D zero-fills them: 6 kB each); the grid doubles past this.
_INITIAL_BLOCKS = 4096
# Bytes per voxel: float32 tsdf + uint16 weight + 3 x uint16 colour.
_VOXEL_BYTES = 4 + 2 + 6
# JPEG quality of stored keyframe colour: colour only tints the map, depth is stored losslessly.
_JPEG_QUALITY = 92
# Size of one panel of map.png.
_RENDER_SIZE = (640, 480)


class MappingError(DynSlamError):
    """The map was given inconsistent keyframes or poses."""


@dataclass(frozen=True)
class MapPoints:
    """Coloured point cloud of the map: positions (N,3) float64 world metres, colors (N,3) uint8 RGB,
    normals (N,3) float64 unit vectors."""

    positions: np.ndarray
    colors: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class MapMesh:
    """Triangle mesh of the map: vertices (V,3) float64 world metres, triangles (F,3) int32,
    colors (V,3) uint8 RGB per vertex, normals (V,3) float64."""

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    normals: np.ndarray


def _o3d():
    import_deferring("open3d", OPEN3D_DEFERRED)  # at once when Open3D is already imported
    import open3d as o3d
    import open3d.core as o3c

    return o3d, o3c


# Parts of Open3D that `import open3d` loads and dynslam never uses, with the names its own
# package imports from them. open3d.ml's datasets pull in scikit-learn, pandas and PyYAML, and
# draw_plotly Dash and Plotly: 1.7 of the 2.2 s of CPU that `import open3d` took here (0.19,
# loaded machine), and 0.6 s more at the interpreter's exit. They load on first use instead.
OPEN3D_DEFERRED = {"open3d.ml": (), "open3d.visualization.draw_plotly": ("draw_plotly", "draw_plotly_server")}


def auto_integration_scale(intrinsics: CameraIntrinsics, voxel_size: float, max_depth: float) -> float:
    """The smallest image scale (1, 1/2 or 1/4) at which a pixel at ``max_depth`` is still no wider
    than a voxel: finer images add no detail to the TSDF, only cost (cleaning, storing, block
    allocation). 640x480 at f = 525 px: 2 cm voxels to 4 m -> 1/2; 1 cm voxels -> 1."""
    f = min(intrinsics.fx, intrinsics.fy)
    for scale in (0.25, 0.5):
        if max_depth / (f * scale) <= voxel_size:
            return scale
    return 1.0


def _zlib_compress(raw: bytes) -> bytes:
    """``raw`` as a zlib stream at level 1: libdeflate's when the ``deflate`` package is there
    (2.4 vs 4.4 ms for a 640x480 depth image, 13 % smaller), else zlib's; either reads back with
    either (the same format), so checkpoints resume whichever wrote them."""
    if _deflate is not None:
        return bytes(_deflate.zlib_compress(raw, 1))
    return zlib.compress(raw, 1)


def _zlib_decompress(data: bytes, size: int) -> bytes:
    """The ``size`` bytes of zlib stream ``data``."""
    if _deflate is not None:
        out = _deflate.zlib_decompress(data, size)
    else:
        out = zlib.decompress(data)
    if len(out) != size:
        raise MappingError(f"a stored keyframe depth image holds {len(out)} bytes, expected {size}")
    return out


class _KeyframeStore(SpillStore):
    """Cleaned keyframe images, compressed: depth uint16 zlib (lossless), colour JPEG.

    A ``dynslam.cache.SpillStore`` (shared with the loop detector): in memory until
    ``budget_bytes`` is used, then in a temporary spill file, so a long sequence costs disk, not RAM.
    """

    def __init__(self, budget_bytes: float):
        super().__init__(budget_bytes, prefix="dynslam_map_")

    def put_images(self, kf_id: int, depth_u16: np.ndarray, rgb: np.ndarray) -> np.ndarray:
        """Store one keyframe's images; returns the colour as stored (decoded from its JPEG), so
        that the first fusion paints the map with the same colours as a re-fusion or a resumed
        run's replay, which read it back from the store."""
        d = _zlib_compress(np.ascontiguousarray(depth_u16).tobytes())
        ok, c = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        if not ok:
            raise MappingError(f"keyframe {kf_id}: colour image could not be encoded")
        self.put_encoded(kf_id, d, c.tobytes())
        return _decode_colour(c)

    def put_encoded(self, kf_id: int, d, c) -> None:
        try:
            self.put(kf_id, (d, c))
        except OSError as exc:
            raise OutputError(f"{self.folder}: cannot store keyframe images for re-fusion ({exc.strerror})") from None

    def images(self, kf_id: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        d, c = self.get(kf_id)
        depth = np.frombuffer(_zlib_decompress(d, shape[0] * shape[1] * 2), dtype=np.uint16).reshape(shape)
        return depth, _decode_colour(c)


def _decode_colour(jpeg) -> np.ndarray:
    """RGB image from a stored keyframe colour JPEG."""
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


class StaticMap:
    """TSDF map of the static scene, fused from keyframes with their dynamic pixels removed.

    cfg: the ``mapping`` config section. intrinsics: of the keyframe images (full size).
    depth_range: (min, max) metres of valid depth, usually (input.min_depth, input.max_depth);
    the fused range is further capped at ``cfg.max_depth``.
    """

    def __init__(self, cfg: MappingConfig, intrinsics: CameraIntrinsics, depth_range: tuple[float, float]):
        self.cfg = cfg
        self.intrinsics = intrinsics
        lo, hi = float(depth_range[0]), float(depth_range[1])
        self.min_depth = max(lo, 0.0)
        self.max_depth = min(hi, float(cfg.max_depth))
        if not self.max_depth > self.min_depth:
            raise MappingError(f"depth range [{self.min_depth}, {self.max_depth}] m is empty "
                               "(check input.min_depth, input.max_depth and mapping.max_depth)")
        self.scale = float(cfg.integration_scale) or auto_integration_scale(intrinsics, cfg.voxel_size, self.max_depth)
        self.fuse_intrinsics = intrinsics if self.scale == 1.0 else intrinsics.scaled(self.scale)
        # Depth is stored as uint16 with this many units per metre: 1/5000 m (TUM's unit)
        # unless the range needs coarser units to fit in 16 bits.
        self.depth_units = float(min(5000.0, math.floor(65535.0 / self.max_depth)))
        radius = int(cfg.mask_margin)
        self._dilate_kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
                               if radius > 0 else None)
        self._store = _KeyframeStore(cfg.store_memory_mb * 1024 * 1024)
        _o3d()  # import Open3D now (~4 s) so that it is not counted as fusion time
        self._poses: dict[int, np.ndarray] = {}        # latest T_world_cam of every keyframe
        self._fused_poses: dict[int, np.ndarray] = {}  # pose each keyframe is in the grid with
        self._fused_order: list[int] = []              # integration order since the grid was built
        self._masked_fraction: dict[int, float] = {}
        self._grid = None
        self._stale = False
        self._cache: tuple[MapPoints, MapMesh] | None = None
        self.fuse_seconds = 0.0      # cleaning + compression + integration + re-fusion
        self.extract_seconds = 0.0
        self.integrations = 0
        self.refusions = 0
        self.grow_copies = 0
        self.carved_blocks = 0

    # ---- building the map ------------------------------------------------------------------

    def add_keyframe(self, keyframe: Keyframe) -> None:
        """Clean, store and (unless a re-fusion is pending) fuse one keyframe.

        Adding a keyframe id again replaces it (the map is re-fused with the new images).
        """
        t0 = time.perf_counter()
        frame = keyframe.frame
        H, W = self.intrinsics.height, self.intrinsics.width
        if frame.depth.shape != (H, W) or frame.rgb.shape[:2] != (H, W):
            raise MappingError(f"keyframe {keyframe.id}: images are {frame.depth.shape[1]}x{frame.depth.shape[0]}, "
                               f"expected {W}x{H} (the map's intrinsics)")
        if keyframe.mask is not None and keyframe.mask.shape != (H, W):
            raise MappingError(f"keyframe {keyframe.id}: mask is {keyframe.mask.shape[1]}x{keyframe.mask.shape[0]}, "
                               f"expected {W}x{H}")
        T = np.asarray(keyframe.T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise MappingError(f"keyframe {keyframe.id}: T_world_cam must be a finite 4x4 matrix")
        depth_u16, rgb, masked = self._clean(frame.depth, frame.rgb, keyframe.mask)
        replaced = keyframe.id in self._poses
        rgb = self._store.put_images(keyframe.id, depth_u16, rgb)
        self._poses[keyframe.id] = T.copy()
        self._masked_fraction[keyframe.id] = masked
        self._cache = None
        if replaced:
            self._stale = True
        if not self._stale:
            self._integrate(keyframe.id, depth_u16, rgb, T)
        elif self.cfg.refuse == "immediate":
            self._refuse()
        self.fuse_seconds += time.perf_counter() - t0

    def update_poses(self, poses: dict[int, np.ndarray]) -> int:
        """Take the optimised T_world_cam of keyframes (id -> 4x4); returns how many moved.

        A keyframe moved when its pose differs from the one it was fused with by more than
        ``refuse_translation`` / ``refuse_rotation_deg``; then the map is re-fused (now with
        ``refuse: immediate``, else when next read). Ids never added are an error.
        """
        t0 = time.perf_counter()
        moved = 0
        for kf_id, T in poses.items():
            if kf_id not in self._poses:
                raise MappingError(f"update_poses: keyframe {kf_id} was never added to the map")
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise MappingError(f"update_poses: keyframe {kf_id}: expected a finite 4x4 T_world_cam")
            self._poses[kf_id] = T.copy()
            fused = self._fused_poses.get(kf_id)
            if fused is not None and pose_moved(fused, T, self.cfg.refuse_translation, self.cfg.refuse_rotation_deg):
                moved += 1
        if moved:
            self._stale = True
            self._cache = None
            if self.cfg.refuse == "immediate":
                self._refuse()
        self.fuse_seconds += time.perf_counter() - t0
        return moved

    def remove_keyframe(self, kf_id: int) -> None:
        """Forget a keyframe (e.g. one the back end rejected); the map is re-fused without it."""
        if kf_id not in self._poses:
            raise MappingError(f"remove_keyframe: keyframe {kf_id} was never added to the map")
        self._store.discard(kf_id)
        for d in (self._poses, self._fused_poses, self._masked_fraction):
            d.pop(kf_id, None)
        self._fused_order = [k for k in self._fused_order if k != kf_id]
        self._stale = True
        self._cache = None

    def finalize(self) -> None:
        """Bring the map up to date with the latest poses and extract points and mesh."""
        if self._stale:
            t0 = time.perf_counter()
            self._refuse()
            self.fuse_seconds += time.perf_counter() - t0
        if self._cache is None:
            t0 = time.perf_counter()
            self._cache = self._extract()
            self.extract_seconds += time.perf_counter() - t0

    def close(self) -> None:
        """Remove the stored keyframe images (the map can no longer be re-fused)."""
        self._store.close()

    # ---- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything needed to rebuild this map exactly (for the pipeline's resume checkpoints).

        Holds the compressed keyframe images (bytes), poses and the integration order, not the
        voxel grid: ``load_state_dict`` replays the integrations, which reproduces the grid
        bit for bit (TSDF updates are deterministic on one thread).
        """
        return {
            "version": 1,
            "images": {k: self._store.state_entry(k) for k in self._poses},
            "poses": {k: T.copy() for k, T in self._poses.items()},
            "fused_poses": {k: T.copy() for k, T in self._fused_poses.items()},
            "fused_order": list(self._fused_order),
            "masked_fraction": dict(self._masked_fraction),
            "stale": self._stale,
            "counters": {"fuse_seconds": self.fuse_seconds, "extract_seconds": self.extract_seconds,
                         "integrations": self.integrations, "refusions": self.refusions,
                         "grow_copies": self.grow_copies, "carved_blocks": self.carved_blocks},
        }

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or state.get("version") != 1:
            raise MappingError("map checkpoint: unknown format (expected version 1 from StaticMap.state_dict)")
        self._store.close()
        for k, (d, c) in state["images"].items():
            self._store.put_encoded(k, d, c)
        self._poses = {k: np.asarray(T, np.float64).copy() for k, T in state["poses"].items()}
        self._masked_fraction = dict(state["masked_fraction"])
        self._grid = None
        self._fused_poses, self._fused_order = {}, []
        shape = (self.fuse_intrinsics.height, self.fuse_intrinsics.width)
        for k in state["fused_order"]:
            depth_u16, rgb = self._store.images(k, shape)
            self._integrate(k, depth_u16, rgb, np.asarray(state["fused_poses"][k], np.float64))
        self._stale = bool(state["stale"])
        self._cache = None
        for name, value in state["counters"].items():
            setattr(self, name, value)

    # ---- reading the map ---------------------------------------------------------------------

    def points(self) -> MapPoints:
        self.finalize()
        return self._cache[0]

    def mesh(self) -> MapMesh:
        self.finalize()
        return self._cache[1]

    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Latest T_world_cam of every keyframe in the map."""
        return {k: T.copy() for k, T in self._poses.items()}

    def stats(self) -> dict:
        """Size and cost of the map (brings it up to date first)."""
        self.finalize()
        pts, mesh = self._cache
        blocks, capacity = self._block_counts()
        block_bytes = _BLOCK_RESOLUTION ** 3 * _VOXEL_BYTES
        return {
            "keyframes": len(self._poses),
            "points": len(pts),
            "triangles": int(mesh.triangles.shape[0]),
            "vertices": int(mesh.vertices.shape[0]),
            "blocks": blocks,
            "voxel_size": self.cfg.voxel_size,
            "grid_memory_bytes": capacity * block_bytes,
            "store_memory_bytes": self._store.memory_bytes,
            "store_disk_bytes": self._store.disk_bytes,
            "integrations": self.integrations,
            "refusions": self.refusions,
            "grid_grows": self.grow_copies,
            "carved_blocks": self.carved_blocks,
            "fuse_seconds": round(self.fuse_seconds, 4),
            "extract_seconds": round(self.extract_seconds, 4),
            "masked_fraction_mean": (float(np.mean(list(self._masked_fraction.values())))
                                     if self._masked_fraction else 0.0),
        }

    def save(self, out_dir: str) -> dict[str, str]:
        """Write map_mesh.ply, map_points.ply and map.png into ``out_dir`` (atomically).

        Returns {name: path} of the files written.
        """
        self.finalize()
        pts, mesh = self._cache
        paths = {name: os.path.join(out_dir, name) for name in ("map_mesh.ply", "map_points.ply", "map.png")}
        write_mesh_ply(paths["map_mesh.ply"], mesh)
        write_points_ply(paths["map_points.ply"], pts)
        image = render_map(mesh, np.array(list(self._poses.values())).reshape(-1, 4, 4),
                           title=f"dynslam static map: {len(pts)} points, {mesh.triangles.shape[0]} triangles, "
                                 f"voxel {100 * self.cfg.voxel_size:g} cm, {len(self._poses)} keyframes")
        write_png(paths["map.png"], cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        return paths

    # ---- internals ------------------------------------------------------------------------------

    def _clean(self, depth: np.ndarray, rgb: np.ndarray, mask: np.ndarray | None):
        """Depth with dynamic (dilated mask) and out-of-range pixels removed, as stored uint16."""
        depth = np.array(depth, dtype=np.float32)  # a copy: the keyframe is not modified
        masked = 0.0
        if mask is not None and mask.any():
            m = mask.astype(np.uint8)
            if self._dilate_kernel is not None:
                m = cv2.dilate(m, self._dilate_kernel)
            depth[m.astype(bool)] = 0.0
            masked = float(m.mean())
        depth[~np.isfinite(depth) | (depth < self.min_depth) | (depth > self.max_depth)] = 0.0
        if self.scale != 1.0:
            size = (self.fuse_intrinsics.width, self.fuse_intrinsics.height)
            # Nearest neighbour: averaging depth across an object boundary invents surfaces.
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        depth_u16 = np.round(depth * self.depth_units).astype(np.uint16)
        return depth_u16, np.ascontiguousarray(rgb, dtype=np.uint8), masked

    def _new_grid(self, capacity: int = _INITIAL_BLOCKS):
        o3d, o3c = _o3d()
        return o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
            attr_channels=((1), (1), (3)),
            voxel_size=float(self.cfg.voxel_size),
            block_resolution=_BLOCK_RESOLUTION,
            block_count=int(capacity),
            device=o3c.Device("CPU:0"),
        )

    def _integrate(self, kf_id: int, depth_u16: np.ndarray, rgb: np.ndarray, T_world_cam: np.ndarray) -> None:
        if not depth_u16.any():
            # Nothing left to fuse (all masked or no reading); Open3D would raise "No block is
            # touched in TSDF volume".
            return
        o3d, o3c = _o3d()
        if self._grid is None:
            self._grid = self._new_grid()
        # Open3D 0.19's integration kernel looks a projected voxel up at pixel (int(u), int(v)),
        # i.e. it truncates; dynslam's pixel centres are at integer coordinates, so shifting the
        # principal point by half a pixel makes that a round-to-nearest. Without it slanted
        # surfaces are biased by half a pixel (median error 0.75 mm -> 0.03 mm on a rendered room).
        K_np = self.fuse_intrinsics.K.copy()
        K_np[:2, 2] += 0.5
        K = o3c.Tensor(K_np, o3c.float64)
        extrinsic = o3c.Tensor(inverse(T_world_cam), o3c.float64)  # Open3D wants T_cam_world
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_u16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
        trunc = float(self.cfg.truncation_voxels)
        blocks = self._grid.compute_unique_block_coordinates(depth, K, extrinsic, self.depth_units,
                                                             self.max_depth, trunc)
        hashmap = self._grid.hashmap()
        if self.cfg.carve and hashmap.size() > 0:
            blocks = self._with_free_space_blocks(blocks, depth_u16, T_world_cam)
        if hashmap.size() + len(blocks) > hashmap.capacity():
            self._grid = self._grown(self._grid, max(2 * hashmap.capacity(), hashmap.size() + 2 * len(blocks)))
        self._grid.integrate(blocks, depth, color, K, K, extrinsic, self.depth_units, self.max_depth, trunc)
        self._fused_poses[kf_id] = T_world_cam.copy()
        self._fused_order.append(kf_id)
        self.integrations += 1

    def _with_free_space_blocks(self, blocks, depth_u16: np.ndarray, T_world_cam: np.ndarray):
        """Add to this keyframe's blocks the mapped blocks it sees through (free-space carving).

        Open3D integrates only the blocks it is given, and a frame's own blocks are those within
        the truncation band of its surfaces; a voxel block left by something that has moved away
        is never revisited, so it would stay in the map for good. Here every allocated block whose
        centre this camera sees, entirely in front of the measured depth (by half the block's
        diagonal plus the truncation), is integrated too. Open3D's update clamps the SDF of such
        voxels to +1 (free), so after as many free observations as it had surface observations,
        the zero crossing is gone: the weighted-average TSDF of Curless & Levoy (eq. 1-2)
        carving free space, as in Voxblox's ray clearing (Oleynikova et al., IROS 2017).
        Each voxel still uses its own pixel, so static surfaces inside such a block are updated
        normally; only voxels whose pixel's depth lies more than the truncation behind them move
        towards free.
        """
        o3d, o3c = _o3d()
        hashmap = self._grid.hashmap()
        active = hashmap.active_buf_indices().numpy().astype(np.int64)
        keys = hashmap.key_tensor().numpy()[active].astype(np.int64)
        vs = float(self.cfg.voxel_size)
        centres = (keys * _BLOCK_RESOLUTION + 0.5 * (_BLOCK_RESOLUTION - 1)) * vs
        T_cam_world = inverse(T_world_cam)
        p = centres @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        cam = self.fuse_intrinsics
        z = p[:, 2]
        front = z > max(self.min_depth, 1e-3)
        u = np.full(len(z), -1, np.int64)
        v = np.full(len(z), -1, np.int64)
        u[front] = np.round(cam.fx * p[front, 0] / z[front] + cam.cx).astype(np.int64)
        v[front] = np.round(cam.fy * p[front, 1] / z[front] + cam.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = np.nonzero(inside)[0]
        d = depth_u16[v[idx], u[idx]].astype(np.float64) / self.depth_units
        margin = 0.5 * math.sqrt(3.0) * _BLOCK_RESOLUTION * vs + self.cfg.truncation_voxels * vs
        free = idx[(d > 0) & (d > z[idx] + margin)]
        if not len(free):
            return blocks
        merged = np.unique(np.concatenate([blocks.numpy().astype(np.int64), keys[free]]), axis=0)
        self.carved_blocks += len(free)
        return o3c.Tensor(merged.astype(np.int32))

    def _grown(self, grid, capacity: int):
        """A copy of ``grid`` with room for ``capacity`` blocks.

        Open3D 0.19 grows a full hash map by itself, but its CPU rehash takes ~130 us per block
        (0.9 s for 6500 blocks here, several seconds per sequence at 1 cm voxels); copying the
        active blocks into a bigger grid through numpy views takes ~20 us per block. Doubling
        keeps the total copying linear in the final map size.
        """
        o3d, o3c = _o3d()
        old = grid.hashmap()
        active = old.active_buf_indices().numpy().astype(np.int64)
        bigger = self._new_grid(capacity)
        new = bigger.hashmap()
        buf, _ = new.activate(o3c.Tensor(np.ascontiguousarray(old.key_tensor().numpy()[active])))
        buf = buf.numpy().astype(np.int64)
        for i in range(3):  # tsdf, weight, color; .numpy() are views of the grid's buffers
            new.value_tensor(i).numpy()[buf] = old.value_tensor(i).numpy()[active]
        self.grow_copies += 1
        return bigger

    def _refuse(self) -> None:
        """Rebuild the grid from every stored keyframe at its latest pose."""
        self._grid = None
        self._fused_poses.clear()
        self._fused_order = []
        shape = (self.fuse_intrinsics.height, self.fuse_intrinsics.width)
        for kf_id in sorted(self._poses):
            depth_u16, rgb = self._store.images(kf_id, shape)
            self._integrate(kf_id, depth_u16, rgb, self._poses[kf_id])
        self._stale = False
        self._cache = None
        self.refusions += 1

    def _block_counts(self) -> tuple[int, int]:
        if self._grid is None:
            return 0, 0
        hashmap = self._grid.hashmap()
        return int(hashmap.size()), int(hashmap.capacity())

    def _extract(self) -> tuple[MapPoints, MapMesh]:
        empty_pts = MapPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros((0, 3)))
        empty_mesh = MapMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8),
                             np.zeros((0, 3)))
        if self._grid is None or self._block_counts()[0] == 0:
            return empty_pts, empty_mesh
        w = float(self.cfg.min_weight)
        # One after the other: Open3D's copy of the points is freed before the mesh is extracted
        # (at the end of a long run this is the run's peak memory).
        pcd = self._grid.extract_point_cloud(w)
        pts = empty_pts
        if "positions" in pcd.point and len(pcd.point.positions) > 0:
            pts = MapPoints(pcd.point.positions.numpy().astype(np.float64),
                            _to_u8(pcd.point.colors.numpy()) if "colors" in pcd.point else
                            np.full((len(pcd.point.positions), 3), 200, np.uint8),
                            pcd.point.normals.numpy().astype(np.float64) if "normals" in pcd.point else
                            np.zeros((len(pcd.point.positions), 3)))
        del pcd
        tmesh = self._grid.extract_triangle_mesh(w)
        mesh = empty_mesh
        if "positions" in tmesh.vertex and len(tmesh.vertex.positions) > 0 and len(tmesh.triangle.indices) > 0:
            V = tmesh.vertex.positions.numpy().astype(np.float64)
            mesh = MapMesh(V, tmesh.triangle.indices.numpy().astype(np.int32),
                           _to_u8(tmesh.vertex.colors.numpy()) if "colors" in tmesh.vertex else
                           np.full((len(V), 3), 200, np.uint8),
                           tmesh.vertex.normals.numpy().astype(np.float64) if "normals" in tmesh.vertex else
                           np.zeros_like(V))
        return pts, mesh


def _to_u8(colors01: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(colors01, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


# ---- PLY files --------------------------------------------------------------------------------

def _write_ply(path: str, vertex: np.ndarray, faces: np.ndarray | None) -> None:
    """Binary little-endian PLY (the format Open3D, MeshLab and CloudCompare read), atomically."""
    props = "".join(
        f"property {'float' if vertex.dtype[name] == np.float32 else 'uchar'} {name}\n"
        for name in vertex.dtype.names)
    header = f"ply\nformat binary_little_endian 1.0\ncomment written by dynslam\nelement vertex {len(vertex)}\n{props}"
    if faces is not None:
        header += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    header += "end_header\n"
    with atomic_open(path, "wb", encoding=None) as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertex.tobytes())
        if faces is not None:
            rows = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
            rows["n"] = 3
            rows["v"] = faces
            fh.write(rows.tobytes())


def _vertex_array(positions, normals, colors) -> np.ndarray:
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
             ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    v = np.empty(len(positions), dtype=dtype)
    for k, name in enumerate("xyz"):
        v[name] = positions[:, k]
        v["n" + name] = normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        v[name] = colors[:, k]
    return v


def write_points_ply(path: str, points: MapPoints) -> None:
    """Coloured point cloud with normals as a binary PLY."""
    _write_ply(path, _vertex_array(points.positions, points.normals, points.colors), None)


def write_mesh_ply(path: str, mesh: MapMesh) -> None:
    """Triangle mesh with per-vertex colour and normals as a binary PLY."""
    _write_ply(path, _vertex_array(mesh.vertices, mesh.normals, mesh.colors), mesh.triangles)


# ---- map.png -------------------------------------------------------------------------------------

def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` looking at ``target`` (optical frame: y down)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, -up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def _shade(scene, mesh: MapMesh, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray-cast HxW rays: vertex colours interpolated, Lambert shading with a head light."""
    o3d, o3c = _o3d()
    H, W = dirs.shape[:2]
    rays = o3c.Tensor(np.concatenate([origins, dirs], axis=-1).astype(np.float32))
    hit = scene.cast_rays(rays)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    uv = hit["primitive_uvs"].numpy()
    normals = hit["primitive_normals"].numpy()
    image = np.full((H, W, 3), 245, np.uint8)
    ok = prim != np.iinfo(np.uint32).max
    if ok.any():
        tri = mesh.triangles[prim[ok]]
        a, b = uv[ok][:, :1], uv[ok][:, 1:2]
        col = ((1 - a - b) * mesh.colors[tri[:, 0]] + a * mesh.colors[tri[:, 1]] + b * mesh.colors[tri[:, 2]])
        lambert = np.abs(np.sum(normals[ok] * dirs[ok], axis=-1, keepdims=True))
        image[ok] = np.clip(col * (0.35 + 0.65 * lambert), 0, 255).astype(np.uint8)
    return image


def _draw_cameras(image: np.ndarray, uv: np.ndarray) -> None:
    """Keyframe camera centres as small red dots, so the trajectory shows in the picture."""
    H, W = image.shape[:2]
    for x, y in np.round(uv).astype(int):
        if 0 <= x < W and 0 <= y < H:
            cv2.circle(image, (int(x), int(y)), 2, (220, 30, 30), -1)


def _perspective_view(scene, mesh, T_world_cam, fx, size, cameras) -> np.ndarray:
    W, H = size
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dirs = np.stack([(u - W / 2) / fx, (v - H / 2) / fx, np.ones_like(u)], axis=-1) @ T_world_cam[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    image = _shade(scene, mesh, np.broadcast_to(T_world_cam[:3, 3], dirs.shape), dirs)
    if len(cameras):
        p = (cameras[:, :3, 3] - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        front = p[:, 2] > 1e-3
        _draw_cameras(image, p[front, :2] / p[front, 2:3] * fx + np.array([W / 2, H / 2]))
    return image


def _plan_view(scene, mesh, up, fwd, top, size, cameras) -> np.ndarray:
    """Orthographic view straight down from height ``top`` (a floor plan)."""
    W, H = size
    right = np.cross(fwd, up)
    lo, hi = np.percentile(mesh.vertices @ np.stack([right, fwd], 1), [1, 99], axis=0)
    if len(cameras):
        c = cameras[:, :3, 3] @ np.stack([right, fwd], 1)
        lo, hi = np.minimum(lo, c.min(0)), np.maximum(hi, c.max(0))
    scale = 1.1 * max((hi[0] - lo[0]) / W, (hi[1] - lo[1]) / H, 1e-3)   # metres per pixel
    mid = 0.5 * (lo + hi)
    u, v = np.meshgrid(np.arange(W) + 0.5 - W / 2, np.arange(H) + 0.5 - H / 2)
    origins = (right * (mid[0] + u[..., None] * scale) + fwd * (mid[1] - v[..., None] * scale) + up * top)
    image = _shade(scene, mesh, origins, np.broadcast_to(-up, origins.shape))
    if len(cameras):
        c = cameras[:, :3, 3] @ np.stack([right, fwd], 1)
        _draw_cameras(image, np.stack([(c[:, 0] - mid[0]) / scale + W / 2, H / 2 - (c[:, 1] - mid[1]) / scale], 1))
    return image


def _up_direction(cams: np.ndarray) -> np.ndarray:
    """World "up": the mean of the cameras' up directions (-y of the optical frame), snapped to a
    world axis when within 30 degrees of one, as most worlds are either gravity-aligned (TUM's
    mocap, synth: z up) or the first camera's frame (-y up)."""
    if not len(cams):
        return np.array([0.0, 0.0, 1.0])
    up = -cams[:, :3, 1].mean(axis=0)
    if np.linalg.norm(up) < 1e-3:
        return np.array([0.0, 0.0, 1.0])
    up /= np.linalg.norm(up)
    k = int(np.argmax(np.abs(up)))
    if abs(up[k]) > math.cos(math.radians(30.0)):
        up = np.zeros(3)
        up[k] = math.copysign(1.0, -cams[:, :3, 1].mean(axis=0)[k])
    return up


def render_map(mesh: MapMesh, cameras: np.ndarray, title: str = "") -> np.ndarray:
    """A picture of the map for people without a 3D viewer: HxWx3 uint8 RGB, two panels.

    Left: perspective from behind and above the mean keyframe camera; right: a floor plan
    (orthographic, straight down). Geometry more than 0.5 m above the highest camera (a
    ceiling) is cut away so both views look into the room. Rendering is software ray casting
    (Open3D RaycastingScene), so it needs no display or GPU.
    """
    o3d, o3c = _o3d()
    W, H = _RENDER_SIZE
    panels = []
    cams = np.asarray(cameras, dtype=np.float64).reshape(-1, 4, 4)
    up = _up_direction(cams)
    heights = mesh.vertices @ up if len(mesh.vertices) else np.zeros(0)
    top = (float((cams[:, :3, 3] @ up).max()) + 0.5) if len(cams) else (float(heights.max()) + 1.0
                                                                       if len(heights) else 1.0)
    keep = (heights[mesh.triangles].min(axis=1) < top) if mesh.triangles.shape[0] else np.zeros(0, bool)
    if not keep.any():
        blank = np.full((H, W, 3), 245, np.uint8)
        cv2.putText(blank, "empty map", (W // 2 - 80, H // 2), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (60, 60, 60), 2)
        panels = [blank, blank.copy()]
    else:
        tris = mesh.triangles[keep]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3c.Tensor(mesh.vertices.astype(np.float32)), o3c.Tensor(tris.astype(np.uint32)))
        shown = MapMesh(mesh.vertices, tris, mesh.colors, mesh.normals)
        fwd = cams[:, :3, 2].mean(axis=0) if len(cams) else np.array([1.0, 0.0, 0.0])
        fwd = fwd - up * np.dot(fwd, up)
        if np.linalg.norm(fwd) < 1e-3:
            fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
        fwd /= np.linalg.norm(fwd)
        # Robust extent: stray voxels far away should not shrink the picture of the scene.
        lo, hi = np.percentile(mesh.vertices[np.unique(tris)], [1, 99], axis=0)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 0.1)
        fx = 0.5 * W / math.tan(math.radians(30.0))   # 60 degree horizontal field of view
        dist = radius / math.tan(math.radians(25.0))
        mean_cam = cams[:, :3, 3].mean(axis=0) if len(cams) else centre - fwd * dist
        back = mean_cam - fwd * 0.6 * radius + up * 0.6 * radius - centre
        back = back / np.linalg.norm(back) if np.linalg.norm(back) > 1e-6 else up
        panels.append(_perspective_view(scene, shown, _look_at(centre + back * dist, centre, up), fx, (W, H), cams))
        panels.append(_plan_view(scene, shown, up, fwd, top, (W, H), cams))
    image = np.concatenate(panels, axis=1)
    for k, label in enumerate(("view from behind the cameras", "floor plan (from above, ceiling cut away)")):
        cv2.putText(image, label, (k * W + 10, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 40), 1, cv2.LINE_AA)
    if title:
        cv2.putText(image, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 40), 1, cv2.LINE_AA)
    return image
