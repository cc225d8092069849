"""The bundle contract (Manifest v2): round trip, validation of untrusted manifests, lookup by id."""
import json
import os
import shutil

import numpy as np
import pytest

from sixd_infer.bundle import (MANIFEST, Manifest, bundle_path, clear_index, dir_index, find_bundle, load_bundle,
                               read_manifest, upgrade_v1)
from sixd_infer.errors import SixdError


def _manifest_dict(n_obj: int = 2, n_kp: int = 4) -> dict:
    objs = [{"obj_id": oid, "obj_name": name, "keypoints_3d": (np.arange(n_kp * 3).reshape(n_kp, 3) + i).tolist(),
             "diameter": 100.0 + i, "symmetries_discrete": [], "symmetries_continuous": [],
             "bbox_3d": {"min_x": -1, "min_y": -1, "min_z": -1, "size_x": 2, "size_y": 2, "size_z": 2}}
            for i, (oid, name) in enumerate([(9, "duck"), (10, "eggbox")][:n_obj])]
    return {"format": "sixd-bundle", "version": 2, "objects": objs, "roi_size": 64, "heatmap_size": 16,
            "pad_ratio": 1.5, "n_keypoints": n_kp, "condition": "none", "default_mode": "heatmap",
            "translation": "pnp",
            "diffusion": {"schedule": "cosine", "parameterisation": "x0", "K": 20, "cosine_s": 0.008, "clip": 1.5,
                          "ddim_steps": 4, "n_samples": 3},
            "moc": {"n_kernels": 3, "n_iter": 5},
            "graphs": {g: {"file": f"{g}.onnx", "sha256": "0" * 64} for g in ("initializer", "encoder", "step")},
            "precision": {g: "fp32" for g in ("initializer", "encoder", "step")}}


def test_manifest_round_trip():
    m = Manifest.from_json(json.dumps(_manifest_dict()), "x")
    assert m.obj_ids == [9, 10] and m.objects[1].obj_name == "eggbox"
    assert m.objects[0].keypoints_3d.shape == (4, 3) and m.objects[1].diameter == 101.0
    m2 = Manifest.from_json(m.to_json(), "x")
    assert m2.obj_ids == m.obj_ids and np.array_equal(m2.objects[1].keypoints_3d, m.objects[1].keypoints_3d)
    assert m2.diffusion == m.diffusion and m2.graphs == m.graphs
    with pytest.raises(SixdError, match="not object ape"):
        m.obj(1)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(objects="abc"), "objects"),
    (lambda d: d["objects"][0].update(obj_id="abc"), "objects.obj_id"),
    (lambda d: d["objects"][0].update(keypoints_3d=[[1, 2]]), "objects.keypoints_3d"),
    (lambda d: d["objects"][0].pop("bbox_3d"), "objects.bbox_3d"),
    (lambda d: d["objects"][0].update(obj_name="\x1b[31mred"), "objects.obj_name"),
    (lambda d: d.update(graphs=[1, 2]), "graphs"),
    (lambda d: d.update(pad_ratio=0), "pad_ratio"),
    (lambda d: d.update(roi_size=1e9), "roi_size"),
    (lambda d: d["diffusion"].update(n_samples=100000), "diffusion.n_samples"),
    (lambda d: d["moc"].update(n_iter=10 ** 6), "moc.n_iter"),
    (lambda d: d["graphs"]["step"].update(file="../../x.onnx"), "graphs.step"),
    (lambda d: d["graphs"]["step"].update(file="/etc/passwd"), "graphs.step"),
    (lambda d: d.update(default_mode="fast"), "default_mode"),
    (lambda d: d.update(translation="guess"), "translation"),
    (lambda d: d.update(views=5), "views"),
    (lambda d: d.update(views=True), "views"),
])
def test_bad_manifest_fields_are_named(mutate, field):
    d = _manifest_dict()
    mutate(d)
    with pytest.raises(SixdError) as e:
        Manifest.from_json(json.dumps(d), "b")
    assert f"field {field!r}" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("text", ["[1, 2]", '"just a string"', "{", "[" * 100000 + "]" * 100000, "null"])
def test_non_manifests_give_one_line_errors(text):
    with pytest.raises(SixdError) as e:
        Manifest.from_json(text, "b")
    assert "\n" not in str(e.value)


def test_version_1_asks_for_an_explicit_upgrade(tmp_path):
    v2 = _manifest_dict(n_obj=1)
    o = v2["objects"][0]
    v1 = {"format": "sixd-bundle", "version": 1, **{k: o[k] for k in o}, "roi_size": 64, "heatmap_size": 16,
          "n_keypoints": 4, "diffusion": {k: v for k, v in v2["diffusion"].items() if k != "cosine_s"},
          "moc": v2["moc"], "graphs": v2["graphs"], "accuracy": {"synthetic": {"heatmap": {"add_s_01d": 5.0}}}}
    with pytest.raises(SixdError, match="sixd upgrade"):
        Manifest.from_json(json.dumps(v1), "b")
    m = Manifest.from_json(json.dumps(upgrade_v1(v1)), "b")
    # every v1 default is written out explicitly
    assert (m.pad_ratio, m.diffusion["cosine_s"], m.default_mode, m.condition, m.translation) == \
        (1.5, 0.008, "diffusion", "none", "pnp")
    assert m.accuracy == {"duck": {"synthetic": {"heatmap": {"add_s_01d": 5.0}}}}


