"""Tests of the benchmark sequence generators (dynslam.synth)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from dynslam.geometry import make_transform
from dynslam.io import TumSequence, read_trajectory
from dynslam.synth.room import (SceneObject, box_mesh, generate_room, make_room_scene, pixel_rays, quad_mesh,
                                render_view, rot_z)
from dynslam.synth.sensor import SensorModel
from dynslam.types import CameraIntrinsics

SMALL = CameraIntrinsics(131.25, 131.25, 79.5, 59.5, 160, 120, 5000.0)


def _plane_object(normal, offset, size=50.0):
    """A large quad on the plane n . X = offset (world frame)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = n * offset
    corners = [c + size * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    v, f = quad_mesh(corners)
    return SceneObject("plane", v, f, np.eye(4), 1)


def test_plane_depth_matches_analytic(rng):
    # A tilted plane n . X = d seen from a random pose: depth of pixel ray r (camera frame,
    # r_z = 1) is z = (d - n . t) / (n . R r).
    n = np.array([0.2, -0.3, 1.0])
    n /= np.linalg.norm(n)
    d = 2.5
    R = rot_z(0.3) @ np.array([[1, 0, 0], [0, math.cos(0.2), -math.sin(0.2)], [0, math.sin(0.2), math.cos(0.2)]])
    t = rng.uniform(-0.3, 0.3, 3)
    T_wc = make_transform(R, t)
    view = render_view([_plane_object(n, d)], [], T_wc, SMALL)
    rays = pixel_rays(SMALL)
    expected = ((d - n @ t) / ((rays @ R.T) @ n)).reshape(SMALL.height, SMALL.width)
    assert np.all(expected > 0)
    np.testing.assert_allclose(view.depth, expected, rtol=2e-6, atol=2e-6)
    assert not view.mask.any()
    # Incidence cosine is |n . r| / |r| in the camera frame.
    cos_expected = np.abs((rays @ R.T) @ n) / np.linalg.norm(rays, axis=1)
    np.testing.assert_allclose(view.cos_incidence.ravel(), cos_expected, atol=1e-5)


def test_mover_mask_is_exactly_where_the_mover_is_nearest():
    # A wall at z = 3 and a 0.4 m cube at z = 1.5 straight ahead: mask = cube pixels, and
    # those are exactly the pixels whose ray meets the cube (analytic slab test).
    wall = _plane_object([0, 0, 1], 3.0)
    v, f = box_mesh(np.array([0.2, 0.2, 0.2]))
    cube = SceneObject("mover0", v, f, np.eye(4), 2)
    T_cube = make_transform(np.eye(3), np.array([0.1, -0.05, 1.5]))
    view = render_view([wall], [(cube, T_cube)], np.eye(4), SMALL)
    rays = pixel_rays(SMALL)
    # Ray p = s r meets the axis-aligned cube [c - h, c + h] (slab test on x and y at the front face
    # z = 1.3, or through the sides before z = 1.7).
    lo, hi = T_cube[:3, 3] - 0.2, T_cube[:3, 3] + 0.2
    with np.errstate(divide="ignore"):
        t1, t2 = (lo / rays), (hi / rays)
    tmin = np.max(np.minimum(t1, t2), axis=1)
    tmax = np.min(np.maximum(t1, t2), axis=1)
    hits = (tmax >= tmin).reshape(SMALL.height, SMALL.width)
    # Pixels whose ray passes within float precision of an edge may go either way.
    margin = np.abs(tmax - tmin).reshape(hits.shape) < 1e-4
    assert np.array_equal(view.mask[~margin], hits[~margin])
    assert view.mask.sum() > 500
    np.testing.assert_allclose(view.depth[view.mask & ~margin], np.maximum(tmin.reshape(hits.shape), 0)
                               [view.mask & ~margin], rtol=1e-5)
    np.testing.assert_allclose(view.depth[~view.mask], 3.0, rtol=1e-6)


def test_room_sequence_loads_back_and_ground_truth_round_trips(tmp_path):
    out = generate_room(tmp_path / "room", frames=6, loop=True, movers=2, seed=4, scale=0.25)
    seq = TumSequence(out)
    assert len(seq) == 6
    assert seq.intrinsics.width == 160 and seq.intrinsics.height == 120
    assert seq.intrinsics_source.endswith("camera.yaml")
    scene = make_room_scene(6, True, 2, 4, intrinsics=seq.intrinsics)
    gt = read_trajectory(os.path.join(out, "groundtruth.txt"))
    np.testing.assert_array_equal(gt.timestamps, seq.timestamps)
    np.testing.assert_allclose(gt.poses, scene.camera_poses(), atol=1e-9)
    poses, valid = seq.groundtruth_at()
    assert valid.all()
    np.testing.assert_allclose(poses, scene.camera_poses(), atol=1e-9)
    for i in range(len(seq)):
        frame = seq[i]
        assert frame.rgb.shape == (120, 160, 3) and frame.depth.shape == (120, 160)
        assert seq.true_mask(i).shape == (120, 160)
        assert 0.3 < np.median(frame.depth[frame.depth > 0]) < 6.0


def test_same_seed_same_bytes(tmp_path):
    a = generate_room(tmp_path / "a", frames=3, loop=False, movers=1, seed=9, scale=0.25)
    b = generate_room(tmp_path / "b", frames=3, loop=False, movers=1, seed=9, scale=0.25)
    c = generate_room(tmp_path / "c", frames=3, loop=False, movers=1, seed=10, scale=0.25)

    def files(root):
        out = {}
        for dirpath, _, names in os.walk(root):
            for name in names:
                path = os.path.join(dirpath, name)
                with open(path, "rb") as fh:
                    out[os.path.relpath(path, root)] = fh.read()
        return out

    fa, fb, fc = files(a), files(b), files(c)
    assert fa.keys() == fb.keys()
    for key in fa:
        assert fa[key] == fb[key], key
    assert fa["groundtruth.txt"] != fc["groundtruth.txt"]
