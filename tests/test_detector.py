"""The detector's code path end to end: the decode (peaks -> boxes in photo px -> per-object NMS)
on a hand-built ONNX graph with known peaks, the detector manifest and bundle lookup, the BOP'22
detections round trip, `sixd detect`, the no-box `sixd predict` and detector-driven `sixd bop`, the
recall / AP figures on hand-made boxes, and a tiny train -> export -> onnxruntime-vs-torch parity.
Truth is the manifest's box definition (centre ((j + dx) s, (i + dy) s), size (w, h) s input px,
photo px = input px / letterbox scale), worked out by hand below."""
import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_cli.main import app
from sixd_infer.bop.detection_eval import average_precision, evaluate_detections, match
from sixd_infer.bop.detections import load_detections, write_detections
from sixd_infer.bop.inout import Detection
from sixd_infer.bundle import (MANIFEST, DetectorManifest, DetectorObject, clear_index, detector_index, dir_index,
                               find_bundle, find_detector, load_bundle, load_detector_bundle, read_manifest)
from sixd_infer.detector import Detector, decode, letterbox
from sixd_infer.errors import SixdError
from sixd_infer.estimator import PoseEstimator
from sixd_infer.images import read_rgb
from sixd_infer.bop.diagnose import box_iou
from sixd_infer.bop.inout import load_camera
from sixd_infer.roi import roi_from_bbox
from sixd_infer.verify import REFINE, blend_boxes, heatmap_confidence, pose_box

REPO = Path(__file__).resolve().parents[1]
DUCK = REPO / "tests" / "data" / "duck_manifest.json"             # a single-object v2 pose manifest
EXAMPLE = REPO / "examples" / "eggbox"
LMO8_DIR = REPO / "sixd_infer" / "bundles" / "lmo8"
W, H, S = 320, 240, 8                      # graph input px and stride: 40 x 30 cells
runner = CliRunner()


# ----------------------------------------------------------------------------- a hand-built graph


