"""ONNX YOLO object detection -> list[Detection].

Three output layouts are decoded (``detection.format``, or ``auto`` from the output shapes):

- ``fastestv2``: Yolo-FastestV2 (dog-qiuqiu) as exported by hpc203, one output (cells, 12 + 3 + C):
  per cell 3 anchors x (x, y, w, h) raw, then 3 objectness values, then C class scores (already
  sigmoids), the cells of the stride-16 grid first, then the stride-32 grid. Plain resize to the
  square input, BGR, scaled by 1/255. Box: xy = (2v - 0.5 + cell) * stride, wh = (2v)^2 * anchor;
  score = class * objectness (as the Yolo-FastestV2 reference post-processing).
- ``yolov5``: Ultralytics YOLOv5 export, (1, N, 5 + C) rows (cx, cy, w, h, objectness, classes) in
  input pixels; letterbox (aspect kept, grey 114 padding), RGB, 1/255; score = class * objectness.
- ``yolov8``: Ultralytics YOLOv8/v11 export, (1, 4 + C, N) columns (cx, cy, w, h, classes), no
  objectness; same letterbox pre-processing as yolov5.

After decoding: score threshold, per-class greedy NMS (IoU > ``nms_threshold`` suppressed), boxes
mapped back to the input image and clipped. ``Detector.detect`` keeps no per-call state, so one
Detector may serve several threads (onnxruntime sessions allow concurrent ``run`` calls and release
the GIL).

Model paths: ``detection.model`` may use ``~`` and ``$VARS``; a relative path is resolved against the
current working directory (the config loader does not remember where a YAML file was), so
``configs/semantic.yaml`` works when dynslam runs from the repository root.
"""

from __future__ import annotations

import ast
import os
from dataclasses import dataclass

import numpy as np

from dynslam.errors import ConfigError, InputError
from dynslam.types import Detection

# Yolo-FastestV2 COCO anchors (w, h in input pixels), three per output stride.
FASTESTV2_STRIDES = (16, 32)
FASTESTV2_ANCHORS = (
    ((12.64, 19.39), (37.88, 51.48), (55.71, 138.31)),
    ((126.91, 78.23), (131.57, 214.55), (279.92, 258.87)),
)

# Ultralytics pads letterboxed images with this grey.
_LETTERBOX_FILL = 114


