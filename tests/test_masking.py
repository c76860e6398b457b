"""Masking: box masks, the motion check and the temporal carry against known (pasted) masks.

A real person cut-out (shared people/person_01.png) is pasted into real freiburg1_rpy frames as a
fronto-parallel billboard with its own depth, drawn only where it is in front of the scene, so
the true dynamic mask is known exactly. Camera motion comes from the ground truth, interpolated
at the DEPTH timestamps (depth is what the motion check compares; fr1 rotates fast).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dynslam.config import DynSlamConfig
from dynslam.errors import ConfigError, InputError
from dynslam.geometry import inverse
from dynslam.masking import Masker, depth_region
from dynslam.types import Detection, RGBDFrame

FR1 = "rgbd_dataset_freiburg1_rpy"


@pytest.fixture(scope="module")
def data():
    import cv2

    from conftest import shared_path
    from dynslam.io.tum import TumSequence

    seq = TumSequence(str(shared_path(FR1)))
    poses, ok = seq.groundtruth_at(np.array([r.depth_timestamp for r in seq.records]))
    assert ok.all()
    person = cv2.imread(str(shared_path("people", "person_01.png")), cv2.IMREAD_UNCHANGED)
    model = shared_path("models", "yolo_fastestv2_onnx", "yolo-fastestv2_352.onnx")
    return seq, poses, person, str(model)


def paste(frame: RGBDFrame, person: np.ndarray, x: int, y: int, height: int, depth: float):
    """Frame with the person drawn at (x, y) (top-left), ``height`` px tall, at ``depth`` m."""
    import cv2

    s = height / person.shape[0]
    p = cv2.resize(person, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    alpha, colour = p[..., 3] > 127, p[..., 2::-1]
    H, W = frame.depth.shape
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + p.shape[1], W), min(y + p.shape[0], H)
    sub = alpha[y0 - y:y1 - y, x0 - x:x1 - x]
    scene = frame.depth[y0:y1, x0:x1]
    visible = sub & ((scene == 0) | (scene > depth))
    mask = np.zeros((H, W), bool)
    mask[y0:y1, x0:x1] = visible
    rgb, dep = frame.rgb.copy(), frame.depth.copy()
    rgb[y0:y1, x0:x1][visible] = colour[y0 - y:y1 - y, x0 - x:x1 - x][visible]
    dep[y0:y1, x0:x1][visible] = depth
    return RGBDFrame(frame.index, frame.timestamp, rgb, dep), mask


def recall_precision(est, true):
    tp = np.count_nonzero(est & true)
    return tp / max(np.count_nonzero(true), 1), tp / max(np.count_nonzero(est), 1)


def make_masker(seq, mode="semantic+motion", model="", **masking):
    cfg = DynSlamConfig()
    cfg.masking.mode = mode
    cfg.detection.model = model
    for k, v in masking.items():
        setattr(cfg.masking, k, v)
    return Masker(cfg, seq.intrinsics)


# (frame, x, y, height px, depth m): person fully in front of the desk scene
PLACEMENTS = [(12, 250, 150, 230, 0.75), (57, 320, 130, 210, 0.7), (101, 180, 140, 220, 0.8),
              (165, 300, 170, 200, 0.75), (211, 240, 120, 230, 0.7)]


def tight_box(xs, ys):
    """A detector-like box a few pixels around the true mask's pixels."""
    return (xs.min() - 3.0, ys.min() - 3.0, xs.max() + 4.0, ys.max() + 4.0)


def box_mask_scores(masker, seq, person, placements, box_of=tight_box, no_depth=False):
    """(recalls, precisions) of masker._box_mask (no GrabCut refinement) against the true masks
    of the person pasted at ``placements``; the box is ``box_of(xs, ys)`` of the true pixels."""
    recalls, precisions = [], []
    for k, x, y, h, d in placements:
        frame, true = paste(seq[k], person, x, y, h, d)
        if no_depth:
            frame = RGBDFrame(frame.index, frame.timestamp, frame.rgb, np.zeros_like(frame.depth))
        ys, xs = np.nonzero(true)
        r, p = recall_precision(masker._box_mask(frame, box_of(xs, ys), refine=False), true)
        recalls.append(r)
        precisions.append(p)
    return recalls, precisions


def test_depth_box_masks_against_true_masks(data):
    seq, _, person, _ = data
    masker = make_masker(seq, mode="motion", grabcut_every=0)
    recalls, precisions = box_mask_scores(masker, seq, person, PLACEMENTS)
    assert min(recalls) > 0.97
    assert np.mean(precisions) > 0.7 and min(precisions) > 0.4


