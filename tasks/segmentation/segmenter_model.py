"""The ``model`` segmenter: a YOLO instance-segmentation ONNX export run on the CPU by onnxruntime.

Why this format: torchvision (Mask R-CNN) does not install beside torch 2.13 here, while an ONNX
graph needs only onnxruntime. The YOLO instance-segmentation exports are the most widely
published ones, single fixed-size graphs with no custom operators, so any of their checkpoints
(COCO-trained or fine-tuned with another class list and a matching class map) loads here.
Weights are read only from the path the user gives (``segmenter.path``); nothing is downloaded.
How to make each export: docs/segmenter_exports.md.

The exports' contract (``nm`` = 32 mask coefficients, ``nc`` classes, ``A`` anchors):

* input ``images`` (1, 3, S_h, S_w) float32 RGB in [0, 1], the frame letterboxed: scaled by
  r = min(S_h / H, S_w / W) (bilinear), centred, padded with grey 114;
* the 3-D output, in one of two layouts (:data:`LAYOUTS`), found from the output shapes or set
  with ``segmenter.layout``:

  - ``v8`` (YOLOv8-seg / YOLO11-seg, ``yolo export model=yolo11n-seg.pt format=onnx``):
    (1, 4 + nc + nm, A), per anchor the box (cx, cy, w, h) in input pixels, nc class scores
    (already sigmoid), nm mask coefficients;
  - ``v5`` (YOLOv5-seg / YOLOv7-seg, ``python export.py --weights yolov5s-seg.pt --include onnx``):
    (1, A, 5 + nc + nm), per anchor the box (cx, cy, w, h) in input pixels, the objectness, nc class
    probabilities, nm mask coefficients; a class's score is objectness x class probability
    (YOLOv5's ``non_max_suppression``);

* the 4-D output (1, nm, m_h, m_w): mask prototypes (m = S / 4).

Decoding, as Ultralytics' predictor does: a detection's score is its best class score; scores
<= ``score_threshold`` are dropped; class-aware greedy NMS at ``iou_threshold`` (Ultralytics'
default 0.7), at most ``max_detections`` kept by decreasing score; mask = sigmoid(coefficients @
prototypes), resampled bilinearly straight from prototype resolution onto the frame's pixels
through the letterbox (one resampling instead of Ultralytics' two: the same map up to
interpolation), cropped to the box (pixel columns x1 <= c < x2, Ultralytics' ``crop_mask``) and
thresholded at ``mask_threshold``. YOLOv5's own NMS also multiplies the mask coefficients by the
objectness; that scales the logit and keeps its sign, so at mask_threshold 0.5 the masks are the
same, and here both layouts read the coefficients as they are (one network exported in both
layouts decodes to the same result). Overlaps go to the higher score. The model's class index is
mapped to NYU40 by a CSV (``tasks/segmentation/data/coco_to_nyu40.csv`` by default, see its ``why`` column);
detections of classes mapped to 0 still occlude what lies behind them, then their pixels are
unlabelled. Detection ids 1..K follow decreasing score; a detection's probability is its score,
and so is every pixel of it in the probability map.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from tasks.segmentation.segmenter_interface import SegmentationResult, empty_result

VERSION = "1"

DEFAULT_CLASS_MAP = Path(__file__).resolve().parent / "data" / "coco_to_nyu40.csv"
LETTERBOX_GREY = 114
NMS_CLASS_OFFSET = 7680.0  # Ultralytics' max_wh: shifts each class's boxes apart for class-aware NMS
LAYOUTS = {  # the 3-D output's layouts read, by name
    "v8": "(1, 4+nc+nm, A) (YOLOv8-seg / YOLO11-seg: box cx,cy,w,h, nc class scores, nm coefficients)",
    "v5": "(1, A, 5+nc+nm) (YOLOv5-seg / YOLOv7-seg: box cx,cy,w,h, objectness, nc class scores, nm coefficients)",
}
LAYOUT_CHOICES = ("auto", *LAYOUTS)


@dataclass(frozen=True)
class ModelParams:
    path: str
    class_map: Optional[str] = None  # CSV model_index -> nyu40_id; None = DEFAULT_CLASS_MAP
    score_threshold: float = 0.25
    iou_threshold: float = 0.7
    mask_threshold: float = 0.5
    input_size: Optional[int | Sequence[int]] = 640  # S or (S_h, S_w); None = the model's static size
    max_detections: int = 100
    threads: int = 1  # onnxruntime intra-op threads (the machine's cores are shared)
    layout: str = "auto"  # "v8" | "v5" | "auto" = found from the output shapes (LAYOUTS)

    def __post_init__(self):
        if self.layout not in LAYOUT_CHOICES:
            raise ValueError(f"segmenter.layout={self.layout!r}: expected one of {', '.join(LAYOUT_CHOICES)}")


@dataclass(frozen=True)
class Letterbox:
    """Frame (H, W) -> input (S_h, S_w): x_in = r x + left, y_in = r y + top (pixel edges)."""

    height: int
    width: int
    input_h: int
    input_w: int
    r: float
    top: int
    left: int
    new_h: int
    new_w: int


def letterbox_geometry(height: int, width: int, input_h: int, input_w: int) -> Letterbox:
    """Ultralytics' ``LetterBox(auto=False, center=True)`` arithmetic."""
    r = min(input_h / height, input_w / width)
    new_w, new_h = int(round(width * r)), int(round(height * r))
    dw, dh = (input_w - new_w) / 2, (input_h - new_h) / 2
    return Letterbox(height, width, input_h, input_w, r, int(round(dh - 0.1)), int(round(dw - 0.1)), new_h, new_w)


