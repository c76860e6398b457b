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


# ---- damage ------------------------------------------------------------------------------------

def _read(path):
    with open(path, "rb") as fh:
        return fh.read()


def test_damage_blanks_exactly_the_range_and_keeps_truth(tmp_path):
    import cv2

    from dynslam.synth.damage import damage_sequence

    src = generate_room(tmp_path / "room", frames=8, loop=False, movers=1, seed=2, scale=0.25)
    out = damage_sequence(src, tmp_path / "dmg", start=2, length=3)
    a, b = TumSequence(src), TumSequence(out)
    assert len(a) == len(b) == 8
    np.testing.assert_array_equal(a.timestamps, b.timestamps)
    assert _read(os.path.join(src, "groundtruth.txt")) == _read(os.path.join(out, "groundtruth.txt"))
    assert _read(os.path.join(src, "scene_mesh.ply")) == _read(os.path.join(out, "scene_mesh.ply"))
    for i, (ra, rb) in enumerate(zip(a.records, b.records)):
        assert ra.rgb_file == rb.rgb_file and ra.depth_file == rb.depth_file
        assert _read(a.mask_path(i)) == _read(b.mask_path(i))
        rgb = cv2.imread(os.path.join(out, rb.rgb_file), cv2.IMREAD_UNCHANGED)
        depth = cv2.imread(os.path.join(out, rb.depth_file), cv2.IMREAD_UNCHANGED)
        if 2 <= i < 5:
            assert rgb.shape == (120, 160, 3) and not rgb.any()
            assert depth.dtype == np.uint16 and not depth.any()
        else:
            assert _read(os.path.join(src, ra.rgb_file)) == _read(os.path.join(out, rb.rgb_file))
            assert _read(os.path.join(src, ra.depth_file)) == _read(os.path.join(out, rb.depth_file))


def test_damage_rejects_a_start_outside_the_sequence(tmp_path):
    from dynslam.errors import DynSlamError
    from dynslam.synth.damage import damage_sequence

    src = generate_room(tmp_path / "room", frames=3, seed=1, scale=0.25)
    with pytest.raises(DynSlamError, match="outside the sequence"):
        damage_sequence(src, tmp_path / "dmg", start=3)


# ---- people ------------------------------------------------------------------------------------

def _mini_tum(shared, out, frames):
    """The first ``frames`` frames of the shared fr1_rpy sequence as a TUM folder (copied files)."""
    import shutil

    from dynslam.io.tum import write_associations, write_file_list

    src = shared("rgbd_dataset_freiburg1_rpy")
    seq = TumSequence(src)
    os.makedirs(out / "rgb")
    os.makedirs(out / "depth")
    rows = []
    for r in seq.records[:frames]:
        shutil.copyfile(src / r.rgb_file, out / r.rgb_file)
        shutil.copyfile(src / r.depth_file, out / r.depth_file)
        rows.append((r.timestamp, r.rgb_file, r.depth_timestamp, r.depth_file))
    write_file_list(out / "rgb.txt", [(r[0], r[1]) for r in rows], "rgb")
    write_file_list(out / "depth.txt", [(r[2], r[3]) for r in rows], "depth")
    write_associations(out / "associations.txt", rows)
    shutil.copyfile(src / "groundtruth.txt", out / "groundtruth.txt")
    return out


@pytest.fixture(scope="module")
def people_run(tmp_path_factory):
    from conftest import shared_path

    from dynslam.synth.people import insert_people

    root = tmp_path_factory.mktemp("people")
    src = _mini_tum(lambda *p: shared_path(*p), root / "fr1_rpy_mini", 45)
    # A smaller search than the default keeps the test fast; the rules must still hold.
    out = insert_people(src, root / "out", people=2, seed=3, cutouts=[str(shared_path("people", "person_01.png"))],
                        plan_options={"candidates": 60, "refine": 30})
    return src, out


