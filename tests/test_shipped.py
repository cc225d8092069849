"""The shipped bundles: one 8-object network (`lmo8`, fp32) and its int8 variant (`lmo8-int8`), every
LM-O object found by name, within the size budget; the README's first command names a shipped
example and gives a correct pose on it."""
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from sixd_infer.bundle import SHIPPED_DIR as BUNDLES       # the installed package's (the wheel's in CI)

REPO = Path(__file__).resolve().parents[1]
LMO_NAMES = ["ape", "can", "cat", "driller", "duck", "eggbox", "glue", "holepuncher"]
SHIPPED = "lmo8"


def readme_example():
    """(image, obj, camera, bbox or None) of the README's first `sixd predict` command (None: no
    --bbox, the shipped detector finds the box)."""
    readme = (REPO / "README.md").read_text()
    m = re.search(r"sixd predict (examples/(\w+)/000000\.png) --obj (\w+) --camera (\S+)( --bbox (\S+))?", readme)
    assert m, "README has no `sixd predict examples/...` command"
    assert m.group(2) == m.group(3)
    bbox = None if m.group(6) is None else [float(v) for v in m.group(6).split(",")]
    return REPO / m.group(1), m.group(3), REPO / m.group(4), bbox


def box_iou(a, b) -> float:
    """IoU of two [x, y, w, h] boxes."""
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    return iw * ih / (aw * ah + bw * bh - iw * ih)


def test_the_shipped_detector_is_found_for_every_object_with_its_measured_accuracy(monkeypatch):
    from sixd_infer.bundle import clear_index, find_detector, load_detector_bundle
    from sixd_infer.objects import resolve_obj
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    paths = {find_detector(None, resolve_obj(n)) for n in LMO_NAMES}
    assert paths == {BUNDLES / "lmo-detector"}
    m = load_detector_bundle(BUNDLES / "lmo-detector").manifest
    for name in LMO_NAMES:
        real = m.accuracy[name]["real_lmo"]
        assert 0 <= real["recall_top1_iou50"] <= 100 and "sixd detect" in real["command"]
    assert m.recipe["pretrained"].startswith("efficientnet") and m.recipe["data"]
    # its int8 variant: found only when asked for, quantized from this very graph, measured on its own
    paths8 = {find_detector(None, resolve_obj(n), "int8") for n in LMO_NAMES}
    assert paths8 == {BUNDLES / "lmo-detector-int8"}
    m8 = load_detector_bundle(BUNDLES / "lmo-detector-int8").manifest
    assert m8.precision == "int8" and m8.recipe["quantize"]["from_sha256"] == m.graph["sha256"]
    assert (m8.input_width, m8.input_height) == (m.input_width, m.input_height)
    for name in LMO_NAMES:
        for split in ("real_lmo", "real_lmo_verified", "synthetic_cluster_verified"):
            assert 0 <= m8.accuracy[name][split]["recall_top1_iou50"] <= 100, (name, split)


@pytest.mark.parametrize("name", LMO_NAMES)
def test_every_lmo_object_has_a_shipped_bundle(name, monkeypatch):
    from sixd_infer.bundle import bundle_path, clear_index, load_bundle
    from sixd_infer.objects import resolve_obj
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    clear_index()
    path = bundle_path(name)
    assert path == BUNDLES / SHIPPED
    b = load_bundle(path)
    assert resolve_obj(name) in b.obj_ids and len(b.obj_ids) == len(LMO_NAMES)
    acc = b.manifest.accuracy[name]
    assert {"synthetic", "real_lmo"} <= set(acc), "manifest must record the measured accuracy"
    for split in ("synthetic", "real_lmo"):
        assert "sixd bop" in acc[split]["command"] and "sixd eval" in acc[split]["command"]
    r = b.manifest.recipe                                   # how to rebuild it: data, config, lineage
    assert r["config"] == "lite" and r["data"]
    lineage, pretrained = r, None                           # warm starts back to the ImageNet weights
    while lineage and pretrained is None:
        pretrained, lineage = lineage.get("pretrained"), lineage.get("init_from_recipe")
    assert pretrained and pretrained.startswith("efficientnet")


@pytest.mark.parametrize("name", LMO_NAMES)
def test_every_lmo_object_has_a_shipped_int8_variant(name, monkeypatch):
    """NAME-int8 beside NAME: found by --int8, int8 graphs, its own measured accuracy."""
    from sixd_infer.bundle import bundle_path, load_bundle
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    b8 = load_bundle(bundle_path(name, precision="int8"))
    b32 = load_bundle(bundle_path(name))
    assert b8.path == BUNDLES / f"{SHIPPED}-int8" and b32.path == BUNDLES / SHIPPED
    assert b8.precision == "int8" and b32.precision == "fp32" and b8.obj_ids == b32.obj_ids
    assert b8.manifest.default_mode == b32.manifest.default_mode
    for o8, o32 in zip(b8.manifest.objects, b32.manifest.objects):
        assert o8.obj_id == o32.obj_id and np.allclose(o8.keypoints_3d, o32.keypoints_3d)
    for ds in ("synthetic", "real_lmo"):
        assert "--int8" in b8.manifest.accuracy[name][ds]["command"]