def letterbox_image(rgb: np.ndarray, lb: Letterbox) -> np.ndarray:
    """(1, 3, S_h, S_w) float32 input tensor of an (H, W, 3) uint8 RGB frame."""
    img = rgb if (lb.new_h, lb.new_w) == rgb.shape[:2] else cv2.resize(rgb, (lb.new_w, lb.new_h), interpolation=cv2.INTER_LINEAR)
    out = np.full((lb.input_h, lb.input_w, 3), LETTERBOX_GREY, np.uint8)
    out[lb.top:lb.top + lb.new_h, lb.left:lb.left + lb.new_w] = img
    return np.ascontiguousarray(out.transpose(2, 0, 1)[None], np.float32) / 255.0


def read_class_map(path=None) -> np.ndarray:
    """(nc,) int64 NYU40 id per model class index from a CSV with columns model_index, nyu40_id."""
    path = Path(path) if path else DEFAULT_CLASS_MAP
    if not path.is_file():
        raise FileNotFoundError(f"segmenter.class_map={path}: no such file")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    try:
        pairs = {int(r["model_index"]): int(r["nyu40_id"]) for r in rows}
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"segmenter.class_map={path}: needs integer columns model_index and nyu40_id ({e})") from e
    n = len(pairs)
    if sorted(pairs) != list(range(n)) or any(not 0 <= v <= 40 for v in pairs.values()):
        raise ValueError(f"segmenter.class_map={path}: model_index must run 0..{n - 1} once each, nyu40_id lie in 0..40")
    return np.array([pairs[i] for i in range(n)], np.int64)


def _layouts_read(nc, nm=None) -> str:
    nm = "nm (32 in the YOLO exports)" if nm is None else f"nm = {nm}"
    return "; ".join(f"{k} {v}" for k, v in LAYOUTS.items()) + f", with {nm} from the prototypes (1, nm, m_h, m_w) and nc = {nc} from the class map"