def test_people_masks_are_exactly_where_the_people_are(people_run):
    import json

    import cv2

    src, out = people_run
    a, b = TumSequence(src), TumSequence(out)
    with open(os.path.join(out, "people.json"), encoding="utf-8") as fh:
        info = json.load(fh)
    K = b.intrinsics.K
    poses, valid = b.groundtruth_at()
    assert valid.all() and len(b) == len(a) == 45
    any_person = 0
    for i in range(len(b)):
        fa, fb, mask = a[i], b[i], b.true_mask(i)
        # Outside the mask nothing changed, to the byte.
        assert np.array_equal(fa.rgb[~mask], fb.rgb[~mask])
        assert np.array_equal(fa.depth[~mask], fb.depth[~mask])
        entry = info["frames"][i]
        assert entry["name"] == b.frame_name(i)
        inside = np.zeros(mask.shape, bool)
        plane_depths = [np.full(mask.shape, np.inf)]
        T_cw = np.linalg.inv(poses[i])
        covered = 0
        for person in entry["people"]:
            corners = np.array(person["corners_world"])
            c_cam = corners @ T_cw[:3, :3].T + T_cw[:3, 3]
            covered += person["coverage"]
            if np.all(c_cam[:, 2] > 0.05):
                uv = (c_cam @ K.T)[:, :2] / c_cam[:, 2:3]
                poly = np.zeros(mask.shape, np.uint8)
                cv2.fillPoly(poly, [np.round(uv * 16).astype(np.int32)], 1, shift=4)
                quad = cv2.dilate(poly, np.ones((3, 3), np.uint8)) > 0
            else:  # the person passes beside the camera: its quad does not project as a polygon
                poly = np.ones(mask.shape, np.uint8)
                quad = poly > 0
            inside |= quad
            # The person's plane from its corners: depth of every pixel ray on it, inside its quad.
            n = np.cross(c_cam[1] - c_cam[0], c_cam[3] - c_cam[0])
            u, v = np.meshgrid(np.arange(mask.shape[1]), np.arange(mask.shape[0]))
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (n @ c_cam[0]) / (rays @ n)
            plane_depths.append(np.where((poly > 0) & (s > 0), s, np.inf))
        # Mask pixels lie on a projected person quad; the mask area is the reported coverage.
        assert not np.any(mask & ~inside)
        assert mask.mean() == pytest.approx(covered, abs=1e-5)
        # Where the person has a depth reading it is the plane's (Kinect noise: < 5 sigma).
        m = mask & (fb.depth > 0)
        if m.any():
            any_person += 1
            # A person's quad includes its transparent surround, where someone behind shows:
            # the depth must lie on the plane of one of the people whose quad holds the pixel.
            cand = np.stack([d[m] for d in plane_depths])
            k = np.argmin(np.abs(cand - fb.depth[m]), axis=0)
            z = np.take_along_axis(cand, k[None], 0)[0]
            assert np.all(np.isfinite(z))
            err = np.abs(fb.depth[m] - z)
            assert np.all(err < 5 * (0.0012 + 0.0019 * (z - 0.4) ** 2) + z * z / 348 + 1e-3)
            # And the person is in front of what the sensor saw there (where it saw anything).
            real = fa.depth[m]
            assert np.all((real == 0) | (fb.depth[m] <= real + 0.05))
    assert any_person >= len(b) // 2


def test_people_rules_hold_and_json_matches(people_run):
    import json

    src, out = people_run
    with open(os.path.join(out, "people.json"), encoding="utf-8") as fh:
        info = json.load(fh)
    n = info["frames_total"]
    assert len(info["people"]) == 2 and len(info["frames"]) == n
    for k, p in enumerate(info["people"]):
        cov = np.array([next(q["coverage"] for q in f["people"] if q["id"] == k) for f in info["frames"]])
        assert p["visible_frames"] == int(np.sum(cov >= 0.05))
        assert p["visible_frames"] >= n / 2
        assert cov.max() <= 0.35
        assert p["rules_met"]
        assert 0.5 <= p["speed_mps"] <= 1.5
        assert 1.5 <= p["height_m"] <= 1.95
        # Upright on the floor (z = 0): bottom corners at z ~ 0 (gait bob < 3 cm), top at the height.
        for f in info["frames"]:
            q = next(q for q in f["people"] if q["id"] == k)
            assert q["visible_part"] is None or 0.0 <= q["visible_part"] <= 1.0
            assert (q["visible_box"] is None) == (q["coverage"] == 0.0)
            c = np.array(q["corners_world"])
            assert np.all(np.abs(c[2:, 2]) < 0.03)
            assert np.allclose(c[:2, 2] - c[2:, 2][::-1], p["height_m"], atol=1e-5)
    # The original ground truth is copied byte for byte.
    assert _read(os.path.join(src, "groundtruth.txt")) == _read(os.path.join(out, "groundtruth.txt"))


# ---- camera paths and the sensor model -------------------------------------------------------

@pytest.mark.parametrize("loop", [True, False])
def test_camera_path_is_handheld_like_and_loops_only_when_asked(loop):
    from dynslam.geometry import so3_log

    frames = 3000  # 100 s: several laps
    scene = make_room_scene(frames, loop=loop, movers=3, seed=7, intrinsics=SMALL)
    P = scene.camera_poses()
    dt = 1 / 30
    speed = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) / dt
    rate = np.array([np.linalg.norm(so3_log(P[i, :3, :3].T @ P[i + 1, :3, :3])) for i in range(frames - 1)]) / dt
    assert speed.max() < 0.6 and np.degrees(rate.max()) < 40
    assert 0.2 < speed.mean() < 0.5
    c = P[:, :3, 3]
    assert np.all((c[:, 2] > 1.0) & (c[:, 2] < 1.8))
    # Never inside (or within 0.5 m of) furniture, movers 0.5 m clear of the camera centre.
    for lo, hi in scene.layout.boxes_xy():
        assert np.linalg.norm(np.maximum(np.maximum(lo - c, c - hi), 0), axis=1).min() > 0.5
    for i in range(0, frames, 10):
        for T in scene.mover_poses(scene.timestamps[i] - scene.timestamps[0]):
            assert np.linalg.norm(T[:3, 3] - c[i]) > 0.5
    # Revisits: the fraction of positions within 0.3 m of a position more than 10 s older.
    sub = c[::15]
    revisit = np.mean([np.min(np.linalg.norm(sub[: k - 20] - sub[k], axis=1)) < 0.3 for k in range(21, len(sub))])
    if loop:
        lap = scene.path.params["lap"]
        assert scene.path.params["laps"] >= 3
        k = int(round(lap * 30))
        assert np.linalg.norm(c[k] - c[0]) < 0.15  # back where it started after one lap
        assert revisit > 0.5
    else:
        assert revisit == 0.0
        assert np.all(np.diff(c[:, 0]) > 0)  # only ever moves forward along the hall


