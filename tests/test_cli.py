"""`sixd predict` end to end on a tiny bundle, and its one-line errors for bad input."""
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sixd_cli.main import app

runner = CliRunner()


@pytest.fixture(scope="module")
def example(tiny_data, tmp_path_factory):
    sd = tiny_data / "train" / "000000"
    info = json.loads((sd / "scene_gt_info.json").read_text())
    cam = json.loads((sd / "scene_camera.json").read_text())
    tmp = tmp_path_factory.mktemp("cli")
    (tmp / "cam_entry.json").write_text(json.dumps(cam["0"]))
    bb = ",".join(str(v) for v in info["0"][0]["bbox_visib"])
    return sd / "rgb" / "000000.png", tiny_data / "camera.json", tmp / "cam_entry.json", bb, tmp


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_predict_writes_json_and_overlay(tiny_bundle, example):
    img, camera, _, bb, tmp = example
    r = run("predict", img, "--obj", "obj_000009", "--model", tiny_bundle, "--camera", camera, "--bbox", bb,
            "--out", tmp / "p.json", "--overlay", tmp / "o.png", "--seed", 1)
    assert (tmp / "p.json").exists(), r.output
    d = json.loads((tmp / "p.json").read_text())
    for k in ("obj_id", "obj_name", "R", "t", "score", "bbox", "K", "keypoints_2d", "timings_ms"):
        assert k in d
    assert d["obj_id"] == 9 and d["obj_name"] == "duck" and len(d["R"]) == 9 and len(d["t"]) == 3
    assert np.allclose(np.array(d["K"]).reshape(3, 3)[0, 0], 572.4114)
    import cv2
    assert cv2.imread(str(tmp / "o.png")).shape == (480, 640, 3)


def test_predict_accepts_scene_camera_entry_and_K(tiny_bundle, example):
    img, _, entry, bb, tmp = example
    r1 = run("predict", img, "--obj", "9", "--model", tiny_bundle, "--camera", entry, "--bbox", bb, "--out", tmp / "a.json")
    r2 = run("predict", img, "--obj", "duck", "--model", tiny_bundle, "--K", "572.4114,573.57043,325.2611,242.04899",
             "--bbox", bb, "--out", tmp / "b.json")
    a, b = json.loads((tmp / "a.json").read_text()), json.loads((tmp / "b.json").read_text())
    assert a["keypoints_2d"] == b["keypoints_2d"], (r1.output, r2.output)


@pytest.mark.parametrize("mutate,needle", [
    (lambda a: a.__setitem__(1, "missing.png"), "not found"),
    (lambda a: a.__setitem__(3, "teapot"), "unknown object"),
    (lambda a: a.__setitem__(a.index("--bbox") + 1, "10,10,0,5"), "zero size"),
    (lambda a: a.__setitem__(a.index("--bbox") + 1, "5000,10,20,20"), "outside"),
    (lambda a: a.__setitem__(a.index("--bbox") + 1, "1,2,3"), "--bbox"),
    (lambda a: a.__setitem__(a.index("--model") + 1, "/nonexistent/bundle"), "not found"),
    (lambda a: a.extend(["--views", "4"]), "--views 4"),
    (lambda a: a.extend(["--views", "5", "--diffusion"]), "--views 5"),
])
def test_bad_input_one_line_error(tiny_bundle, example, mutate, needle):
    img, camera, _, bb, tmp = example
    args = ["predict", str(img), "--obj", "duck", "--model", str(tiny_bundle), "--camera", str(camera), "--bbox", bb]
    mutate(args)
    r = runner.invoke(app, args)
    assert r.exit_code != 0
    assert needle.lower() in r.output.lower()
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)
    assert len([ln for ln in r.output.strip().splitlines() if ln.strip()]) <= 2


def test_zero_focal_length(tiny_bundle, example):
    img, _, _, bb, _ = example
    r = run("predict", img, "--obj", "duck", "--model", tiny_bundle, "--K", "0,500,320,240", "--bbox", bb)
    assert r.exit_code == 1 and "focal" in r.output


def test_unreadable_image(tiny_bundle, example):
    img, camera, _, bb, tmp = example
    bad = tmp / "bad.png"
    bad.write_bytes(b"not a png")
    r = run("predict", bad, "--obj", "duck", "--model", tiny_bundle, "--camera", camera, "--bbox", bb)
    assert r.exit_code == 1 and "cannot read image" in r.output


def test_predict_int8_picks_the_int8_bundle(tiny_bundle, tiny_data, example, monkeypatch):
    import shutil

    from sixd_export.quantize import quantize_bundle
    from sixd_infer import bundle
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    img, camera, _, bb, tmp = example
    monkeypatch.setattr(bundle, "SHIPPED_DIR", tmp / "no_shipped_bundles")
    d = tmp / "models_int8"
    shutil.copytree(tiny_bundle, d / "duck")
    args = ("predict", img, "--obj", "duck", "--model-dir", d, "--camera", camera, "--bbox", bb, "--int8")
    r = run(*args, "--out", tmp / "i8.json")
    assert r.exit_code == 1 and "no int8 model bundle" in r.output and "Traceback" not in r.output
    quantize_bundle(d / "duck", d / "duck-int8", [tiny_data], n_calib=8)
    run(*args, "--out", tmp / "i8.json")
    assert json.loads((tmp / "i8.json").read_text())["model"] == str(d / "duck-int8")


def test_bad_output_paths_and_markup_are_one_line_errors(tmp_path):
    """--out a folder, --overlay with an unknown extension, --seed -1, and a message holding [brackets]:
    one escaped line, exit 1, no traceback."""
    from typer.testing import CliRunner

    from sixd_cli.main import app
    ex = Path(__file__).resolve().parents[1] / "examples" / "eggbox"
    base = ["predict", str(ex / "000000.png"), "--obj", "eggbox", "--camera", str(ex / "camera.json"),
            "--bbox", "10,282,138,144", "--no-diffusion"]
    for extra, words in (([ "--out", str(tmp_path)], "cannot write --out"),
                         (["--overlay", str(tmp_path / "o.xyz")], "cannot write overlay"),
                         (["--seed", "-1"], "--seed")):
        r = CliRunner().invoke(app, base + extra)
        assert r.exit_code == 1 and words in r.output and "Traceback" not in r.output, r.output
    odd = tmp_path / "[bold]x[/bold].png"
    r = CliRunner().invoke(app, ["predict", str(odd), "--obj", "duck", "--bbox", "1,1,5,5", "--K", "1,1,1,1"])
    assert r.exit_code == 1 and "[bold]x[/bold].png" in r.output, r.output


def test_image_size_must_match_the_cameras(tmp_path):
    """A photo 2x the size of the camera file's 640x480 is refused in one line, before any pose."""
    import cv2
    from typer.testing import CliRunner

    from sixd_cli.main import app
    ex = Path(__file__).resolve().parents[1] / "examples" / "eggbox"
    big = tmp_path / "big.png"
    img = cv2.imread(str(ex / "000000.png"))
    cv2.imwrite(str(big), cv2.resize(img, (1280, 960)))
    r = CliRunner().invoke(app, ["predict", str(big), "--obj", "eggbox", "--camera", str(ex / "camera.json"),
                                 "--bbox", "666,242,256,244"])
    assert r.exit_code == 1 and "1280x960" in r.output and "640x480" in r.output, r.output