def stub_graph(path: Path, heat: np.ndarray, size: np.ndarray, offset: np.ndarray) -> None:
    """detector.onnx whose outputs are the given maps (the peak mask computed in the graph by a
    3x3 max-pool, as the exported graph does), whatever the image."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper
    o, h, w = heat.shape
    const = lambda name, a: helper.make_node("Constant", [], [name], value=numpy_helper.from_array(
        np.ascontiguousarray(a[None], np.float32), name + "_v"))
    nodes = [const("heat_c", heat), const("size_c", size), const("off_c", offset),
             helper.make_node("Identity", ["heat_c"], ["heatmap"]),
             helper.make_node("MaxPool", ["heat_c"], ["pooled"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
             helper.make_node("Equal", ["pooled", "heat_c"], ["peak"]),
             helper.make_node("Identity", ["size_c"], ["size"]), helper.make_node("Identity", ["off_c"], ["offset"])]
    vi = lambda n, t, shp: helper.make_tensor_value_info(n, t, shp)
    graph = helper.make_graph(nodes, "stub_detector", [vi("image", TensorProto.FLOAT, [1, 3, H, W])],
                              [vi("heatmap", TensorProto.FLOAT, [1, o, h, w]), vi("peak", TensorProto.BOOL, [1, o, h, w]),
                               vi("size", TensorProto.FLOAT, [1, 2, h, w]), vi("offset", TensorProto.FLOAT, [1, 2, h, w])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def write_detector_bundle(folder: Path, heat, size, offset, objects=((9, "duck"), (10, "eggbox")),
                          score_threshold: float = 0.1) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    stub_graph(folder / "detector.onnx", heat, size, offset)
    m = DetectorManifest(objects=[DetectorObject(o, n) for o, n in objects], input_width=W, input_height=H, stride=S,
                         score_threshold=score_threshold, nms_iou=0.5, max_per_object=10,
                         graph={"file": "detector.onnx",
                                "sha256": hashlib.sha256((folder / "detector.onnx").read_bytes()).hexdigest()},
                         recipe={"stub": "hand-built graph"})
    (folder / MANIFEST).write_text(m.to_json())
    clear_index()
    return folder


def maps(n_obj: int = 2):
    return (np.zeros((n_obj, H // S, W // S), np.float32), np.zeros((2, H // S, W // S), np.float32),
            np.zeros((2, H // S, W // S), np.float32))


def put(heat, size, off, ch, i, j, score, wh, dxy):
    heat[ch, i, j] = score
    size[:, i, j] = wh
    off[:, i, j] = dxy


@pytest.fixture(scope="module")
def scene_bundle(tmp_path_factory) -> Path:
    """Known peaks, channel 0 duck, 1 eggbox:
    duck   (i 10, j 20) 0.9, size (10, 4) cells, offset (0.25, 0.5): centre (162, 84), box [122, 68, 80, 32]
    duck   (i 10, j 22) 0.6, same size: 16 px right, IoU 2/3 with the first -> NMS drops it
    duck   (i 25, j 5)  0.3, size (2, 2), offset (0, 0): box [32, 192, 16, 16]
    duck   (i 2, j 35)  0.05: below the 0.1 threshold
    eggbox (i 10, j 22) 0.5, size (10, 4): the dropped duck's box, kept (another object)
    eggbox (i 0, j 0)   0.7, size (4, 4), offset (0.5, 0.5): box [-12, -12, 32, 32], clipped at the edge"""
    heat, size, off = maps()
    put(heat, size, off, 0, 10, 20, 0.9, (10, 4), (0.25, 0.5))
    put(heat, size, off, 0, 10, 22, 0.6, (10, 4), (0.25, 0.5))
    put(heat, size, off, 0, 25, 5, 0.3, (2, 2), (0, 0))
    put(heat, size, off, 0, 2, 35, 0.05, (3, 3), (0, 0))
    heat[1, 10, 22] = 0.5                                   # shares the size / offset maps (class-agnostic)
    put(heat, size, off, 1, 0, 0, 0.7, (4, 4), (0.5, 0.5))
    return write_detector_bundle(tmp_path_factory.mktemp("det") / "scene_detector", heat, size, off)


def boxes_of(dets):
    return [(d.obj_id, round(d.score, 4), tuple(round(v, 4) for v in d.bbox)) for d in dets]


def test_decode_resize_back_and_nms_give_the_known_boxes(scene_bundle):
    det = Detector.from_bundle(scene_bundle, threads=1)
    img = np.zeros((480, 640, 3), np.uint8)                 # letterbox scale 1/2 exactly
    got = boxes_of(det.detect(img))
    assert got == [(9, 0.9, (244.0, 136.0, 160.0, 64.0)),
                   (10, 0.7, (0.0, 0.0, 40.0, 40.0)),       # [-24, -24, 64, 64] clipped to the photo
                   (10, 0.5, (276.0, 136.0, 160.0, 64.0)),
                   (9, 0.3, (64.0, 384.0, 32.0, 32.0))]
    assert boxes_of(det.detect(img, obj_ids=[9], max_per_obj=1)) == [got[0]]
    assert [d[0] for d in boxes_of(det.detect(img, obj_ids=[10]))] == [10, 10]
    # a lower threshold lets the 0.05 peak through; the NMS still drops the 0.6 duck
    low = boxes_of(det.detect(img, obj_ids=[9], score_threshold=0.01))
    assert [s for _, s, _ in low] == [0.9, 0.3, 0.05]
    with pytest.raises(SixdError, match="not ape"):
        det.detect(img, obj_ids=[1])


def test_another_aspect_is_letterboxed_and_mapped_back_exactly(scene_bundle):
    """500 x 300 px: scale min(320/500, 240/300) = 0.64, the photo fills 320 x 192 input px."""
    img = np.full((300, 500, 3), 200, np.uint8)
    canvas, sx, sy = letterbox(img, W, H)
    assert (sx, sy) == (0.64, 0.64) and canvas.shape == (H, W, 3)
    assert (canvas[:192] == 200).all() and (canvas[192:] == 0).all()
    det = Detector.from_bundle(scene_bundle, threads=1)
    got = {(o, s): b for o, s, b in boxes_of(det.detect(img))}
    assert got[(9, 0.9)] == pytest.approx((122 / 0.64, 68 / 0.64, 80 / 0.64, 32 / 0.64))
    # the 0.3 duck lies in the padding below the photo: clipped to nothing at its bottom edge
    assert got[(9, 0.3)] == pytest.approx((32 / 0.64, 300.0, 16 / 0.64, 0.0))


def test_decode_keeps_top_k_per_channel():
    heat, size, off = maps()
    heat[0, ::2, ::2] = np.linspace(0.2, 0.9, heat[0, ::2, ::2].size).reshape(heat[0, ::2, ::2].shape)
    heat[1, 5, 5] = 0.15
    ch, score, boxes = decode(heat, heat > 0, size, off, S, 0.1, top_k=3)
    assert list(ch) == [0, 0, 0, 1] and score[0] == pytest.approx(0.9) and boxes.shape == (4, 4)


# ----------------------------------------------------------------------------- manifest and lookup


def _det_manifest() -> dict:
    return {"format": "sixd-detector", "version": 1, "objects": [{"obj_id": 9, "obj_name": "duck"}],
            "input_width": 320, "input_height": 240, "stride": 8, "score_threshold": 0.1, "nms_iou": 0.5,
            "max_per_object": 10, "graph": {"file": "detector.onnx", "sha256": "0" * 64}, "precision": "fp32",
            "model_config": {}, "recipe": {"iters": 3}, "accuracy": {}, "parity": {}}


def test_detector_manifest_round_trip():
    m = DetectorManifest.from_json(json.dumps(_det_manifest()), "x")
    assert m.obj_ids == [9] and m.objects[0].obj_name == "duck" and (m.input_width, m.input_height) == (320, 240)
    m2 = DetectorManifest.from_json(m.to_json(), "x")
    assert m2 == m and json.loads(m2.to_json())["format"] == "sixd-detector"


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(input_width=100), "input_width"),
    (lambda d: d.update(input_height="240"), "input_height"),
    (lambda d: d.update(stride=5), "stride"),
    (lambda d: d.update(objects=[]), "objects"),
    (lambda d: d.update(objects=[{"obj_id": 9, "obj_name": "duck"}] * 2), "objects"),
    (lambda d: d["objects"][0].update(obj_id=True), "objects.obj_id"),
    (lambda d: d["objects"][0].update(obj_name="\x1b[31mred"), "objects.obj_name"),
    (lambda d: d["graph"].update(file="../../x.onnx"), "graph"),
    (lambda d: d["graph"].update(file="/etc/passwd"), "graph"),
    (lambda d: d["graph"].update(sha256="abc"), "graph"),
    (lambda d: d.update(score_threshold=1.5), "score_threshold"),
    (lambda d: d.update(nms_iou=float("nan")), "nms_iou"),
    (lambda d: d.update(max_per_object=0), "max_per_object"),
    (lambda d: d.update(precision="int4"), "precision"),
    (lambda d: d.update(recipe=[1]), "recipe"),
])
def test_bad_detector_manifest_fields_are_named(mutate, field):
    d = _det_manifest()
    mutate(d)
    with pytest.raises(SixdError) as e:
        DetectorManifest.from_json(json.dumps(d), "b")
    assert f"field {field!r}" in str(e.value) and "export-detector" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("text", ["[1]", "{", '{"format": "sixd-bundle", "version": 2}', '{"format": "sixd-detector"}'])
def test_non_detector_manifests_give_one_line_errors(text):
    with pytest.raises(SixdError) as e:
        DetectorManifest.from_json(text, "b")
    assert "\n" not in str(e.value)


def test_graph_symlink_or_other_file_is_refused(scene_bundle, tmp_path):
    import shutil
    b = tmp_path / "b"
    shutil.copytree(scene_bundle, b)
    assert load_detector_bundle(b).obj_ids == [9, 10]
    (b / "detector.onnx").write_bytes(b"other")
    with pytest.raises(SixdError, match="does not match the manifest"):
        load_detector_bundle(b)
    (b / "detector.onnx").unlink()
    os.symlink(scene_bundle / "detector.onnx", b / "detector.onnx")
    with pytest.raises(SixdError, match="not a file inside the bundle"):
        load_detector_bundle(b)


@pytest.fixture
def no_shipped_detector(tmp_path, monkeypatch):
    """The shipped folder seen without its detector bundle (its pose bundles stay): for the paths
    taken when no detector is installed."""
    from sixd_infer import bundle
    d = tmp_path / "shipped_without_detector"
    d.mkdir()
    detectors = {e.path for e in detector_index(bundle.SHIPPED_DIR)}
    assert detectors, "the shipped folder has no detector bundle to hide"
    for p in bundle.SHIPPED_DIR.iterdir():
        if p.is_dir() and p not in detectors:
            os.symlink(p, d / p.name)
    monkeypatch.setattr(bundle, "SHIPPED_DIR", d)
    clear_index()
    yield d
    clear_index()


@pytest.fixture
def model_dir(scene_bundle, tmp_path, monkeypatch) -> Path:
    """A lookup folder with a pose bundle (the shipped duck's manifest over placeholder graphs) and
    the scene detector."""
    import shutil
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    d = tmp_path / "models"
    pose = d / "duck_pose"
    pose.mkdir(parents=True)
    m = json.loads(DUCK.read_text())
    for g in ("initializer", "encoder", "step"):
        (pose / f"{g}.onnx").write_bytes(g.encode())
        m["graphs"][g] = {"file": f"{g}.onnx", "sha256": hashlib.sha256(g.encode()).hexdigest()}
    (pose / MANIFEST).write_text(json.dumps(m))
    shutil.copytree(scene_bundle, d / "a_detector")           # sorts before the pose bundle
    clear_index()
    yield d
    clear_index()


def test_lookup_never_takes_a_detector_for_a_pose_bundle(model_dir, no_shipped_detector):
    entries, notes = dir_index(model_dir)
    assert [e.path.name for e in entries] == ["duck_pose"] and notes == []
    assert [e.path.name for e in detector_index(model_dir)] == ["a_detector"]
    assert find_bundle(9, model_dir=model_dir) == model_dir / "duck_pose"
    assert find_detector(model_dir) == find_detector(model_dir, 10) == model_dir / "a_detector"
    with pytest.raises(SixdError, match="no detector is installed for object ape"):
        find_detector(model_dir, 1)
    with pytest.raises(SixdError, match="a detector bundle"):
        read_manifest(model_dir / "a_detector")
    with pytest.raises(SixdError, match="a detector bundle"):
        load_bundle(model_dir / "a_detector")
    r = runner.invoke(app, ["models", "--model-dir", str(model_dir)])
    assert r.exit_code == 0 and "detector bundles" in r.output and "duck, eggbox" in r.output, r.output
    assert "skipped" not in r.output


def test_no_detector_installed(tmp_path, monkeypatch, no_shipped_detector):
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    (tmp_path / "lmo8").symlink_to(LMO8_DIR)     # a lookup folder with a pose bundle and no detector
    with pytest.raises(SixdError, match="no detector is installed"):
        Detector.from_bundle(None, tmp_path)


# ----------------------------------------------------------------------------- BOP'22 detections


def test_detections_round_trip_through_load_detections(lmo_root, tmp_path):
    """The CosyPose file, loaded, written by write_detections and loaded again: the same detections,
    their masks too."""
    src = load_detections(lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json")
    n = write_detections(tmp_path / "d.json", src)
    back = load_detections(tmp_path / "d.json")
    assert n == sum(len(v) for v in src.values()) and back.keys() == src.keys()
    for k in src:
        assert [(d.obj_id, d.bbox, d.score) for d in back[k]] == [(d.obj_id, d.bbox, d.score) for d in src[k]]
        assert [d.mask for d in back[k]] == [d.mask for d in src[k]] and all(d.mask is not None for d in src[k])
        assert {d.time for d in back[k]} == {max(d.time for d in src[k])}   # one time per image
    rows = json.loads((tmp_path / "d.json").read_text())
    assert set(rows[0]) == {"scene_id", "image_id", "category_id", "score", "bbox", "time", "segmentation"}
    with pytest.raises(SixdError, match="is a folder"):
        write_detections(tmp_path, src)


def test_sixd_detect_on_images_and_on_a_bop_root(scene_bundle, tmp_path, monkeypatch):
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    img = np.zeros((480, 640, 3), np.uint8)
    files = [tmp_path / "in" / "000003.png", tmp_path / "in" / "000011.png"]
    files[0].parent.mkdir()
    for f in files:
        cv2.imwrite(str(f), img)
    out = tmp_path / "dets.json"
    r = runner.invoke(app, ["detect", *map(str, files), "--out", str(out), "--model-dir", str(scene_bundle.parent),
                            "--obj", "duck", "--overlay", str(tmp_path / "vis"), "--no-verify"])
    assert r.exit_code == 0, r.output
    d = load_detections(out)
    assert sorted(d) == [(0, 3), (0, 11)]
    assert [(x.obj_id, x.bbox) for x in d[(0, 3)]] == [(9, (244.0, 136.0, 160.0, 64.0)), (9, (64.0, 384.0, 32.0, 32.0))]
    assert all(x.time > 0 for v in d.values() for x in v)
    assert sorted(p.name for p in (tmp_path / "vis").iterdir()) == ["000000_000003.png", "000000_000011.png"]
    # a BOP split root: ids from ROOT/test/SCENE/rgb/IM.png
    root = tmp_path / "root"
    (root / "test" / "000002" / "rgb").mkdir(parents=True)
    cv2.imwrite(str(root / "test" / "000002" / "rgb" / "000005.png"), img)
    r = runner.invoke(app, ["detect", str(root), "--out", str(out), "--model", str(scene_bundle), "--no-verify"])
    assert r.exit_code == 0, r.output
    d = load_detections(out)
    assert list(d) == [(2, 5)] and {x.obj_id for x in d[(2, 5)]} == {9, 10}
    r = runner.invoke(app, ["detect", str(tmp_path / "in"), "--out", str(out), "--model", str(scene_bundle)])
    assert r.exit_code == 1 and "not a BOP dataset root" in r.output


# ----------------------------------------------------------------------------- predict and bop


@pytest.fixture(scope="module")
def eggbox_detector(tmp_path_factory) -> Path:
    """The eggbox of the shipped example at its GT box [10, 282, 138, 144] px = input [5, 141, 69,
    72]: centre (39.5, 177) = cell (j 4, i 22) + offset (0.9375, 0.125), size (8.625, 9) cells; the
    duck channel is empty."""
    heat, size, off = maps()
    put(heat, size, off, 1, 22, 4, 0.8, (8.625, 9), (0.9375, 0.125))
    return write_detector_bundle(tmp_path_factory.mktemp("egg") / "detector", heat, size, off)


@pytest.fixture(scope="module")
def eggbox_decoy_detector(tmp_path_factory) -> Path:
    """The eggbox's box of eggbox_detector at 0.4, and a box of the same size on the background,
    around the purple distractor ball (cell i 12, j 24: input [161, 89, 69, 72] -> photo [322, 178,
    138, 144] px), at 0.6."""
    heat, size, off = maps()
    put(heat, size, off, 1, 22, 4, 0.4, (8.625, 9), (0.9375, 0.125))
    put(heat, size, off, 1, 12, 24, 0.6, (8.625, 9), (0.9375, 0.125))
    return write_detector_bundle(tmp_path_factory.mktemp("decoy") / "detector", heat, size, off)


def test_predict_without_bbox_takes_the_box_the_pose_network_verifies(eggbox_decoy_detector, lmo_root, tmp_path,
                                                                      monkeypatch):
    """The detector ranks a background box first; the pose network's heatmap peaks put the eggbox's
    box ahead, and the pose from it matches the ground truth (ADD-S < 0.1 d)."""
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    det = Detector.from_bundle(eggbox_decoy_detector)
    img = read_rgb(EXAMPLE / "000000.png")
    assert [d.bbox for d in det.detect(img, obj_ids=[10])][0] != (10.0, 282.0, 138.0, 144.0)   # the decoy first
    r = runner.invoke(app, ["predict", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--camera",
                            str(EXAMPLE / "camera.json"), "--model-dir", str(eggbox_decoy_detector.parent),
                            "--out", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "p.json").read_text())
    assert a["detection"]["detector_bbox"] == [10.0, 282.0, 138.0, 144.0] and a["detection"]["detector_score"] == pytest.approx(0.4)
    assert box_iou(a["detection"]["bbox"], (10.0, 282.0, 138.0, 144.0)) > 0.9      # refined by the pose (verify.REFINE)
    from sixd_infer.bop import load_model_points, load_models_info
    from sixd_infer.metrics import add_or_adds
    gt = json.loads((EXAMPLE / "gt.json").read_text())
    models = lmo_root / "models"
    info = load_models_info(models / "models_info.json")[10]
    err = add_or_adds(np.array(a["R"]).reshape(3, 3), np.array(a["t"]), np.array(gt["R"]).reshape(3, 3),
                      np.array(gt["t"]), load_model_points(models / "obj_000010.ply"), info.symmetric)
    assert err < 0.1 * info.diameter, f"ADD-S {err:.1f} mm"


def test_predict_without_bbox_uses_the_detector_and_bbox_overrides_it(eggbox_detector, tmp_path, monkeypatch):
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    base = ["predict", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--camera", str(EXAMPLE / "camera.json"),
            "--model-dir", str(eggbox_detector.parent)]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "det.json"), "--overlay", str(tmp_path / "o.png")])
    assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "det.json").read_text())
    assert a["detection"]["source"] == "detector" and a["detection"]["detector_bbox"] == [10.0, 282.0, 138.0, 144.0]
    assert a["detection"]["detector_score"] == pytest.approx(0.8) and a["bbox"] == a["detection"]["bbox"]
    est = PoseEstimator.from_bundle("eggbox", threads=1)              # the score is verified by the pose network
    img = read_rgb(EXAMPLE / "000000.png")
    conf = heatmap_confidence(est, img, [(10.0, 282.0, 138.0, 144.0)], [10])[0]
    # the box: the detector's, refined by the pose the pose network gives it (the camera is known)
    roi = roi_from_bbox((10.0, 282.0, 138.0, 144.0), est.roi_size, est.pad_ratio)
    hm, _, ls = est.initialize(roi.crop(img)[None], est.object_index([10]))
    pb = pose_box(est, 10, roi, hm[0], float(ls[0]), load_camera(EXAMPLE / "camera.json"), 640, 480)
    assert a["bbox"] == pytest.approx(list(blend_boxes((10.0, 282.0, 138.0, 144.0), pb, REFINE)), abs=1e-6)
    assert a["detection"]["score"] == pytest.approx(0.8 * conf, rel=1e-4) and 0.3 < conf < 1
    assert cv2.imread(str(tmp_path / "o.png")).shape == (480, 640, 3)
    r = runner.invoke(app, base + ["--bbox", "10,282,138,144", "--out", str(tmp_path / "given.json")])
    assert r.exit_code == 0, r.output
    b = json.loads((tmp_path / "given.json").read_text())
    assert b["detection"] == {"bbox": [10.0, 282.0, 138.0, 144.0], "score": None, "source": "given"}
    r = runner.invoke(app, base + ["--bbox", ",".join(repr(v) for v in a["bbox"]), "--out", str(tmp_path / "same.json")])
    c = json.loads((tmp_path / "same.json").read_text())
    assert a["R"] == c["R"] and a["t"] == c["t"]              # the same box gives the same pose
    r = runner.invoke(app, base + ["--bbox", "12,280,136,146", "--out", str(tmp_path / "other.json")])
    assert json.loads((tmp_path / "other.json").read_text())["detection"]["bbox"] == [12.0, 280.0, 136.0, 146.0]


def _one_line_error(r, *needles):
    assert r.exit_code == 1, r.output
    assert len([ln for ln in r.output.strip().splitlines() if ln.strip()]) <= 2 and "Traceback" not in r.output
    for n in needles:
        assert n in r.output.replace("\n", " "), r.output


def test_predict_object_not_found_and_no_detector(eggbox_detector, tmp_path, monkeypatch, no_shipped_detector):
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    args = ["predict", str(EXAMPLE / "000000.png"), "--camera", str(EXAMPLE / "camera.json")]
    r = runner.invoke(app, args + ["--obj", "duck", "--model-dir", str(eggbox_detector.parent)])
    _one_line_error(r, "no duck found", "--bbox")
    (tmp_path / "poses").mkdir()      # a folder with the pose bundle and no detector
    (tmp_path / "poses" / "lmo8").symlink_to(LMO8_DIR)
    r = runner.invoke(app, args + ["--obj", "eggbox", "--model-dir", str(tmp_path / "poses")])
    _one_line_error(r, "no box", "no detector is installed", "--bbox")


def test_bop_without_detections_runs_the_detector(eggbox_detector, lmo_root, tmp_path, monkeypatch,
                                                  no_shipped_detector):
    """One LM-O image, eggbox only: the stub's box gives a row; the settings record the detector's
    graph hash in place of a detections file's, and the image time covers the detector's."""
    from sixd_infer.bop import read_results
    from sixd_infer.bop.batch import run_bop
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    out = tmp_path / "r.csv"
    s = run_bop(lmo_root, None, out, objects="eggbox", model_dir=eggbox_detector.parent, limit=1, threads=1)
    rows = read_results(out)
    assert s.n_images == 1 and len(s.detector_ms) == 1 and s.n_targets == 1 and s.n_no_detection == 0
    # one row: a checked pose, or a failed one's best effort (written with a near-zero score)
    assert len(rows) == 1 and s.n_failed == s.n_failed_written
    assert rows[0].obj_id == 10 and rows[0].time >= s.detector_ms[0] / 1e3
    st = json.loads((tmp_path / "r.csv.settings.json").read_text())
    assert st["detector_sha256"] == load_detector_bundle(eggbox_detector).manifest.graph["sha256"]
    assert "detections_sha256" not in st and st["verify"] is True
    with pytest.raises(SixdError, match="other settings.*verify"):       # a resume without verification: refused
        run_bop(lmo_root, None, out, objects="eggbox", model_dir=eggbox_detector.parent, limit=2, threads=1,
                resume=True, verify=False)
    (tmp_path / "poses").mkdir()      # a folder with the pose bundle and no detector
    (tmp_path / "poses" / "lmo8").symlink_to(LMO8_DIR)
    r = runner.invoke(app, ["bop", str(lmo_root), "--out", str(tmp_path / "r2.csv"), "--objects", "eggbox",
                            "--model-dir", str(tmp_path / "poses"), "--limit", "1"])
    _one_line_error(r, "no detector is installed")
    # --int8: the int8 pose bundle and the int8 detector, never the fp32 detector beside it
    import shutil
    both = tmp_path / "both"
    shutil.copytree(eggbox_detector, both / "fp32_det")
    _mark_int8(shutil.copytree(eggbox_detector, both / "int8_det"))
    r = runner.invoke(app, ["bop", str(lmo_root), "--out", str(tmp_path / "r3.csv"), "--objects", "eggbox",
                            "--model-dir", str(both), "--limit", "1", "--int8"])
    assert r.exit_code == 0, r.output
    st = json.loads((tmp_path / "r3.csv.settings.json").read_text())
    assert Path(st["detector"]) == both / "int8_det" and st["precision"] == "int8"
    r = runner.invoke(app, ["bop", str(lmo_root), "--out", str(tmp_path / "r4.csv"), "--objects", "eggbox",
                            "--model-dir", str(eggbox_detector.parent), "--limit", "1", "--int8"])
    _one_line_error(r, "no int8 detector is installed")


# ----------------------------------------------------------------------------- recall and AP


def test_average_precision_on_known_cases():
    # 2 GT; best first: TP, FP, TP, FP -> recall .5 .5 1 1, precision 1 .5 2/3 .5 -> AP .5 * 1 + .5 * 2/3
    assert average_precision([0.9, 0.8, 0.7, 0.3], [True, False, True, False], 2) == pytest.approx(5 / 6)
    assert average_precision([0.3, 0.9, 0.7, 0.8], [False, True, True, False], 2) == pytest.approx(5 / 6)
    assert average_precision([0.5, 0.4], [True, True], 2) == pytest.approx(1.0)
    assert average_precision([0.5], [True], 4) == pytest.approx(0.25)
    assert average_precision([0.5], [False], 1) == 0.0 and average_precision([], [], 0) == 0.0


def test_match_takes_each_gt_once():
    gt = [[0, 0, 10, 10], [100, 100, 10, 10]]
    tp, iou = match([[0, 0, 10, 10], [1, 0, 10, 10], [100, 100, 10, 12], [50, 50, 5, 5]], gt)
    assert tp == [True, False, True, False]                   # the second box finds its GT taken
    assert iou[0] == 1.0 and iou[1] == pytest.approx(90 / 110) and iou[3] == 0.0


def test_recall_and_ap_on_real_ground_truth(lmo_root, tmp_path):
    """Two duck targets of LM-O. GT boxes from the model's vertices projected with cv2.projectPoints
    (independent of the code under test). Image A: the GT box (0.9) and a far box (0.3); image B: a
    far box (0.8) above the GT box shifted by a tenth of its width (0.7). Top-1 recall 1/2; AP: TP,
    FP, TP, FP over 2 GT = 5/6."""
    from sixd_infer.bop import BopDataset
    ds = BopDataset(lmo_root)
    tg = sorted((t for t in ds.targets() if t.obj_id == 9), key=lambda t: (t.scene_id, t.im_id))[:2]
    (tmp_path / "t.json").write_text(json.dumps([{"scene_id": t.scene_id, "im_id": t.im_id, "obj_id": 9,
                                                  "inst_count": 1} for t in tg]))
    pts = ds.model_points(9)
    boxes = []
    for t in tg:
        (g,) = ds.gt(t.scene_id, t.im_id, 9)
        uv = cv2.projectPoints(pts, cv2.Rodrigues(g.R)[0], g.t, ds.K(t.scene_id, t.im_id), None)[0].reshape(-1, 2)
        lo, hi = np.clip(uv.min(0), 0, [640, 480]), np.clip(uv.max(0), 0, [640, 480])
        boxes.append((*lo, *(hi - lo)))
    far = (0.0, 0.0, 5.0, 5.0)
    ka, kb = (tg[0].scene_id, tg[0].im_id), (tg[1].scene_id, tg[1].im_id)
    shifted = (boxes[1][0] + 0.1 * boxes[1][2],) + tuple(boxes[1][1:])
    dets = {ka: [Detection(9, boxes[0], 0.9), Detection(9, far, 0.3)],
            kb: [Detection(9, far, 0.8), Detection(9, shifted, 0.7)]}
    res = evaluate_detections(lmo_root, dets, [9], targets_path=tmp_path / "t.json")
    assert res[9]["n_targets"] == 2 and res[9]["n_detections"] == 4
    assert res[9]["recall_top1"] == 50.0 and res[9]["ap"] == pytest.approx(83.3)
    assert res[9]["median_iou_top1"] == pytest.approx(0.5, abs=0.01)        # IoU 1 and 0 -> median 0.5
    assert res["mean"] == {"recall_top1": 50.0, "ap": 83.3}


# ----------------------------------------------------------------------------- training and export


def test_targets_decode_back_to_their_boxes():
    """CenterNet targets of hand-made boxes, read back as the graph's outputs (peaks by a 3x3
    maximum filter): the decode returns the boxes."""
    pytest.importorskip("torch")
    from scipy.ndimage import maximum_filter
    from sixd_models.detector import PRESETS, centernet_targets
    from dataclasses import replace
    cfg = replace(PRESETS["tiny"], n_objects=2)                 # 64 x 48 px: 8 x 6 cells
    boxes = np.array([[10.3, 5.2, 20.0, 16.0], [40.0, 20.0, 12.0, 20.0], [3.0, 30.0, 9.0, 9.0]])
    t = centernet_targets(boxes, np.array([0, 1, 1]), cfg)
    h, w = cfg.output_size
    size, off = np.zeros((2, h, w), np.float32), np.zeros((2, h, w), np.float32)
    for m in np.flatnonzero(t["mask"]):
        size[:, t["ind"][m] // w, t["ind"][m] % w] = t["size"][m]
        off[:, t["ind"][m] // w, t["ind"][m] % w] = t["offset"][m]
    heat = t["heatmap"]
    peak = (maximum_filter(heat, size=(1, 3, 3), mode="constant") == heat) & (heat > 0)
    ch, score, got = decode(heat, peak, size, off, 8, 0.99)
    assert sorted(zip(ch.tolist(), np.round(got, 4).tolist())) == sorted(zip([0, 1, 1], np.round(boxes, 4).tolist()))
    assert np.all(score == 1.0)


@pytest.fixture(scope="module")
def multi_data(tmp_path_factory, lmo_root) -> Path:
    """4 small (160 x 120) synthetic tabletop scenes of the duck and the eggbox, 2-3 objects each."""
    pytest.importorskip("torch")
    from sixd_models.synth import generate
    from sixd_infer.objects import LMO_K
    out = tmp_path_factory.mktemp("det_data")
    K = LMO_K * [[0.25], [0.25], [1.0]]
    generate(lmo_root / "models", [9, 10], 4, out, seed=5, K=K, width=160, height=120, backend="numpy",
             objects_per_image=(2, 3), n_distractors=(0, 1), poses="tabletop")
    return out


def test_sampler_without_augmentation_is_the_runtime_letterbox(multi_data):
    from sixd_models.detector import PRESETS
    from sixd_models.detector_train import DetectionSampler, DetectorTrainConfig, load_image_boxes
    from dataclasses import replace
    cfg = replace(PRESETS["tiny"], n_objects=2)
    images = load_image_boxes([multi_data], [9, 10])
    sampler = DetectionSampler(images, cfg, DetectorTrainConfig())
    it = next(i for i in images if len(i.boxes))
    x, boxes, labels = sampler.view(it, np.random.default_rng(0), augment=False)
    canvas, sx, sy = letterbox(sampler.image(it.image), cfg.input_width, cfg.input_height)
    assert (sx, sy) == (0.4, 0.4) and np.array_equal(x, canvas)
    keep = (it.boxes[:, 2] * 0.4 >= 2) & (it.boxes[:, 3] * 0.4 >= 2)      # boxes under 2 input px are dropped
    np.testing.assert_allclose(boxes, it.boxes[keep] * 0.4)
    assert list(labels) == list(it.labels[keep])
    b = sampler.sample(3, np.random.default_rng(1))
    assert b["image"].shape == (3, 3, 48, 64) and b["heatmap"].shape == (3, 2, 6, 8)
    assert b["image"].dtype == np.float32 and 0.0 <= b["image"].min() and b["image"].max() <= 1.0


def test_whole_object_boxes_are_the_projected_models_and_hold_the_visible_part(multi_data, lmo_root):
    """`--box obj` (the shipped detector's training boxes) trains on the box of the whole projected model,
    the box the detector is measured against, not the visible part's."""
    from sixd_infer.bop import load_model_points
    from sixd_infer.bop.diagnose import projected_box
    from sixd_models.detector_train import load_image_boxes
    vis = load_image_boxes([multi_data], [9, 10], min_visib=0.0)
    whole = load_image_boxes([multi_data], [9, 10], min_visib=0.0, box="obj")
    sd = next(p.parent for p in multi_data.rglob("scene_gt.json"))
    gt, cam = (json.loads((sd / f).read_text()) for f in ("scene_gt.json", "scene_camera.json"))
    pts = {o: load_model_points(lmo_root / "models" / f"obj_{o:06d}.ply") for o in (9, 10)}
    n_hidden = 0
    for v, w in zip(vis, whole):
        assert v.image == w.image and list(v.labels) == list(w.labels)
        im = str(int(v.image.stem))
        K = np.array(cam[im]["cam_K"], float).reshape(3, 3)
        anns = [a for a in gt[im] if a["obj_id"] in (9, 10)]
        for a, bv, bw in zip(anns, v.boxes, w.boxes):
            ref = projected_box(pts[a["obj_id"]], np.array(a["cam_R_m2c"]).reshape(3, 3), np.array(a["cam_t_m2c"]),
                                K, 160, 120)
            edges = lambda b: np.array([b[0], b[1], min(b[0] + b[2], 160), min(b[1] + b[3], 120)])
            assert np.abs(edges(bw) - edges(ref)).max() <= 1.5, (bw, ref)           # pixel-edged, so within 1.5 px
            assert bw[0] <= bv[0] + 1 and bw[1] <= bv[1] + 1                          # it holds the visible box
            assert bw[0] + bw[2] >= bv[0] + bv[2] - 1 and bw[1] + bw[3] >= bv[1] + bv[3] - 1
            n_hidden += bool(bw[2] * bw[3] > 1.2 * bv[2] * bv[3])
    assert n_hidden >= 1, "no hidden object in the fixture: the test would not tell the two boxes apart"


def test_tiny_train_resume_export_and_runtime_parity(multi_data, lmo_root, tmp_path, monkeypatch):
    import torch
    from sixd_export.detector_export import torch_outputs
    from sixd_models.detector_train import detector_from_checkpoint
    from sixd_models.train import load_checkpoint
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    run = tmp_path / "run"
    base = ["train-detector", str(multi_data), "--obj", "duck", "--obj", "eggbox", "--models-dir",
            str(lmo_root / "models"), "--out", str(run), "--config", "tiny", "--batch", "2"]
    r = runner.invoke(app, base + ["--iters", "2"])
    assert r.exit_code == 0, r.output
    ck = load_checkpoint(run / "detector.pt")
    assert ck["iteration"] == 2 and ck["obj_ids"] == [9, 10] and "pretrained" in ck["recipe"]
    _one_line_error(runner.invoke(app, base + ["--iters", "3"]), "already holds detector.pt", "--resume")
    _one_line_error(runner.invoke(app, [a if a != "eggbox" else "ape" for a in base] + ["--iters", "3", "--resume"]),
                    "trained for objects [9, 10]")
    r = runner.invoke(app, base + ["--iters", "3", "--resume"])
    assert r.exit_code == 0, r.output
    ck = load_checkpoint(run / "detector.pt")
    assert ck["iteration"] == 3
    fresh = [a if a != str(run) else str(tmp_path / "new") for a in base]
    _one_line_error(runner.invoke(app, fresh + ["--resume"]), "holds no detector.pt")
    bundle = tmp_path / "models" / "det"
    r = runner.invoke(app, ["export-detector", str(run / "detector.pt"), "--out", str(bundle)])
    assert r.exit_code == 0, r.output
    m = load_detector_bundle(bundle).manifest
    assert m.obj_ids == [9, 10] and (m.input_width, m.input_height) == (64, 48) and m.recipe["iters"] == 3
    assert max(v for p in m.parity.values() for k, v in p.items() if k != "peak_mismatch") < 1e-4
    # onnxruntime through the runtime against torch on a real synthetic photo
    det = Detector.from_bundle(None, bundle.parent, threads=1)
    img = cv2.cvtColor(cv2.imread(str(next((multi_data / "train" / "000000" / "rgb").glob("*.png")))), cv2.COLOR_BGR2RGB)
    got, sx, sy = det.outputs(img)
    _, net = detector_from_checkpoint(ck)
    canvas, _, _ = letterbox(img, 64, 48)
    ref = torch_outputs(net.float(), np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], np.float32) / 255.0)
    for k in ("heatmap", "size", "offset"):
        assert np.abs(got[k] - ref[k][0]).max() < 1e-4, k
    assert np.array_equal(got["peak"], ref["peak"][0])
    dets = det.detect(img, score_threshold=0.0)
    assert dets and all(d.obj_id in (9, 10) for d in dets)
    # the bundle's graph back into torch: the checkpoint's function; a new run starts from it
    from sixd_export.onnx_import import import_detector_bundle
    _, imported, _ = import_detector_bundle(bundle)
    back = torch_outputs(imported, np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], np.float32) / 255.0)
    for k in ("heatmap", "size", "offset"):
        assert np.abs(back[k] - ref[k]).max() < 1e-4, k
    again = [a if a != str(run) else str(tmp_path / "again") for a in base]
    _one_line_error(runner.invoke(app, again + ["--iters", "1", "--init-from", str(tmp_path / "nowhere")]),
                    "not a detector bundle folder")
    _one_line_error(runner.invoke(app, [a if a != "eggbox" else "ape" for a in again] + ["--iters", "1", "--init-from",
                                                                                          str(bundle)]), "detects objects [9, 10]")
    r = runner.invoke(app, again + ["--iters", "1", "--lr", "1e-12", "--init-from", str(bundle)])
    assert r.exit_code == 0, r.output
    ck2 = load_checkpoint(tmp_path / "again" / "detector.pt")
    assert ck2["recipe"]["init_from_recipe"]["bundle"] == str(bundle)
    assert ck2["recipe"].get("pretrained") == ck2["recipe"]["init_from_recipe"].get("pretrained")  # its lineage's
    src = imported.state_dict()
    for k, v in ck2["detector"].items():
        if k.endswith("weight") and v.dim() == 4:                 # convolutions: the bundle's (lr ~ 0)
            assert torch.allclose(v.float(), src[k], atol=1e-6), k