def test_grabcut_without_depth_still_finds_the_person(data):
    seq, _, person, _ = data
    masker = make_masker(seq, mode="motion", grabcut_scale=0.5)
    recalls, precisions = box_mask_scores(masker, seq, person, PLACEMENTS[:3], no_depth=True)
    # Colour alone is weaker than depth: the dark trousers look like a dark floor.
    assert np.mean(recalls) > 0.75 and np.mean(precisions) > 0.75


def test_grabcut_crop_is_capped_and_still_finds_the_person(data, monkeypatch):
    """masking.grabcut_max_pixels: GrabCut's crop of a large box holds at most ~that many pixels
    (its cost grows with them) and the person is still found, as well as without the cap."""
    import cv2

    import dynslam.masking as masking

    seq, _, person, _ = data
    sizes = []
    grabcut = cv2.grabCut

    def counted(img, *args, **kwargs):
        sizes.append(img.shape[0] * img.shape[1])
        return grabcut(img, *args, **kwargs)

    monkeypatch.setattr(masking.cv2, "grabCut", counted)
    scores = {}
    for cap in (0, 2500):
        sizes.clear()
        masker = make_masker(seq, mode="motion", grabcut_scale=0.5, grabcut_max_pixels=cap)
        scores[cap] = box_mask_scores(masker, seq, person, PLACEMENTS[:3], no_depth=True), max(sizes)
    (recalls, precisions), largest = scores[2500]
    assert scores[0][1] > 3 * 2500  # without the cap these crops are far larger
    assert largest <= 1.05 * 2500  # (each side is rounded)
    assert np.mean(recalls) > 0.75 and np.mean(precisions) > 0.75


def test_semantic_finds_pasted_person(data):
    seq, _, person, model = data
    masker = make_masker(seq, mode="semantic", model=model, detect_every=1)
    hits = 0
    for k, x, y, h, d in PLACEMENTS:
        frame, true = paste(seq[k], person, x, y, h, d)
        result = masker.semantic(frame)
        assert result.mask.shape == true.shape and result.mask.dtype == bool
        assert all(det.class_name == "person" for det in result.detections)
        r, _ = recall_precision(result.mask, true)
        hits += r > 0.9
    assert hits >= 4  # the detector may miss one; the temporal carry covers that
    # masking.detect_every: the detector runs on every Nth frame index only (the tracks bridge).
    sparse = make_masker(seq, mode="semantic", model=model, detect_every=2)
    k, x, y, h, d = PLACEMENTS[1]  # frame 57: odd
    frame, true = paste(seq[k], person, x, y, h, d)
    assert not sparse.semantic(frame).mask.any() and not sparse.semantic(frame).detections
    even = RGBDFrame(k + 1, frame.timestamp, frame.rgb, frame.depth)
    assert recall_precision(sparse.semantic(even).mask, true)[0] > 0.9


def test_semantic_is_thread_safe(data):
    seq, _, person, model = data
    masker = make_masker(seq, mode="semantic+motion", model=model, grabcut_every=2)
    frames = [paste(seq[k], person, x, y, h, d)[0] for k, x, y, h, d in PLACEMENTS]
    sequential = [masker.semantic(f).mask for f in frames]
    results = [None] * (2 * len(frames))

    def work(i):
        results[i] = masker.semantic(frames[i % len(frames)]).mask

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(results))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, m in enumerate(results):
        np.testing.assert_array_equal(m, sequential[i % len(frames)])


def test_motion_check_finds_moved_person_and_not_static_scene(data):
    seq, poses, person, _ = data
    masker = make_masker(seq, mode="motion")
    for k in (40, 80, 160):
        ref_k = k - 3
        T_ref_cur = inverse(poses[ref_k]) @ poses[k]
        ref, ref_true = paste(seq[ref_k], person, 200, 160, 230, 0.75)
        cur, true = paste(seq[k], person, 250, 150, 230, 0.75)
        moving = masker.motion(ref, ref_true, cur, T_ref_cur, known_mask=None)
        r, p = recall_precision(moving, true)
        assert r > 0.9 and p > 0.5, (k, r, p)
        # The same pair without the person: (almost) nothing moves.
        static = masker.motion(seq[ref_k], None, seq[k], T_ref_cur, known_mask=None)
        assert static.mean() < 0.01, (k, static.mean())
        # Known pixels are not returned again.
        again = masker.motion(ref, ref_true, cur, T_ref_cur, known_mask=true)
        assert not (again & true).any()


def test_motion_check_off_and_wrong_pose(data):
    seq, poses, person, _ = data
    ref, ref_true = paste(seq[77], person, 200, 160, 230, 0.75)
    cur, true = paste(seq[80], person, 250, 150, 230, 0.75)
    T = inverse(poses[77]) @ poses[80]
    off = make_masker(seq, mode="none")
    assert not off.motion(ref, ref_true, cur, T).any()
    assert not off.semantic(cur).mask.any()


