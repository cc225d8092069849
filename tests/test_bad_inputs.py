"""The corpus of bad inputs, in one place: each case runs the public CLI and gives one clear line
(or, where the input is only partly bad, a note and a count) and its exit code."""
import hashlib
import json
import shutil
from pathlib import Path

import cv2
import pytest
from typer.testing import CliRunner

from sixd_cli.main import app

REPO = Path(__file__).resolve().parents[1]
EX = REPO / "examples" / "eggbox"
BOX = "10,282,138,144"
DUCK = REPO / "tests" / "data" / "duck_manifest.json"             # a single-object v2 manifest
CAM = {"fx": 572.4114, "fy": 573.57043, "cx": 325.2611, "cy": 242.04899, "width": 640, "height": 480}
EYE = "1 0 0 0 1 0 0 0 1"


def make_root(lmo_root: Path, out: Path, n_images: int = 3) -> tuple[Path, Path, list[int]]:
    """A BOP root of the first n LM-O photographs with a duck target (images linked, not copied),
    and a detections file of their duck boxes -> (root, detections, image ids)."""
    root = out / "lmo"
    src, dst = lmo_root / "test" / "000002", root / "test" / "000002"
    (root / "models").mkdir(parents=True)
    (dst / "rgb").mkdir(parents=True)
    shutil.copy(lmo_root / "camera.json", root)
    shutil.copy(lmo_root / "models" / "models_info.json", root / "models")
    (root / "models" / "obj_000009.ply").symlink_to(lmo_root / "models" / "obj_000009.ply")
    for f in ("scene_camera.json", "scene_gt.json"):
        shutil.copy(src / f, dst)
    targets = [t for t in json.loads((lmo_root / "test_targets_bop19.json").read_text())
               if t["obj_id"] == 9 and t["scene_id"] == 2][:n_images]
    ims = [t["im_id"] for t in targets]
    for im in ims:
        (dst / "rgb" / f"{im:06d}.png").symlink_to(src / "rgb" / f"{im:06d}.png")
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    dets = [d for d in json.loads((lmo_root / "detections" / "cosypose-maskrcnn-pbr_lmo-test.json").read_text())
            if d["scene_id"] == 2 and d["image_id"] in ims and d["category_id"] == 9]
    (out / "dets.json").write_text(json.dumps(dets))
    return root, out / "dets.json", ims


class Case:
    """One case's folder, and the paths and files its command line is built from."""

    def __init__(self, folder: Path, root: Path, dets: Path, ims: list[int]):
        self.dir, self.root, self.dets, self.ims = folder, root, dets, ims
        folder.mkdir()

    def file(self, name: str, content) -> str:
        """Write bytes, text or (anything else) JSON to the case's folder; -> its path."""
        p = self.dir / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content if isinstance(content, str) else json.dumps(content))
        return str(p)

    def predict(self, image=None, camera=None, bbox=BOX, *extra):
        return ["predict", str(image or EX / "000000.png"), "--obj", "eggbox",
                *(["--camera", str(camera or EX / "camera.json")] if camera != "" else []),
                *(["--bbox", bbox] if bbox else []), "--no-diffusion", *extra]

    def camera(self, cam) -> list:
        return self.predict(None, self.file("camera.json", cam))

    def bop(self, dets=None, *extra):
        return ["bop", str(self.root), "--detections", str(dets or self.dets), "--out", str(self.dir / "r.csv"),
                "--objects", "duck", "--no-diffusion", *extra]

    def dets_file(self, dets) -> list:
        return self.bop(self.file("dets.json", dets))

    def eval(self, *rows, header="scene_id,im_id,obj_id,score,R,t,time") -> list:
        text = "\n".join([header, *(r.format(im=self.ims[0]) for r in rows)]) + "\n"
        return ["eval", self.file("r.csv", text), "--dataset", str(self.root), "--objects", "duck"]

    def bundle(self, edit=None, text=None, layout=None) -> list:
        """A bundle folder: the shipped duck's manifest (edited, or replaced by text) over placeholder
        graphs whose sha256 it records, then layout(folder) changes the files."""
        b = self.dir / "bundle"
        b.mkdir()
        m = json.loads(DUCK.read_text())
        for g in ("initializer", "encoder", "step"):
            m["graphs"][g] = {"file": f"{g}.onnx", "sha256": hashlib.sha256(g.encode()).hexdigest()}
            (b / f"{g}.onnx").write_bytes(g.encode())
        if edit:
            edit(m)
        (b / "manifest.json").write_text(text if text is not None else json.dumps(m))
        if layout:
            layout(b)
        return self.predict(None, None, BOX, "--model", str(b))


