"""The ``model`` segmenter (tasks/segmentation/segmenter_model.py): YOLO-seg ONNX decoding (v8 and v5 layouts) and plumbing."""

import csv

import numpy as np
import pytest

from tasks.segmentation.labels import NYU40_ID as L
from tasks.segmentation.labels import NYU40_NAMES
from tasks.segmentation.segmenter_model import (DEFAULT_CLASS_MAP, ModelParams, ModelSegmenter, decode, find_layout,
                                   letterbox_geometry, letterbox_image, nms, read_class_map)
from tasks.segmentation.segmenters import make_segmenter
from tasks.geometry.sequence import Frame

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


def _raw_outputs(layout="v8"):
    """Hand-built YOLO-seg outputs for a 120x160 frame letterboxed into 160x160 (r = 1, 20 px of
    grey above and below; prototypes at 40x40, i.e. 4 input pixels per prototype pixel), in the
    ``v8`` layout (1, 4+80+32, A), class score = objectness x class probability, or the ``v5``
    layout (1, A, 5+80+32) with the two apart; both decode to the same result.

    Prototype 0 is on (+10, else -10) over prototype rows 9-20, cols 4-15 = frame rows 16-63,
    cols 16-63 (wider than its box, which crops it); prototype 1 over rows 15-24, cols 9-25 =
    frame rows 40-79 (bilinear: the 0.5 crossing falls on the prototype pixels' edge), cols 36-103;
    prototype 2 over rows 25-34, cols 30-39 = frame rows 80-119, cols 120-159; prototype 3 over
    rows 24-34, cols 0-10 = frame rows 76-119, cols 0-43.
    Anchors (box cx, cy, w, h in input pixels; class; objectness; class probability; prototype):
      0: chair 0.90 = 1.0 x 0.90 on prototype 0, box = frame x 20-60, y 20-60: the box gives the mask's edges
      1: chair 0.80, nearly the same box: suppressed by NMS (IoU 0.86 > 0.7)
      2: couch 0.85 = 0.85 x 1.0 on prototype 1, box = frame x 40-100, y 30-90: its rows come from
         the prototype (40-79), its columns from the box; it loses the overlap to the chair
      3: bed 0.10: below the score threshold
      4: car 0.95 on prototype 2 (car maps to NYU40 0): dropped, its pixels unlabelled
      5: tv 0.60 with the chair's box and mask: another class, kept by NMS, but the chair
         covers all of it, so it owns no pixel and is not a detection
      6: bed, class probability 0.95 but objectness 0.2 (score 0.19), on prototype 3, box = frame
         x 0-40, y 80-120: below the threshold (read without the objectness it would be kept)
    """
    nc, nm = 80, 32
    protos = np.full((1, nm, 40, 40), -10.0, np.float32)
    protos[0, 0, 9:21, 4:16] = 10
    protos[0, 1, 15:25, 9:26] = 10
    protos[0, 2, 25:35, 30:40] = 10
    protos[0, 3, 24:35, 0:11] = 10
    anchors = [((40, 60, 40, 40), "chair", 1.0, 0.90, 0), ((42, 61, 40, 40), "chair", 0.80, 1.0, 0),
               ((70, 80, 60, 60), "couch", 0.85, 1.0, 1), ((80, 80, 40, 40), "bed", 0.5, 0.20, 1),
               ((140, 120, 40, 40), "car", 0.95, 1.0, 2), ((40, 60, 40, 40), "tv", 0.75, 0.80, 0),
               ((20, 120, 40, 40), "bed", 0.2, 0.95, 3)]
    rows = np.zeros((len(anchors), 5 + nc + nm), np.float32)  # the v5 layout's rows
    for a, (box, cls, obj, prob, proto) in enumerate(anchors):
        rows[a, :4], rows[a, 4], rows[a, 5 + COCO[cls]], rows[a, 5 + nc + proto] = box, obj, prob, 1.0
    if layout == "v5":
        return rows[None], protos
    v8 = np.concatenate([rows[:, :4], rows[:, 5:5 + nc] * rows[:, 4:5], rows[:, 5 + nc:]], axis=1)
    return v8.T[None], protos