def _fake_bundle(path, d=None):
    path.mkdir(parents=True)
    d = d or _manifest_dict()
    for g in ("initializer", "encoder", "step"):
        (path / f"{g}.onnx").write_bytes(b"onnx " + g.encode())
        import hashlib
        d["graphs"][g]["sha256"] = hashlib.sha256((path / f"{g}.onnx").read_bytes()).hexdigest()
    (path / MANIFEST).write_text(json.dumps(d))
    return path


def test_configure_changes_the_runtime_choices_and_keeps_the_graphs(tmp_path):
    """`sixd configure`: views / default mode / translation / accuracy rewritten in the manifest, every
    other field and the graph files as they were; a missing `views` reads as 1; bad values are
    one-line errors that leave the manifest untouched."""
    from typer.testing import CliRunner
    from sixd_cli.main import app
    b = _fake_bundle(tmp_path / "b")
    assert load_bundle(b).manifest.views == 1                       # written before views existed
    before = json.loads((b / MANIFEST).read_text())
    graphs = {g: (b / f"{g}.onnx").read_bytes() for g in ("initializer", "encoder", "step")}
    (tmp_path / "acc.json").write_text(json.dumps({"duck": {"synthetic": {"heatmap": {"add_s_01d": 9.0}}}}))
    assert load_bundle(b).manifest.diffusion_views == 1
    r = CliRunner().invoke(app, ["configure", str(b), "--views", "11", "--default-mode", "diffusion",
                                 "--accuracy", str(tmp_path / "acc.json"), "--diffusion-views", "3", "--steps", "4"])
    assert r.exit_code == 0, r.output
    m = load_bundle(b).manifest
    assert (m.views, m.diffusion_views, m.default_mode, m.translation) == (11, 3, "diffusion", "pnp")
    assert m.diffusion["ddim_steps"] == 4
    assert m.accuracy["duck"]["synthetic"]["heatmap"]["add_s_01d"] == 9.0
    assert m.recipe["configured"] == [{"views": 11, "diffusion_views": 3, "default_mode": "diffusion",
                                       "ddim_steps": 4, "accuracy": "replaced"}]
    after = json.loads((b / MANIFEST).read_text())
    assert {k: v for k, v in after["diffusion"].items() if k != "ddim_steps"} == \
        {k: v for k, v in before["diffusion"].items() if k != "ddim_steps"}
    keep = set(before) - {"default_mode", "accuracy", "recipe", "diffusion"}
    assert {k: after[k] for k in keep} == {k: before[k] for k in keep}
    assert graphs == {g: (b / f"{g}.onnx").read_bytes() for g in graphs}
    text = (b / MANIFEST).read_text()
    for args, needle in ((["--views", "4"], "views 4"), (["--translation", "size_head"], "needs a size head"),
                         (["--default-mode", "fast"], "default mode"), (["--diffusion-views", "5"], "views 5"),
                         (["--steps", "0"], "--steps 0"), (["--steps", "100000"], "schedule's K")):
        r = CliRunner().invoke(app, ["configure", str(b), *args])
        assert r.exit_code != 0 and needle in r.output and r.output.count("\n") == 1, r.output
        assert (b / MANIFEST).read_text() == text


def test_graph_outside_the_bundle_is_refused_before_reading(tmp_path):
    b = _fake_bundle(tmp_path / "b")
    secret = tmp_path / "secret.onnx"
    secret.write_bytes(b"secret")
    (b / "step.onnx").unlink()
    os.symlink(secret, b / "step.onnx")                 # a symlink out of the bundle
    with pytest.raises(SixdError, match="not a file inside the bundle"):
        load_bundle(b)
    (b / "step.onnx").unlink()
    with pytest.raises(SixdError, match="not a file inside the bundle"):
        load_bundle(b)                                    # missing: the same message, no existence oracle


def test_lookup_by_id_skips_broken_bundles_and_ignores_cwd(tmp_path, monkeypatch):
    d = tmp_path / "models"
    good = _fake_bundle(d / "lmo")
    bad = d / "broken"
    bad.mkdir()
    (bad / MANIFEST).write_text("[1, 2]")
    clear_index()
    entries, notes = dir_index(d)
    assert [e.path for e in entries] == [good] and len(notes) == 1 and "broken" in notes[0]
    assert find_bundle(10, model_dir=d) == good
    # a folder named like the object id in the working directory changes nothing
    cwd = tmp_path / "cwd"
    _fake_bundle(cwd / "10", _manifest_dict(n_obj=1))
    monkeypatch.chdir(cwd)
    assert bundle_path("10", model_dir=d) == good
    assert bundle_path("eggbox", model_dir=d) == good
    assert bundle_path("./10") == cwd / "10" or bundle_path("./10").resolve() == (cwd / "10").resolve()
    with pytest.raises(SixdError, match="for a bundle folder give its path"):
        bundle_path("mybundle", model_dir=d)
    clear_index()


def test_shipped_bundles_are_v2_and_every_lmo_object_is_found():
    from sixd_infer.bundle import SHIPPED_DIR
    from sixd_infer.objects import LMO_OBJECTS
    clear_index()
    for oid in LMO_OBJECTS:
        p = find_bundle(oid)
        assert p.parent == SHIPPED_DIR
        m = read_manifest(p)
        assert oid in m.obj_ids
        assert m.recipe, "every shipped bundle records how it was made"
