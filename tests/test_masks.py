"""Detection masks: the BOP / COCO run-length encodings against pycocotools' own strings and the real
detections file (the file round trip: tests/test_detector.py), the mask's outline moved onto the photo's edges, the refinement with the real
CosyPose masks against the LM-O ground truth, and the wiring through `sixd bop` and `sixd predict`."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from sixd_infer import edges
from sixd_infer.bop.detections import coco_counts, load_detections, parse_rle
from sixd_infer.bop.inout import Rle
from sixd_infer.errors import SixdError
from sixd_infer.pnp import project

from conftest import REPO

LMO8 = REPO / "sixd_infer" / "bundles" / "lmo8"
EXAMPLE = REPO / "examples" / "eggbox"

# written by pycocotools 2.0.11 (mask.encode of the Fortran-ordered uint8 mask), the independent truth
SMALL_STRING = "01305074E00000000000?L"
SMALL = np.zeros((9, 12), bool)
SMALL[2:7, 3:10] = True
SMALL[4, 0:2] = True
SMALL[8, 11] = True
SMALL[0, 0] = True
# the first detection of the real file (image 415, the duck), its mask as pycocotools compresses it
DUCK_STRING = ("jna5:d>4L7J2O2N1O1O2N001O1O100O1O1N1F<M101N101O1O1O000000000010O0010O0001O1O002N1O3M1O1N3N002M102N"
               "002N2N1N2N102M1O3M2N3L3M4N3Je]m2")


def test_rle_decodes_pycocotools_strings_and_bop_run_lists_alike(lmo_root):
    assert (Rle(9, 12, tuple(coco_counts(SMALL_STRING))).decode() == SMALL).all()
    assert Rle.encode(SMALL).counts == tuple(coco_counts(SMALL_STRING))
    first = json.loads((lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json").read_text())[0]
    assert (first["image_id"], first["category_id"]) in ((415, 9), ("415", "9"))
    runs = parse_rle(first["segmentation"], "test").decode()
    assert runs.shape == (480, 640) and runs.sum() == 2240          # pycocotools' area of it
    assert (parse_rle({"size": [480, 640], "counts": DUCK_STRING}, "test").decode() == runs).all()
    x, y, w, h = json.loads(first["bbox"]) if isinstance(first["bbox"], str) else first["bbox"]
    ys, xs = np.nonzero(runs)                                        # the mask lies in its box
    assert xs.min() >= x - 1 and xs.max() <= x + w + 1 and ys.min() >= y - 1 and ys.max() <= y + h + 1


@pytest.mark.parametrize("seg, words", [({"size": [4, 5], "counts": [3, 4]}, "sum to 7, not 4 x 5"),
                                        ({"size": [4, 5], "counts": [30, -10]}, "negative"),
                                        ([[1, 2, 3, 4, 5, 6]], "must be an RLE mask")])
def test_a_broken_mask_is_a_one_line_error_naming_the_entry(tmp_path, seg, words):
    p = tmp_path / "d.json"
    p.write_text(json.dumps([{"scene_id": 2, "image_id": 3, "category_id": 9, "score": 0.5,
                              "bbox": [1, 2, 3, 4], "segmentation": seg}]))
    with pytest.raises(SixdError) as e:
        load_detections(p)
    assert "entry 0" in str(e.value) and words in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("shrink", [0, 1, 2, 3])
def test_outline_offset_finds_how_far_a_mask_lies_inside_the_edges(shrink):
    """A drawn object (an ellipse and a notch, 4x supersampled) and its mask eroded by `shrink` px:
    the outline is moved back out by that many px (within 1 px where the erosion's square kernel
    cuts corners deeper)."""
    big = np.full((480, 640), 60, np.uint8)
    cv2.ellipse(big, (320, 240), (160, 100), 20, 0, 360, 200, -1)
    cv2.rectangle(big, (300, 120), (360, 170), 60, -1)
    img = cv2.resize(big, (160, 120), interpolation=cv2.INTER_AREA)
    mask = img > 130
    if shrink:
        mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=shrink) > 0
    g = edges.image_gradients(np.dstack([img] * 3), None, mask)
    assert g.mask_offset in (shrink, shrink + 1) if shrink >= 2 else g.mask_offset == shrink


def model_mask(mesh: trimesh.Trimesh, R, t, K, size) -> np.ndarray:
    """(H,W) bool: the mesh's faces filled at the pose (the whole silhouette)."""
    m = np.zeros((size[1], size[0]), np.uint8)
    p = np.round(project(mesh.vertices, R, t, K) * 8).astype(np.int32)
    for f in mesh.faces:
        cv2.fillConvexPoly(m, p[f], 1, lineType=cv2.LINE_8, shift=3)
    return m > 0