def test_depth_region_stops_at_depth_edges():
    depth = np.full((60, 80), 2.0, np.float32)
    depth[10:50, 20:40] = 1.0          # the object
    depth[10:50, 40:60] = 1.1          # touching it, 10 cm behind: an edge, but inside the band
    seed = np.zeros_like(depth, bool)
    seed[25:35, 25:35] = True
    region = depth_region(depth, seed, 1.0, 0.3)
    obj = depth == 1.0
    r, p = recall_precision(region, obj)
    assert r > 0.99 and p > 0.9      # corners aside; at most the one-pixel edge band is given back


def test_temporal_carry_through_detector_miss_and_state_round_trip(data):
    seq, poses, person, _ = data
    masker = make_masker(seq, mode="motion", carry_frames=3)
    ks = [100, 101, 102, 103, 104, 105, 106]
    frames = [paste(seq[k], person, 250, 150, 230, 0.75) for k in ks]
    out = []
    for i, (k, (frame, true)) in enumerate(zip(ks, frames)):
        observed = true if i < 2 else None  # the detector sees the person in the first two frames only
        out.append(masker.combine(k, observed, None, poses[k], depth=frame.depth))
        if i == 2:
            state = masker.state_dict()
    for i in (2, 3, 4):  # carried, warped by the camera motion
        r, p = recall_precision(out[i], frames[i][1])
        assert r > 0.9 and p > 0.5, (i, r, p)
    assert not out[5].any() and not out[6].any()  # carried at most carry_frames frames
    resumed = make_masker(seq, mode="motion", carry_frames=3)
    resumed.load_state_dict(state)
    for i in (3, 4, 5):
        again = resumed.combine(ks[i], None, None, poses[ks[i]], depth=frames[i][0].depth)
        np.testing.assert_array_equal(again, out[i])


def test_carry_drops_region_when_the_wall_behind_is_visible(data):
    seq, poses, person, _ = data
    masker = make_masker(seq, mode="motion", carry_frames=3)
    frame, true = paste(seq[100], person, 250, 150, 230, 0.75)
    masker.combine(100, true, None, poses[100], depth=frame.depth)
    # Next frame: the person has gone; the scene behind is visible where they stood.
    empty = seq[101]
    carried = masker.combine(101, None, None, poses[101], depth=empty.depth)
    assert carried.mean() < 0.2 * true.mean()


def test_errors(data, tmp_path):
    seq, _, _, _ = data
    with pytest.raises(ConfigError, match="detection.model"):
        make_masker(seq, mode="semantic+motion", model="")
    with pytest.raises(InputError, match="nothing.onnx"):
        make_masker(seq, mode="semantic", model=str(tmp_path / "nothing.onnx"))
    masker = make_masker(seq, mode="motion")
    small = RGBDFrame(0, 0.0, np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320), np.float32))
    with pytest.raises(InputError, match="320x240, expected 640x480"):
        masker.motion(small, None, small, np.eye(4))
    with pytest.raises(InputError, match="not a Masker.state_dict"):
        masker.load_state_dict({"tracks": []})


def test_motion_regions_need_confirmation(data):
    seq, poses, person, _ = data
    masker = make_masker(seq, mode="motion")
    frame, true = paste(seq[120], person, 250, 150, 230, 0.75)
    # A moving region seen once, touching nothing earlier, is held back ...
    first = masker.combine(120, None, true, poses[120], depth=frame.depth)
    assert not first.any()
    # ... and joins the mask when it is seen again in the next frame.
    frame2, true2 = paste(seq[121], person, 254, 150, 230, 0.75)
    second = masker.combine(121, None, true2, poses[121], depth=frame2.depth)
    r, p = recall_precision(second, true2)
    assert r > 0.97 and p > 0.8
    # Without confirmation it is taken at once.
    eager = make_masker(seq, mode="motion", motion_confirm=False)
    r, _ = recall_precision(eager.combine(120, None, true, poses[120], depth=frame.depth), true)
    assert r > 0.97


def test_semantic_config_file_builds_a_masker(data, monkeypatch):
    from conftest import REPO, SHARED_DATA
    from dynslam.config import load_config

    seq, _, _, model = data
    # The model path in the file is relative to the working directory (the repository root),
    # pointing at ../shared/data; the test's shared data may live elsewhere, so override it.
    cfg = load_config(str(REPO / "configs" / "semantic.yaml"), [f"detection.model={model}"])
    assert cfg.masking.mode == "semantic+motion" and cfg.detection.format == "fastestv2"
    masker = Masker(cfg, seq.intrinsics)
    assert masker.use_semantic and masker.use_motion
    if (SHARED_DATA / "models").resolve() == (REPO.parent / "shared" / "data" / "models").resolve():
        monkeypatch.chdir(REPO)
        assert Masker(load_config(str(REPO / "configs" / "semantic.yaml")), seq.intrinsics).detector is not None