@pytest.mark.parametrize("layout", ["v8", "v5"])
@pytest.mark.parametrize("given", [False, True])
def test_golden_decode_of_hand_built_outputs(layout, given):
    out0, protos = _raw_outputs(layout)
    assert out0.shape == ((1, 116, 7) if layout == "v8" else (1, 7, 117))
    lb = letterbox_geometry(120, 160, 160, 160)
    r = decode(out0, protos, lb, read_class_map(), ModelParams(path="unused", layout=layout if given else "auto"))
    expected = np.zeros((120, 160), np.int32)
    expected[40:80, 40:100] = 2  # couch, painted first (lower score) ...
    expected[20:60, 20:60] = 1  # ... then the chair on top
    np.testing.assert_array_equal(r.instance_map, expected)
    assert r.classes.tolist() == [0, L["chair"], L["sofa"]]
    np.testing.assert_allclose(r.scores, [0, 0.90, 0.85], rtol=1e-6)
    np.testing.assert_allclose(r.probability_map, np.choose(expected, [0, 0.90, 0.85]), rtol=1e-6)
    assert r.source_ids is None


def test_the_v5_layout_needs_the_objectness():
    """Read as if its class probabilities were scores, the v5 rows keep the low-objectness bed."""
    rows, protos = _raw_outputs("v5")
    as_v8 = np.concatenate([rows[0, :, :4], rows[0, :, 5:]], axis=1).T[None]  # objectness dropped
    r = decode(as_v8, protos, letterbox_geometry(120, 160, 160, 160), read_class_map(), ModelParams(path="unused"))
    bed = r.classes.tolist().index(L["bed"])
    assert np.all(r.instance_map[80:120, 0:40] == bed) and (r.instance_map == bed).sum() == 40 * 40


def test_layouts_are_found_from_the_output_shapes():
    p = (1, 32, 160, 160)
    assert find_layout((1, 116, 8400), p, 80) == "v8"  # yolo11n-seg / yolov8n-seg at 640
    assert find_layout((1, 25200, 117), p, 80) == "v5"  # yolov5s-seg / yolov7-seg at 640
    assert find_layout((1, 116, 25200), p, 80) == "v8"  # yolov5s-seg re-exported in the v8 layout
    assert find_layout((1, 40, 8400), p, 4) == "v8" and find_layout((1, 8400, 41), p, 4) == "v5"  # 4 classes
    assert find_layout((1, 116, 8400), p, 80, "v8") == "v8"
    with pytest.raises(ValueError, match=r"segmenter.layout=v5 .*\(1, 116, 8400\)"):
        find_layout((1, 116, 8400), p, 80, "v5")
    with pytest.raises(ValueError, match="set segmenter.layout=v8 or v5"):
        find_layout((1, 116, 117), p, 80)  # 117 anchors of v8, or 116 of v5: only the user knows
    with pytest.raises(ValueError, match="expected one of auto, v8, v5"):
        ModelParams(path="x", layout="v7")


def test_an_unknown_layout_errors_with_the_shapes_and_the_layouts_read():
    protos = np.zeros((1, 32, 40, 40), np.float32)
    lb = letterbox_geometry(120, 160, 160, 160)
    # an end-to-end export with NMS inside (x1, y1, x2, y2, score, class, 32 coefficients)
    with pytest.raises(ValueError) as e:
        decode(np.zeros((1, 300, 38), np.float32), protos, lb, read_class_map(), ModelParams(path="unused"))
    msg = str(e.value)
    for part in ("unknown YOLO-seg output layout", "(1, 300, 38)", "(1, 32, 40, 40)", "v8 (1, 4+nc+nm, A)",
                 "v5 (1, A, 5+nc+nm)", "nm = 32", "nc = 80"):
        assert part in msg, (part, msg)
    with pytest.raises(ValueError, match=r"not a YOLO-seg output layout: found output0 \(300, 38\)"):
        decode(np.zeros((300, 38), np.float32), protos, lb, read_class_map(), ModelParams(path="unused"))
    # a 20-class v8 export with the COCO map: the message says what the shapes imply
    with pytest.raises(ValueError, match="read as v8 it would have 20 classes: .*segmenter.class_map"):
        decode(np.zeros((1, 56, 400), np.float32), protos, lb, read_class_map(), ModelParams(path="unused"))


def test_decode_with_nothing_above_threshold_is_empty():
    out0, protos = _raw_outputs()
    r = decode(out0, protos, letterbox_geometry(120, 160, 160, 160), read_class_map(),
               ModelParams(path="unused", score_threshold=0.99))
    assert r.num_instances == 0 and not r.instance_map.any()


