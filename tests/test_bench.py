"""sixd_export.bench: the FLOP counter against the analytic counts, and one tiny end-to-end run."""
import json

import numpy as np
import pytest

from sixd_export import bench

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402


def _one_node(op, x_shape, w_shape, y_shape, **attrs) -> "onnx.ModelProto":
    """A 1-node graph y = op(x, w) with w an initializer; x may have a symbolic batch."""
    w = helper.make_tensor("w", TensorProto.FLOAT, w_shape, np.zeros(int(np.prod(w_shape)), np.float32))
    g = helper.make_graph([helper.make_node(op, ["x", "w"], ["y"], **attrs)], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, x_shape)],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, y_shape)], [w])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_conv_flops_match_formula():
    B, cin, cout, kh, kw = 2, 3, 8, 3, 5
    m = _one_node("Conv", ["B", cin, 17, 16], [cout, cin, kh, kw], ["B", cout, None, None],
                  strides=[2, 2], pads=[1, 2, 1, 2])
    hout, wout = (17 + 2 - kh) // 2 + 1, (16 + 4 - kw) // 2 + 1          # 8, 8
    fl = bench.count_flops(m, {"x": [B, cin, 17, 16]})
    assert fl["total"] == 2 * cout * cin * kh * kw * hout * wout * B
    assert fl["nodes"]["Conv"] == 1 and fl["unresolved"] == []


def test_grouped_conv_and_conv_transpose_flops():
    m = _one_node("Conv", [1, 8, 10, 10], [8, 2, 3, 3], [1, 8, 10, 10], group=4, pads=[1, 1, 1, 1])
    assert bench.count_flops(m, {"x": [1, 8, 10, 10]})["total"] == 2 * 8 * 2 * 9 * 100
    # each of the Cin*Hin*Win inputs scatters into Cout*kh*kw outputs: 2 * B * Cin * Hin * Win * Cout * kh * kw
    m = _one_node("ConvTranspose", [3, 4, 5, 5], [4, 6, 4, 4], [3, 6, 10, 10], strides=[2, 2], pads=[1, 1, 1, 1])
    assert bench.count_flops(m, {"x": [3, 4, 5, 5]})["total"] == 2 * 3 * 4 * 25 * 6 * 16


def test_matmul_and_gemm_flops():
    m = _one_node("MatMul", ["B", 4, 5, 6], [6, 7], ["B", 4, 5, 7])
    assert bench.count_flops(m, {"x": [3, 4, 5, 6]})["total"] == 2 * 3 * 4 * 5 * 6 * 7
    m = _one_node("Gemm", [9, 6], [7, 6], [9, 7], transB=1)
    assert bench.count_flops(m, {"x": [9, 6]})["by_op"]["Gemm"] == 2 * 9 * 6 * 7


def _step_flops(cfg, B, M) -> int:
    """Analytic multiply-add count x 2 of the Step graph (sixd_models.networks.Step)."""
    d, N, f, T = cfg.d_model, cfg.n_keypoints, cfg.ff_dim, cfg.feat_size ** 2
    L = N + 1                                                           # keypoint tokens + step token
    tok = B * M * L
    self_att = 2 * tok * d * d * 4 + 2 * 2 * tok * L * d                 # q, kv (2d), o; QK^T and AV
    cross = 2 * tok * d * d * 2 + 2 * 2 * tok * T * d                 # q, o; QK^T, AV (K/V come in cross_kv)
    ff = 2 * tok * d * f * 2
    io = 2 * B * M * N * 2 * d + 2 * 2 * B * d * d + 2 * B * M * N * d * 2   # Linear(2,d), t_mlp, Linear(d,2)
    return cfg.dec_layers * (self_att + cross + ff) + io


@pytest.fixture(scope="module")
def tiny_random(tmp_path_factory, lmo_root):
    pytest.importorskip("torch")
    cache = tmp_path_factory.mktemp("bench_cache")
    from sixd_export.torch_baseline import random_bundle
    return cache, random_bundle("tiny", cache, lmo_root / "models")