def test_bench_times_the_detector_per_stage_and_the_timings_add_up(scene_bundle, lmo_root):
    from sixd_export.bench import BenchOptions, _detector, detector_timings
    from sixd_infer.images import read_rgb
    det = Detector.from_bundle(scene_bundle, threads=1)
    tm: dict = {}
    assert boxes_of(det.detect(np.zeros((480, 640, 3), np.uint8), timings=tm))[0][0] == 9   # same boxes as untimed
    assert set(tm) == {"prep", "graph", "post", "total"} and tm["total"] >= tm["prep"] + tm["graph"] + tm["post"] > 0
    photo = read_rgb(next((lmo_root / "test").glob("*/rgb/*.png")))
    res = detector_timings(det, [photo], repeats=3)
    assert res["image"] == [640, 480] and res["input"] == [320, 240] and res["boxes_per_image"] == 4
    st = res["stages"]
    assert all(st[s]["n"] == 3 and 0 < st[s]["median"] <= st[s]["p90"] for s in st)
    assert st["total"]["median"] >= st["graph"]["median"]
    assert _detector(BenchOptions(detector=None), [], {}) is None              # --detector none: skipped


def test_measure_detector_merges_splits_into_one_accuracy_record(lmo_root, tmp_path):
    """benchmarks/measure_detector.py --accuracy-out: a second split is added beside the first (each with
    its command), the figures are those of evaluate_detections on the same file."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("measure_detector", Path(__file__).resolve().parents[1]
                                                  / "benchmarks" / "measure_detector.py")
    md = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(md)
    from sixd_infer.bop.detection_eval import evaluate_detections
    dets = lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    out = tmp_path / "acc.json"
    md.main([str(dets), "--objects", "duck,glue", "--accuracy-out", str(out), "--command", "made by X"])
    md.main([str(dets), "--objects", "duck,glue", "--accuracy-out", str(out), "--split", "again"])
    rec = json.loads(out.read_text())
    ref = evaluate_detections(lmo_root, dets, [9, 11], iou_thr=0.5)
    assert set(rec) == {"duck", "glue"} and set(rec["duck"]) == {"real_lmo", "again"}
    assert rec["duck"]["real_lmo"]["recall_top1_iou50"] == ref[9]["recall_top1"] == rec["duck"]["again"]["recall_top1_iou50"]
    assert rec["glue"]["real_lmo"]["command"].startswith("made by X && python benchmarks/measure_detector.py")
    assert not rec["glue"]["again"]["command"].startswith("made by X")


def test_train_detector_resume_keeps_the_runs_own_settings(multi_data, lmo_root, tmp_path):
    """`sixd train-detector --resume` goes on with the checkpoint's learning rate, seed and boxes (not
    the defaults); an option given again overrides its setting; `--workers 2` draws the batches in
    two processes."""
    from sixd_models.train import load_checkpoint
    run = tmp_path / "run"
    base = ["train-detector", str(multi_data), "--obj", "duck", "--obj", "eggbox", "--models-dir",
            str(lmo_root / "models"), "--out", str(run), "--config", "tiny", "--batch", "2"]
    r = runner.invoke(app, base + ["--iters", "1", "--lr", "0.0005", "--seed", "3", "--box", "obj"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, base + ["--iters", "2", "--resume"])
    assert r.exit_code == 0, r.output
    tc = load_checkpoint(run / "detector.pt")["train_cfg"]
    assert (tc["lr"], tc["seed"], tc["box"], tc["iters"]) == (0.0005, 3, "obj", 2)
    r = runner.invoke(app, base + ["--iters", "3", "--resume", "--lr", "0.0002"])
    assert r.exit_code == 0, r.output
    tc = load_checkpoint(run / "detector.pt")["train_cfg"]
    assert (tc["lr"], tc["seed"], tc["box"]) == (0.0002, 3, "obj")
    r = runner.invoke(app, base + ["--iters", "4", "--resume", "--workers", "2"])   # batch processes
    assert r.exit_code == 0, r.output
    ck = load_checkpoint(run / "detector.pt")
    assert ck["iteration"] == 4 and ck["train_cfg"]["workers"] == 2 and ck["train_cfg"]["seed"] == 3


def test_verify_gate_flag_reaches_detect_and_bop(eggbox_decoy_detector, lmo_root, tmp_path, monkeypatch,
                                                 no_shipped_detector):
    """`--verify-gate`: the decoy (0.6) and the eggbox (0.4) are 0.67 apart, so a gate of 0.7 keeps the
    detector's order (scores x KEPT_SCALE, the decoy first) while 0.6 and the default (0) verify them and
    put the eggbox first; `sixd bop` records the gate in its settings; a gate outside [0, 1] is a
    one-line error."""
    from sixd_infer.verify import KEPT_SCALE
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    gt = (10.0, 282.0, 138.0, 144.0)
    base = ["detect", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--model-dir", str(eggbox_decoy_detector.parent)]
    ranked = {}
    for gate in (None, "0.6", "0.7"):
        out = tmp_path / f"d{gate}.json"
        r = runner.invoke(app, base + ["--out", str(out)] + (["--verify-gate", gate] if gate else []))
        assert r.exit_code == 0, r.output
        ranked[gate] = sorted(next(iter(load_detections(out).values())), key=lambda d: -d.score)
    assert tuple(ranked[None][0].bbox) == gt and tuple(ranked["0.6"][0].bbox) == gt
    kept = ranked["0.7"]                                  # not verified: the decoy first, both scores x KEPT_SCALE
    assert tuple(kept[0].bbox) != gt and tuple(kept[1].bbox) == gt
    assert [d.score for d in kept[:2]] == [pytest.approx(0.6 * KEPT_SCALE, abs=2e-3), pytest.approx(0.4 * KEPT_SCALE, abs=2e-3)]
    _one_line_error(runner.invoke(app, base + ["--out", str(tmp_path / "x.json"), "--verify-gate", "1.5"]),
                    "--verify-gate must be in [0, 1]")
    r = runner.invoke(app, ["bop", str(lmo_root), "--out", str(tmp_path / "r.csv"), "--objects", "eggbox",
                            "--model-dir", str(eggbox_decoy_detector.parent), "--limit", "1", "--verify-gate", "0.7"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "r.csv.settings.json").read_text())["verify_gate"] == 0.7
    _one_line_error(runner.invoke(app, ["bop", str(lmo_root), "--out", str(tmp_path / "r3.csv"), "--objects", "eggbox",
                                        "--model-dir", str(eggbox_decoy_detector.parent), "--verify-gate", "-1"]),
                    "--verify-gate must be in [0, 1]")


def test_export_at_a_larger_input_runs_the_same_weights_on_the_photo_seen_larger(multi_data, lmo_root, tmp_path,
                                                                                  monkeypatch):
    """`sixd export-detector --input-size WxH`: the trained weights at another input (the shipped
    detector runs at 448 x 336 what was trained at 320 x 240); the graph is torch's function at that
    size, the manifest says the size and the recipe the trained one, and bad sizes are one-line errors."""
    from sixd_export.detector_export import torch_outputs
    from sixd_models.detector_train import detector_from_checkpoint
    from sixd_models.train import load_checkpoint
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    run = tmp_path / "run"
    r = runner.invoke(app, ["train-detector", str(multi_data), "--obj", "duck", "--obj", "eggbox", "--models-dir",
                            str(lmo_root / "models"), "--out", str(run), "--config", "tiny", "--batch", "2",
                            "--iters", "2"])
    assert r.exit_code == 0, r.output
    bundle = tmp_path / "models" / "det96"
    r = runner.invoke(app, ["export-detector", str(run / "detector.pt"), "--out", str(bundle), "--input-size", "96x80"])
    assert r.exit_code == 0, r.output
    m = load_detector_bundle(bundle).manifest
    assert (m.input_width, m.input_height) == (96, 80) and m.recipe["trained_input"] == [64, 48]
    assert (m.model_config["input_width"], m.model_config["input_height"]) == (96, 80)
    det = Detector.from_bundle(bundle, threads=1)
    img = cv2.cvtColor(cv2.imread(str(next((multi_data / "train" / "000000" / "rgb").glob("*.png")))), cv2.COLOR_BGR2RGB)
    got, sx, sy = det.outputs(img)
    assert got["heatmap"].shape == (2, 10, 12) and (sx, sy) == (0.6, 0.6)         # 160 x 120 photo -> 96 x 72 px
    _, net = detector_from_checkpoint(load_checkpoint(run / "detector.pt"))
    canvas, _, _ = letterbox(img, 96, 80)
    ref = torch_outputs(net.float(), np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], np.float32) / 255.0)
    for k in ("heatmap", "size", "offset"):
        assert np.abs(got[k] - ref[k][0]).max() < 1e-4, k
    base = ["export-detector", str(run / "detector.pt"), "--out", str(tmp_path / "bad"), "--input-size"]
    _one_line_error(runner.invoke(app, base + ["96x60"]), "multiples of 16")
    _one_line_error(runner.invoke(app, base + ["96"]), "WIDTHxHEIGHT")


# ----------------------------------------------------------------------------- int8 detectors


def _mark_int8(folder: Path) -> Path:
    m = json.loads((folder / MANIFEST).read_text())
    m["precision"] = "int8"
    (folder / MANIFEST).write_text(json.dumps(m))
    clear_index()
    return folder


def test_an_int8_detector_is_taken_only_when_asked_for(scene_bundle, tmp_path, monkeypatch, no_shipped_detector):
    """One folder with the scene detector (fp32) and an int8 one whose graph finds one other duck box:
    no precision gives the fp32 one even though the int8 one sorts first; --int8 gives the int8 one's
    box through `sixd detect`; where there is none, one line says how to build it."""
    import shutil
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    d = tmp_path / "models"
    shutil.copytree(scene_bundle, d / "z_fp32")
    heat, size, off = maps()
    put(heat, size, off, 0, 20, 30, 0.8, (4, 4), (0.0, 0.0))     # centre (240, 160), box [224, 144, 32, 32]
    _mark_int8(write_detector_bundle(d / "a_int8", heat, size, off))
    assert find_detector(d) == find_detector(d, 9) == d / "z_fp32"
    assert find_detector(d, 9, "int8") == find_detector(d, None, "int8") == d / "a_int8"
    assert Detector.from_bundle(None, d, precision="int8").bundle.manifest.precision == "int8"
    with pytest.raises(SixdError, match="no int8 detector is installed.*sixd quantize"):
        find_detector(scene_bundle.parent, 9, "int8")
    with pytest.raises(SixdError, match="unknown precision"):
        find_detector(d, 9, "fp16")
    img = tmp_path / "000001.png"
    cv2.imwrite(str(img), np.zeros((H, W, 3), np.uint8))
    out = tmp_path / "dets.json"
    for flags, want in (([], (122.0, 68.0, 80.0, 32.0)), (["--int8"], (224.0, 144.0, 32.0, 32.0))):
        r = runner.invoke(app, ["detect", str(img), "--out", str(out), "--model-dir", str(d), "--obj", "duck",
                                "--no-verify", *flags])
        assert r.exit_code == 0, r.output
        assert next(iter(load_detections(out).values()))[0].bbox == want, flags
    r = runner.invoke(app, ["detect", str(img), "--out", str(out), "--model", str(d / "z_fp32"), "--int8"])
    assert r.exit_code == 1 and "leave out --int8" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["models", "--model-dir", str(d)])
    assert r.exit_code == 0 and "int8" in r.output and "fp32" in r.output, r.output


def test_quantize_a_detector_keeps_its_boxes_on_the_shipped_example(tmp_path, monkeypatch):
    """`sixd quantize DETECTOR` writes an int8 detector (QDQ graph, its own hash, precision, recipe and
    parity against fp32) whose best eggbox box on the shipped example stays on the true box as the fp32
    one's does; the int8 detector then serves `sixd predict --int8` without --bbox."""
    pytest.importorskip("torch")                               # sixd quantize is a training-side command
    onnx = pytest.importorskip("onnx")
    from sixd_infer.bop.diagnose import box_iou
    from sixd_infer.bundle import SHIPPED_DIR
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    src = next(e.path for e in detector_index(SHIPPED_DIR) if e.precision == "fp32")
    data = tmp_path / "data" / "train" / "000000" / "rgb"       # a synth-style root: ROOT/train/SCENE/rgb
    data.mkdir(parents=True)
    for i, p in enumerate([EXAMPLE / "000000.png"] * 2):
        img = cv2.imread(str(p))
        cv2.imwrite(str(data / f"{i:06d}.png"), img if i == 0 else cv2.flip(img, 1))
    out = tmp_path / "models" / "det-int8"
    r = runner.invoke(app, ["quantize", str(src), "--out", str(out), "--data", str(tmp_path / "data"),
                            "--n-calib", "2", "--reduce-range"])
    assert r.exit_code == 0, r.output
    b = load_detector_bundle(out)                              # the manifest's hash matches the new graph
    m = b.manifest
    assert m.precision == "int8" and m.recipe["quantize"]["n_calib"] == 2 and m.recipe["quantize"]["reduce_range"]
    assert m.accuracy == {} and 0 < m.parity["int8_vs_fp32_heatmap"]["max_abs"] < 0.5
    assert "QuantizeLinear" in {n.op_type for n in onnx.load(str(b.graph)).graph.node}
    gt = json.loads((EXAMPLE / "gt.json").read_text())
    rgb = read_rgb(EXAMPLE / "000000.png")
    boxes = {}
    for k, det in (("fp32", Detector.from_bundle(src)), ("int8", Detector.from_bundle(out))):
        boxes[k] = det.detect(rgb, obj_ids=[10], max_per_obj=1)[0].bbox
    assert box_iou(boxes["int8"], boxes["fp32"]) > 0.8 and box_iou(boxes["int8"], gt["bbox"]) > 0.8, boxes
    r = runner.invoke(app, ["quantize", str(out), "--out", str(tmp_path / "again"), "--data", str(tmp_path / "data")])
    assert r.exit_code == 1 and "already an int8 detector" in r.output
    r = runner.invoke(app, ["predict", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--camera",
                            str(EXAMPLE / "camera.json"), "--int8", "--model-dir", str(out.parent),
                            "--out", str(tmp_path / "pose.json")])
    assert r.exit_code == 0, r.output
    det = json.loads((tmp_path / "pose.json").read_text())["detection"]
    assert det["source"] == "detector" and Path(det["detector"]) == out and box_iou(det["bbox"], gt["bbox"]) > 0.7


