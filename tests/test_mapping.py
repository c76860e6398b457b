"""Static map (dynslam.mapping): TSDF fusion of keyframes rendered from a known box room.

Depth is ray-cast from a triangle mesh at known poses, so the true surface is known exactly
and every fused point can be checked against it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynslam.config import MappingConfig
from dynslam.geometry import make_transform, pose_moved, so3_exp
from dynslam.mapping import MappingError, StaticMap
from dynslam.types import CameraIntrinsics, Keyframe, RGBDFrame

o3d = pytest.importorskip("open3d")
o3c = o3d.core

CAM = CameraIntrinsics(120.0, 120.0, 79.5, 59.5, 160, 120, 5000.0)
VOXEL = 0.02


def _box(lo, hi, inward: bool) -> "o3d.geometry.TriangleMesh":
    box = o3d.geometry.TriangleMesh.create_box(*(np.subtract(hi, lo)))
    box.translate(lo)
    if inward:
        box.triangles = o3d.utility.Vector3iVector(np.asarray(box.triangles)[:, ::-1])
    return box


def room_mesh(with_object: bool = False):
    """A 4 x 3 x 2.5 m room (z up), a 0.6 m crate on the floor, optionally a 'person' box."""
    mesh = _box((-2.0, -1.5, 0.0), (2.0, 1.5, 2.5), inward=True)
    mesh += _box((0.8, 0.3, 0.0), (1.4, 0.9, 0.6), inward=False)
    if with_object:
        mesh += person_box()
    return mesh


def person_box():
    return _box((-1.2, -0.2, 0.0), (-0.8, 0.2, 1.7), inward=False)


def camera_poses(n: int = 12) -> list[np.ndarray]:
    """Cameras at 1.4 m height near the room centre, turning around (yaw) and tilted down 20 deg."""
    poses = []
    for k in range(n):
        yaw = 2 * math.pi * k / n
        fwd = np.array([math.cos(yaw), math.sin(yaw), -math.tan(math.radians(20))])
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd], axis=1)
        poses.append(make_transform(R, [0.1 * math.cos(yaw), 0.1 * math.sin(yaw), 1.4]))
    return poses


def render(mesh, T_world_cam: np.ndarray, cam: CameraIntrinsics = CAM):
    """Depth (float32 m, along the optical axis), colour and per-pixel triangle ids."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], axis=-1)
    d_world = d_cam @ T_world_cam[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_world_cam[:3, 3], d_world.shape), d_world], axis=-1)
    hit = scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))
    t = hit["t_hit"].numpy()
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)   # ray z-component is 1: t is depth
    points = T_world_cam[:3, 3] + d_world * np.where(np.isfinite(t), t, 0.0)[..., None]
    # A colour pattern that varies over the walls, so colour fusion can be checked for sanity.
    rgb = (np.stack([np.sin(points[..., 0] * 3), np.cos(points[..., 1] * 3), np.sin(points[..., 2] * 2)], -1)
           * 100 + 128).astype(np.uint8)
    return depth, rgb, hit["primitive_ids"].numpy()


def keyframe(k: int, depth, rgb, T, mask=None) -> Keyframe:
    frame = RGBDFrame(k, float(k), rgb, depth)
    return Keyframe(k, k, float(k), frame, T, mask)