# ---- a rendered mover: tracking and region growing (no shared data) ---------------------------

CAM = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)


def render_box_scene(t: int, texture: np.ndarray, box_x0: float = -0.4, speed: float = 0.02,
                     cam_speed: float = 0.005):
    """Frame t of a static textured wall (z = 2 m) with a textured box (0.4 m x 0.7 m, z = 1.2 m)
    moving right at ``speed`` m per frame, seen by a camera translating right at ``cam_speed``.

    Exact ray-plane intersection per pixel, so colour, depth and the true mask agree. Returns
    (RGBDFrame, true mask, T_world_cam).
    """
    from dynslam.types import CameraIntrinsics

    cam = CameraIntrinsics(**CAM)
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    dx, dy = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    tx = cam_speed * t
    # Wall: X = tx + 2 dx, Y = 2 dy; box plane: X = tx + 1.2 dx, Y = 1.2 dy.
    bx0 = box_x0 + speed * t
    X, Y = tx + 1.2 * dx, 1.2 * dy
    box = (X >= bx0) & (X < bx0 + 0.4) & (Y >= -0.3) & (Y < 0.4)

    def tex(Xw, Yw, offset):
        iy = np.clip(((Yw + 2.0) * 100).astype(int), 0, texture.shape[0] - 1)
        ix = np.clip(((Xw + 2.0) * 100).astype(int) + offset, 0, texture.shape[1] - 1)
        return texture[iy, ix]

    wall = tex(tx + 2 * dx, 2 * dy, 0)
    skin = tex(X - bx0, Y, 500)  # the box's own texture moves with it
    grey = np.where(box, skin, wall)
    rgb = np.stack([grey, grey, grey], axis=-1)
    # The box is reddish, the wall neutral (colour is what the movers' histogram learns).
    rgb[..., 0] = np.where(box, np.minimum(grey + 90, 255), grey)
    rgb[..., 2] = np.where(box, grey // 2, grey)
    depth = np.where(box, 1.2, 2.0).astype(np.float32)
    T = np.eye(4)
    T[0, 3] = tx
    return RGBDFrame(t, t / 30.0, rgb.astype(np.uint8), depth), box, T, cam


@pytest.fixture(scope="module")
def box_texture():
    import cv2

    rng = np.random.default_rng(7)
    noise = rng.uniform(40, 200, (400, 1200)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 2.0).astype(np.int32)


def run_masker(masker, frames, keyframe_every=8, semantic=None):
    """The pipeline's recipe with exact poses: motion against the keyframe, then combine."""
    out = []
    kf = None
    for i, (frame, _, T, _) in enumerate(frames):
        sem = semantic(i, frame) if semantic is not None else None
        moving = None
        if kf is not None:
            moving = masker.motion(kf[0], kf[1], frame, inverse(kf[2]) @ T, known_mask=sem)
        final = masker.combine(frame.index, sem, moving, T, depth=frame.depth)
        if kf is None or i % keyframe_every == 0:
            kf = (frame, final, T)
        out.append(final)
    return out


def test_moving_box_is_tracked_as_a_whole(box_texture):
    # The box moves 2 cm per frame but is 40 cm wide: against the keyframe only its leading edge
    # (<= 16 cm) has left its old place. Region growing over its depth and the
    # track must still give the whole box, and nothing of the wall behind it.
    frames = [render_box_scene(t, box_texture) for t in range(24)]
    cam = frames[0][3]
    cfg = DynSlamConfig()
    cfg.masking.mode = "motion"
    masker = Masker(cfg, cam)
    out = run_masker(masker, frames)
    recalls, precisions = zip(*[recall_precision(out[i], frames[i][1]) for i in range(6, 24)])
    # Misses: the 4-pixel boundary quantisation of the motion resolution re-fitted to depth, and the
    # margin; the box covers ~12 % of the image, its boundary ~1000 pixels.
    assert min(recalls) > 0.95, recalls
    assert min(precisions) > 0.9, precisions


def test_track_survives_detector_miss_and_dies_when_the_box_leaves(box_texture):
    # The detector sees the box in the first 4 frames only; the track keeps it through the rest.
    frames = [render_box_scene(t, box_texture, speed=0.03) for t in range(40)]
    cam = frames[0][3]
    cfg = DynSlamConfig()
    cfg.masking.mode = "motion"
    masker = Masker(cfg, cam)
    out = run_masker(masker, frames, semantic=lambda i, f: frames[i][1] if i < 4 else None)
    for i in range(4, 40):
        true = frames[i][1]
        if true.mean() < 0.02:
            break
        r, p = recall_precision(out[i], true)
        assert r > 0.9 and p > 0.85, (i, r, p)


def test_static_surface_a_detection_swallowed_is_released(box_texture):
    # One bad detection marks a large piece of the wall as dynamic; the wall matches the earlier
    # views, so the mask lets it go at once and never tracks it.
    frames = [render_box_scene(t, box_texture, box_x0=-3.0, speed=0.0) for t in range(12)]  # no box in view
    cam = frames[0][3]
    cfg = DynSlamConfig()
    cfg.masking.mode = "motion"
    masker = Masker(cfg, cam)
    bad = np.zeros((480, 640), bool)
    bad[100:300, 200:400] = True
    assert not any(f[1].any() for f in frames)
    out = run_masker(masker, frames, semantic=lambda i, f: bad if i == 6 else None)
    assert all(o.mean() < 0.01 for o in out[7:]), [o.mean() for o in out]


def test_second_motion_check_of_a_frame_replaces_the_first(box_texture):
    # The pipeline checks a frame again with its refined pose: the second call must leave the
    # masker exactly as one call with that pose would (colour learning not counted twice), so
    # the mask of the next frame does not depend on how many checks ran.
    frames = [render_box_scene(t, box_texture) for t in range(8)]
    cam = frames[0][3]
    cfg = DynSlamConfig()
    cfg.masking.mode = "motion"
    outs = []
    for twice in (False, True):
        masker = Masker(cfg, cam)
        kf = frames[0]
        masker.combine(0, None, None, kf[2], depth=kf[0].depth)
        for frame, _, T, _ in frames[1:]:
            T_kf_cur = inverse(kf[2]) @ T
            if twice:
                wrong = T_kf_cur.copy()
                wrong[0, 3] += 0.05  # a first pose 5 cm off
                masker.motion(kf[0], None, frame, wrong)
            moving = masker.motion(kf[0], None, frame, T_kf_cur)
            final = masker.combine(frame.index, None, moving, T, depth=frame.depth)
        outs.append((final, masker._colour))
    assert np.array_equal(outs[0][0], outs[1][0])
    assert outs[0][0].any()
    np.testing.assert_allclose(outs[0][1], outs[1][1])


def test_robust_scale_leaves_out_the_known_movers(data):
    # A static plane at 1 m (1 cm depth noise) seen again from the same pose, and a mover over 40 %
    # of the image 10-50 cm in front of it. The threshold must be the fixed one of the static
    # plane (4 cm + 1 cm/m^2 * z^2 = 5 cm), as it is when the mover is known; counting the mover's
    # own residuals in the robust scale raises it over the mover.
    seq, _, _, _ = data
    masker = make_masker(seq, mode="motion")
    h, w = masker._small_shape
    rng = np.random.default_rng(5)
    view = np.full((h, w), 1.0, np.float32)
    z = (view + rng.normal(0.0, 0.01, (h, w))).astype(np.float32)
    mover = np.zeros((h, w), bool)
    mover[:, : int(0.4 * w)] = True
    z[mover] = (1.0 - rng.uniform(0.1, 0.5, int(mover.sum()))).astype(np.float32)
    z_near = masker._near_depth(view)
    _, thr_known, valid, *_ = masker._front_residual(z, z_near, np.eye(4), None, None, mover)
    _, thr_blind, *_ = masker._front_residual(z, z_near, np.eye(4), None)
    expected = masker.cfg.motion_depth_threshold + masker.cfg.motion_depth_quadratic * z * z
    assert valid[~mover].all()
    np.testing.assert_allclose(thr_known[~mover], expected[~mover], rtol=1e-5)
    assert np.median(thr_blind[~mover]) > 1.5 * np.median(expected[~mover])


def test_unconfirmed_region_waits_pending_frames_for_its_second_sighting(data):
    # A box 30 cm in front of a wall, flagged as moving on frames 1 and 3 but not on frame 2:
    # with motion_pending_frames=1 it waits (pending, not in the final mask) through frame 2 and
    # is confirmed on frame 3; with 0 it is dropped on frame 2 and pending again on frame 3.
    seq, _, _, _ = data
    for pending, confirmed_on_3 in ((1, True), (0, False)):
        masker = make_masker(seq, mode="motion", motion_pending_frames=pending)
        h, w = masker._small_shape
        z = np.full((h, w), 1.2, np.float32)
        box = np.zeros((h, w), bool)
        box[30:70, 40:80] = True
        z[box] = 0.9
        none = np.zeros((h, w), bool)
        static, colour = none, np.ones((h, w), np.float32)
        fresh = np.full((h, w), 255, np.uint8)
        region, age, confirmed, *_ = masker._regions(z, static, colour, box, none, none, fresh)
        assert (region == box).all() and not confirmed.any() and (age[box] == 255).all()
        region, age2, confirmed, *_ = masker._regions(z, static, colour, none, none, box, age)
        assert not confirmed.any()
        if pending:
            assert (region == box).all() and (age2[box] == 254).all()
        else:
            assert not region.any()
            age2 = fresh
        region, _, confirmed, *_ = masker._regions(z, static, colour, box, none, box if pending else none, age2)
        assert (region == box).all()
        assert (confirmed == box).all() if confirmed_on_3 else not confirmed.any()


def test_box_mask_finds_a_person_off_centre_in_the_box(data):
    # A detector box often holds the person at one side and the room beside it (a person cut by
    # the border, a loose box): the object is the nearest clear depth peak of the box, not the
    # mode of its centre (which here is the desk behind).
    seq, _, person, _ = data
    masker = make_masker(seq, mode="motion", grabcut_every=0)

    def loose_box(xs, ys):  # the room beside the person, 1.5 person-widths of it
        w = xs.max() - xs.min()
        return (xs.min() - 3.0, ys.min() - 3.0, min(xs.max() + 1.5 * w, 639.0), ys.max() + 4.0)

    recalls, precisions = box_mask_scores(masker, seq, person, PLACEMENTS[:4], box_of=loose_box)
    # (the box-centre mode found 1-4 % of the person in three of these four; the precision lost
    # is the desk beside the person at the same depth, inside the loose box)
    assert min(recalls) > 0.95, recalls
    assert np.mean(precisions) > 0.55, precisions


def test_misplaced_older_view_is_left_out(data):
    # The older views are placed through the world poses; when those jumped between a view and
    # the keyframe (a frame's estimate off and corrected later), the view disagrees with the
    # static scene everywhere and must not flag it.
    seq, poses, _, _ = data
    k, ref_k = 160, 157
    T_off = np.eye(4)
    T_off[:3, 3] = (0.03, -0.02, 0.10)  # 10 cm along the view's rays, a few cm sideways
    flagged = {}
    for fit in (0.0, 0.6):
        masker = make_masker(seq, mode="motion", motion_view_fit=fit)
        for j in (k - 40, k - 15, k - 5, ref_k):
            T = poses[j] @ T_off if j == k - 40 else poses[j]
            masker.combine(j, None, None, T, depth=seq[j].depth)
        moving = masker.motion(seq[ref_k], None, seq[k], inverse(poses[ref_k]) @ poses[k])
        flagged[fit] = moving.mean()
    assert flagged[0.0] > 0.01, flagged  # the misplaced view flags the static scene (1.5 %)
    assert flagged[0.6] < 0.003, flagged  # left out: what is left (0.2 %) is the keyframe's


class _FixedDetector:
    """Detects the same box with the same score on every call (a false detection on a static object)."""

    def __init__(self, box, score):
        self.box, self.score = box, score

    def detect(self, rgb):
        return [Detection(0, "person", self.score, self.box)]

    def dynamic(self, detections):
        return detections


def test_low_score_detection_of_a_static_object_is_released(box_texture):
    # A static box detected from the first frame on, at a low score: masked from its first frame,
    # it agrees with its own masked self in every later view, so the static test never sees it.
    # Released after release_frames frames of agreement; kept at a high score (a person standing
    # still) and with the release off.
    frames = [render_box_scene(t, box_texture, box_x0=-0.2, speed=0.0) for t in range(24)]
    cam = frames[0][3]
    ys, xs = np.nonzero(frames[0][1])
    box = (float(xs.min()) - 5, float(ys.min()) - 5, float(xs.max()) + 5, float(ys.max()) + 5)
    for score, release_frames, kept in ((0.3, 2, False), (0.8, 2, True), (0.3, 0, True)):
        cfg = DynSlamConfig()
        cfg.masking.mode = "semantic+motion"
        cfg.masking.release_frames = release_frames
        masker = Masker(cfg, cam, detector=_FixedDetector(box, score))
        out = run_masker(masker, frames, semantic=lambda i, f: masker.semantic(f).mask)
        recalls = [recall_precision(out[i], frames[i][1])[0] for i in range(8, 24)]
        if kept:
            assert min(recalls) > 0.9, (score, release_frames, recalls)
        else:
            assert max(o.mean() for o in out[8:]) < 0.01, [round(float(o.mean()), 3) for o in out]


def test_fast_resizes_give_the_same_pixels_as_cv2_resize(data):
    """The motion check's integer-factor shortcuts (rows repeated, the box filter's block means,
    every f-th pixel) equal cv2.resize pixel for pixel, and the masker's _small does too."""
    import cv2

    from dynslam.masking import _upsample

    seq = data[0]
    rng = np.random.default_rng(3)
    for h, w, f in [(96, 128, 5), (7, 13, 2), (24, 31, 3), (5, 9, 4)]:
        for dtype in (np.uint8, np.float32):
            a = (rng.random((h, w)) * 250).astype(dtype)
            assert np.array_equal(_upsample(a, (w * f, h * f)), cv2.resize(a, (w * f, h * f), interpolation=cv2.INTER_NEAREST))
    a = rng.integers(0, 2, (96, 128), dtype=np.uint8)  # not an integer factor: OpenCV's own resize
    assert np.array_equal(_upsample(a, (300, 200)), cv2.resize(a, (300, 200), interpolation=cv2.INTER_NEAREST))
    masker = Masker(DynSlamConfig(), seq.intrinsics)
    frame = seq[30]
    assert np.array_equal(masker._small(frame.rgb, nearest=False), cv2.resize(frame.rgb, (128, 96), interpolation=cv2.INTER_AREA))
    # The compiled block mean against OpenCV's area resize: odd factors, colour and gray, every
    # possible block sum reached (saturated blocks included).
    for f in (1, 3, 5, 7):
        shape = (12 * f, 16 * f)
        img = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
        img[:f, :f] = 255
        img[:f, f:2 * f] = 0
        small = type("M", (), {"_small_shape": (12, 16)})
        for a in (img, img[..., 0].copy()):
            assert np.array_equal(Masker._small(small, a, nearest=False), cv2.resize(a, (16, 12), interpolation=cv2.INTER_AREA)), f
    assert np.array_equal(masker._small(frame.depth, nearest=True), cv2.resize(frame.depth, (128, 96), interpolation=cv2.INTER_NEAREST))


def test_view_fit_kernel_gives_the_numpy_robust_scale():
    # The compiled robust-scale floor and fit against the NumPy formula they replaced: the same
    # float32 thresholds bit for bit (odd and even samples, ties, a constant sample).
    from dynslam.masking import _VIEW_FIT, _median

    rng = np.random.default_rng(11)
    for n_rv in (26, 27, 100, 101, 3072, 3073):
        for kind in ("normal", "ties", "constant"):
            rv = (rng.normal(0, 0.02, 4000) if kind == "normal" else rng.integers(-3, 4, 4000) * 0.01
                  if kind == "ties" else np.full(4000, 0.004)).astype(np.float32)
            r = rng.normal(0, 0.03, 5000).astype(np.float32)
            thr = rng.uniform(0.005, 0.05, 5000).astype(np.float32)
            valid, masked = rng.random(5000) < 0.8, rng.random(5000) < 0.1
            sample = rv[:n_rv]
            want = np.maximum(thr, np.float32(3.0 * (1.4826 * float(_median(np.abs(sample - _median(sample)))))))
            got = thr.copy()
            n_free, n_close = _VIEW_FIT(rv, n_rv, 3.0, r, got, valid, masked)
            assert np.array_equal(got, want), (n_rv, kind)
            free = valid & ~masked
            assert (n_free, n_close) == (int(free.sum()), int((free & (np.abs(r) < 0.5 * want)).sum()))


def test_dilate_in_a_window_gives_the_full_dilation():
    import cv2

    from dynslam.masking import _dilate

    rng = np.random.default_rng(5)
    for radius in (1, 2, 4):
        for y0, y1, x0, x1 in [(0, 30, 0, 40), (10, 47, 33, 64), (20, 21, 5, 6), (0, 0, 0, 0)]:
            m = np.zeros((48, 64), bool)
            m[y0:y1, x0:x1] = rng.random((y1 - y0, x1 - x0)) < 0.3
            m[y0:y1, x0] = y1 > y0 and x1 > x0  # set pixels on the window's border too
            full = cv2.dilate(m.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2))
            assert np.array_equal(_dilate(m, radius, (y0, y1, x0, x1)), full.astype(bool))
            assert np.array_equal(_dilate(m, radius), full.astype(bool))