def find_layout(output0_shape, output1_shape, nc: int, layout: str = "auto") -> str:
    """``"v8"`` or ``"v5"``: how to read a YOLO-seg export's 3-D output, from the shapes of its
    3-D output and 4-D prototypes and the class map's length ``nc``; ``layout`` other than
    ``"auto"`` is checked against the shapes. Raises ValueError naming the shapes otherwise."""
    s0, s1 = tuple(output0_shape), tuple(output1_shape)
    found = f"found output0 {s0} and prototypes {s1}"
    if layout not in LAYOUT_CHOICES:
        raise ValueError(f"segmenter.layout={layout!r}: expected one of {', '.join(LAYOUT_CHOICES)}")
    if len(s0) != 3 or len(s1) != 4 or s0[0] != 1 or s1[0] != 1:
        raise ValueError(f"not a YOLO-seg output layout: {found}; the layouts read are {_layouts_read(nc)}")
    nm = int(s1[1])
    fits = {"v8": s0[1] == 4 + nc + nm, "v5": s0[2] == 5 + nc + nm}
    if layout != "auto":
        if not fits[layout]:
            raise ValueError(f"segmenter.layout={layout} reads output0 as {LAYOUTS[layout]} with nc = {nc} (class map) "
                             f"and nm = {nm} (prototypes), but {found}; the layouts read are {_layouts_read(nc, nm)}")
        return layout
    matched = [k for k, ok in fits.items() if ok]
    if len(matched) == 1:
        return matched[0]
    if matched:  # (1, 4+nc+nm, 5+nc+nm): either layout, by its anchor count alone
        raise ValueError(f"{found}: both layouts fit ({_layouts_read(nc, nm)}); set segmenter.layout=v8 or v5")
    # Neither fits the class map: say how many classes the shapes imply, reading the longer axis
    # as the anchors as in every real export (a fine-tuned model needs its own class map).
    k, n = ("v8", s0[1] - 4 - nm) if s0[2] > s0[1] else ("v5", s0[2] - 5 - nm)
    hint = (f" (read as {k} it would have {n} class{'es' if n > 1 else ''}: a model with another class list needs "
            "segmenter.class_map with that many rows)") if n >= 1 else ""
    raise ValueError(f"unknown YOLO-seg output layout: {found}; the layouts read are {_layouts_read(nc, nm)}{hint}")


def detection_rows(output0: np.ndarray, nc: int, layout: str) -> np.ndarray:
    """(A, 4 + nc + nm) rows [cx, cy, w, h, nc class scores, nm coefficients] of a 3-D output in
    ``layout``; for ``v5`` a class score is objectness x class probability (YOLOv5's conf)."""
    if layout == "v8":
        return output0[0].T
    p = output0[0]
    return np.concatenate([p[:, :4], p[:, 5:5 + nc] * p[:, 4:5], p[:, 5 + nc:]], axis=1)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression of (N, 4) xyxy boxes: kept indices by decreasing score."""
    order = np.argsort(-scores, kind="stable")
    area = np.maximum(boxes[:, 2] - boxes[:, 0], 0) * np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    keep = []
    while order.size:
        i, rest = order[0], order[1:]
        keep.append(i)
        w = np.clip(np.minimum(boxes[i, 2], boxes[rest, 2]) - np.maximum(boxes[i, 0], boxes[rest, 0]), 0, None)
        h = np.clip(np.minimum(boxes[i, 3], boxes[rest, 3]) - np.maximum(boxes[i, 1], boxes[rest, 1]), 0, None)
        inter = w * h
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-12)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, np.int64)


def _resample_matrix(n_out: int, scale: float, offset: float, n_in: int) -> np.ndarray:
    """(n_out, n_in) bilinear weights sampling a grid at x_in = (x_out + 0.5) scale + offset - 0.5
    (pixel centres, OpenCV's convention), edges clamped."""
    x = (np.arange(n_out) + 0.5) * scale + offset - 0.5
    x = np.clip(x, 0, n_in - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), n_in - 1)
    x1 = np.minimum(x0 + 1, n_in - 1)
    f = x - x0
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), x0), 1 - f)
    np.add.at(m, (np.arange(n_out), x1), f)
    return m


