"""Torch vs onnxruntime parity of the three graphs at two batch sizes; bundle manifest contents."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def test_parity_two_batch_sizes(tiny_run, tiny_bundle):
    from sixd_export.onnx_export import PARITY_TOL, parity
    from sixd_models.train import load_checkpoint, models_from_checkpoint
    cfg, init, den = models_from_checkpoint(load_checkpoint(tiny_run / "stage2.pt"))
    rep = parity(init, den, tiny_bundle, cfg, batches=(1, 4), m=2)
    assert set(rep) == {"1", "4"}
    for r in rep.values():
        assert set(r) == {"heatmaps", "f_app", "f_enc", "step"}
        assert max(r.values()) <= PARITY_TOL


def test_manifest_has_what_the_runtime_needs(tiny_bundle, lmo_root):
    m = json.loads((tiny_bundle / "manifest.json").read_text())
    info = json.loads((lmo_root / "models" / "models_info.json").read_text())["9"]
    assert m["obj_id"] == 9 and m["obj_name"] == "duck"
    assert abs(m["diameter"] - info["diameter"]) < 1e-6
    kp = np.array(m["keypoints_3d"])
    assert kp.shape == (m["n_keypoints"], 3)
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]])
    hi = lo + np.array([info["size_x"], info["size_y"], info["size_z"]])
    assert np.all(kp >= lo - 1.0) and np.all(kp <= hi + 1.0)     # on the model, in mm
    assert m["diffusion"]["parameterisation"] == "x0" and m["diffusion"]["K"] == 20
    assert m["heatmap_size"] * 4 == m["roi_size"]


def test_export_refuses_stage1_checkpoint(tiny_run, tmp_path):
    from sixd_export.onnx_export import export_bundle
    from sixd_infer.errors import SixdError
    with pytest.raises(SixdError, match="stage-1"):
        export_bundle(tiny_run / "stage1.pt", tmp_path / "b")


def test_int8_bundle_loads_and_stays_close(tiny_bundle, tiny_data, tmp_path):
    """The static-QDQ initializer keeps the fp32 heatmaps' peaks and the bundle stays loadable."""
    import onnx
    from sixd_export.quantize import calibration_rois, quantize_bundle
    from sixd_infer import PoseEstimator
    from sixd_infer.bundle import load_bundle
    m = quantize_bundle(tiny_bundle, tmp_path / "q", [tiny_data], n_calib=8)
    assert "int8" in m["precision"]["initializer"]
    ops = {n.op_type for n in onnx.load(str(tmp_path / "q" / "initializer.onnx")).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    e32, e8 = PoseEstimator.from_bundle(tiny_bundle), PoseEstimator.from_bundle(tmp_path / "q")
    x = calibration_rois([tiny_data], load_bundle(tiny_bundle), 4, seed=1)
    h32 = e32.sessions["initializer"].run(None, {"roi": x})[0]
    h8 = e8.sessions["initializer"].run(None, {"roi": x})[0]
    assert np.abs(h8 - h32).max() < 0.25 * (np.abs(h32).max() + 1e-6)


def test_paper_method_without_condition_exports_and_runs(tmp_path, tiny_run):
    """condition='none' (f_app only, the paper's full method): encoder takes f_app alone; parity holds."""
    from dataclasses import asdict, replace

    import onnxruntime as ort
    from sixd_export.onnx_export import PARITY_TOL, export_bundle, parity
    from sixd_infer import PoseEstimator
    from sixd_models.config import PRESETS
    from sixd_models.networks import build
    from sixd_models.train import load_checkpoint, save_checkpoint
    ck = load_checkpoint(tiny_run / "stage2.pt")
    cfg = replace(PRESETS["tiny"], condition="none")
    init, den = build(cfg)
    save_checkpoint(tmp_path / "s2.pt", **{**ck, "model_cfg": asdict(cfg), "initializer": init.state_dict(),
                                           "denoiser": den.state_dict()})
    m = export_bundle(tmp_path / "s2.pt", tmp_path / "b")
    assert m["condition"] == "none"
    enc = ort.InferenceSession(str(tmp_path / "b" / "encoder.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in enc.get_inputs()] == ["f_app"]
    rep = parity(init.eval(), den.eval(), tmp_path / "b", cfg, batches=(1, 2), m=2)
    assert max(v for r in rep.values() for v in r.values()) <= PARITY_TOL
    est = PoseEstimator.from_bundle(tmp_path / "b")
    img = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    kp, smp = est.keypoints(np.stack([img[:64, :64]]), samples=2)
    assert kp.shape == (1, 8, 2) and smp.shape == (1, 2, 8, 2)