def distances_to(mesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene.compute_distance(o3c.Tensor(points.astype(np.float32))).numpy()


def cfg(**kw) -> MappingConfig:
    return dataclasses.replace(MappingConfig(), voxel_size=VOXEL, **kw)


@pytest.fixture(scope="module")
def room_views():
    mesh = room_mesh()
    return mesh, [(T,) + render(mesh, T)[:2] for T in camera_poses()]


def build(views, config=None, masks=None, poses=None) -> StaticMap:
    smap = StaticMap(config or cfg(), CAM, (0.1, 6.0))
    for k, (T, depth, rgb) in enumerate(views):
        smap.add_keyframe(keyframe(k, depth, rgb, poses[k] if poses else T, None if masks is None else masks[k]))
    return smap


def test_fused_surface_lies_on_the_true_surface(room_views):
    mesh, views = room_views
    smap = build(views)
    pts = smap.points()
    assert len(pts) > 5000
    d = distances_to(mesh, pts.positions)
    # Noise-free depth: zero crossings are interpolated to well within a voxel.
    assert np.median(d) < 0.15 * VOXEL
    assert np.percentile(d, 99) < 0.75 * VOXEL
    # A few zero crossings at occlusion edges (the crate's silhouette) are off by up to 2 voxels.
    assert d.max() < 3 * VOXEL and np.mean(d > VOXEL) < 0.005
    # Mesh vertices too.
    assert np.median(distances_to(mesh, smap.mesh().vertices)) < 0.15 * VOXEL
    stats = smap.stats()
    assert stats["keyframes"] == 12 and stats["integrations"] == 12 and stats["refusions"] == 0
    assert stats["points"] == len(pts) and stats["triangles"] > 5000 and stats["grid_memory_bytes"] > 0


def test_half_resolution_fusion_stays_accurate(room_views):
    mesh, views = room_views
    smap = build(views, cfg(integration_scale=0.5))
    d = distances_to(mesh, smap.points().positions)
    assert len(d) > 3000 and np.median(d) < 0.2 * VOXEL


def test_map_covers_the_seen_walls(room_views):
    """Completeness: sample the true walls seen by the cameras; most lie within 2 voxels of a map point."""
    mesh, views = room_views
    smap = build(views, cfg(min_weight=1.0))
    seen = []
    for T, depth, _ in views:
        v, u = np.nonzero(depth[::4, ::4] > 0)
        z = depth[::4, ::4][v, u]
        p_cam = np.stack([(4 * u - CAM.cx) / CAM.fx * z, (4 * v - CAM.cy) / CAM.fy * z, z], axis=1)
        seen.append(p_cam @ T[:3, :3].T + T[:3, 3])
    seen = np.concatenate(seen)
    pcd = o3d.t.geometry.PointCloud(o3c.Tensor(smap.points().positions.astype(np.float32)))
    nn = o3c.nns.NearestNeighborSearch(pcd.point.positions)
    nn.knn_index()
    _, d2 = nn.knn_search(o3c.Tensor(seen.astype(np.float32)), 1)
    covered = np.mean(np.sqrt(d2.numpy()[:, 0]) < 2 * VOXEL)
    assert covered > 0.97


def test_masked_object_never_reaches_the_map():
    """A box rendered into every view but masked as dynamic leaves no map points on it."""
    mesh_dyn = room_mesh(with_object=True)
    static = room_mesh()
    n_static_tris = len(static.triangles)
    views, masks = [], []
    for T in camera_poses():
        depth, rgb, prim = render(mesh_dyn, T)
        views.append((T, depth, rgb))
        masks.append((prim != np.iinfo(np.uint32).max) & (prim >= n_static_tris))
    assert sum(m.sum() for m in masks) > 500  # the object is seen
    person = person_box()

    def on_person(smap):
        pts = smap.points().positions
        near_person = distances_to(person, pts) < 0.05
        far_from_static = distances_to(static, pts) > 0.05
        return int(np.sum(near_person & far_from_static))

    assert on_person(build(views)) > 100            # unmasked: the object is in the map
    masked = build(views, cfg(mask_margin=2), masks=masks)
    assert on_person(masked) == 0
    assert masked.stats()["masked_fraction_mean"] > 0.0
    # The wall behind the object is still mapped where other views saw it.
    assert len(masked.points()) > 5000


def test_refusion_follows_corrected_poses(room_views):
    mesh, views = room_views
    # Fuse with every pose shifted by 0.2 m (a drifted trajectory), then correct the poses.
    shift = make_transform(np.eye(3), [0.15, 0.15, 0.15])   # moves every wall of the room
    smap = build(views, poses=[shift @ T for T, _, _ in views])
    before = distances_to(mesh, smap.points().positions)
    assert np.median(before) > 0.05
    # A change below the tolerance does not trigger a re-fusion.
    nudge = make_transform(so3_exp([0.0, 0.0, 1e-4]), [0.001, 0.0, 0.0])
    assert smap.update_poses({k: nudge @ shift @ T for k, (T, _, _) in enumerate(views)}) == 0
    assert smap.stats()["refusions"] == 0
    moved = smap.update_poses({k: T for k, (T, _, _) in enumerate(views)})
    assert moved == len(views)
    after = distances_to(mesh, smap.points().positions)
    assert np.median(after) < 0.15 * VOXEL
    assert smap.stats()["refusions"] == 1 and smap.stats()["integrations"] == 2 * len(views)
    # The re-fused map equals a map fused from the right poses in the first place.
    direct = build(views)
    assert len(direct.points()) == len(smap.points())
    np.testing.assert_allclose(np.sort(direct.points().positions, axis=0),
                               np.sort(smap.points().positions, axis=0), atol=1e-5)


def test_immediate_refusion_and_keyframes_added_while_stale(room_views):
    mesh, views = room_views
    shift = make_transform(np.eye(3), [0.0, 0.3, 0.0])
    for mode in ("deferred", "immediate"):
        smap = StaticMap(cfg(refuse=mode), CAM, (0.1, 6.0))
        half = len(views) // 2
        for k, (T, depth, rgb) in enumerate(views[:half]):
            smap.add_keyframe(keyframe(k, depth, rgb, shift @ T))
        smap.update_poses({k: T for k, (T, _, _) in enumerate(views[:half])})
        assert smap.integrations == (2 * half if mode == "immediate" else half)
        for k, (T, depth, rgb) in enumerate(views[half:], start=half):
            smap.add_keyframe(keyframe(k, depth, rgb, T))
        d = distances_to(mesh, smap.points().positions)
        assert np.median(d) < 0.15 * VOXEL, mode


def test_store_spills_to_disk_with_identical_result(room_views, tmp_path):
    _, views = room_views
    in_memory = build(views[:6])
    on_disk = build(views[:6], cfg(store_memory_mb=0.0))
    assert on_disk.stats()["store_memory_bytes"] == 0 and on_disk.stats()["store_disk_bytes"] > 0
    shift = make_transform(np.eye(3), [0.05, 0.0, 0.0])
    for m in (in_memory, on_disk):
        m.update_poses({k: shift @ T for k, (T, _, _) in enumerate(views[:6])})
    np.testing.assert_array_equal(in_memory.points().positions, on_disk.points().positions)
    # Checkpoints reference the spilled images (not appended again), and a resumed map is exact.
    from dynslam.io.checkpoint import CheckpointStore

    ck = CheckpointStore(str(tmp_path / "ck"))
    ck.write(on_disk.state_dict())
    first = ck.last_new_bytes
    assert first >= on_disk.stats()["store_disk_bytes"]
    ck.write(on_disk.state_dict())
    assert ck.last_new_bytes == 0
    resumed = StaticMap(cfg(store_memory_mb=0.0), CAM, (0.1, 6.0))
    resumed.load_state_dict(CheckpointStore(ck.folder).read())
    np.testing.assert_array_equal(resumed.points().positions, on_disk.points().positions)
    resumed.close()
    folder = on_disk._store.folder
    on_disk.close()
    assert not __import__("os").path.exists(folder)


def test_ply_files_load_back_with_colours(room_views, tmp_path):
    _, views = room_views
    smap = build(views)
    paths = smap.save(str(tmp_path / "run"))
    pts, mesh = smap.points(), smap.mesh()
    pcd = o3d.io.read_point_cloud(paths["map_points.ply"])
    assert len(pcd.points) == len(pts) and pcd.has_colors() and pcd.has_normals()
    np.testing.assert_allclose(np.asarray(pcd.points), pts.positions, atol=1e-5)
    np.testing.assert_allclose(np.asarray(pcd.colors) * 255, pts.colors, atol=0.51)
    tm = o3d.io.read_triangle_mesh(paths["map_mesh.ply"])
    assert len(tm.triangles) == len(mesh.triangles) > 1000 and tm.has_vertex_colors()
    np.testing.assert_array_equal(np.asarray(tm.triangles), mesh.triangles)
    # Colours come from the images: the fused pattern is not flat grey.
    assert np.asarray(tm.vertex_colors).std() > 0.05
    import cv2

    png = cv2.imread(paths["map.png"])
    assert png.shape == (480, 1280, 3)
    drawn = np.any(np.abs(png.astype(int) - 245) > 12, axis=2)
    assert drawn[:, :640].mean() > 0.02 and drawn[:, 640:].mean() > 0.02   # both panels show the map
    # No temporary files are left beside the outputs.
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["map.png", "map_mesh.ply", "map_points.ply"]


def test_empty_map_saves_valid_files(tmp_path):
    smap = StaticMap(cfg(), CAM, (0.1, 6.0))
    paths = smap.save(str(tmp_path))
    assert len(o3d.io.read_point_cloud(paths["map_points.ply"]).points) == 0
    assert smap.stats()["points"] == 0


def test_bad_input_is_an_error(room_views):
    _, views = room_views
    T, depth, rgb = views[0]
    smap = StaticMap(cfg(), CAM, (0.1, 6.0))
    with pytest.raises(MappingError, match="expected 160x120"):
        smap.add_keyframe(keyframe(0, depth[:-1], rgb[:-1], T))
    with pytest.raises(MappingError, match="mask"):
        smap.add_keyframe(keyframe(0, depth, rgb, T, np.zeros((10, 10), bool)))
    with pytest.raises(MappingError, match="never added"):
        smap.update_poses({7: T})
    with pytest.raises(MappingError, match="depth range"):
        StaticMap(cfg(), CAM, (5.0, 6.0))  # mapping.max_depth 4 m < 5 m


def test_pose_moved_thresholds():
    T = make_transform(so3_exp([0.1, 0.2, 0.3]), [1.0, 2.0, 3.0])
    assert not pose_moved(T, T, 0.01, 0.5)
    assert pose_moved(T, T @ make_transform(np.eye(3), [0.0, 0.02, 0.0]), 0.01, 0.5)
    assert pose_moved(T, T @ make_transform(so3_exp([0.0, math.radians(0.6), 0.0]), [0, 0, 0]), 0.01, 0.5)
    assert not pose_moved(T, T @ make_transform(so3_exp([0.0, math.radians(0.4), 0.0]), [0, 0, 0]), 0.01, 0.5)


def test_checkpoint_round_trip_rebuilds_the_same_map(room_views):
    import pickle

    _, views = room_views
    shift = make_transform(np.eye(3), [0.0, 0.05, 0.0])
    smap = build(views[:6])
    smap.update_poses({k: shift @ T for k, (T, _, _) in enumerate(views[:6])})   # pending re-fusion
    state = pickle.loads(pickle.dumps(smap.state_dict()))
    resumed = StaticMap(cfg(), CAM, (0.1, 6.0))
    resumed.load_state_dict(state)
    for m in (smap, resumed):   # both continue the same way
        for k, (T, depth, rgb) in enumerate(views[6:], start=6):
            m.add_keyframe(keyframe(k, depth, rgb, shift @ T))
    np.testing.assert_array_equal(smap.points().positions, resumed.points().positions)
    np.testing.assert_array_equal(smap.mesh().colors, resumed.mesh().colors)
    assert resumed.stats()["refusions"] == smap.stats()["refusions"] == 1
    # Without a pending re-fusion the grid itself is replayed.
    fresh = build(views[:4])
    copy = StaticMap(cfg(), CAM, (0.1, 6.0))
    copy.load_state_dict(pickle.loads(pickle.dumps(fresh.state_dict())))
    np.testing.assert_array_equal(fresh.points().positions, copy.points().positions)
    assert copy.stats()["refusions"] == 0 and copy.stats()["integrations"] == 4
    with pytest.raises(MappingError, match="checkpoint"):
        resumed.load_state_dict({"version": 99})


def test_auto_integration_scale():
    from dynslam.mapping import auto_integration_scale

    kinect = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    assert auto_integration_scale(kinect, 0.02, 4.0) == 0.5     # 4 m / 262 px = 1.5 cm <= 2 cm
    assert auto_integration_scale(kinect, 0.01, 4.0) == 1.0
    assert auto_integration_scale(kinect, 0.05, 4.0) == 0.25
    smap = StaticMap(MappingConfig(), kinect, (0.1, 6.0))        # defaults: 2 cm voxels, 4 m
    assert smap.scale == 0.5 and smap.fuse_intrinsics.width == 320


def test_free_space_carving_removes_an_unmasked_object_that_left():
    """The object stands there (unmasked) for 3 views, then is gone: later views see through it."""
    with_obj, static = room_mesh(with_object=True), room_mesh()
    person = person_box()
    # Three laps of the same 12 views: in the first, views 5-7 (yaw 150-210 deg) see the object;
    # later laps see the place empty. A voxel's TSDF is a weighted average, so the object goes
    # once it has been seen free more often than occupied (after two equal laps it is at 0).
    poses = camera_poses(12) * 3
    views = []
    for k, T in enumerate(poses):
        depth, rgb, _ = render(with_obj if k in (5, 6, 7) else static, T)
        views.append((T, depth, rgb))

    def on_person(smap):
        pts = smap.points().positions
        return int(np.sum((distances_to(person, pts) < 0.05) & (distances_to(static, pts) > 0.05)))

    kept = build(views, cfg(carve=False))
    carved = build(views, cfg(carve=True))
    assert on_person(kept) > 100
    assert on_person(carved) == 0
    assert carved.stats()["carved_blocks"] > 0
    # Carving leaves the static room as accurate as before.
    d = distances_to(static, carved.points().positions)
    assert np.median(d) < 0.15 * VOXEL and len(d) > 0.9 * len(kept.points())


def test_removed_keyframe_leaves_the_map(room_views):
    _, views = room_views
    smap = build(views[:3])
    only_two = build(views[:2])
    smap.remove_keyframe(2)
    np.testing.assert_array_equal(np.sort(smap.points().positions, axis=0),
                                  np.sort(only_two.points().positions, axis=0))
    assert smap.stats()["keyframes"] == 2 and smap.stats()["refusions"] == 1
    with pytest.raises(MappingError, match="never added"):
        smap.remove_keyframe(2)


def test_keyframe_without_any_depth_is_stored_not_fused():
    """A keyframe whose depth is all masked or missing adds nothing and raises nothing."""
    from dynslam.config import MappingConfig
    from dynslam.mapping import StaticMap
    from dynslam.types import CameraIntrinsics, Keyframe, RGBDFrame

    cam = CameraIntrinsics(100.0, 100.0, 39.5, 29.5, 80, 60)
    smap = StaticMap(MappingConfig(voxel_size=0.05), cam, (0.1, 4.0))
    blank = RGBDFrame(0, 0.0, np.zeros((60, 80, 3), np.uint8), np.zeros((60, 80), np.float32))
    smap.add_keyframe(Keyframe(0, 0, 0.0, blank, np.eye(4), None))
    assert smap.stats()["points"] == 0 and smap.stats()["keyframes"] == 1


def test_stored_depth_reads_back_whichever_compressor_wrote_it(rng, monkeypatch):
    """Keyframe depth is kept as a zlib stream, by libdeflate when installed: either writer's
    stream reads back exactly with either reader (checkpoints written without it resume)."""
    import zlib

    from dynslam import mapping

    depth = rng.integers(0, 60000, (48, 64), dtype=np.uint16)
    depth[:, :20] = 0  # runs of no reading, as in real frames
    raw = depth.tobytes()
    fast = mapping._zlib_compress(raw)
    assert type(fast) is bytes  # the checkpoint writer stores bytes blobs once (not bytearray)
    monkeypatch.setattr(mapping, "_deflate", None)
    slow = mapping._zlib_compress(raw)
    assert slow == zlib.compress(raw, 1)
    for stream in (fast, slow):
        assert zlib.decompress(stream) == raw
        assert bytes(mapping._zlib_decompress(stream, len(raw))) == raw
    monkeypatch.undo()
    for stream in (fast, slow):
        assert bytes(mapping._zlib_decompress(stream, len(raw))) == raw
    with pytest.raises(mapping.MappingError, match="expected"):
        mapping._zlib_decompress(slow, len(raw) + 2)
