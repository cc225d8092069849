"""The shipped duck bundle on the shipped example: the README's first command gives a correct pose."""
import json
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
EX = REPO / "examples" / "duck"


def test_shipped_duck_is_found_by_name_and_correct_on_the_example(lmo_root):
    from sixd_infer import PoseEstimator
    from sixd_infer.bop import load_camera, load_model_points
    from sixd_infer.metrics import add
    est = PoseEstimator.from_bundle("duck")
    assert est.obj_id == 9 and est.bundle.manifest["accuracy"]
    gt = json.loads((EX / "gt.json").read_text())
    img = cv2.cvtColor(cv2.imread(str(EX / "000000.png")), cv2.COLOR_BGR2RGB)
    pose = est.predict(img, load_camera(EX / "camera.json"), gt["bbox"])
    pts = load_model_points(lmo_root / "models" / "obj_000009.ply")
    err = add(pose.R, pose.t, np.array(gt["R"]).reshape(3, 3), np.array(gt["t"]), pts)
    assert err < 0.1 * est.diameter, f"ADD {err:.1f} mm"


def test_readme_first_command_is_the_one_tested():
    readme = (REPO / "README.md").read_text()
    gt = json.loads((EX / "gt.json").read_text())
    bb = ",".join(str(v) for v in gt["bbox"])
    assert f"sixd predict examples/duck/000000.png --obj duck --camera examples/duck/camera.json --bbox {bb}" in readme