def test_detect_refines_the_verified_boxes_when_the_camera_is_known(eggbox_detector, lmo_root, tmp_path, monkeypatch,
                                                                   no_shipped_detector):
    """`sixd detect IMAGE --camera`: the eggbox's verified box is the detector's (10,282,138,144) refined by the pose,
    the same box `sixd predict` takes (verify.REFINE), still on the eggbox (IoU > 0.9); without --camera it is the
    detector's box; --camera with a BOP root (which has its own cameras) is a one-line error."""
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    gt = (10.0, 282.0, 138.0, 144.0)
    base = ["detect", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--model-dir", str(eggbox_detector.parent)]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "plain.json")])
    assert r.exit_code == 0, r.output
    assert tuple(next(iter(load_detections(tmp_path / "plain.json").values()))[0].bbox) == gt
    r = runner.invoke(app, base + ["--camera", str(EXAMPLE / "camera.json"), "--out", str(tmp_path / "cam.json")])
    assert r.exit_code == 0, r.output
    box = next(iter(load_detections(tmp_path / "cam.json").values()))[0].bbox
    r = runner.invoke(app, ["predict", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--camera",
                            str(EXAMPLE / "camera.json"), "--model-dir", str(eggbox_detector.parent),
                            "--out", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    pred = json.loads((tmp_path / "p.json").read_text())["detection"]
    assert tuple(box) != gt and box_iou(box, gt) > 0.9
    assert list(box) == pytest.approx(pred["bbox"], abs=0.01) and pred["detector_bbox"] == list(gt)
    _one_line_error(runner.invoke(app, ["detect", str(lmo_root), "--out", str(tmp_path / "x.json"), "--camera",
                                        str(EXAMPLE / "camera.json"), "--model-dir", str(eggbox_detector.parent)]),
                    "--camera is for image files")