# The 80 COCO class names in the order the Darknet/Ultralytics COCO models use.
COCO_NAMES = (
    "person", "bicycle", "car", "motorbike", "aeroplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "sofa",
    "pottedplant", "bed", "diningtable", "toilet", "tvmonitor", "laptop", "mouse", "remote", "keyboard",
    "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)


# ---- pre-processing ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the network input: input = image * scale + (pad_x, pad_y)."""

    scale_x: float
    scale_y: float
    pad_x: float
    pad_y: float

    def to_image(self, boxes: np.ndarray) -> np.ndarray:
        """Map (N, 4) x0 y0 x1 y1 boxes from network-input pixels back to image pixels."""
        out = boxes.astype(np.float64).copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.scale_x
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.scale_y
        return out


def preprocess(rgb: np.ndarray, size: tuple[int, int], letterbox: bool, bgr: bool) -> tuple[np.ndarray, Letterbox]:
    """HxWx3 uint8 RGB -> (1, 3, h, w) float32 blob in [0, 1] and the mapping back.

    ``size`` is (width, height) of the network input. ``letterbox`` keeps the aspect ratio and pads
    with grey (Ultralytics); otherwise the image is stretched (Yolo-FastestV2's own demo).
    """
    import cv2

    in_w, in_h = size
    h, w = rgb.shape[:2]
    if letterbox:
        r = min(in_w / w, in_h / h)
        new_w, new_h = int(round(w * r)), int(round(h * r))
        resized = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
        pad_x, pad_y = (in_w - new_w) // 2, (in_h - new_h) // 2
        img = np.full((in_h, in_w, 3), _LETTERBOX_FILL, np.uint8)
        img[pad_y:pad_y + new_h, pad_x:pad_x + new_w] = resized
        lb = Letterbox(new_w / w, new_h / h, float(pad_x), float(pad_y))
    else:
        img = cv2.resize(rgb, (in_w, in_h), interpolation=cv2.INTER_LINEAR)
        lb = Letterbox(in_w / w, in_h / h, 0.0, 0.0)
    # Planes split by OpenCV and scaled straight into the blob: the same values as transposing
    # and converting the interleaved image, 2.4x cheaper.
    planes = cv2.split(img)
    if bgr:
        planes = planes[::-1]
    blob = np.empty((1, 3, in_h, in_w), np.float32)
    for c, plane in enumerate(planes):
        np.multiply(plane, np.float32(1.0 / 255.0), out=blob[0, c])
    return blob, lb


# ---- decoders: raw output -> (boxes x0 y0 x1 y1 in input pixels, scores, class ids) -------------

def _cxcywh_to_xyxy(b: np.ndarray) -> np.ndarray:
    out = np.empty_like(b)
    out[:, 0] = b[:, 0] - 0.5 * b[:, 2]
    out[:, 1] = b[:, 1] - 0.5 * b[:, 3]
    out[:, 2] = b[:, 0] + 0.5 * b[:, 2]
    out[:, 3] = b[:, 1] + 0.5 * b[:, 3]
    return out


def _best_class(scores: np.ndarray, threshold: float):
    """Per row the best class and its score; rows below ``threshold`` dropped. Returns (rows, score, cls)."""
    cls = np.argmax(scores, axis=1)
    best = scores[np.arange(scores.shape[0]), cls]
    keep = np.nonzero(best >= threshold)[0]
    return keep, best[keep], cls[keep]


def fastestv2_grids(input_size: tuple[int, int]) -> list[tuple[int, int, int]]:
    """(stride, grid width, grid height) of the Yolo-FastestV2 heads for an input (w, h)."""
    w, h = input_size
    return [(s, w // s, h // s) for s in FASTESTV2_STRIDES]


def decode_fastestv2(out: np.ndarray, input_size: tuple[int, int], threshold: float):
    """Decode a Yolo-FastestV2 output (cells, 15 + C); see the module docstring for the layout."""
    out = np.asarray(out, dtype=np.float32).reshape(-1, out.shape[-1])
    n_cls = out.shape[1] - 15
    grids = fastestv2_grids(input_size)
    if n_cls < 1 or sum(gw * gh for _, gw, gh in grids) != out.shape[0]:
        raise ValueError(f"output {out.shape} does not match Yolo-FastestV2 grids {grids}")
    boxes, scores, classes = [], [], []
    row0 = 0
    for (stride, gw, gh), anchors in zip(grids, FASTESTV2_ANCHORS):
        block = out[row0:row0 + gw * gh]
        row0 += gw * gh
        cls_scores = block[:, 15:]
        # The best class of a cell is the same for its three anchors (score = class * objectness):
        # found once, and only the cells above the threshold are decoded.
        cls = np.argmax(cls_scores, axis=1)
        cls_best = cls_scores[np.arange(cls_scores.shape[0]), cls]
        for a, (aw, ah) in enumerate(anchors):
            best = cls_best * block[:, 12 + a]
            keep = np.nonzero(best >= threshold)[0]
            if keep.size == 0:
                continue
            # Rows run over the grid row-major (y outer, x inner), as the export flattens (H, W).
            gy, gx = np.divmod(keep, gw)
            v = block[keep, 4 * a:4 * a + 4]
            cx = (v[:, 0] * 2.0 - 0.5 + gx) * stride
            cy = (v[:, 1] * 2.0 - 0.5 + gy) * stride
            bw = (v[:, 2] * 2.0) ** 2 * aw
            bh = (v[:, 3] * 2.0) ** 2 * ah
            boxes.append(_cxcywh_to_xyxy(np.stack([cx, cy, bw, bh], axis=1)))
            scores.append(best[keep])
            classes.append(cls[keep])
    return _concat(boxes, scores, classes)


def decode_yolov5(out: np.ndarray, threshold: float):
    """Decode an Ultralytics YOLOv5 output (1, N, 5 + C): cx cy w h (input pixels), obj, classes."""
    rows = np.asarray(out, dtype=np.float32).reshape(-1, out.shape[-1])
    if rows.shape[1] < 6:
        raise ValueError(f"YOLOv5 rows need 5 + classes values, got {rows.shape[1]}")
    pre = np.nonzero(rows[:, 4] >= threshold)[0]  # score <= objectness: a cheap first cut
    rows = rows[pre]
    keep, best, cls = _best_class(rows[:, 5:] * rows[:, 4:5], threshold)
    return _cxcywh_to_xyxy(rows[keep, :4]).astype(np.float64), best, cls


def decode_yolov8(out: np.ndarray, threshold: float):
    """Decode an Ultralytics YOLOv8 output (1, 4 + C, N): cx cy w h (input pixels), classes."""
    cols = np.asarray(out, dtype=np.float32).reshape(out.shape[-2], out.shape[-1])
    if cols.shape[0] < 5:
        raise ValueError(f"YOLOv8 columns need 4 + classes values, got {cols.shape[0]}")
    rows = cols.T
    keep, best, cls = _best_class(rows[:, 4:], threshold)
    return _cxcywh_to_xyxy(rows[keep, :4]).astype(np.float64), best, cls


def _concat(boxes, scores, classes):
    if not boxes:
        return np.zeros((0, 4)), np.zeros(0, np.float32), np.zeros(0, np.int64)
    return (np.concatenate(boxes).astype(np.float64), np.concatenate(scores),
            np.concatenate(classes).astype(np.int64))


def guess_format(output_shape: tuple[int, ...], input_size: tuple[int, int]) -> str:
    """Which decoder an output shape belongs to, or '' if none fits.

    Yolo-FastestV2 has a 2-D output whose row count is the two grids' cell count. Ultralytics
    exports are (1, A, B): many more candidate boxes than values per box, so rows (N, 5 + C) are
    YOLOv5 and columns ((4 + C), N) are YOLOv8.
    """
    shape = tuple(int(s) for s in output_shape)
    if len(shape) == 2 and shape[1] > 15:
        cells = sum(gw * gh for _, gw, gh in fastestv2_grids(input_size))
        if shape[0] == cells:
            return "fastestv2"
    if len(shape) == 3 and shape[0] == 1:
        a, b = shape[1], shape[2]
        if a > b and b >= 6:
            return "yolov5"
        if b > a and a >= 5:
            return "yolov8"
    return ""


def classes_in_output(fmt: str, output_shape: tuple[int, ...]) -> int:
    if fmt == "fastestv2":
        return int(output_shape[-1]) - 15
    if fmt == "yolov5":
        return int(output_shape[-1]) - 5
    return int(output_shape[-2]) - 4


# ---- non-maximum suppression -------------------------------------------------------------------

def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one x0 y0 x1 y1 box with each of (N, 4) boxes."""
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[2], boxes[:, 2])
    y1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-12)


def nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy per-class NMS: indices kept, best score first.

    A box is dropped when its IoU with a higher-scoring kept box of the same class exceeds
    ``iou_threshold``.
    """
    order = np.argsort(-scores, kind="stable")
    kept = []
    suppressed = np.zeros(len(order), bool)
    for pos, i in enumerate(order):
        if suppressed[pos]:
            continue
        kept.append(int(i))
        rest = order[pos + 1:]
        same = classes[rest] == classes[i]
        over = box_iou(boxes[i], boxes[rest]) > iou_threshold
        suppressed[pos + 1:] |= same & over
    return np.array(kept, dtype=np.int64)


# ---- class names -----------------------------------------------------------------------------

def read_names(path: str) -> list[str]:
    """A names file: one class name per line (blank lines at the end ignored)."""
    try:
        with open(path, encoding="utf-8") as fh:
            names = [line.strip() for line in fh.read().splitlines()]
    except FileNotFoundError:
        raise InputError(path, "class names file not found (detection.names; one name per line)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read class names ({getattr(exc, 'strerror', None) or exc})") from None
    while names and not names[-1]:
        names.pop()
    if not names or any(not n for n in names):
        raise InputError(path, "expected one non-empty class name per line")
    return names


def _names_from_metadata(session) -> list[str] | None:
    """Ultralytics exports store ``names`` as a dict literal {0: 'person', ...} in the metadata."""
    try:
        raw = session.get_modelmeta().custom_metadata_map.get("names")
    except Exception:  # metadata is optional; any failure simply means "not there"
        return None
    if not raw:
        return None
    try:
        table = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(table, dict) and table and all(isinstance(k, int) for k in table):
        return [str(table.get(i, f"class{i}")) for i in range(max(table) + 1)]
    if isinstance(table, (list, tuple)):
        return [str(n) for n in table]
    return None


def resolve_model_path(path: str) -> str:
    """``~`` and ``$VARS`` expanded; relative paths are relative to the working directory."""
    return os.path.abspath(os.path.expandvars(os.path.expanduser(path)))


# ---- the detector ----------------------------------------------------------------------------

class Detector:
    """A YOLO ONNX model with its decoder and class names (built from DetectionConfig).

    ``detect(rgb)`` returns every detection above the score threshold after NMS;
    ``dynamic(detections)`` keeps those of ``detection.dynamic_classes``.
    """

    def __init__(self, cfg):
        import onnxruntime as ort

        self.cfg = cfg
        if not cfg.model:
            raise ConfigError("config key detection.model: no model given (a YOLO ONNX file is needed "
                              "for semantic masking)")
        self.model_path = resolve_model_path(cfg.model)
        if os.path.isdir(self.model_path):
            raise InputError(self.model_path, "detection.model: is a folder, expected an ONNX model file in it "
                                              "(e.g. yolo-fastestv2_352.onnx)")
        if not os.path.isfile(self.model_path):
            raise InputError(self.model_path, "detection.model: ONNX model file not found (relative paths "
                                              "are resolved against the working directory)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(cfg.threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(self.model_path, sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for corrupt or unsupported files
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(self.model_path, f"detection.model: not a loadable ONNX model ({first[:200]})") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise InputError(self.model_path, "detection.model: expected one image input (1, 3, H, W)")
        self.input_name = inputs[0].name
        self.input_size = self._input_size(inputs[0].shape)
        self.output_name = self.session.get_outputs()[0].name
        out_shape = self._output_shape()
        guessed = guess_format(out_shape, self.input_size)
        self.format = cfg.format if cfg.format != "auto" else guessed
        if not self.format:
            raise InputError(self.model_path, f"detection.format auto: output shape {out_shape} matches no "
                                              "known layout (fastestv2 (cells, 15+C), yolov5 (1, N, 5+C), "
                                              "yolov8 (1, 4+C, N)); set detection.format")
        if cfg.format != "auto" and guessed and guessed != cfg.format:
            raise InputError(self.model_path, f"detection.format {cfg.format}: output shape {out_shape} "
                                              f"looks like {guessed}")
        self.num_classes = classes_in_output(self.format, out_shape)
        self.names = self._class_names()
        unknown = [c for c in cfg.dynamic_classes if c not in self.names]
        if unknown:
            raise ConfigError(f"config key detection.dynamic_classes: unknown class name(s) "
                              f"{', '.join(map(repr, unknown))} for model {self.model_path} "
                              f"(names from {self.names_source}; e.g. {', '.join(self.names[:5])})")
        self.dynamic_ids = frozenset(self.names.index(c) for c in cfg.dynamic_classes)

    def _input_size(self, shape) -> tuple[int, int]:
        h, w = shape[2], shape[3]
        fixed = isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0
        if self.cfg.input_size:
            if fixed and (h, w) != (self.cfg.input_size, self.cfg.input_size):
                raise ConfigError(f"config key detection.input_size: {self.cfg.input_size}, but model "
                                  f"{self.model_path} takes a fixed {w}x{h} input")
            return int(self.cfg.input_size), int(self.cfg.input_size)
        if fixed:
            return int(w), int(h)
        return 640, 640  # Ultralytics' export default for dynamic-shape models

    def _output_shape(self) -> tuple[int, ...]:
        shape = self.session.get_outputs()[0].shape
        if all(isinstance(s, int) and s > 0 for s in shape):
            return tuple(shape)
        # Dynamic output dims: run once on a blank input to see the real shape.
        w, h = self.input_size
        out = self.session.run([self.output_name], {self.input_name: np.zeros((1, 3, h, w), np.float32)})[0]
        return tuple(out.shape)

    def _class_names(self) -> list[str]:
        if self.cfg.names:
            path = resolve_model_path(self.cfg.names)
            names, self.names_source = read_names(path), path
        else:
            beside = os.path.join(os.path.dirname(self.model_path), "coco.names")
            meta = _names_from_metadata(self.session)
            if meta:
                names, self.names_source = meta, "the model's metadata"
            elif os.path.isfile(beside):
                names, self.names_source = read_names(beside), beside
            else:
                names, self.names_source = list(COCO_NAMES), "the built-in COCO list"
        if len(names) < self.num_classes:
            raise InputError(self.names_source, f"{len(names)} class names, but model {self.model_path} "
                                                f"has {self.num_classes} classes")
        return names[:self.num_classes]

    def detect(self, rgb: np.ndarray) -> list[Detection]:
        """All detections in an HxWx3 uint8 RGB image, best score first."""
        letterbox = self.format in ("yolov5", "yolov8")
        blob, lb = preprocess(rgb, self.input_size, letterbox=letterbox, bgr=self.format == "fastestv2")
        out = self.session.run([self.output_name], {self.input_name: blob})[0]
        thr = float(self.cfg.score_threshold)
        if self.format == "fastestv2":
            boxes, scores, classes = decode_fastestv2(out, self.input_size, thr)
        elif self.format == "yolov5":
            boxes, scores, classes = decode_yolov5(out, thr)
        else:
            boxes, scores, classes = decode_yolov8(out, thr)
        if boxes.shape[0] == 0:
            return []
        keep = nms(boxes, scores, classes, float(self.cfg.nms_threshold))
        boxes = lb.to_image(boxes[keep])
        h, w = rgb.shape[:2]
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, w)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, h)
        result = []
        for b, s, c in zip(boxes, scores[keep], classes[keep]):
            if b[2] - b[0] < 1.0 or b[3] - b[1] < 1.0:
                continue  # clipped to nothing: the box lay outside the image
            result.append(Detection(int(c), self.names[int(c)], float(s), (float(b[0]), float(b[1]),
                                                                           float(b[2]), float(b[3]))))
        return result

    def dynamic(self, detections: list[Detection]) -> list[Detection]:
        return [d for d in detections if d.class_id in self.dynamic_ids]