def test_depth_noise_follows_the_kinect_model():
    from dynslam.synth.sensor import apply_depth_model

    model = SensorModel(edge_dropout=0.0, random_dropout=0.0)
    z0 = 2.0
    z = np.full((200, 300), z0, np.float32)
    out = apply_depth_model(z, np.ones_like(z), model, seed=1, index=0)
    assert np.all(out > 0)
    sigma = model.axial_sigma(np.array(z0), np.array(0.0))  # Nguyen et al.: 1.2 + 1.9 * 1.6^2 mm
    assert sigma == pytest.approx(0.0012 + 0.0019 * 1.6 ** 2)
    # Disparity quantisation: every value is focal_baseline / (k / 8).
    d = model.focal_baseline / out.astype(np.float64)
    np.testing.assert_allclose(d * 8, np.round(d * 8), atol=1e-3)
    # The noise (quantised, step ~1.1 cm at 2 m) keeps the model's spread and no bias.
    err = out.astype(np.float64) - z0
    step = z0 ** 2 / (model.focal_baseline * 8)
    assert abs(err.mean()) < 0.001
    assert np.sqrt(err.var() - step ** 2 / 12) == pytest.approx(sigma, rel=0.1)
    # Out of range and grazing: no reading.
    far = apply_depth_model(np.full((10, 10), 5.0, np.float32), np.ones((10, 10), np.float32), model, 1, 0)
    grazing = apply_depth_model(z[:10, :10], np.full((10, 10), np.cos(np.radians(85)), np.float32), model, 1, 0)
    assert not far.any() and not grazing.any()
    # Seeded: same (seed, frame) gives the same values, another frame other values.
    assert np.array_equal(out, apply_depth_model(z, np.ones_like(z), model, seed=1, index=0))
    assert not np.array_equal(out, apply_depth_model(z, np.ones_like(z), model, seed=1, index=1))


def test_people_same_seed_same_bytes(tmp_path, shared):
    from dynslam.synth.people import insert_people

    src = _mini_tum(shared, tmp_path / "mini", 6)
    cut = [str(shared("people", "person_01.png"))]
    opts = {"candidates": 10, "refine": 5}
    a = insert_people(src, tmp_path / "a", people=1, seed=5, cutouts=cut, plan_options=opts)
    b = insert_people(src, tmp_path / "b", people=1, seed=5, cutouts=cut, plan_options=opts)
    for sub in ("rgb", "depth", "masks"):
        names = sorted(os.listdir(os.path.join(a, sub)))
        assert names == sorted(os.listdir(os.path.join(b, sub))) and len(names) == 6
        for name in names:
            assert _read(os.path.join(a, sub, name)) == _read(os.path.join(b, sub, name))
    assert _read(os.path.join(a, "people.json")).replace(str(a).encode(), b"") == \
        _read(os.path.join(b, "people.json")).replace(str(b).encode(), b"")


# ---- the command line ----------------------------------------------------------------------------

def test_cli_synth_room_and_errors(tmp_path, capsys):
    from dynslam.cli import main

    out = tmp_path / "room"
    assert main(["synth", "room", str(out), "--frames", "2", "--scale", "0.25", "--texture", "repeated",
                 "--movers", "1", "--seed", "3"]) == 0
    assert len(TumSequence(out)) == 2
    assert os.path.isfile(out / "scene_mesh.ply") and os.path.isfile(out / "movers" / "mover0.txt")
    # A non-empty output folder and a bad frame count are one-line errors, exit status 1.
    capsys.readouterr()
    assert main(["synth", "room", str(out), "--frames", "2", "--scale", "0.25"]) == 1
    assert "not empty" in capsys.readouterr().err
    assert main(["synth", "room", str(tmp_path / "x"), "--frames", "0"]) == 1
    assert "frames must be at least 1" in capsys.readouterr().err
    assert main(["synth", "damage", str(out), str(tmp_path / "d"), "--start", "5"]) == 1
    assert "outside the sequence" in capsys.readouterr().err
    assert main(["synth", "people", str(out), str(tmp_path / "p"), "--cutout", str(out / "camera.yaml")]) == 1
    assert "cut-out" in capsys.readouterr().err