def _tiny_yolo_seg(path, input_size=160, seed=0, layout="v8", nc=80, dynamic=False):
    """A randomly initialised graph with a YOLO-seg export's inputs and outputs: images
    (1, 3, S, S) -> output0 = sigmoid(conv) scaled so boxes lie in input pixels, over A = S/8 * S/8
    anchors, and output1 (1, 32, S/4, S/4) = prototypes through a Resize. ``layout``:

    * ``"v8"``: output0 (1, 4 + nc + 32, A), class scores sigmoid - 0.3 (YOLOv8/11-seg);
    * ``"v5"``: output0 (1, A, 5 + nc + 32), objectness and class probabilities (YOLOv5/v7-seg);
    * ``"v5_as_v8"``: the same network as ``"v5"`` (same seed) exported in the v8 layout, class
      score = objectness x class probability (as /work/shared/tools/real_weights exports yolov5s-seg).

    ``dynamic``: the input's and outputs' sizes are symbolic (an ``export.py --dynamic`` graph).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    s, nm = input_size, 32
    v5 = layout in ("v5", "v5_as_v8")
    c = (5 if v5 else 4) + nc + nm  # channels of the head
    obj = [1.0] if v5 else []
    w = {
        "w_stem": rng.normal(0, 0.5, (8, 3, 4, 4)),  # stride 4: S/4
        "w_head": rng.normal(0, 0.5, (c, 8, 2, 2)),  # stride 2 more: S/8
        "w_proto": rng.normal(0, 1.0, (nm, 8, 2, 2)),  # S/8, resized back to S/4
        "scale": np.concatenate([[s, s, s / 3, s / 3], obj, np.ones(nc), 2 * np.ones(nm)]).reshape(1, c, 1),
        "shift": np.concatenate([np.zeros(4 + len(obj)), (0 if v5 else -0.3) * np.ones(nc), -np.ones(nm)]).reshape(1, c, 1),
        "shape": np.array([1, c, -1], np.int64),
        "resize_scales": np.array([1, 1, 2, 2], np.float32),
    }
    head_out = "output0" if layout == "v8" else "raw"  # raw: (1, c, A)
    nodes = [
        helper.make_node("Conv", ["images", "w_stem"], ["stem"], strides=[4, 4]),
        helper.make_node("Relu", ["stem"], ["feat"]),
        helper.make_node("Conv", ["feat", "w_head"], ["head"], strides=[2, 2]),
        helper.make_node("Reshape", ["head", "shape"], ["flat"]),
        helper.make_node("Sigmoid", ["flat"], ["sig"]),
        helper.make_node("Mul", ["sig", "scale"], ["scaled"]),
        helper.make_node("Add", ["scaled", "shift"], [head_out]),
        helper.make_node("Conv", ["feat", "w_proto"], ["proto_small"], strides=[2, 2]),
        helper.make_node("Resize", ["proto_small", "", "resize_scales"], ["output1"], mode="linear"),
    ]
    a = (s // 8) ** 2
    if layout == "v5":
        nodes.append(helper.make_node("Transpose", ["raw"], ["output0"], perm=[0, 2, 1]))
        out0_shape = [1, a, c]
    elif layout == "v5_as_v8":
        cuts = {"box": (0, 4), "obj": (4, 5), "cls": (5, 5 + nc), "coef": (5 + nc, c)}
        for name, (lo, hi) in cuts.items():
            w[f"{name}_lo"], w[f"{name}_hi"] = np.array([lo], np.int64), np.array([hi], np.int64)
            nodes.append(helper.make_node("Slice", ["raw", f"{name}_lo", f"{name}_hi", "axis1"], [name]))
        w["axis1"] = np.array([1], np.int64)
        nodes += [helper.make_node("Mul", ["cls", "obj"], ["conf"]),
                  helper.make_node("Concat", ["box", "conf", "coef"], ["output0"], axis=1)]
        out0_shape = [1, c - 1, a]
    else:
        out0_shape = [1, c, a]
    in_shape, out1_shape = [1, 3, s, s], [1, nm, s // 4, s // 4]
    if dynamic:
        in_shape, out1_shape = ["batch", 3, "height", "width"], ["batch", nm, "mh", "mw"]
        out0_shape = ["batch", *("anchors" if d == a else d for d in out0_shape[1:])]
    inits = [numpy_helper.from_array(v.astype(v.dtype if v.dtype == np.int64 else np.float32), k) for k, v in w.items()]
    graph = helper.make_graph(
        nodes, "tiny_yolo_seg", [helper.make_tensor_value_info("images", TensorProto.FLOAT, in_shape)],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, out0_shape),
         helper.make_tensor_value_info("output1", TensorProto.FLOAT, out1_shape)], inits)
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


def test_a_tiny_v5_layout_model_runs_through_onnxruntime_as_its_v8_layout_twin(tmp_path):
    """The same random network exported in both layouts: the v5 file's layout is found from its
    shapes, and both files give the same detections, masks and scores."""
    v5 = _tiny_yolo_seg(tmp_path / "v5.onnx", seed=3, layout="v5")
    v8 = _tiny_yolo_seg(tmp_path / "v8.onnx", seed=3, layout="v5_as_v8")
    seg5, seg8 = make_segmenter("model", path=v5, input_size=160), make_segmenter("model", path=v8, input_size=160)
    assert (seg5.layout, seg8.layout) == ("v5", "v8")
    assert seg5.session.get_outputs()[0].shape == [1, 400, 117] and seg8.session.get_outputs()[0].shape == [1, 116, 400]
    r5, r8 = seg5(_frame()), seg8(_frame())
    assert r5.num_instances >= 1
    np.testing.assert_array_equal(r5.instance_map, r8.instance_map)
    np.testing.assert_array_equal(r5.classes, r8.classes)
    np.testing.assert_allclose(r5.scores, r8.scores, rtol=1e-6)
    forced = make_segmenter("model", path=v5, input_size=160, layout="v5")(_frame())
    np.testing.assert_array_equal(forced.instance_map, r5.instance_map)
    with pytest.raises(ValueError, match=r"v5.onnx: segmenter.layout=v8 .*\(1, 400, 117\)"):
        make_segmenter("model", path=v5, input_size=160, layout="v8")


def test_a_dynamic_export_has_its_layout_read_from_its_first_outputs(tmp_path):
    dyn = _tiny_yolo_seg(tmp_path / "dyn.onnx", seed=3, layout="v5", dynamic=True)
    seg = make_segmenter("model", path=dyn, input_size=160)
    assert seg.layout == "auto" and seg.session.get_outputs()[0].shape[1:] == ["anchors", 117]
    static = make_segmenter("model", path=_tiny_yolo_seg(tmp_path / "v5.onnx", seed=3, layout="v5"), input_size=160)
    r, ref = seg(_frame()), static(_frame())
    assert r.num_instances >= 1
    np.testing.assert_array_equal(r.instance_map, ref.instance_map)
    np.testing.assert_array_equal(r.classes, ref.classes)


def test_an_export_without_prototypes_is_refused_with_its_shapes(tmp_path, tiny_model):
    """A detection-only graph (or a YOLOv7 u7 export that lost its prototypes output)."""
    import onnx

    m = onnx.load(tiny_model)
    del m.graph.output[1]
    onnx.save(m, str(tmp_path / "det.onnx"))
    with pytest.raises(ValueError, match=r"det.onnx: expected one .* outputs \[\[1, 116, 400\]\]; the layouts read are v8"):
        make_segmenter("model", path=str(tmp_path / "det.onnx"), input_size=160)


def test_an_export_with_another_class_list_names_its_shapes_and_takes_its_class_map(tmp_path):
    path = _tiny_yolo_seg(tmp_path / "m20.onnx", nc=20)
    with pytest.raises(ValueError) as e:
        make_segmenter("model", path=path, input_size=160)
    msg = str(e.value)
    assert "m20.onnx" in msg and "(1, 56, 400)" in msg and "(1, 32, 40, 40)" in msg and "read as v8 it would have 20 classes" in msg
    cmap = tmp_path / "map20.csv"
    cmap.write_text("model_index,nyu40_id\n" + "".join(f"{i},{[5, 6, 3, 7][i % 4]}\n" for i in range(20)))
    seg = make_segmenter("model", path=path, input_size=160, class_map=str(cmap))
    assert seg.layout == "v8" and np.all(np.isin(seg(_frame()).classes[1:], [3, 5, 6, 7]))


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
    with pytest.raises(ValueError, match="tiny-seg.onnx: unknown YOLO-seg output layout.*nc = 1 from the class map"):
        make_segmenter("model", path=tiny_model, input_size=None, class_map=str(bad_map))(_frame())


def test_the_segment_step_key_follows_the_weights_bytes(tmp_path, tiny_model):
    import shutil

    from tasks.segmentation.segmenters import backend_version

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