def _desk_spill_frames(box_texture, speed):
    """The box scene with a static grey desk at the box's depth, and a semantic mask = the box plus
    the desk around it (a detection's depth segment spilled onto it)."""
    frames = []
    for t in range(16):
        frame, box, T, cam = render_box_scene(t, box_texture, speed=speed)
        v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
        X, Y = T[0, 3] + 1.2 * (u - cam.cx) / cam.fx, 1.2 * (v - cam.cy) / cam.fy
        desk = (Y >= 0.4) & (Y < 0.6) & (X >= -1.0) & (X < 1.0) & ~box  # static, at the box's depth
        frame.depth[desk] = 1.2
        grey = frame.rgb[..., 1].copy()
        frame.rgb[desk] = np.stack([grey, grey, grey], axis=-1)[desk]
        xs = np.nonzero(box.any(axis=0))[0]
        spill = desk.copy()
        spill[:, :max(xs.min() - 20, 0)] = False
        spill[:, xs.max() + 20:] = False
        frames.append((frame, box, T, cam, box | spill))
    return frames


def _desk_spill_scores(frames, option: str, value: float) -> np.ndarray:
    """Mean (recall, precision) over frames 8-15 of the motion masker with masking.<option> =
    value, the spilled box masks given as the semantic masks."""
    cfg = DynSlamConfig()
    cfg.masking.mode = "motion"
    setattr(cfg.masking, option, value)
    out = run_masker(Masker(cfg, frames[0][3]), [f[:4] for f in frames], semantic=lambda i, f: frames[i][4])
    return np.mean([recall_precision(out[i], frames[i][1]) for i in range(8, 16)], axis=0)