def test_refine_with_the_detections_masks_brings_perturbed_gt_poses_back_on_real_photographs(lmo_root):
    """Real photographs, real masks (CosyPose's Mask R-CNN), independent truth: the GT poses of the
    targets that LM-O hides least, in 5 images, pushed 4 % too far, refined along each detection's mask:
    the median depth error falls from 3.9 % to under 2.5 % and most come nearer (measured: 1.9 %, 90 %
    of the 21; the photo's edges alone 1.6 %, 95 %: on targets this visible the mask's gain is not
    seen, it is in clutter, docs/EXPERIMENTS.md)."""
    from sixd_infer.bop import BopDataset
    ds = BopDataset(lmo_root)
    dets = load_detections(lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json")
    gt = json.loads((lmo_root / "test" / "000002" / "scene_gt.json").read_text())
    cam = json.loads((lmo_root / "test" / "000002" / "scene_camera.json").read_text())
    e = json.loads((LMO8 / "manifest.json").read_text()).get("edges")
    if not e:
        pytest.skip("the shipped lmo8 has no edge models")
    before, after = [], []
    for im in sorted(gt, key=int)[:5]:
        img = cv2.cvtColor(cv2.imread(str(ds.image_path(2, int(im)))), cv2.COLOR_BGR2RGB)
        Kc = np.array(cam[im]["cam_K"]).reshape(3, 3)
        for a in gt[im]:
            d = next((d for d in dets.get((2, int(im)), []) if d.obj_id == a["obj_id"]), None)
            if a["obj_id"] not in (1, 5, 6, 9, 12) or d is None or d.score < 0.5:
                continue
            R, t = np.array(a["cam_R_m2c"]).reshape(3, 3), np.array(a["cam_t_m2c"])
            m = edges.load_edge_model(LMO8 / e["models"][str(a["obj_id"])]["file"])
            t1 = t * 1.04
            g = edges.image_gradients(img, edges.pose_region(m, Kc, R, t1), d.mask.decode())
            res = edges.refine_pose(m, g, Kc, R, t1)
            before.append(abs(np.log(t1[2] / t[2])))
            after.append(abs(np.log(res.t[2] / t[2])))
    assert len(after) >= 15
    assert np.median(after) < 0.025 and np.mean(np.array(after) < np.array(before)) >= 0.75, np.round(after, 3)


def test_predict_with_a_mask_refines_along_it_and_finds_its_offset(lmo_root, tmp_path):
    """The wiring: the shipped example through `sixd predict --mask`, the mask the model's silhouette at
    the true pose eroded by 2 px (as the real CosyPose masks sit 2-3 px inside the photos' edges): the
    JSON says the mask was used and moved out by 2 px (+-1), and the pose is within 0.1 d."""
    from typer.testing import CliRunner
    from sixd_cli.main import app
    from sixd_infer.bop import load_model_points, load_models_info
    from sixd_infer.metrics import add_or_adds
    if not json.loads((LMO8 / "manifest.json").read_text()).get("edges"):
        pytest.skip("the shipped lmo8 has no edge models")
    gt = json.loads((EXAMPLE / "gt.json").read_text())
    R, t = np.array(gt["R"]).reshape(3, 3), np.array(gt["t"])
    cam = json.loads((EXAMPLE / "camera.json").read_text())
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    mesh = trimesh.load(lmo_root / "models" / "obj_000010.ply", process=False)
    mask = cv2.erode(model_mask(mesh, R, t, K, (cam["width"], cam["height"])).astype(np.uint8),
                     np.ones((3, 3), np.uint8), iterations=2)
    cv2.imwrite(str(tmp_path / "mask.png"), mask * 255)
    args = ["predict", str(EXAMPLE / "000000.png"), "--obj", "eggbox", "--camera", str(EXAMPLE / "camera.json"),
            "--bbox", ",".join(map(str, gt["bbox"]))]
    r = CliRunner().invoke(app, [*args, "--mask", str(tmp_path / "mask.png"), "--out", str(tmp_path / "p.json"),
                                 "--overlay", str(tmp_path / "o.png")])
    assert r.exit_code == 0, r.output
    assert "along the mask's outline" in " ".join(r.output.replace("│", " ").split())
    p = json.loads((tmp_path / "p.json").read_text())
    assert p["refine"]["mask"] is True and p["refine"]["mask_offset_px"] in (1, 2, 3)
    # along a mask the heatmaps' pose is refined too, and the one more on the mask's outline kept
    sc = p["refine"]["hypothesis_scores"]
    assert set(sc) == {"diffusion", "heatmap"} and sc[p["refine"]["hypothesis"]] == max(sc.values())
    assert p["mode"] == p["refine"]["hypothesis"]
    pts = load_model_points(lmo_root / "models" / "obj_000010.ply")
    info = load_models_info(lmo_root / "models" / "models_info.json")[10]
    assert add_or_adds(np.array(p["R"]).reshape(3, 3), np.array(p["t"]), R, t, pts, True) < 0.1 * info.diameter
    r = CliRunner().invoke(app, [*args, "--mask", str(tmp_path / "mask.png"), "--no-diffusion", "--out",
                                 str(tmp_path / "h.json")])
    assert r.exit_code == 0 and "hypothesis" not in json.loads((tmp_path / "h.json").read_text())["refine"]
    # bad masks: one line each, non-zero, no traceback
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((10, 10), np.uint8))
    cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((cam["height"], cam["width"]), np.uint8))
    for extra, words in ((["--mask", str(tmp_path / "small.png")], "is 10x10 px but the image is 640x480"),
                         (["--mask", str(tmp_path / "empty.png")], "is empty"),
                         (["--mask", str(tmp_path / "none.png")], "not found"),
                         (["--mask", str(tmp_path / "mask.png"), "--no-refine"], "--mask is for the edge refinement")):
        r = CliRunner().invoke(app, [*args, *extra])
        assert r.exit_code != 0 and words in r.output and "Traceback" not in r.output, r.output


