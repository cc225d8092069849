"""A pose bundle's ONNX graphs back into torch (export/onnx_import.py) and training from it
(`sixd train --init-from BUNDLE`): the imported modules compute what the graphs compute and what the
checkpoint that made the bundle computed."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from sixd_export.onnx_export import example_inputs, parity  # noqa: E402
from sixd_export.onnx_import import import_bundle  # noqa: E402
from sixd_models import train as tr  # noqa: E402
from sixd_models.config import PRESETS, TrainConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LMO8 = REPO / "sixd_infer" / "bundles" / "lmo8"


def _worst(rep: dict) -> float:
    return max(v for r in rep.values() for v in r.values())


def test_imported_tiny_bundle_computes_what_its_checkpoint_computed(tiny_bundle, tiny_run):
    """The from-scratch ResNet (BatchNorms folded by the exporter): the imported initializer and
    denoiser give the outputs of the stage-2 checkpoint's own torch modules, and the graphs'."""
    cfg, init, den, manifest = import_bundle(tiny_bundle)
    assert [o.obj_id for o in manifest.objects] == [9]
    assert _worst(parity(init, den, tiny_bundle, cfg)) <= 1e-4
    _, init0, den0 = tr.models_from_checkpoint(tr.load_checkpoint(tiny_run / "stage2.pt"))
    x = example_inputs(cfg, 3, cfg.n_samples, seed=7)
    roi, obj = torch.from_numpy(x["roi"]), torch.from_numpy(x["obj"])
    anchor = torch.from_numpy(x["anchor"])
    with torch.no_grad():
        (hm, fa), (hm0, fa0) = init(roi, obj), init0(roi, obj)
        d, d0 = (m.step(torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"]), m.encoder(fa0, anchor, obj), obj,
                        anchor=anchor) for m in (den, den0))
    assert torch.allclose(hm, hm0, atol=1e-4) and torch.allclose(fa, fa0, atol=1e-4)
    assert torch.allclose(d, d0, atol=1e-5)
    # the denoiser has no BatchNorm: its tensors come back exactly
    for k, v in den0.state_dict().items():
        if v.dtype.is_floating_point and v.numel() > 1:
            assert torch.allclose(den.state_dict()[k], v, atol=1e-6), k


def test_shipped_lmo8_imports_with_parity():
    """The shipped EfficientNet-Lite bundle (phase-rewritten deconvolutions, per-object head)."""
    if not LMO8.is_dir():
        pytest.skip("shipped lmo8 bundle not present")
    cfg, init, den, manifest = import_bundle(LMO8)
    assert cfg.backbone == "efficientnet_lite0" and len(manifest.objects) == 8
    assert _worst(parity(init, den, LMO8, cfg)) <= 1e-4


def test_recalibrate_batchnorm_keeps_the_eval_function_and_takes_the_batch_statistics(tiny_bundle):
    cfg, init, _, _ = import_bundle(tiny_bundle)
    g = torch.Generator().manual_seed(0)
    batches = [(torch.rand(4, 3, cfg.roi_size, cfg.roi_size, generator=g), torch.zeros(4, dtype=torch.long))
               for _ in range(2)]
    with torch.no_grad():
        before = init(*batches[0])[0]
    bn = init.backbone.stem[1]
    seen = []
    h = bn.register_forward_pre_hook(lambda m, i: seen.append(i[0].detach()))
    n = tr.recalibrate_batchnorm(init, batches)
    h.remove()
    assert n == sum(isinstance(m, torch.nn.BatchNorm2d) for m in init.modules()) > 0
    x = torch.cat([s.transpose(0, 1).flatten(1) for s in seen], 1)
    assert torch.allclose(bn.running_mean, x.mean(1), atol=1e-4)
    assert torch.allclose(bn.running_var, x.var(1, unbiased=False), rtol=1e-3)
    with torch.no_grad():
        after = init(*batches[0])[0]
    assert torch.allclose(before, after, atol=1e-4)


def test_stage1_from_a_bundle_starts_from_its_weights(tiny_bundle, tiny_run, tiny_data, tmp_path):
    """With lr 0, one iteration from a bundle: the checkpoint's convolutions are the bundle's, its
    recipe names the bundle, and in eval mode it gives the graphs' heatmaps (BN recalibrated, not
    reset: a network whose BatchNorms stayed at the identity would be far off in training mode)."""
    src = tr.load_checkpoint(tiny_run / "stage1.pt")
    tc = replace(TrainConfig(**src["train_cfg"]), stage1_iters=1, lr=0.0)
    tr.stage1(tmp_path, [tiny_data], 9, src["keypoints_3d"], PRESETS["tiny"], tc, src["metas"], init_from=tiny_bundle)
    ck = tr.load_checkpoint(tmp_path / "stage1.pt")
    assert ck["recipe"]["init_from_recipe"]["bundle"] == str(tiny_bundle)
    cfg, init, den, _ = import_bundle(tiny_bundle)
    for k, v in init.state_dict().items():
        if "conv" in k and k.endswith("weight"):
            assert torch.equal(ck["initializer"][k], v), k
    init.load_state_dict(ck["initializer"])
    init.eval()
    x = example_inputs(cfg, 2, 2, seed=3)
    import onnxruntime as ort
    sess = ort.InferenceSession(str(tiny_bundle / "initializer.onnx"), providers=["CPUExecutionProvider"])
    hm_graph = sess.run(None, {"roi": x["roi"], "obj": x["obj"]})[0]
    with torch.no_grad():
        hm = init(torch.from_numpy(x["roi"]), torch.from_numpy(x["obj"]))[0].numpy()
    # one training-mode step moved the running statistics a little towards that batch's
    assert np.abs(hm - hm_graph).max() <= 0.05 * np.abs(hm_graph).max()


def test_stage1_from_a_bundle_at_another_roi_size_keeps_its_weights(tiny_bundle, tiny_run, tiny_data, tmp_path):
    """A config that differs from the bundle's in roi_size alone fine-tunes the same network at the new
    resolution: with lr 0 the convolutions are the bundle's, the heatmaps come out at R/4, the recipe says
    which ROI size it came from; any other difference is still refused."""
    from sixd_infer.errors import SixdError
    src = tr.load_checkpoint(tiny_run / "stage1.pt")
    tc = replace(TrainConfig(**src["train_cfg"]), stage1_iters=1, lr=0.0)
    tiny = PRESETS["tiny"]
    big = replace(tiny, name="tiny96", roi_size=tiny.roi_size + 32)
    tr.stage1(tmp_path / "a", [tiny_data], 9, src["keypoints_3d"], big, tc, src["metas"], init_from=tiny_bundle)
    ck = tr.load_checkpoint(tmp_path / "a" / "stage1.pt")
    assert ck["model_cfg"]["roi_size"] == big.roi_size
    assert ck["recipe"]["init_from_recipe"]["roi_size_from"] == tiny.roi_size
    _, init, _, _ = import_bundle(tiny_bundle)
    n = 0
    for k, v in init.state_dict().items():
        if "conv" in k and k.endswith("weight"):
            assert torch.equal(ck["initializer"][k], v), k
            n += 1
    assert n > 0
    net, _ = tr.build(replace(big, n_objects=1))
    net.load_state_dict(ck["initializer"])
    net.eval()
    with torch.no_grad():
        hm = net(torch.rand(1, 3, big.roi_size, big.roi_size), torch.zeros(1, dtype=torch.long))[0]
    assert hm.shape[-2:] == (big.heatmap_size, big.heatmap_size)
    # stage 2 there from the same bundle: its denoiser, on the larger feature grid
    s2 = tr.load_checkpoint(tiny_run / "stage2.pt")
    tr.stage2(tmp_path / "a", [tiny_data], replace(TrainConfig(**s2["train_cfg"]), stage2_iters=1, lr=0.0),
              init_from=tiny_bundle)
    ck2 = tr.load_checkpoint(tmp_path / "a" / "stage2.pt")
    assert ck2["recipe"]["denoiser_init_from"]["roi_size_from"] == tiny.roi_size
    for k, v in s2["denoiser"].items():
        if v.dtype.is_floating_point and v.numel() > 1:
            assert torch.allclose(ck2["denoiser"][k], v, atol=1e-6), k
    other = replace(big, deconv_channels=tiny.deconv_channels * 2)
    with pytest.raises(SixdError, match="deconv_channels"):
        tr.stage1(tmp_path / "b", [tiny_data], 9, src["keypoints_3d"], other, tc, src["metas"], init_from=tiny_bundle)


def test_stage1_from_a_bundle_for_other_objects_is_refused(tiny_bundle, tiny_run, tiny_data, tmp_path):
    from sixd_infer.errors import SixdError
    from sixd_models.datasets import object_meta
    src = tr.load_checkpoint(tiny_run / "stage1.pt")
    tc = replace(TrainConfig(**src["train_cfg"]), stage1_iters=1)
    meta = object_meta(REPO.parent / "shared" / "data" / "lmo" / "models", 5)
    with pytest.raises(SixdError, match="serves objects"):
        tr.stage1(tmp_path, [tiny_data], 5, src["keypoints_3d"], PRESETS["tiny"], tc, meta, init_from=tiny_bundle)


def test_cli_train_from_a_bundle_uses_its_keypoints(tiny_bundle, tiny_data, lmo_root, tmp_path):
    """`sixd train --init-from BUNDLE`: keypoints.json holds the bundle's keypoints (its heatmap head
    was trained for them), and the run's checkpoint says where it started."""
    from typer.testing import CliRunner

    from sixd_cli.main import app
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(tiny_data), "--obj", "duck", "--models-dir", str(lmo_root / "models"),
                                 "--out", str(run), "--config", "tiny", "--stage", "1", "--stage1-iters", "1",
                                 "--batch", "2", "--init-from", str(tiny_bundle)])
    assert r.exit_code == 0, r.output
    kp = np.array(json.loads((run / "keypoints.json").read_text())["9"])
    manifest = json.loads((tiny_bundle / "manifest.json").read_text())
    assert np.allclose(kp, np.array(manifest["objects"][0]["keypoints_3d"]), atol=1e-4)
    assert tr.load_checkpoint(run / "stage1.pt")["recipe"]["init_from_recipe"]["bundle"] == str(tiny_bundle)
    bad = CliRunner().invoke(app, ["train", str(tiny_data), "--obj", "duck", "--models-dir", str(lmo_root / "models"),
                                   "--out", str(tmp_path / "r2"), "--config", "tiny", "--init-from",
                                   str(tmp_path / "nowhere")])
    assert bad.exit_code != 0 and "bundle folder" in bad.output


