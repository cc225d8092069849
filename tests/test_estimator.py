"""The torch-free runtime on a tiny trained bundle: predicts, is seeded, and rejects bad input."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from sixd_infer.errors import SixdError

from sixd_infer.objects import LMO_K as K  # noqa: E402


@pytest.fixture(scope="module")
def sample(tiny_data):
    import cv2
    sd = tiny_data / "train" / "000000"
    info = json.loads((sd / "scene_gt_info.json").read_text())
    img = cv2.cvtColor(cv2.imread(str(sd / "rgb" / "000000.png")), cv2.COLOR_BGR2RGB)
    return img, info["0"][0]["bbox_visib"]


def test_predict_shapes_and_determinism(tiny_bundle, sample):
    from sixd_infer import PoseEstimator
    est = PoseEstimator.from_bundle(tiny_bundle)
    img, bb = sample
    p1 = est.predict(img, K, bb, seed=5)
    p2 = est.predict(img, K, bb, seed=5)
    assert p1.R.shape == (3, 3) and p1.t.shape == (3,)
    assert p1.keypoints_2d.shape == (8, 2) and p1.samples_2d.shape == (3, 8, 2)
    assert np.array_equal(p1.keypoints_2d, p2.keypoints_2d)
    for k in ("roi", "initializer", "moc", "encoder", "ddim", "pnp", "total"):
        assert k in p1.timings_ms
    assert np.allclose(p1.R @ p1.R.T, np.eye(3), atol=1e-6) and np.linalg.det(p1.R) > 0   # a rotation, pose or not
    nd = est.predict(img, K, bb, diffusion=False)
    assert nd.samples_2d is None and nd.keypoints_2d.shape == (8, 2)


@pytest.mark.parametrize("bad,msg", [
    (dict(bbox=[10, 10, 0, 20]), "zero size"),
    (dict(bbox=[1000, 10, 20, 20]), "outside"),
    (dict(K=np.diag([0.0, 500.0, 1.0])), "focal"),
])
def test_bad_input_is_a_sixd_error(tiny_bundle, sample, bad, msg):
    from sixd_infer import PoseEstimator
    est = PoseEstimator.from_bundle(tiny_bundle)
    img, bb = sample
    kw = {"K": K, "bbox": bb, **bad}
    with pytest.raises(SixdError, match=msg):
        est.predict(img, kw["K"], kw["bbox"])


def test_bundle_missing_or_mismatched_onnx(tiny_bundle, tmp_path):
    from sixd_infer import PoseEstimator
    b = tmp_path / "b"
    shutil.copytree(tiny_bundle, b)
    (b / "step.onnx").write_bytes(b"not onnx")
    with pytest.raises(SixdError, match="does not match"):
        PoseEstimator.from_bundle(b)
    (b / "step.onnx").unlink()
    with pytest.raises(SixdError, match="missing"):
        PoseEstimator.from_bundle(b)


def test_runtime_works_with_torch_unimportable(tiny_bundle, sample, tmp_path):
    img, bb = sample
    np.save(tmp_path / "img.npy", img)
    code = f"""
import sys
sys.modules['torch'] = None          # any `import torch` now raises ImportError
import numpy as np
from sixd_infer import PoseEstimator
est = PoseEstimator.from_bundle({str(tiny_bundle)!r})
p = est.predict(np.load({str(tmp_path / 'img.npy')!r}), np.array({K.tolist()}), {list(bb)})
assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]
print('OK', p.t.shape)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "OK (3,)" in r.stdout


def test_no_runtime_module_imports_torch():
    import pkgutil

    import sixd_infer
    mods = [m.name for m in pkgutil.iter_modules(sixd_infer.__path__)]
    code = ("import sys, importlib; sys.modules['torch'] = None\n"
            + "".join(f"importlib.import_module('sixd_infer.{m}')\n" for m in mods) + "print('OK')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr


def test_predict_batch_equals_one_by_one(tiny_bundle, sample):
    from sixd_infer import PoseEstimator
    est = PoseEstimator.from_bundle(tiny_bundle)
    img, bb = sample
    boxes = [bb, [bb[0] + 3, bb[1] - 2, bb[2], bb[3]]]
    poses, tm = est.predict_batch(img, K, boxes, seed=0, samples=1)
    assert len(poses) == 2 and "ddim" in tm
    assert all(p.keypoints_2d.shape == (8, 2) and p.samples_2d.shape == (1, 8, 2) for p in poses)
    nd, _ = est.predict_batch(img, K, boxes, diffusion=False)
    nd1 = est.predict(img, K, boxes[1], diffusion=False)
    assert np.allclose(nd[1].keypoints_2d, nd1.keypoints_2d, atol=1e-4)


def test_runtime_sources_never_import_the_torch_side():
    """Not even lazily inside a function: torch, sixd_models and sixd_export stay out of sixd_infer."""
    import ast
    from pathlib import Path

    import sixd_infer
    banned = ("torch", "sixd_models", "sixd_export")
    for path in Path(sixd_infer.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            assert not any(n.split(".")[0] in banned for n in names), f"{path.name}:{node.lineno} imports {names}"


def test_adaptive_session_picks_a_thread_count_per_shape_without_changing_results(tiny_bundle):
    import onnxruntime as ort

    from sixd_infer.sessions import AdaptiveSession, make_session
    path = tiny_bundle / "encoder.onnx"
    ad, ref = AdaptiveSession(path, threads=2, trials=2), make_session(path, threads=1)
    assert [i.name for i in ad.get_inputs()] == [i.name for i in ref.get_inputs()]
    rng = np.random.default_rng(0)
    feeds = {B: {"f_app": rng.random((B, 32, 4, 4), dtype=np.float32),
                 "anchor": rng.uniform(-1, 1, (B, 8, 2)).astype(np.float32),
                 "obj": np.zeros(B, np.int64)} for B in (1, 3)}
    for _ in range(6):                                 # (1 warm-up + 2 trials) x 2 sessions, then the choice
        for B, f in feeds.items():
            for a, b in zip(ad.run(None, f), ref.run(None, f)):
                assert np.array_equal(a, b)            # bit-identical whichever session ran
    assert ad.choice.keys() == {tuple((k, v.shape) for k, v in sorted(f.items())) for f in feeds.values()}
    assert set(ad.choice.values()) <= {0, 1} and not ad.times
    assert ad.settle(feeds[1]) in (1, 2)
    fresh = AdaptiveSession(path, threads=2, trials=1)
    assert fresh.settle(feeds[3]) in (1, 2) and len(fresh.choice) == 1
    assert isinstance(ad.sessions[1], ort.InferenceSession) and ad.get_providers() == ["CPUExecutionProvider"]
