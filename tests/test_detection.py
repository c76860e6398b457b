"""Detection: pre-processing, the three decoders, NMS, model loading errors, the real model.

The decoder tests run tiny ONNX models built here with the ``onnx`` helper API whose output is a
constant we choose (plus 0 x the input, so the input is used), so every decoded box is known.
"""

from __future__ import annotations

import numpy as np
import pytest

from dynslam.config import DetectionConfig
from dynslam.detection import (
    Detector,
    box_iou,
    decode_fastestv2,
    guess_format,
    nms,
    preprocess,
    read_names,
)
from dynslam.errors import ConfigError, DynSlamError, InputError


def constant_model(path, output: np.ndarray, input_hw=(320, 320), names=None, dynamic=False):
    """An ONNX model with input (1, 3, H, W) whose output is ``output`` (any shape).

    ``dynamic``: symbolic input and output dims, as Ultralytics' ``dynamic=True`` export writes.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    h, w = input_hw
    const = numpy_helper.from_array(output.astype(np.float32), name="const")
    nodes = [
        helper.make_node("ReduceMax", ["images"], ["m"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=numpy_helper.from_array(np.array(0.0, np.float32))),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["const", "m0"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes, "const_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT,
                                       ["batch", 3, "height", "width"] if dynamic else [1, 3, h, w])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT,
                                       ["batch", "c", "n"] if dynamic else list(output.shape))],
        initializer=[const],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if names is not None:
        entry = model.metadata_props.add()
        entry.key, entry.value = "names", repr(dict(enumerate(names)))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def make_cfg(model, **kw) -> DetectionConfig:
    cfg = DetectionConfig()
    cfg.model = str(model)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


NAMES3 = ["person", "dog", "chair"]


def v5_rows(n=40):
    """YOLOv5 rows (cx, cy, w, h, obj, c0, c1, c2) in 320x320 letterbox pixels; most rows are empty."""
    rows = np.zeros((n, 8), np.float32)
    rows[:, :4] = [10, 10, 4, 4]
    rows[0] = [100, 120, 40, 80, 0.9, 0.9, 0.1, 0.0]   # person, score 0.81
    rows[1] = [104, 122, 40, 80, 0.8, 0.9, 0.1, 0.0]   # same person, lower (0.72): suppressed by NMS
    rows[2] = [102, 121, 40, 80, 0.9, 0.1, 0.8, 0.0]   # a dog at the same place: other class, kept
    rows[3] = [250, 200, 20, 20, 0.3, 0.5, 0.0, 0.0]   # 0.15: below the threshold
    rows[4] = [280, 100, 60, 60, 0.7, 0.0, 0.0, 0.9]   # chair, 0.63
    return rows


def letterbox_to_image(cx, cy, w, h):
    # 640x480 into 320x320: scale 0.5, resized 320x240, padded 40 rows on top.
    return ((cx - w / 2) / 0.5, (cy - h / 2 - 40) / 0.5, (cx + w / 2) / 0.5, (cy + h / 2 - 40) / 0.5)


def test_yolov5_decoder_letterbox_and_nms(tmp_path):
    model = constant_model(tmp_path / "v5.onnx", v5_rows()[None], names=NAMES3)
    det = Detector(make_cfg(model, score_threshold=0.25, nms_threshold=0.45, dynamic_classes=["person", "dog"]))
    assert det.format == "yolov5" and det.input_size == (320, 320) and det.names == NAMES3
    found = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert [d.class_name for d in found] == ["person", "dog", "chair"]
    assert [round(d.score, 4) for d in found] == [0.81, 0.72, 0.63]
    np.testing.assert_allclose(found[0].box, letterbox_to_image(100, 120, 40, 80), atol=1e-3)
    np.testing.assert_allclose(found[2].box, letterbox_to_image(280, 100, 60, 60), atol=1e-3)
    assert [d.class_name for d in det.dynamic(found)] == ["person", "dog"]


def test_yolov8_decoder(tmp_path):
    rows = v5_rows()
    # YOLOv8: no objectness, columns (4 + C, N); put the v5 products in as class scores.
    cols = np.concatenate([rows[:, :4], rows[:, 5:] * rows[:, 4:5]], axis=1).T.copy()
    model = constant_model(tmp_path / "v8.onnx", cols[None], names=NAMES3)
    det = Detector(make_cfg(model, score_threshold=0.25))
    assert det.format == "yolov8"
    found = det.detect(np.zeros((480, 640, 3), np.uint8))
    assert [d.class_name for d in found] == ["person", "dog", "chair"]
    np.testing.assert_allclose([d.score for d in found], [0.81, 0.72, 0.63], atol=1e-6)
    np.testing.assert_allclose(found[1].box, letterbox_to_image(102, 121, 40, 80), atol=1e-3)
    # Lower NMS threshold: the dog overlaps the person but is another class, so it stays.
    det2 = Detector(make_cfg(model, score_threshold=0.25, nms_threshold=0.1))
    assert len(det2.detect(np.zeros((480, 640, 3), np.uint8))) == 3


def fastestv2_output(n_cls=2, size=352):
    cells = (size // 16) ** 2 + (size // 32) ** 2
    out = np.zeros((cells, 15 + n_cls), np.float32)
    # Stride-16 grid (22x22): cell x=5, y=7, anchor 2 (55.71 x 138.31), class 1.
    r = 7 * 22 + 5
    out[r, 8:12] = [0.5, 0.75, 0.5, 0.6]          # raw x, y, w, h of anchor 2
    out[r, 12 + 2] = 0.9                          # its objectness
    out[r, 15 + 1] = 0.8                          # class 1 score -> 0.72
    # Stride-32 grid (11x11), after the 484 stride-16 cells: x=9, y=2, anchor 0 (126.91 x 78.23).
    r2 = 484 + 2 * 11 + 9
    out[r2, 0:4] = [0.25, 0.5, 0.4, 0.5]
    out[r2, 12] = 0.5
    out[r2, 15 + 0] = 0.9                         # class 0 -> 0.45
    return out


def expected_fastestv2():
    # xy = (2v - 0.5 + cell) * stride, wh = (2v)^2 * anchor (in 352x352 input pixels).
    cx, cy = (2 * 0.5 - 0.5 + 5) * 16, (2 * 0.75 - 0.5 + 7) * 16
    w, h = (2 * 0.5) ** 2 * 55.71, (2 * 0.6) ** 2 * 138.31
    a = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
    cx, cy = (2 * 0.25 - 0.5 + 9) * 32, (2 * 0.5 - 0.5 + 2) * 32
    w, h = (2 * 0.4) ** 2 * 126.91, (2 * 0.5) ** 2 * 78.23
    b = (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)
    return a, b


def test_fastestv2_decoder_known_cells():
    boxes, scores, classes = decode_fastestv2(fastestv2_output(), (352, 352), 0.3)
    order = np.argsort(-scores)
    a, b = expected_fastestv2()
    np.testing.assert_allclose(scores[order], [0.72, 0.45], atol=1e-6)
    assert list(classes[order]) == [1, 0]
    np.testing.assert_allclose(boxes[order[0]], a, atol=1e-3)
    np.testing.assert_allclose(boxes[order[1]], b, atol=1e-3)


def test_fastestv2_model_plain_resize(tmp_path):
    model = constant_model(tmp_path / "f2.onnx", fastestv2_output(), input_hw=(352, 352))
    (tmp_path / "coco.names").write_text("person\nbicycle\n")
    det = Detector(make_cfg(model, score_threshold=0.3))
    assert det.format == "fastestv2" and det.names == ["person", "bicycle"]
    found = det.detect(np.zeros((480, 640, 3), np.uint8))
    a, b = expected_fastestv2()
    sx, sy = 640 / 352, 480 / 352  # plain resize: each axis scaled on its own
    np.testing.assert_allclose(found[0].box, (a[0] * sx, a[1] * sy, a[2] * sx, a[3] * sy), atol=1e-3)
    assert found[0].class_name == "bicycle" and found[1].class_name == "person"


def test_guess_format_from_shapes():
    assert guess_format((605, 95), (352, 352)) == "fastestv2"
    assert guess_format((1, 25200, 85), (640, 640)) == "yolov5"
    assert guess_format((1, 84, 8400), (640, 640)) == "yolov8"
    assert guess_format((1, 10), (640, 640)) == ""
    assert guess_format((600, 95), (352, 352)) == ""


def test_preprocess_letterbox_round_trip(rng):
    img = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    blob, lb = preprocess(img, (320, 320), letterbox=True, bgr=False)
    assert blob.shape == (1, 3, 320, 320) and blob.dtype == np.float32
    assert blob.min() >= 0.0 and blob.max() <= 1.0
    np.testing.assert_allclose(blob[0, :, :40], 114 / 255, atol=1e-6)  # grey padding rows
    boxes = np.array([[0.0, 40.0, 320.0, 280.0]])  # the whole letterboxed image
    np.testing.assert_allclose(lb.to_image(boxes), [[0, 0, 640, 480]], atol=1e-9)
    blob_bgr, _ = preprocess(img, (320, 320), letterbox=False, bgr=True)
    blob_rgb, _ = preprocess(img, (320, 320), letterbox=False, bgr=False)
    np.testing.assert_array_equal(blob_bgr[0, 0], blob_rgb[0, 2])


def test_nms_against_brute_force(rng):
    boxes = np.concatenate([rng.uniform(0, 100, (60, 2)), np.zeros((60, 2))], axis=1)
    boxes[:, 2:] = boxes[:, :2] + rng.uniform(10, 40, (60, 2))
    scores = rng.uniform(0, 1, 60)
    classes = rng.integers(0, 2, 60)
    keep = nms(boxes, scores, classes, 0.4)
    kept = set(keep.tolist())
    for i in range(60):
        same = [j for j in kept if classes[j] == classes[i] and j != i]
        over = [j for j in same if box_iou(boxes[i], boxes[j][None])[0] > 0.4]
        if i in kept:
            assert all(scores[j] < scores[i] for j in over) or not over
        else:
            # A dropped box overlaps a kept, better box of its class.
            assert any(scores[j] > scores[i] for j in over)


def test_missing_and_corrupt_model(tmp_path):
    with pytest.raises(InputError, match="missing.onnx.*not found"):
        Detector(make_cfg(tmp_path / "missing.onnx"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf \x00\x01\x02" * 10)
    with pytest.raises(InputError, match="bad.onnx.*not a loadable ONNX model"):
        Detector(make_cfg(bad))
    with pytest.raises(ConfigError, match="detection.model"):
        Detector(make_cfg(""))


def test_unknown_dynamic_class_and_names_file(tmp_path):
    model = constant_model(tmp_path / "v5.onnx", v5_rows()[None], names=NAMES3)
    with pytest.raises(ConfigError, match="detection.dynamic_classes.*'unicorn'"):
        Detector(make_cfg(model, dynamic_classes=["person", "unicorn"]))
    names = tmp_path / "my.names"
    names.write_text("walker\nbarker\n")
    with pytest.raises(InputError, match="my.names.*2 class names.*3 classes"):
        Detector(make_cfg(model, names=str(names)))
    names.write_text("walker\nbarker\nsitter\n\n")
    det = Detector(make_cfg(model, names=str(names), dynamic_classes=["barker"]))
    assert det.names == ["walker", "barker", "sitter"] and det.dynamic_ids == {1}
    with pytest.raises(InputError, match="nope.names"):
        read_names(str(tmp_path / "nope.names"))


def test_format_mismatch_is_an_error(tmp_path):
    model = constant_model(tmp_path / "v5.onnx", v5_rows()[None], names=NAMES3)
    with pytest.raises(DynSlamError, match="yolov8.*looks like yolov5"):
        Detector(make_cfg(model, format="yolov8"))


def test_real_fastestv2_finds_the_person(shared):
    import cv2

    model = shared("models", "yolo_fastestv2_onnx", "yolo-fastestv2_352.onnx")
    image = cv2.imread(str(shared("models", "person_test.jpg")))[..., ::-1].copy()
    det = Detector(make_cfg(model))
    assert det.format == "fastestv2" and det.num_classes == 80
    people = det.dynamic(det.detect(image))
    assert len(people) == 1 and people[0].score > 0.6
    # people/person_01.png is this person cut out of this image: template matching put its top-left
    # corner at (181, 93); its alpha covers x 192..274, y 99..327 (the dog hides the legs).
    truth = np.array([192.0, 99.0, 274.0, 327.0])
    assert box_iou(truth, np.array([people[0].box]))[0] > 0.6
    names = {d.class_name for d in det.detect(image)}
    assert {"person", "dog"} <= names


def test_dynamic_shape_export_uses_input_size(tmp_path):
    model = constant_model(tmp_path / "v5dyn.onnx", v5_rows()[None], names=NAMES3, dynamic=True)
    det = Detector(make_cfg(model, input_size=320))
    assert det.input_size == (320, 320) and det.format == "yolov5"  # format from a trial run's output
    found = det.detect(np.zeros((480, 640, 3), np.uint8))
    np.testing.assert_allclose(found[0].box, letterbox_to_image(100, 120, 40, 80), atol=1e-3)
    assert Detector(make_cfg(model)).input_size == (640, 640)  # Ultralytics' default when not given
