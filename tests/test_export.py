"""Torch vs onnxruntime parity of the three graphs at two batch sizes; bundle manifest contents."""
import json
import warnings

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
        assert set(r) == {"heatmaps", "f_app", "f_enc", "cross_kv", "step"}   # the tiny config has no size head
        assert max(r.values()) <= PARITY_TOL


def test_manifest_has_what_the_runtime_needs(tiny_bundle, lmo_root):
    from sixd_infer.bundle import read_manifest
    raw = json.loads((tiny_bundle / "manifest.json").read_text())
    assert raw["version"] == 2 and raw["format"] == "sixd-bundle"
    m = read_manifest(tiny_bundle)
    info = json.loads((lmo_root / "models" / "models_info.json").read_text())["9"]
    (o,) = m.objects
    assert o.obj_id == 9 and o.obj_name == "duck"
    assert abs(o.diameter - info["diameter"]) < 1e-6
    kp = o.keypoints_3d
    assert kp.shape == (m.n_keypoints, 3)
    lo = np.array([info["min_x"], info["min_y"], info["min_z"]])
    hi = lo + np.array([info["size_x"], info["size_y"], info["size_z"]])
    assert np.all(kp >= lo - 1.0) and np.all(kp <= hi + 1.0)     # on the model, in mm
    assert m.diffusion["parameterisation"] == "x0" and m.diffusion["K"] == 20
    assert m.heatmap_size * 4 == m.roi_size and m.translation == "pnp"
    assert m.recipe["train_cfg"]["stage1_iters"] == 4 and m.recipe["stage2_iters"] == 3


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
    assert "int8" in m.precision["initializer"] and m.recipe["quantize"]["n_calib"] == 8
    ops = {n.op_type for n in onnx.load(str(tmp_path / "q" / "initializer.onnx")).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    e32, e8 = PoseEstimator.from_bundle(tiny_bundle), PoseEstimator.from_bundle(tmp_path / "q")
    x, obj = calibration_rois([tiny_data], load_bundle(tiny_bundle), 4, seed=1)
    h32 = e32.sessions["initializer"].run(None, {"roi": x, "obj": obj})[0]
    h8 = e8.sessions["initializer"].run(None, {"roi": x, "obj": obj})[0]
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
    assert m.condition == "none"
    enc = ort.InferenceSession(str(tmp_path / "b" / "encoder.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in enc.get_inputs()] == ["f_app"]       # obj unused without anchor tokens: pruned
    rep = parity(init.eval(), den.eval(), tmp_path / "b", cfg, batches=(1, 2), m=2)
    assert max(v for r in rep.values() for v in r.values()) <= PARITY_TOL
    est = PoseEstimator.from_bundle(tmp_path / "b")
    img = (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8)
    kp, smp, ls = est.keypoints(np.stack([img[:64, :64]]), diffusion=True, samples=2)
    assert kp.shape == (1, 8, 2) and smp.shape == (1, 2, 8, 2) and ls is None


@pytest.mark.parametrize("hw", [(5, 7), (8, 8)])
def test_phase_deconv_rewrite_is_the_same_function(hw, tmp_path):
    """ConvTranspose(4,2,1) [+BN] [+ReLU] -> one 2x2 Conv + DepthToSpace: same outputs, other deconvs untouched."""
    import onnx
    import onnxruntime as ort
    from torch import nn

    from sixd_export.graph_rewrite import phase_deconv
    torch.manual_seed(0)
    bn = nn.BatchNorm2d(4)
    bn.running_mean.normal_()
    bn.running_var.uniform_(0.5, 2.0)
    bn.weight.data.normal_()
    bn.bias.data.normal_()
    net = nn.Sequential(nn.ConvTranspose2d(6, 4, 4, 2, 1, bias=False), bn, nn.ReLU(),
                        nn.ConvTranspose2d(4, 3, 4, 2, 1, bias=False),            # no BN, no ReLU
                        nn.ConvTranspose2d(3, 2, 3, 2, 1, bias=False)).eval()     # k=3: not rewritten
    x = torch.randn(2, 6, *hw)
    path = tmp_path / "h.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), str(path), dynamo=False, input_names=["x"], output_names=["y"],
                          dynamic_axes={"x": {0: "B"}}, opset_version=17)
    m = onnx.load(str(path))
    assert phase_deconv(m) == 2
    onnx.checker.check_model(m)
    ops = [n.op_type for n in m.graph.node]
    assert ops.count("ConvTranspose") == 1 and "BatchNormalization" not in ops and ops.count("DepthToSpace") == 2
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    for b in (1, 3):
        xb = torch.randn(b, 6, *hw)
        with torch.no_grad():
            ref = net(xb).numpy()
        assert np.abs(sess.run(None, {"x": xb.numpy()})[0] - ref).max() < 1e-5


def test_exported_graphs_use_convolutions_and_fused_attention(tiny_bundle):
    import onnx
    ops = {g: {n.op_type for n in onnx.load(str(tiny_bundle / f"{g}.onnx")).graph.node}
           for g in ("initializer", "encoder", "step")}
    assert "ConvTranspose" not in ops["initializer"] and "DepthToSpace" in ops["initializer"]
    assert "BatchNormalization" not in ops["initializer"]                 # folded or fused, none left
    assert "MultiHeadAttention" in ops["encoder"] and "MultiHeadAttention" in ops["step"]
    assert "Softmax" not in ops["step"]


def test_full_int8_bundle_quantizes_the_denoiser_and_keeps_its_keypoints(tiny_bundle, tiny_data, tmp_path):
    """Dynamic int8 matmuls in encoder and step: int8 ops in the graphs, a step output close to fp32."""
    import onnx
    import onnxruntime as ort
    from sixd_export.onnx_export import example_inputs
    from sixd_export.quantize import quantize_bundle
    from sixd_models.config import PRESETS
    m = quantize_bundle(tiny_bundle, tmp_path / "q", [tiny_data], n_calib=8)
    assert all("int8" in m.precision[g] for g in ("initializer", "encoder", "step"))
    ops = {n.op_type for n in onnx.load(str(tmp_path / "q" / "step.onnx")).graph.node}
    assert ops & {"MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "DynamicQuantizeLinear"}
    from sixd_infer import PoseEstimator
    cfg = PRESETS["tiny"]
    x = example_inputs(cfg, 3, 2, seed=5)
    f_app = np.random.default_rng(0).random((3, cfg.widths[-1], cfg.feat_size, cfg.feat_size), np.float32)
    e32 = PoseEstimator.from_bundle(tiny_bundle)
    obj = np.zeros(3, np.int64)
    enc = dict(zip(e32.encoder_outputs, e32.sessions["encoder"].run(None, {"f_app": f_app, "anchor": x["anchor"],
                                                                           "obj": obj})))
    feed = {"d_k": x["d_k"], "k": x["k"], "f_enc": enc["f_enc"], "cross_kv": enc["cross_kv"], "obj": obj}
    y32 = ort.InferenceSession(str(tiny_bundle / "step.onnx"), providers=["CPUExecutionProvider"]).run(None, feed)[0]
    y8 = ort.InferenceSession(str(tmp_path / "q" / "step.onnx"), providers=["CPUExecutionProvider"]).run(None, feed)[0]
    corr = y32 - x["d_k"]                                  # the denoiser's correction, what int8 may perturb
    assert np.abs(corr).max() > 1e-4                       # a trained step: not the identity
    assert np.abs(y8 - y32).max() < 0.1 * np.abs(corr).max() + 1e-3
    m8 = quantize_bundle(tiny_bundle, tmp_path / "q2", [tiny_data], n_calib=8, denoiser=False)
    assert m8.precision["step"] == "fp32"
    from sixd_infer.errors import SixdError
    with pytest.raises(SixdError, match="already an int8 bundle"):
        quantize_bundle(tmp_path / "q", tmp_path / "q3", [tiny_data], n_calib=8)


def test_reduce_range_quantizes_the_weights_to_7_bits(tiny_bundle, tiny_data, tmp_path):
    """--reduce-range (for CPUs without VNNI): every int8 weight of the initializer within [-64, 64]
    (without it the full [-127, 127] is used), recorded in the recipe and the precision."""
    import onnx
    from onnx import numpy_helper
    from sixd_export.quantize import quantize_bundle

    def int8_weights(path):
        return [numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer
                if t.data_type == onnx.TensorProto.INT8 and t.dims and np.prod(t.dims) > 16]
    quantize_bundle(tiny_bundle, tmp_path / "full", [tiny_data], n_calib=8, denoiser=False)
    full = int8_weights(tmp_path / "full" / "initializer.onnx")
    m = quantize_bundle(tiny_bundle, tmp_path / "rr", [tiny_data], n_calib=8, denoiser=False, reduce_range=True)
    rr = int8_weights(tmp_path / "rr" / "initializer.onnx")
    assert full and rr and len(full) == len(rr)
    assert max(int(np.abs(w).max()) for w in full) > 100
    assert max(int(np.abs(w).max()) for w in rr) <= 64
    assert m.recipe["quantize"]["reduce_range"] is True and "7-bit" in m.precision["initializer"]


def test_int8_bundles_are_found_by_name_beside_fp32(tiny_bundle, tiny_data, tmp_path, monkeypatch):
    """A model dir holding a bundle and its int8 variant: each found by object name and precision."""
    import shutil

    from typer.testing import CliRunner

    from sixd_cli.main import app
    from sixd_export.quantize import quantize_bundle
    from sixd_infer.bundle import find_bundle, list_bundles
    from sixd_infer import bundle
    from sixd_infer.errors import SixdError
    monkeypatch.delenv("SIXD_MODEL_DIR", raising=False)
    monkeypatch.setattr(bundle, "SHIPPED_DIR", tmp_path / "no_shipped_bundles")
    d = tmp_path / "models"
    shutil.copytree(tiny_bundle, d / "duck")
    bundle.clear_index()
    with pytest.raises(SixdError, match="no int8 model bundle for object duck.*sixd quantize"):
        find_bundle(9, "int8", d)
    quantize_bundle(d / "duck", d / "duck-int8", [tiny_data], n_calib=8)
    assert find_bundle(9, None, d) == d / "duck"
    assert find_bundle(9, "int8", d) == d / "duck-int8"
    assert bundle.bundle_path(d / "duck-int8", "fp32") == d / "duck-int8"        # a folder is taken as given
    only8 = tmp_path / "only_int8"                        # a dir of int8 bundles wins over the shipped fp32 ones
    shutil.copytree(d / "duck-int8", only8 / "duck-int8")
    assert find_bundle(9, None, only8) == only8 / "duck-int8"
    with pytest.raises(SixdError, match="no model bundle for object duck"):
        find_bundle(9, "fp32", only8)
    assert [(b.path, b.precision) for b in list_bundles(d)] == [(d / "duck", "fp32"), (d / "duck-int8", "int8")]
    assert [b.path for b in list_bundles(d, "int8")] == [d / "duck-int8"]
    with pytest.raises(SixdError, match="unknown precision"):
        find_bundle(9, "fp16", d)
    r = CliRunner().invoke(app, ["models", "--model-dir", str(d)], env={"COLUMNS": "250"})
    assert r.exit_code == 0 and "int8" in r.output


def test_bundle_without_cross_kv_cache_still_runs_the_same(tiny_run, tiny_bundle, tmp_path, lmo_root):
    """Bundles exported before the cross-attention K/V cache (encoder -> f_enc only, step takes
    f_enc) run in the current runtime and give the keypoints of the cached graphs."""
    import hashlib
    import shutil

    from sixd_export.onnx_export import _export, example_inputs
    from sixd_infer import PoseEstimator
    from sixd_models.train import load_checkpoint, models_from_checkpoint
    cfg, init, den = models_from_checkpoint(load_checkpoint(tiny_run / "stage2.pt"))
    old = tmp_path / "old"
    shutil.copytree(tiny_bundle, old)
    x = example_inputs(cfg, 2, 2)
    f_app = init(torch.from_numpy(x["roi"]))[1].detach()
    anchor = torch.from_numpy(x["anchor"])
    with torch.no_grad():
        f_enc = den.encoder(f_app, anchor)              # graphs of that time: no obj input
    _export(den.encoder, (f_app, anchor), old / "encoder.onnx", ["f_app", "anchor"], ["f_enc"],
            {"f_app": {0: "B"}, "anchor": {0: "B"}, "f_enc": {0: "B"}})
    _export(den.step, (torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"]), f_enc), old / "step.onnx",
            ["d_k", "k", "f_enc"], ["d0_hat"], {"d_k": {0: "B", 1: "M"}, "k": {0: "B"}, "f_enc": {0: "B"}})
    m = json.loads((old / "manifest.json").read_text())
    for g in ("encoder", "step"):
        m["graphs"][g]["sha256"] = hashlib.sha256((old / f"{g}.onnx").read_bytes()).hexdigest()
    (old / "manifest.json").write_text(json.dumps(m))
    e_old, e_new = PoseEstimator.from_bundle(old), PoseEstimator.from_bundle(tiny_bundle)
    assert e_old.step_from_encoder == ["f_enc"] and e_new.step_from_encoder == ["f_enc", "cross_kv"]
    rois = np.random.default_rng(0).integers(0, 255, (2, cfg.roi_size, cfg.roi_size, 3), dtype=np.uint8)
    k_old, s_old, _ = e_old.keypoints(rois, diffusion=True, seed=3)
    k_new, s_new, _ = e_new.keypoints(rois, diffusion=True, seed=3)
    assert np.abs(s_old - s_new).max() < 1e-4 and np.abs(s_new - s_new[:, :1]).max() > 0


def test_phase_deconv_folds_batchnorm_behind_identity_nodes(tmp_path):
    """Untrained BNs share equal constants, which the torch exporter routes through Identity nodes."""
    import onnx
    import onnxruntime as ort
    from torch import nn

    from sixd_export.graph_rewrite import phase_deconv
    net = nn.Sequential(nn.ConvTranspose2d(4, 4, 4, 2, 1, bias=False), nn.BatchNorm2d(4), nn.ReLU(),
                        nn.ConvTranspose2d(4, 4, 4, 2, 1, bias=False), nn.BatchNorm2d(4), nn.ReLU()).eval()
    x = torch.randn(1, 4, 6, 6)
    path = tmp_path / "h.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x,), str(path), dynamo=False, input_names=["x"], output_names=["y"], opset_version=17)
    m = onnx.load(str(path))
    assert phase_deconv(m) == 2
    ops = [n.op_type for n in m.graph.node]
    assert "BatchNormalization" not in ops and "Identity" not in ops
    y = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x.numpy()})[0]
    with torch.no_grad():
        assert np.abs(y - net(x).numpy()).max() < 1e-5


def test_quantize_rewrites_the_transposed_convs_of_an_older_bundle(tiny_run, tiny_bundle, tiny_data, tmp_path):
    """A bundle exported before the sub-pixel rewrite (ConvTranspose + BN in its initializer) gets the
    rewrite from `sixd quantize`, so its whole head is quantized; the heatmaps stay close to fp32."""
    import hashlib
    import shutil

    import onnx
    import onnxruntime as ort
    from sixd_export.onnx_export import _export, example_inputs
    from sixd_export.quantize import quantize_bundle
    from sixd_models.train import load_checkpoint, models_from_checkpoint
    cfg, init, _ = models_from_checkpoint(load_checkpoint(tiny_run / "stage2.pt"))
    old = tmp_path / "old"
    shutil.copytree(tiny_bundle, old)
    x = example_inputs(cfg, 2, 2)
    _export(init, (torch.from_numpy(x["roi"]),), old / "initializer.onnx", ["roi"], ["heatmaps", "f_app"],
            {"roi": {0: "B"}, "heatmaps": {0: "B"}, "f_app": {0: "B"}})
    assert "ConvTranspose" in {n.op_type for n in onnx.load(str(old / "initializer.onnx")).graph.node}
    m = json.loads((old / "manifest.json").read_text())
    m["graphs"]["initializer"]["sha256"] = hashlib.sha256((old / "initializer.onnx").read_bytes()).hexdigest()
    (old / "manifest.json").write_text(json.dumps(m))
    quantize_bundle(old, tmp_path / "q", [tiny_data], n_calib=8)
    ops = [n.op_type for n in onnx.load(str(tmp_path / "q" / "initializer.onnx")).graph.node]
    assert "ConvTranspose" not in ops and "BatchNormalization" not in ops and "DepthToSpace" in ops
    run = lambda p: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, {"roi": x["roi"]})[0]
    h32, h8 = run(old / "initializer.onnx"), run(tmp_path / "q" / "initializer.onnx")
    assert np.abs(h8 - h32).max() < 0.25 * np.abs(h32).max()


def test_step_anchor_starts_from_the_heatmap_argmax_and_exports_with_it(tmp_path, tiny_run):
    """step_anchor: d0_hat = c d_k + (1 - c) anchor + correction, c = sqrt(abar_k) of the runtime's
    schedule; with a zero correction the step returns the anchor at k = K and d_k at k = 0. The step
    graph takes `anchor`, parity holds, and the runtime feeds it the heatmap argmax."""
    from dataclasses import asdict, replace

    import onnxruntime as ort
    import torch
    from sixd_export.onnx_export import PARITY_TOL, export_bundle, parity
    from sixd_infer import PoseEstimator
    from sixd_infer.diffusion import cosine_alpha_bar
    from sixd_infer.moc import heatmap_argmax
    from sixd_infer.roi import to_network_input
    from sixd_models.config import PRESETS
    from sixd_models.networks import build
    from sixd_models.train import load_checkpoint, save_checkpoint
    cfg = replace(PRESETS["tiny"], step_anchor=True)
    with pytest.raises(ValueError, match="step_anchor needs condition"):
        build(replace(cfg, condition="none"))
    torch.manual_seed(0)
    init, den = build(cfg)
    init, den = init.eval(), den.eval()
    k = torch.arange(0, cfg.diffusion_steps + 1, dtype=torch.float32)
    np.testing.assert_allclose(den.step.sqrt_abar(k).numpy(), np.sqrt(cosine_alpha_bar(cfg.diffusion_steps)), atol=1e-6)
    rois = (np.random.default_rng(0).random((2, cfg.roi_size, cfg.roi_size, 3)) * 255).astype(np.uint8)
    with torch.no_grad():
        hm, f_app = init(torch.from_numpy(to_network_input(rois)))
        anchor = torch.from_numpy(heatmap_argmax(hm.numpy()))
        f_enc = den.encoder(f_app, anchor)
        d_k = torch.rand(2, 3, cfg.n_keypoints, 2) * 2 - 1
        at_K = den.step(d_k, torch.full((2,), float(cfg.diffusion_steps)), f_enc, anchor=anchor)
        at_0 = den.step(d_k, torch.zeros(2), f_enc, anchor=anchor)
    np.testing.assert_allclose(at_K.numpy(), anchor.unsqueeze(1).expand_as(d_k).numpy(), atol=1e-6)
    np.testing.assert_allclose(at_0.numpy(), d_k.numpy(), atol=1e-6)

    ck = load_checkpoint(tiny_run / "stage2.pt")

    def export(name):
        save_checkpoint(tmp_path / f"{name}.pt", **{**ck, "model_cfg": asdict(cfg), "initializer": init.state_dict(),
                                                   "denoiser": den.state_dict()})
        export_bundle(tmp_path / f"{name}.pt", tmp_path / name)
        return tmp_path / name

    # zero correction (as built): one DDIM step from k = K gives the anchor, so the runtime must feed
    # the step the heatmap argmax
    est = PoseEstimator.from_bundle(export("zero"))
    assert est.step_anchor
    kp, smp, _ = est.keypoints(rois, diffusion=True, samples=2, steps=1)
    feed = est.with_obj("initializer", {"roi": to_network_input(rois)}, np.zeros(2, np.int64))
    want = np.clip(heatmap_argmax(est.sessions["initializer"].run(None, feed)[0]), -cfg.clip, cfg.clip)
    np.testing.assert_allclose(smp, np.broadcast_to(want[:, None], smp.shape), atol=1e-5)
    # a non-zero correction: the step graph takes `anchor` and matches torch
    with torch.no_grad():
        for p in den.step.out.parameters():
            p.normal_(0, 0.05)
    b = export("corr")
    st = ort.InferenceSession(str(b / "step.onnx"), providers=["CPUExecutionProvider"])
    assert "anchor" in [i.name for i in st.get_inputs()]
    rep = parity(init, den, b, cfg, batches=(1, 2), m=2)
    assert max(v for r in rep.values() for v in r.values()) <= PARITY_TOL