def test_step_graph_flops_match_the_network(tiny_random):
    from sixd_models.config import PRESETS
    cfg = PRESETS["tiny"]
    _, (bdir, _) = tiny_random
    B, M = 2, 3
    T = cfg.feat_size ** 2
    fl = bench.count_flops(bdir / "step.onnx", {"d_k": [B, M, cfg.n_keypoints, 2], "k": [B], "f_enc": [B, T, cfg.d_model],
                                                 "cross_kv": [B, cfg.dec_layers, T, 2 * cfg.d_model], "obj": [B]})
    assert fl["unresolved"] == []
    assert fl["total"] == _step_flops(cfg, B, M)
    # the encoder graph computes the cross-attention keys/values once per ROI
    enc = bench.count_flops(bdir / "encoder.onnx", {"f_app": [B, cfg.widths[-1], cfg.feat_size, cfg.feat_size],
                                                    "anchor": [B, cfg.n_keypoints, 2], "obj": [B]})
    d, f, Te = cfg.d_model, cfg.ff_dim, T + cfg.n_keypoints                # image + anchor tokens
    layer = 2 * B * Te * d * d * 4 + 2 * 2 * B * Te * Te * d + 2 * B * Te * d * f * 2
    io = 2 * B * cfg.widths[-1] * d * T + 2 * B * cfg.n_keypoints * 2 * d   # 1x1 proj conv, anchor Linear(2,d)
    kv = cfg.dec_layers * 2 * B * Te * d * 2 * d
    assert enc["unresolved"] == [] and enc["total"] == cfg.enc_layers * layer + io + kv