def _truncated_png(c):
    data = (EX / "000000.png").read_bytes()
    return c.predict(c.file("cut.png", data[:len(data) // 3]))


def _resized(c, scale):
    img = cv2.imread(str(EX / "000000.png"))
    cv2.imwrite(str(c.dir / "big.png"), cv2.resize(img, None, fx=scale, fy=scale))
    return c.predict(c.dir / "big.png")


def _float_tiff(c):
    img = cv2.imread(str(EX / "000000.png")).astype("float32") / 255
    cv2.imwrite(str(c.dir / "f.tif"), img)
    return c.predict(c.dir / "f.tif")


def _set(path: str, value):
    """An edit of the manifest dict that sets a dotted path (objects.N.key, graphs.step.file, ...)."""
    def edit(m):
        *head, last = path.split(".")
        d = m
        for k in head:
            d = d[int(k)] if isinstance(d, list) else d[k]
        if value is KeyError:
            del d[last]
        else:
            d[last] = value
    return edit


def _symlink_out(b):
    (b.parent / "outside.onnx").write_bytes(b"step")
    (b / "step.onnx").unlink()
    (b / "step.onnx").symlink_to(b.parent / "outside.onnx")


def _unlink(name):
    return lambda b: (b / name).unlink()


# (id, command line from a Case, words the one line must hold, exit code)
CASES = [
    # images
    ("image missing", lambda c: c.predict(c.dir / "none.png"), "not found", 1),
    ("image a folder", lambda c: c.predict(c.dir), "not found", 1),
    ("image empty file", lambda c: c.predict(c.file("e.png", b"")), "cannot read image", 1),
    ("image not an image", lambda c: c.predict(c.file("t.png", b"hello, I am not a PNG")), "cannot read image", 1),
    ("image truncated PNG", _truncated_png, "cannot read image", 1),
    ("image float pixels", _float_tiff, "unsupported pixel type float32", 1),
    ("image size not the camera's", lambda c: _resized(c, 2), "is 1280x960 px but", 1),
    # cameras
    ("camera missing", lambda c: c.predict(None, c.dir / "none.json"), "camera file not found", 1),
    ("camera not JSON", lambda c: c.camera("{fx: 1"), "invalid JSON", 1),
    ("camera not an object", lambda c: c.camera('"pinhole"'), "not a camera description", 1),
    ("camera missing keys", lambda c: c.camera({"fx": 572.4, "fy": 573.6}), "no intrinsics found", 1),
    ("camera NaN", lambda c: c.camera('{"fx": NaN, "fy": 573.6, "cx": 325.3, "cy": 242.0}'),
     "invalid intrinsics K=[[nan, 0.0, 325.3]", 1),
    ("camera zero focal length", lambda c: c.camera({**CAM, "fx": 0}), "need fx, fy > 0", 1),
    ("camera negative focal length", lambda c: c.camera({**CAM, "fy": -573.6}), "need fx, fy > 0", 1),
    ("camera non-numeric", lambda c: c.camera({**CAM, "cx": "middle"}), "fx, fy, cx, cy must be numbers", 1),
    ("camera K wrong shape", lambda c: c.camera({"K": [[572.4, 0], [0, 573.6]]}), "K must be 9 finite numbers", 1),
    ("camera list wrong length", lambda c: c.camera([572.4, 573.6, 325.3, 242.0]), "must be 9 numbers", 1),
    ("camera size non-integer", lambda c: c.camera({**CAM, "width": "wide"}), "width/height must be integers", 1),
    ("--K three numbers", lambda c: c.predict(None, "", BOX, "--K", "572,573,325"), "--K must be 4", 1),
    ("--K zero focal length", lambda c: c.predict(None, "", BOX, "--K", "0,573,325,242"), "zero or negative focal", 1),
    ("--K and --camera", lambda c: c.predict(None, None, BOX, "--K", "572,573,325,242"), "either --K or --camera", 1),
    # boxes
    ("box negative size", lambda c: c.predict(None, None, "333,121,-128,122"), "has negative size", 1),
    ("box zero size", lambda c: c.predict(None, None, "333,121,0,122"), "has zero size", 1),
    ("box non-numeric", lambda c: c.predict(None, None, "x,y,w,h"), "--bbox must be 4 comma-separated numbers", 1),
    ("box three numbers", lambda c: c.predict(None, None, "333,121,128"), "--bbox must be 4 comma-separated", 1),
    ("box NaN", lambda c: c.predict(None, None, "nan,121,128,122"), "bbox must be 4 finite numbers", 1),
    ("box outside the image", lambda c: c.predict(None, None, "5000,121,128,122"), "outside the 640x480 image", 1),
    # detections files
    ("detections missing", lambda c: c.bop(c.dir / "none.json"), "detections file not found", 1),
    ("detections not JSON", lambda c: c.dets_file("[{"), "invalid JSON", 1),
    ("detections a number", lambda c: c.dets_file(5), "must be a BOP'22 list or a 'scene/im' dict", 1),
    ("detections entry without ids", lambda c: c.dets_file([{"score": 1.0, "bbox": [1, 2, 3, 4]}]),
     "BOP'22 detections need scene_id, image_id", 1),
    ("detections entry without box", lambda c: c.dets_file(
        [{"scene_id": 2, "image_id": c.ims[0], "category_id": 9, "score": 0.9}]), "entry 0: needs a box", 1),
    ("detections box non-numeric", lambda c: c.dets_file(
        [{"scene_id": 2, "image_id": c.ims[0], "category_id": 9, "score": 0.9, "bbox": ["a", 1, 2, 3]}]),
     "bbox [x, y, w, h] must be 4 numbers", 1),
    ("detections negative w/h", lambda c: c.dets_file(
        [{"scene_id": 2, "image_id": c.ims[0], "category_id": 9, "score": 0.9, "bbox": [300, 200, -40, 50]}]),
     "entry 0: bbox [x, y, w, h] has a negative width or height", 1),
    ("detections score non-numeric", lambda c: c.dets_file(
        [{"scene_id": 2, "image_id": c.ims[0], "category_id": 9, "score": "high", "bbox": [1, 2, 3, 4]}]),
     "score and time must be numbers", 1),
    ("detections dict bad key", lambda c: c.dets_file({"2-3": []}), "keys must be 'scene_id/im_id'", 1),
    ("detections of another split", lambda c: c.dets_file(
        [{"scene_id": 99, "image_id": 0, "category_id": 9, "score": 0.9, "bbox": [1, 2, 30, 40]}]),
     "no detection lies in a target image", 1),
    # results CSVs for sixd eval
    ("results missing", lambda c: ["eval", str(c.dir / "none.csv"), "--dataset", str(c.root)],
     "results file not found", 1),
    ("results missing columns", lambda c: c.eval("2,{im},9,0.5," + EYE, header="scene_id,im_id,obj_id,score,R"),
     "expected the header 'scene_id,im_id,obj_id,score,R,t,time'", 1),
    ("results R non-numeric", lambda c: c.eval("2,{im},9,0.5,a b c d e f g h i,0 0 500,1"),
     "non-numeric field R", 1),
    ("results R eight numbers", lambda c: c.eval("2,{im},9,0.5,1 0 0 0 1 0 0 0,0 0 500,1"),
     "R needs 9 values and t 3, got 8 and 3", 1),
    ("results t NaN", lambda c: c.eval(f"2,{{im}},9,0.5,{EYE},nan 0 500,1"), "non-finite t", 1),
    ("results R zero: flagged", lambda c: c.eval("2,{im},9,0.5,0 0 0 0 0 0 0 0 0,0 0 500,1"),
     "rejected 1 estimates whose R is not a rotation", 0),
    ("results R scaled: flagged", lambda c: c.eval("2,{im},9,0.5,2 0 0 0 2 0 0 0 2,0 0 500,1"),
     "rejected 1 estimates whose R is not a rotation", 0),
    ("results R reflection: flagged", lambda c: c.eval("2,{im},9,0.5,-1 0 0 0 1 0 0 0 1,0 0 500,1"),
     "rejected 1 estimates whose R is not a rotation", 0),
    # manifests
    ("manifest a JSON list", lambda c: c.bundle(text="[1, 2]"), "is not a sixd bundle manifest", 1),
    ("manifest a string", lambda c: c.bundle(text='"bundle"'), "is not a sixd bundle manifest", 1),
    ("manifest not JSON", lambda c: c.bundle(text="{"), "manifest.json is not valid JSON", 1),
    ("manifest deeply nested", lambda c: c.bundle(text="[" * 100000 + "]" * 100000), "is not valid JSON", 1),
    ("manifest obj_id a string", lambda c: c.bundle(_set("objects.0.obj_id", "abc")), "field 'objects.obj_id'", 1),
    ("manifest graphs a list", lambda c: c.bundle(_set("graphs", [1, 2])), "field 'graphs'", 1),
    ("manifest pad_ratio 0", lambda c: c.bundle(_set("pad_ratio", 0)), "field 'pad_ratio'", 1),
    ("manifest bbox_3d missing", lambda c: c.bundle(_set("objects.0.bbox_3d", KeyError)),
     "field 'objects.bbox_3d'", 1),
    ("manifest ANSI in obj_name", lambda c: c.bundle(_set("objects.0.obj_name", "\x1b[31mduck")),
     "field 'objects.obj_name'", 1),
    ("manifest n_samples 1e5", lambda c: c.bundle(_set("diffusion.n_samples", 100000)),
     "field 'diffusion.n_samples' must be an integer in [1, 64]", 1),
    ("manifest moc.n_iter 1e6", lambda c: c.bundle(_set("moc.n_iter", 10 ** 6)), "field 'moc.n_iter'", 1),
    ("manifest graph ../x.onnx", lambda c: c.bundle(_set("graphs.step.file", "../x.onnx")), "field 'graphs.step'", 1),
    ("manifest graph absolute path", lambda c: c.bundle(_set("graphs.step.file", "/etc/passwd")),
     "field 'graphs.step'", 1),
    # bundle layouts
    ("bundle graph a symlink out", lambda c: c.bundle(layout=_symlink_out), "graph step is not a file inside", 1),
    ("bundle graph missing", lambda c: c.bundle(layout=_unlink("encoder.onnx")), "graph encoder is not a file inside",
     1),
    ("bundle manifest missing", lambda c: c.bundle(layout=_unlink("manifest.json")), "no manifest.json in it", 1),
    ("bundle graph edited", lambda c: c.bundle(layout=lambda b: (b / "step.onnx").write_bytes(b"x")),
     "step.onnx does not match the manifest (sha256)", 1),
    ("bundle graph not ONNX", lambda c: c.bundle(), "re-export the bundle", 1),
    ("bundle folder missing", lambda c: c.predict(None, None, BOX, "--model", str(c.dir / "none")), "not found", 1),
    # a --model-dir that is not there would let the lookup fall back to the shipped bundles unnoticed
    ("--model-dir missing", lambda c: c.predict(None, None, BOX, "--model-dir", str(c.dir / "none")),
     "no such folder", 1),
    ("bop --model-dir missing", lambda c: c.bop(None, "--model-dir", str(c.dir / "none")), "no such folder", 1),
    # nor one that holds no bundle, or one given the bundle itself in place of its folder
    ("--model-dir empty", lambda c: (c.dir / "e").mkdir(exist_ok=True) or c.predict(None, None, BOX, "--model-dir", str(c.dir / "e")),
     "holds no readable bundle", 1),
    ("bop --model-dir a bundle", lambda c: c.bop(None, "--model-dir", str(REPO / "sixd_infer" / "bundles" / "lmo8")),
     "is a bundle, not a folder of bundles", 1),
    # flags and outputs
    ("--samples 1e6", lambda c: c.predict(None, None, BOX, "--samples", "1000000"), "--samples must be in 1..64", 1),
    ("--steps 0", lambda c: c.predict(None, None, BOX, "--steps", "0"), "--steps must be in 1..", 1),
    ("--seed -1", lambda c: c.predict(None, None, BOX, "--seed", "-1"), "--seed must be an integer >= 0", 1),
    ("--out a folder", lambda c: c.predict(None, None, BOX, "--out", str(c.dir)), "cannot write --out", 1),
    ("--overlay unknown extension", lambda c: c.predict(None, None, BOX, "--overlay", str(c.dir / "o.xyz")),
     "cannot write overlay", 1),
    ("bop --seed -1", lambda c: c.bop(None, "--seed", "-1"), "--seed must be an integer >= 0", 1),
    ("bop --out a folder", lambda c: c.bop(None, "--out", str(c.dir)), "--out", 1),
    ("bop dataset missing", lambda c: ["bop", str(c.dir / "none"), "--detections", str(c.dets), "--out",
                                       str(c.dir / "r.csv"), "--objects", "duck"], "dataset root not found", 1),
    ("bop unknown object", lambda c: c.bop(None, "--objects", "teapot"), "unknown object", 1),
]


@pytest.fixture(scope="module")
def mini(lmo_root, tmp_path_factory):
    return make_root(lmo_root, tmp_path_factory.mktemp("mini"))


@pytest.mark.parametrize("make, words, code", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(make, words, code, mini, tmp_path):
    args = make(Case(tmp_path / "case", *mini))
    r = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert r.exit_code == code, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit), r.output
    assert "Traceback" not in r.output
    if code:
        errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and words in errors[0], r.output
    else:
        assert words in r.output, r.output


def test_bop_skips_unreadable_and_wrong_size_images_with_a_note_and_a_count(lmo_root, tmp_path):
    """One good photograph, one at twice the camera's size, one broken file: the good one gives rows,
    the two others are skipped, named and counted, and not marked done (a --resume redoes them)."""
    from sixd_infer.bop import read_results
    root, dets, ims = make_root(lmo_root, tmp_path)
    rgb = root / "test" / "000002" / "rgb"
    good = cv2.imread(str(rgb / f"{ims[1]:06d}.png"))
    (rgb / f"{ims[1]:06d}.png").unlink()
    cv2.imwrite(str(rgb / f"{ims[1]:06d}.png"), cv2.resize(good, (1280, 960)))
    (rgb / f"{ims[2]:06d}.png").unlink()
    (rgb / f"{ims[2]:06d}.png").write_bytes(b"broken")
    out = tmp_path / "r.csv"
    args = ["bop", str(root), "--detections", str(dets), "--out", str(out), "--objects", "duck", "--no-diffusion"]
    r = CliRunner().invoke(app, args, env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert f"{ims[1]:06d}.png is 1280x960 px but {root / 'camera.json'} is for 640x480" in r.output
    assert f"cannot read image {rgb / f'{ims[2]:06d}.png'}" in r.output
    lines = r.output.splitlines()
    header = next(i for i, ln in enumerate(lines) if "skipped" in ln and "┃" in ln)
    cells = dict(zip([h.strip() for h in lines[header].split("┃")[1:-1]],
                     [v.strip() for v in lines[header + 2].split("│")[1:-1]]))
    assert (cells["images"], cells["skipped"], cells["estimates"]) == ("1", "2", "1"), cells
    assert {e.im_id for e in read_results(out)} == {ims[0]}
    cv2.imwrite(str(rgb / f"{ims[1]:06d}.png"), good)
    r = CliRunner().invoke(app, args + ["--resume"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert {e.im_id for e in read_results(out)} == {ims[0], ims[1]}