def test_stage2_from_a_bundle_starts_from_its_denoiser(tiny_bundle, tiny_run, tiny_data, tmp_path):
    """stage 2 with init_from a bundle: with lr 0 the denoiser stays the bundle's (the stage-2
    checkpoint's, which made the bundle); the recipe names the bundle; other keypoints are refused."""
    import shutil
    from sixd_infer.errors import SixdError
    shutil.copy(tiny_run / "stage1.pt", tmp_path / "stage1.pt")
    src = tr.load_checkpoint(tiny_run / "stage2.pt")
    tc = replace(TrainConfig(**src["train_cfg"]), stage2_iters=1, lr=0.0)
    tr.stage2(tmp_path, [tiny_data], tc, init_from=tiny_bundle)
    ck = tr.load_checkpoint(tmp_path / "stage2.pt")
    assert ck["recipe"]["denoiser_init_from"]["bundle"] == str(tiny_bundle)
    for k, v in src["denoiser"].items():
        if v.dtype.is_floating_point and v.numel() > 1:
            assert torch.allclose(ck["denoiser"][k], v, atol=1e-6), k
    s1 = tr.load_checkpoint(tiny_run / "stage1.pt")
    s1["keypoints_3d"] = np.asarray(s1["keypoints_3d"]) + 1.0
    other = tmp_path / "other"
    other.mkdir()
    tr.save_checkpoint(other / "stage1.pt", **s1)
    with pytest.raises(SixdError, match="other keypoints"):
        tr.stage2(other, [tiny_data], tc, init_from=tiny_bundle)