def decode(output0: np.ndarray, output1: np.ndarray, lb: Letterbox, class_map: np.ndarray,
           params: ModelParams, layout: Optional[str] = None) -> SegmentationResult:
    """A :class:`SegmentationResult` on the frame from the raw YOLO-seg outputs (see module doc);
    ``layout`` (default ``params.layout``) as in :func:`find_layout`."""
    out0, protos = np.asarray(output0, np.float64), np.asarray(output1, np.float64)
    nc = len(class_map)
    layout = find_layout(out0.shape, protos.shape, nc, layout or params.layout)
    nm, mh, mw = protos.shape[1:]
    pred = detection_rows(out0, nc, layout)  # (A, 4 + nc + nm)
    cls_scores = pred[:, 4:4 + nc]
    cls = cls_scores.argmax(axis=1)
    score = cls_scores[np.arange(len(pred)), cls]
    ok = score > params.score_threshold
    pred, cls, score = pred[ok], cls[ok], score[ok]
    if not len(pred):
        return empty_result(lb.height, lb.width)
    cx, cy, bw, bh = pred[:, 0], pred[:, 1], pred[:, 2], pred[:, 3]
    xyxy = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
    keep = nms(xyxy + (cls * NMS_CLASS_OFFSET)[:, None], score, params.iou_threshold)[: params.max_detections]
    xyxy, cls, score, coef = xyxy[keep], cls[keep], score[keep], pred[keep, 4 + nc:]
    # boxes back into frame pixels (undo the padding and the scale), clipped to the frame
    frame_box = (xyxy - [lb.left, lb.top, lb.left, lb.top]) / lb.r
    frame_box = np.clip(frame_box, 0, [lb.width, lb.height, lb.width, lb.height])
    # frame pixel centre x -> input x_in = (x + 0.5) r + left -> prototype centre (x_in) mw / S_w - 0.5
    ry = _resample_matrix(lb.height, lb.r * mh / lb.input_h, lb.top * mh / lb.input_h, mh)
    rx = _resample_matrix(lb.width, lb.r * mw / lb.input_w, lb.left * mw / lb.input_w, mw)
    logits = coef @ protos[0].reshape(nm, -1)
    prob = 1.0 / (1.0 + np.exp(-np.clip(logits, -50, 50)))
    owner = np.zeros((lb.height, lb.width), np.int64)  # index into keep + 1, painted low score first
    for j in np.argsort(score, kind="stable"):
        c0, r0 = int(np.ceil(frame_box[j, 0])), int(np.ceil(frame_box[j, 1]))
        c1, r1 = int(np.ceil(frame_box[j, 2])), int(np.ceil(frame_box[j, 3]))
        if c1 <= c0 or r1 <= r0:
            continue
        m = ry[r0:r1] @ prob[j].reshape(mh, mw) @ rx[c0:c1].T
        owner[r0:r1, c0:c1][m > params.mask_threshold] = j + 1
    nyu = class_map[cls]
    # Ids by decreasing score among the mapped detections that own pixels; dropped classes occlude only.
    present = np.zeros(len(keep) + 1, bool)
    present[np.unique(owner)] = True
    ranked = [j for j in np.argsort(-score, kind="stable") if present[j + 1] and nyu[j] > 0]
    new_id = np.zeros(len(keep) + 1, np.int32)
    new_id[np.asarray(ranked, np.int64) + 1] = np.arange(1, len(ranked) + 1)
    inst = new_id[owner]
    classes = np.zeros(len(ranked) + 1, np.uint16)
    scores = np.zeros(len(ranked) + 1, np.float32)
    classes[1:], scores[1:] = nyu[ranked], score[ranked]
    return SegmentationResult(inst, classes, scores, scores[inst].astype(np.float32))