def test_benchmark_end_to_end_tiny(tiny_random, lmo_root, tiny_data, tmp_path):
    cache, (bdir, ck) = tiny_random
    opt = bench.BenchOptions(config="tiny", cache=str(cache), dataset=str(lmo_root), repeats=2, split_images=2,
                             batch_sizes=(1, 2), matmul_n=256, int8_calib=str(tiny_data), n_calib=8)
    from sixd_export import torch_baseline
    res = bench.run_benchmark(opt, torch_side=torch_baseline)
    assert res["bundle"]["path"] == str(bdir) and res["bundle"]["checkpoint"] == str(ck)
    assert not res["bundle"]["trained"]
    d = res["detector"]                          # the shipped detector, its duck boxes verified by this bundle
    assert d["verified_objects"] == [9] and d["stages"]["verify"]["median"] > 0
    assert d["verified_boxes_per_image"] in (0, 1, 2, 3)     # the duck's best 3 boxes, when in doubt
    assert d["stages"]["verified_total"]["median"] >= d["stages"]["total"]["median"]
    for mode in ("single", "batched"):
        for backend in ("ort", "torch", "int8"):
            st = res[mode][backend]["stages"]
            assert set(bench.STAGES) <= set(st)
            assert all(st[s]["median"] > 0 and st[s]["p90"] >= st[s]["median"] and st[s]["n"] == 2
                       for s in bench.STAGES)
            assert res[mode][backend]["objects_per_s"] > 0
        assert all(v > 0 for v in res[mode]["torch_over_ort"].values())
        assert set(res[mode]["ort_over_int8"]) == set(bench.STAGES) and res[mode]["torch_over_int8_total"] > 0
    b = res["batched"]["ort"]
    assert b["batch_sizes"]["min"] > 1                                   # LM-O images hold several objects
    assert b["per_object"]["total"]["median"] < b["stages"]["total"]["median"]
    assert [r["B"] for r in res["sweep"]] == [1, 2] and all(r["objects_per_s"] > 0 for r in res["sweep"])
    assert res["split"]["images"] == 2 and res["split"]["objects"] > 2 and res["split"]["objects_per_s"] > 0
    assert res["matmul"]["gflops"] > 0
    graphs = {(g["graph"], g["B"]) for g in res["graphs"]}
    assert {("initializer", 1), ("encoder", 1), ("step", 1)} <= graphs
    for g in res["graphs"]:
        assert g["flops"] > 0 and g["gflops_per_s"] > 0 and g["efficiency"] > 0 and g["torch_over_ort"] > 0
    mem = res["memory"]
    assert mem["bench_ort_peak_rss_mb"] > 0 and mem["bench_with_torch_peak_rss_mb"] >= mem["bench_ort_peak_rss_mb"]
    assert mem["sixd_predict"]["ok"] and 0 < mem["sixd_predict"]["peak_rss_mb"] < mem["bench_with_torch_peak_rss_mb"]
    assert mem["sixd_predict_int8"]["ok"] and mem["sixd_predict_int8"]["peak_rss_mb"] > 0
    # the int8 variant: built from the bundle, quantized graphs, its own sweep and split
    assert "int8" in res["bundle"]["int8"]["precision"]["step"] and res["bundle"]["int8"]["path"] != str(bdir)
    assert [r["B"] for r in res["sweep_int8"]] == [1, 2] and res["split_int8"]["objects"] == res["split"]["objects"]
    assert all(g["int8_ms"]["median"] > 0 and g["ort_over_int8"] > 0 for g in res["graphs"])
    # the transformer graphs are timed after their thread pick (sessions.AdaptiveSession); the CNN has none
    for g in res["graphs"]:
        assert set(g["threads"]) == (set() if g["graph"] == "initializer" else {"ort", "int8"})
        assert all(v in (1, 2) for v in g["threads"].values())
    # the torch baseline runs the same checkpoint through the same pipeline: same keypoints
    assert res["single"]["keypoints_max_diff_px"] < 1e-2
    h = res["heatmap"]                                   # the heatmap path, the bundle's views (1 here)
    assert h["bundle_views"] == 1 and set(h) == {"bundle_views", "views_1"}
    assert {"roi", "initializer", "keypoints", "pnp", "total"} <= set(h["views_1"])
    assert all(v["median"] > 0 and v["n"] == 2 for v in h["views_1"].values())
    out = tmp_path / "b.json"
    bench.write_json(res, out)
    assert json.loads(out.read_text())["graphs"][0]["flops"] == res["graphs"][0]["flops"]


def test_cli_rejects_bad_options():
    from typer.testing import CliRunner

    from sixd_cli import bench_cmd  # noqa: F401  (registers `bench`)
    from sixd_cli.main import app
    r = CliRunner().invoke(app, ["bench", "--repeats", "0"])
    assert r.exit_code == 1 and "--repeats" in r.output
    r = CliRunner().invoke(app, ["bench", "--batch-sizes", "1,x"])
    assert r.exit_code == 1 and "--batch-sizes" in r.output


def test_int8_option_refuses_an_fp32_bundle(tiny_random, lmo_root):
    from sixd_export import torch_baseline
    from sixd_infer.errors import SixdError
    cache, (bdir, _) = tiny_random
    opt = bench.BenchOptions(config="tiny", cache=str(cache), dataset=str(lmo_root), int8=str(bdir))
    with pytest.raises(SixdError, match="is an fp32 bundle"):
        bench.run_benchmark(opt, torch_side=torch_baseline)


def test_a_named_object_of_a_multi_object_bundle_is_the_one_benchmarked():
    """`sixd bench --bundle duck` times the duck of the 8-object bundle, not its first object (ape)."""
    from sixd_infer.bundle import bundle_path
    for name, oid in (("duck", 9), ("holepuncher", 12)):
        opt = bench.BenchOptions(bundle=name)
        est = bench.bench_estimator(opt, bundle_path(name, None, None))
        assert est.obj_id == oid and est.obj_name == name