def test_shipped_weights_fit_the_budget():
    """At most a third of the 92 MB that the 16 per-object bundles took."""
    total = sum(p.stat().st_size for p in BUNDLES.rglob("*") if p.is_file())
    assert total <= 92e6 / 3, f"{total / 1e6:.1f} MB"


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_readme_example_is_correct(lmo_root, precision):
    from sixd_infer import PoseEstimator
    from sixd_infer.bop import load_camera, load_model_points, load_models_info
    from sixd_infer.metrics import add_or_adds
    from sixd_infer.detector import Detector
    image, obj, camera, bbox = readme_example()
    gt = json.loads((image.parent / "gt.json").read_text())
    est = PoseEstimator.from_bundle(obj, precision=precision)
    assert est.bundle.precision == precision
    assert est.obj_id == gt["obj_id"] and gt["obj_id"] in est.bundle.obj_ids
    img = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    if bbox is None:                                        # the box the shipped detector finds
        found = Detector.from_bundle(None, threads=1).detect(img, obj_ids=[gt["obj_id"]], max_per_obj=1)
        assert found, "the shipped detector finds no box of the README's object"
        bbox = list(found[0].bbox)
        assert box_iou(bbox, gt["bbox"]) >= 0.5, (bbox, gt["bbox"])
    else:
        assert bbox == [float(v) for v in gt["bbox"]]
    pose = est.predict(img, load_camera(camera), bbox)
    pts = load_model_points(lmo_root / "models" / f"obj_{gt['obj_id']:06d}.ply")
    sym = load_models_info(lmo_root / "models" / "models_info.json")[gt["obj_id"]].symmetric
    err = add_or_adds(pose.R, pose.t, np.array(gt["R"]).reshape(3, 3), np.array(gt["t"]), pts, sym)
    assert err < 0.1 * est.diameter, f"ADD(-S) {err:.1f} mm"


def test_models_command_lists_every_shipped_object_with_its_accuracy(monkeypatch):
    from typer.testing import CliRunner

    from sixd_cli.main import app
    from sixd_cli.predict import accuracy_summary
    from sixd_infer.bundle import read_manifest
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    m = read_manifest(BUNDLES / SHIPPED)
    rec = m.accuracy["eggbox"]["real_lmo"]
    real = (rec.get("edges_masks", rec["edges"]) if m.edges.get("refine") else rec)[m.default_mode]["add_s_01d"]
    assert accuracy_summary(m, "eggbox").startswith(f"{real:.1f} / ")
    assert accuracy_summary(m, "no_such_object") == "-"
    r = CliRunner().invoke(app, ["models"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    for name in LMO_NAMES:
        assert name in r.output


def test_readme_first_command_exits_0_and_writes_a_correct_pose_and_an_overlay(lmo_root, tmp_path):
    """The README's first command as a user runs it (the CLI, the shipped bundle): exit 0, the
    pose printed and written, and within 0.1 d of the example's ground truth."""
    import shlex
    from typer.testing import CliRunner
    from sixd_cli.main import app
    from sixd_infer.bop import load_model_points, load_models_info
    from sixd_infer.metrics import add_or_adds
    readme = (REPO / "README.md").read_text()
    line = re.search(r"pip install \. && (sixd predict [^\n`]+)", readme).group(1)
    args = shlex.split(line)[1:]
    args[args.index("--out") + 1] = str(tmp_path / "pose.json")
    args[args.index("--overlay") + 1] = str(tmp_path / "overlay.png")
    args = [str(REPO / a) if a.startswith("examples/") else a for a in args]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "t (mm)" in r.output and cv2.imread(str(tmp_path / "overlay.png")) is not None
    pose = json.loads((tmp_path / "pose.json").read_text())
    gt = json.loads((REPO / "examples" / args[args.index("--obj") + 1] / "gt.json").read_text())
    source = "given" if "--bbox" in args else "detector"
    assert pose["detection"]["source"] == source
    assert box_iou(pose["detection"]["bbox"], gt["bbox"]) >= 0.5
    pts = load_model_points(lmo_root / "models" / f"obj_{gt['obj_id']:06d}.ply")
    info = load_models_info(lmo_root / "models" / "models_info.json")[gt["obj_id"]]
    err = add_or_adds(np.array(pose["R"]).reshape(3, 3), np.array(pose["t"]), np.array(gt["R"]).reshape(3, 3),
                      np.array(gt["t"]), pts, info.symmetric)
    assert err < 0.1 * info.diameter, f"ADD(-S) {err:.1f} mm"