def test_semantic_seed_leaves_out_still_pixels(box_texture):
    # The desk spill agrees in depth with every earlier view (it is static) and is coloured like
    # the room: it seeds nothing; the moving box stays whole, and so does a box standing still
    # (it agrees with every view too, but is coloured like the movers).
    for speed in (0.02, 0.0):  # measured precision 0.850 -> 0.964 moving, 0.778 -> 0.965 standing; recall 1.0
        frames = _desk_spill_frames(box_texture, speed)
        (r0, p0), (r1, p1) = (_desk_spill_scores(frames, "motion_semantic_still", still) for still in (0.0, 1.0))
        assert p1 > 0.95 and p1 - p0 > 0.1, (speed, p0, p1)
        assert r1 > 0.95 and r1 > r0 - 0.02, (speed, r0, r1)


def test_semantic_seed_leaves_out_static_coloured_pixels(box_texture):
    # A detection's depth segment that spilled onto a static desk at the person's depth (the desk
    # is masked on every frame, so no earlier view ever verifies it static): the desk's colour is
    # the static scene's, so it seeds no moving region; the (reddish) box stays whole.
    frames = _desk_spill_frames(box_texture, 0.02)
    (r0, p0), (r1, p1) = (_desk_spill_scores(frames, "motion_semantic_colour", gate) for gate in (0.0, 0.5))
    assert p0 < 0.87 and p1 > 0.95 and p1 - p0 > 0.1, (p0, p1)  # measured 0.850 -> 0.967
    assert r1 > 0.95 and r1 > r0 - 0.02, (r0, r1)


