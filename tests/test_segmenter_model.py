"""The ``model`` segmenter (tasks/segmenter_model.py): YOLOv8/11-seg ONNX decoding and plumbing."""

import csv

import numpy as np
import pytest

from tasks.labels import NYU40_ID as L
from tasks.labels import NYU40_NAMES
from tasks.segmenter_model import (DEFAULT_CLASS_MAP, ModelParams, ModelSegmenter, decode, letterbox_geometry,
                                   letterbox_image, nms, read_class_map)
from tasks.segmenters import make_segmenter
from tasks.sequence import Frame

COCO = {"car": 2, "chair": 56, "couch": 57, "bed": 59, "tv": 62}  # model class indices


def test_class_map_maps_the_documented_coco_classes_and_names_nyu40_correctly():
    cmap = read_class_map()
    assert len(cmap) == 80
    with open(DEFAULT_CLASS_MAP, newline="") as f:
        rows = list(csv.DictReader(f))
    by_name = {r["coco_name"]: int(r["nyu40_id"]) for r in rows}
    expected = {"couch": "sofa", "chair": "chair", "dining table": "table", "bed": "bed", "tv": "television",
                "toilet": "toilet", "sink": "sink", "refrigerator": "refridgerator", "book": "books"}
    assert {k: by_name[k] for k in expected} == {k: L[v] for k, v in expected.items()}
    assert by_name["car"] == 0 and by_name["giraffe"] == 0  # no indoor counterpart: dropped
    assert all(NYU40_NAMES[int(r["nyu40_id"])] == r["nyu40_name"] for r in rows)
    assert [int(r["model_index"]) for r in rows] == list(range(80))


def test_letterbox_centres_the_scaled_frame_on_grey():
    lb = letterbox_geometry(120, 160, 160, 160)
    assert (lb.r, lb.top, lb.left, lb.new_h, lb.new_w) == (1.0, 20, 0, 120, 160)
    x = letterbox_image(np.full((120, 160, 3), 255, np.uint8), lb)
    assert x.shape == (1, 3, 160, 160) and x.dtype == np.float32
    assert np.all(x[:, :, 20:140] == 1.0) and np.allclose(x[:, :, :20], 114 / 255) and np.allclose(x[:, :, 140:], 114 / 255)


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30]], float)
    assert nms(boxes, np.array([0.8, 0.9, 0.5]), 0.7).tolist() == [1, 2]
    assert nms(boxes, np.array([0.8, 0.9, 0.5]), 0.95).tolist() == [1, 0, 2]  # IoU 0.82 <= 0.95


def _raw_outputs():
    """Hand-built YOLO-seg outputs for a 120x160 frame letterboxed into 160x160 (r = 1, 20 px of
    grey above and below; prototypes at 40x40, i.e. 4 input pixels per prototype pixel).

    Prototype 0 is on (+10, else -10) over prototype rows 9-20, cols 4-15 = frame rows 16-63,
    cols 16-63 (wider than its box, which crops it); prototype 1 over rows 15-24, cols 9-25 =
    frame rows 40-79 (bilinear: the 0.5 crossing falls on the prototype pixels' edge), cols 36-103;
    prototype 2 over rows 25-34, cols 30-39 = frame rows 80-119, cols 120-159.
    Anchors (box cx, cy, w, h in input pixels; class; score; prototype):
      0: chair 0.90 on prototype 0, box = frame x 20-60, y 20-60: the box gives the mask's edges
      1: chair 0.80, nearly the same box: suppressed by NMS (IoU 0.86 > 0.7)
      2: couch 0.85 on prototype 1, box = frame x 40-100, y 30-90: its rows come from the
         prototype (40-79), its columns from the box; it loses the overlap to the chair
      3: bed 0.10: below the score threshold
      4: car 0.95 on prototype 2 (car maps to NYU40 0): dropped, its pixels unlabelled
      5: tv 0.60 with the chair's box and mask: another class, kept by NMS, but the chair
         covers all of it, so it owns no pixel and is not a detection
    """
    nc, nm = 80, 32
    protos = np.full((1, nm, 40, 40), -10.0, np.float32)
    protos[0, 0, 9:21, 4:16] = 10
    protos[0, 1, 15:25, 9:26] = 10
    protos[0, 2, 25:35, 30:40] = 10
    anchors = [((40, 60, 40, 40), "chair", 0.90, 0), ((42, 61, 40, 40), "chair", 0.80, 0),
               ((70, 80, 60, 60), "couch", 0.85, 1), ((80, 80, 40, 40), "bed", 0.10, 1),
               ((140, 120, 40, 40), "car", 0.95, 2), ((40, 60, 40, 40), "tv", 0.60, 0)]
    out0 = np.zeros((1, 4 + nc + nm, len(anchors)), np.float32)
    for a, (box, cls, score, proto) in enumerate(anchors):
        out0[0, :4, a] = box
        out0[0, 4 + COCO[cls], a] = score
        out0[0, 4 + nc + proto, a] = 1.0
    return out0, protos