def test_bop_refines_along_the_files_masks_unless_told_not_to(lmo_root, tmp_path):
    """`sixd bop` with the real detections (they carry masks): the settings record it, and the poses
    differ from the edges-alone run's (--no-masks) while the network's are the same."""
    from sixd_infer.bop.batch import run_bop
    from sixd_infer.bop.results import read_results
    if not json.loads((LMO8 / "manifest.json").read_text()).get("edges"):
        pytest.skip("the shipped lmo8 has no edge models")
    dets = lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json"
    rows = {}
    for use in (True, False):
        out = tmp_path / f"r{int(use)}.csv"
        run_bop(lmo_root, dets, out, objects="ape,cat,duck", model_dir=LMO8.parent, limit=2, masks=use)
        assert json.loads(out.with_name(out.name + ".settings.json").read_text())["masks"] is use
        rows[use] = {(e.im_id, e.obj_id): np.asarray(e.t) for e in read_results(out, check_times=False)}
    assert rows[True].keys() == rows[False].keys() and len(rows[True]) >= 4
    assert any(np.abs(rows[True][k] - rows[False][k]).max() > 0.5 for k in rows[True])
    bad = tmp_path / "bad.json"
    d = json.loads(dets.read_text())[:3]
    for x in d:
        x["segmentation"] = {"size": [10, 20], "counts": [200]}
    bad.write_text(json.dumps(d))
    with pytest.raises(SixdError, match="mask is 20x10 px but the images are 640x480"):
        run_bop(lmo_root, bad, tmp_path / "b.csv", objects="duck", model_dir=LMO8.parent, limit=1)


def test_the_refinement_benchmark_prints_both_forms(lmo_root):
    """benchmarks/bench_refine.py on one photograph: a row for each form, times and depth errors."""
    import subprocess
    import sys
    if not json.loads((LMO8 / "manifest.json").read_text()).get("edges"):
        pytest.skip("the shipped lmo8 has no edge models")
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_refine.py"), "--root", str(lmo_root),
                        "--images", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = {line[:26].strip(): line[26:].split() for line in r.stdout.splitlines()[2:]}
    assert set(rows) == {"the photo's edges", "along the detection's mask"}
    assert rows["the photo's edges"][2] == "1.00" and all(float(v) > 0 for v in rows["along the detection's mask"])