def _look_away_frames(box_texture, speed: float, box_stays: bool = True):
    """48 frames: the box moves ``speed`` m per frame for 18 frames, then stands; it is seen for 16
    frames, the camera then pans 1.3 m right (the box leaves the view at frames 17-20) and back (it
    re-enters at 28-31). With ``box_stays`` False the box is gone when the camera comes back."""
    def cam_x(i):
        return 0.005 * i if i < 12 else 0.06 + 0.11 * min(i - 12, 36 - i) if i < 36 else 0.06 + 0.005 * (i - 36)

    frames = []
    for i in range(48):
        x0 = -0.3 + speed * min(i, 18) if box_stays or i < 24 else -3.0
        f, box, T, cam = render_box_scene(1, box_texture, box_x0=x0, speed=0.0, cam_speed=cam_x(i))
        frames.append((RGBDFrame(i, i / 30.0, f.rgb, f.depth), box, T, cam))
    return frames


def test_region_that_left_the_view_is_found_where_it_comes_back(box_texture):
    # Detected for 16 frames, out of view for 7: where it comes back no view has seen its place
    # unmasked and it no longer moves, so nothing flags it; its parked points seed it again (until
    # the track dies for want of evidence at 39). Without them it is missed until frame 41; where it
    # is gone, nothing is masked; a box that never moved (a static surface a detection swallowed:
    # its depth agrees with every view) is not parked.
    rendered = {}
    for speed, stays, park, found in ((0.01, True, 60, True), (0.01, True, 0, False), (0.01, False, 60, False),
                                      (0.0, True, 60, False)):
        if (speed, stays) not in rendered:
            rendered[(speed, stays)] = _look_away_frames(box_texture, speed, stays)
        frames = rendered[(speed, stays)]
        cfg = DynSlamConfig()
        cfg.masking.mode = "motion"
        cfg.masking.motion_park_frames = park
        out = run_masker(Masker(cfg, frames[0][3]), frames, semantic=lambda i, f: frames[i][1] if i < 16 else None)
        if not stays:
            assert max(o.mean() for o in out[24:]) < 0.005, [round(float(o.mean()), 4) for o in out]
            continue
        scores = [recall_precision(out[i], frames[i][1]) for i in range(28, 39)]
        if found:
            assert min(r for r, _ in scores) > 0.95 and min(p for _, p in scores) > 0.9, scores
        else:
            assert max(r for r, _ in scores) < 0.05, (speed, park, scores)