class ModelSegmenter:
    """``model`` backend: ``ModelSegmenter(ModelParams(path=...))(frame)``; needs only colour."""

    name = "model"

    def __init__(self, params: ModelParams):
        import onnxruntime as ort

        self.params = params
        path = str(params.path) if params.path else ""
        if path in ("", "???"):
            raise ValueError("segmenter=model needs segmenter.path=<YOLO-seg ONNX export (docs/segmenter_exports.md)>")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"segmenter.path={path}: no such ONNX file (the model backend takes a YOLOv8/11-seg or YOLOv5/v7-seg export)")
        self.class_map = read_class_map(params.class_map)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(params.threads)
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for unreadable graphs
            raise ValueError(f"segmenter.path={path}: not a loadable ONNX model ({type(e).__name__}: {e})") from e
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        nc = len(self.class_map)
        if len(inputs) != 1 or len(outputs) < 2 or len(inputs[0].shape) != 4:
            raise ValueError(f"segmenter.path={path}: expected one (1, 3, S, S) input and two outputs "
                             f"(YOLO-seg), found inputs {[i.shape for i in inputs]}, outputs {[o.shape for o in outputs]}; "
                             f"the layouts read are {_layouts_read(nc)}")
        self.input_name = inputs[0].name
        # output0 (boxes, scores, coefficients) is the 3-D output, output1 (prototypes) the 4-D one
        by_rank = {len(o.shape): o for o in outputs}
        if 3 not in by_rank or 4 not in by_rank:
            raise ValueError(f"segmenter.path={path}: expected a 3-D and a 4-D output (YOLO-seg), "
                             f"found {[o.shape for o in outputs]}; the layouts read are {_layouts_read(nc)}")
        self.output_names = [by_rank[3].name, by_rank[4].name]
        self.input_h, self.input_w = self._input_size(inputs[0].shape, path)
        # A static graph's layout is settled (and a wrong one reported) before the first frame;
        # a graph with symbolic output sizes is read from its first outputs.
        shapes = (by_rank[3].shape, by_rank[4].shape)
        self.layout = params.layout
        if all(isinstance(d, int) for shape in shapes for d in shape):
            try:
                self.layout = find_layout(*shapes, nc, params.layout)
            except ValueError as e:
                raise ValueError(f"segmenter.path={path}: {e}") from e

    def _input_size(self, shape, path: str) -> tuple[int, int]:
        static = tuple(shape[2:]) if all(isinstance(s, int) for s in shape[2:]) else None
        want = self.params.input_size
        if want is None:
            if static is None:
                raise ValueError(f"segmenter.path={path}: the model's input size is dynamic {shape}: set segmenter.input_size")
            return static
        hw = (int(want), int(want)) if np.isscalar(want) else tuple(int(v) for v in want)
        if static is not None and static != hw:
            raise ValueError(f"segmenter.input_size={list(hw)} but {path} takes {list(static)} "
                             "(set input_size to null to follow the model)")
        return hw

    def __call__(self, frame) -> SegmentationResult:
        rgb = np.asarray(frame.color)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"{getattr(frame, 'source', None) or 'frame'}: the model segmenter needs (H, W, 3) uint8 RGB, "
                             f"got {rgb.shape} {rgb.dtype}")
        lb = letterbox_geometry(rgb.shape[0], rgb.shape[1], self.input_h, self.input_w)
        out0, out1 = self.session.run(self.output_names, {self.input_name: letterbox_image(rgb, lb)})
        return decode(out0, out1, lb, self.class_map, self.params, self.layout)


_DIGESTS: dict = {}


def file_digest(path) -> str:
    """blake2b of a file's bytes, remembered per (path, size, mtime) so a run hashes its weights once."""
    import hashlib

    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        h = hashlib.blake2b(digest_size=16)
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        _DIGESTS[key] = h.hexdigest()
    return _DIGESTS[key]


def weights_version(path, class_map=None) -> str:
    """Part of the segment step's cache key: the bytes of the weights and of the class map, so new
    weights written over the same path are not mistaken for the cached ones."""
    path = str(path) if path else ""
    if path in ("", "???"):
        raise ValueError("segmenter=model needs segmenter.path=<YOLO-seg ONNX export (docs/segmenter_exports.md)>")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"segmenter.path={path}: no such ONNX file")
    cmap = Path(class_map) if class_map else DEFAULT_CLASS_MAP
    if not cmap.is_file():
        raise FileNotFoundError(f"segmenter.class_map={cmap}: no such file")
    return f"{VERSION}-{file_digest(path)[:12]}-{file_digest(cmap)[:8]}"