def test_golden_decode_of_hand_built_outputs():
    out0, protos = _raw_outputs()
    lb = letterbox_geometry(120, 160, 160, 160)
    r = decode(out0, protos, lb, read_class_map(), ModelParams(path="unused"))
    expected = np.zeros((120, 160), np.int32)
    expected[40:80, 40:100] = 2  # couch, painted first (lower score) ...
    expected[20:60, 20:60] = 1  # ... then the chair on top
    np.testing.assert_array_equal(r.instance_map, expected)
    assert r.classes.tolist() == [0, L["chair"], L["sofa"]]
    np.testing.assert_allclose(r.scores, [0, 0.90, 0.85], rtol=1e-6)
    np.testing.assert_allclose(r.probability_map, np.choose(expected, [0, 0.90, 0.85]), rtol=1e-6)
    assert r.source_ids is None


def test_decode_with_nothing_above_threshold_is_empty():
    out0, protos = _raw_outputs()
    r = decode(out0, protos, letterbox_geometry(120, 160, 160, 160), read_class_map(),
               ModelParams(path="unused", score_threshold=0.99))
    assert r.num_instances == 0 and not r.instance_map.any()


def _tiny_yolo_seg(path, input_size=160, seed=0):
    """A randomly initialised graph with the YOLO-seg export's inputs and outputs: images
    (1, 3, S, S) -> output0 (1, 116, S/8 * S/8) = sigmoid(conv) scaled so boxes lie in input pixels,
    output1 (1, 32, S/4, S/4) = prototypes through a Resize."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    s, nc, nm = input_size, 80, 32
    c = 4 + nc + nm
    w = {
        "w_stem": rng.normal(0, 0.5, (8, 3, 4, 4)),  # stride 4: S/4
        "w_head": rng.normal(0, 0.5, (c, 8, 2, 2)),  # stride 2 more: S/8
        "w_proto": rng.normal(0, 1.0, (nm, 8, 2, 2)),  # S/8, resized back to S/4
        "scale": np.concatenate([[s, s, s / 3, s / 3], np.ones(nc), 2 * np.ones(nm)]).reshape(1, c, 1),
        "shift": np.concatenate([np.zeros(4), -0.3 * np.ones(nc), -np.ones(nm)]).reshape(1, c, 1),
        "shape": np.array([1, c, -1], np.int64),
        "resize_scales": np.array([1, 1, 2, 2], np.float32),
    }
    inits = [numpy_helper.from_array(v.astype(np.int64 if k == "shape" else np.float32), k) for k, v in w.items()]
    nodes = [
        helper.make_node("Conv", ["images", "w_stem"], ["stem"], strides=[4, 4]),
        helper.make_node("Relu", ["stem"], ["feat"]),
        helper.make_node("Conv", ["feat", "w_head"], ["head"], strides=[2, 2]),
        helper.make_node("Reshape", ["head", "shape"], ["flat"]),
        helper.make_node("Sigmoid", ["flat"], ["sig"]),
        helper.make_node("Mul", ["sig", "scale"], ["scaled"]),
        helper.make_node("Add", ["scaled", "shift"], ["output0"]),
        helper.make_node("Conv", ["feat", "w_proto"], ["proto_small"], strides=[2, 2]),
        helper.make_node("Resize", ["proto_small", "", "resize_scales"], ["output1"], mode="linear"),
    ]
    graph = helper.make_graph(
        nodes, "tiny_yolo_seg", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, s, s])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, c, (s // 8) ** 2]),
         helper.make_tensor_value_info("output1", TensorProto.FLOAT, [1, nm, s // 4, s // 4])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return _tiny_yolo_seg(tmp_path_factory.mktemp("model") / "tiny-seg.onnx")


def _frame(seed=1):
    rng = np.random.default_rng(seed)
    return Frame(0, 0.0, rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), np.ones((120, 160), np.float32))


def test_a_tiny_random_model_runs_end_to_end_through_onnxruntime(tiny_model):
    seg = make_segmenter("model", path=tiny_model, input_size=160)
    r = seg(_frame())
    assert r.instance_map.shape == (120, 160) and r.instance_map.dtype == np.int32
    assert r.num_instances >= 1  # class scores sigmoid(.) - 0.3: some clear 0.25
    ids = np.unique(r.instance_map[r.instance_map > 0])
    np.testing.assert_array_equal(ids, np.arange(1, r.num_instances + 1))  # every detection owns pixels
    assert np.all(np.isin(r.classes[1:], read_class_map()[read_class_map() > 0]))
    assert np.all(r.scores[1:] > 0.25) and np.all(np.diff(r.scores[1:]) <= 0)  # ids by decreasing score
    np.testing.assert_array_equal(r.probability_map, r.scores[r.instance_map])
    again = seg(_frame())
    np.testing.assert_array_equal(again.instance_map, r.instance_map)


def test_model_errors_name_the_file(tmp_path, tiny_model):
    missing = tmp_path / "nope.onnx"
    with pytest.raises(FileNotFoundError, match="nope.onnx"):
        make_segmenter("model", path=str(missing))
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"not a protobuf" * 10)
    with pytest.raises(ValueError, match="corrupt.onnx"):
        make_segmenter("model", path=str(corrupt))
    with pytest.raises(ValueError, match="needs segmenter.path"):
        make_segmenter("model", path="???")
    with pytest.raises(ValueError, match="input_size"):
        make_segmenter("model", path=tiny_model, input_size=640)  # the graph is fixed at 160
    bad_map = tmp_path / "map.csv"
    bad_map.write_text("model_index,nyu40_id\n0,5\n")
    with pytest.raises(ValueError, match="1 classes|class map 1"):
        make_segmenter("model", path=tiny_model, input_size=None, class_map=str(bad_map))(_frame())


def test_the_segment_step_key_follows_the_weights_bytes(tmp_path, tiny_model):
    import shutil

    from tasks.segmenters import backend_version

    p = shutil.copy(tiny_model, tmp_path / "m.onnx")
    v1 = backend_version({"backend": "model", "path": str(p)})
    _tiny_yolo_seg(p, seed=5)  # new weights at the same path
    assert backend_version({"backend": "model", "path": str(p)}) != v1
    assert backend_version({"backend": "simulated", "strength": 0.5}) == ""  # ground-truth backends: unchanged keys


def test_the_flow_runs_the_segment_step_with_the_model(tmp_path, tiny_model):
    """segmenter=model on the SMALL synthetic scene, direct runner (no Prefect server)."""
    from flows.config import compose
    from flows.reconstruct import reconstruct
    from tests.flows.conftest import SMALL

    small = [o for o in SMALL if not o.startswith("tracker.")]  # tracker=groundtruth has no icp subtree
    cfg = compose([*small, f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'out'}",
                   "dataset.num_frames=8", "segmenter=model", f"segmenter.path={tiny_model}", "segmenter.input_size=160",
                   "tracker=groundtruth"])
    res = reconstruct(cfg, str(tmp_path / "out"))
    assert not res.outcomes["segment"].cached and "mask_miou_raw" in res.metrics
    assert 0.0 <= res.metrics["mask_coverage_raw"] <= 1.0
    assert reconstruct(cfg, str(tmp_path / "out2")).outcomes["segment"].cached