def test_a_bundle_whose_graphs_do_not_match_its_config_is_refused(tiny_bundle, tmp_path):
    """A manifest that claims another architecture than its graphs hold: one clear error, no
    silently mixed-up weights."""
    import shutil
    from sixd_infer.errors import SixdError
    bad = tmp_path / "bad"
    shutil.copytree(tiny_bundle, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["model_config"]["deconv_channels"] *= 2
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(SixdError, match="does not have the layout|no graph tensor|differ"):
        import_bundle(bad)


def test_recalibration_reaches_the_size_head_so_training_starts_from_the_imported_depths():
    """An imported network's BatchNorms are the identity plus the folded bias (the eval function). In
    training mode a BatchNorm normalises by the batch's statistics instead, so one that the calibration
    forward never reached (the size head lies outside Initializer.forward) would start training from
    another function: the depths of `sixd train --init-from BUNDLE` moved 3 % in one step at lr 0.
    With initializer_forward every BatchNorm is calibrated and the training-mode log size on the
    calibration batch is the eval-mode one; the plain forward is refused, naming the size head."""
    from sixd_infer.errors import SixdError
    from sixd_models.networks import build
    torch.manual_seed(0)
    init, _ = build(replace(PRESETS["tiny"], size_head=True))
    for m in init.modules():                                   # as import_bundle leaves them
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.zero_(), m.running_var.fill_(1.0), m.weight.data.fill_(1.0)
            m.bias.data.normal_(0.0, 0.1)
    g = torch.Generator().manual_seed(1)
    batch = (torch.rand(8, 3, 64, 64, generator=g), torch.zeros(8, dtype=torch.long))

    def log_size(train: bool):
        init.train(train)
        with torch.no_grad():
            return tr.initializer_forward(init, *batch)[2]

    ref = log_size(False)
    assert (log_size(True) - ref).abs().max() > 0.05               # the identity BNs: another function in training
    for m in init.modules():                                       # (restore the eval stats the train pass moved)
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.zero_(), m.running_var.fill_(1.0)
    with pytest.raises(SixdError, match="size_head"):
        tr.recalibrate_batchnorm(init, [batch])
    n = tr.recalibrate_batchnorm(init, [batch], forward=tr.initializer_forward)
    assert n == sum(isinstance(m, torch.nn.BatchNorm2d) for m in init.modules())
    assert torch.allclose(log_size(False), ref, atol=1e-4)          # the eval function is kept
    init.eval()
    for m in init.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = 0.0                                       # keep the stats while we look in train mode
    assert torch.allclose(log_size(True), ref, atol=1e-3)           # and training mode computes it too
