"""Export a trained checkpoint to a model bundle: three ONNX graphs + manifest, with a parity check.

Graphs (no random ops; the runtime feeds noise in; the head's transposed convolutions are written
as sub-pixel convolutions and attention as onnxruntime's fused MultiHeadAttention, for speed):
  initializer: roi (B,3,R,R) float32 RGB [0,1] -> heatmaps (B,N,h,h), f_app (B,C,s,s)
  encoder:     f_app (B,C,s,s) [, anchor (B,N,2) heatmap argmax] -> f_enc (B,T,d),
               cross_kv (B,L,T,2d) (the L decoder layers' cross-attention keys/values, once per ROI)
  step:        d_k (B,M,N,2), k (B,) float32, [f_enc (B,T,d) when anchored,] cross_kv -> d0_hat (B,M,N,2)
"""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import torch

from sixd_infer.bundle import MANIFEST, BUNDLE_FORMAT, BUNDLE_VERSION
from sixd_infer.diffusion import schedule_metadata
from sixd_infer.errors import SixdError
from sixd_models.networks import specialise
from sixd_models.train import checkpoint_objects, load_checkpoint, models_from_checkpoint

from .graph_rewrite import rewrite_initializer

PARITY_TOL = 1e-4


class ExportError(SixdError):
    """The exported graphs do not reproduce torch."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _export(module, args, path: Path, inputs, outputs, dynamic) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic, opset_version=17, do_constant_folding=True)


class EncoderGraph(torch.nn.Module):
    """The encoder graph: f_enc and the step's cross-attention keys/values, computed once per ROI."""

    def __init__(self, den):
        super().__init__()
        self.encoder, self.step = den.encoder, den.step

    def forward(self, f_app, anchor=None):
        f_enc = self.encoder(f_app, anchor)
        return f_enc, self.step.cross_kv(f_enc)


class StepGraph(torch.nn.Module):
    """The step graph: d_k, k, [f_enc,] cross_kv -> d0_hat (f_enc only for the anchor tokens)."""

    def __init__(self, den, anchored: bool):
        super().__init__()
        self.step, self.anchored = den.step, anchored

    def forward(self, d_k, k, *rest):
        f_enc, kv = rest if self.anchored else (None, rest[0])
        return self.step(d_k, k, f_enc, cross_kv=kv)


def example_inputs(cfg, batch: int, m: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random inputs of the three graphs at a batch size (B ROIs, M sample sets)."""
    g = np.random.default_rng(seed)
    return {"roi": g.random((batch, 3, cfg.roi_size, cfg.roi_size), dtype=np.float32),
            "anchor": g.uniform(-1, 1, (batch, cfg.n_keypoints, 2)).astype(np.float32),
            "d_k": g.uniform(-1, 1, (batch, m, cfg.n_keypoints, 2)).astype(np.float32),
            "k": g.integers(1, cfg.diffusion_steps + 1, batch).astype(np.float32)}


def parity(init, den, out_dir: Path, cfg, batches=(1, 3), m: int | None = None) -> dict:
    """Max abs difference torch vs onnxruntime on heatmaps, f_app, f_enc [, cross_kv] and one step, per
    batch size; the step graph gets the torch f_enc / cross_kv, torch runs the step without the cache."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = {n: ort.InferenceSession(str(out_dir / f"{n}.onnx"), so, providers=["CPUExecutionProvider"])
            for n in ("initializer", "encoder", "step")}
    m = m or cfg.n_samples
    report = {}
    for b in batches:
        x = example_inputs(cfg, b, m, seed=b)
        anchor = torch.from_numpy(x["anchor"]) if cfg.condition != "none" else None
        with torch.no_grad():
            hm, f_app = init(torch.from_numpy(x["roi"]))
            f_enc = den.encoder(f_app, anchor)
            d0 = den.step(torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"]), f_enc)
            kv = den.step.cross_kv(f_enc)
        o_hm, o_f = sess["initializer"].run(None, {"roi": x["roi"]})
        enc_feed = {"f_app": f_app.numpy()}
        if anchor is not None:
            enc_feed["anchor"] = x["anchor"]
        o_enc, *o_kv = sess["encoder"].run(None, enc_feed)
        feed = {"d_k": x["d_k"], "k": x["k"], "f_enc": f_enc.numpy(), "cross_kv": kv.numpy()}
        (o_d0,) = sess["step"].run(None, {i.name: feed[i.name] for i in sess["step"].get_inputs()})
        report[str(b)] = {"heatmaps": float(np.abs(o_hm - hm.numpy()).max()),
                          "f_app": float(np.abs(o_f - f_app.numpy()).max()),
                          "f_enc": float(np.abs(o_enc - f_enc.numpy()).max()),
                          "step": float(np.abs(o_d0 - d0.numpy()).max()),
                          **({"cross_kv": float(np.abs(o_kv[0] - kv.numpy()).max())} if o_kv else {})}
    return report


def export_bundle(checkpoint: Path, out_dir: Path, accuracy: dict | None = None, export_batch: int = 2,
                  default_mode: str = "diffusion", obj: int | None = None) -> dict:
    """Write initializer.onnx, encoder.onnx, step.onnx and manifest.json; fail if parity > 1e-4.

    obj: the BOP id to export from a multi-object checkpoint (the graphs are specialised to it,
    so a bundle always serves one object); may be None for a single-object checkpoint."""
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if not checkpoint.is_file():
        raise SixdError(f"checkpoint {checkpoint} not found: train with `sixd train` first")
    ck = load_checkpoint(checkpoint)
    if default_mode not in ("diffusion", "heatmap"):
        raise SixdError(f"default mode {default_mode!r}: use diffusion or heatmap")
    if "denoiser" not in ck:
        raise SixdError(f"{checkpoint} is a stage-1 checkpoint; export needs stage2.pt (run stage 2 of `sixd train`)")
    objects = checkpoint_objects(ck)
    ids = [o for o, _, _ in objects]
    if obj is None and len(ids) > 1:
        raise SixdError(f"{checkpoint} serves objects {ids}: name one with --obj")
    if obj is not None and int(obj) not in ids:
        raise SixdError(f"{checkpoint} has no object {obj}; it serves {ids}")
    index = 0 if obj is None else ids.index(int(obj))
    obj_id, keypoints_3d, meta = objects[index]
    cfg_all, init, den = models_from_checkpoint(ck)
    cfg, init, den = specialise(cfg_all, init, den, index)
    out_dir.mkdir(parents=True, exist_ok=True)
    x = example_inputs(cfg, export_batch, max(2, cfg.n_samples))
    roi = torch.from_numpy(x["roi"])
    anchor = torch.from_numpy(x["anchor"]) if cfg.condition != "none" else None
    with torch.no_grad():
        _, f_app = init(roi)
        f_enc = den.encoder(f_app, anchor)
        kv = den.step.cross_kv(f_enc)
    _export(init, (roi,), out_dir / "initializer.onnx", ["roi"], ["heatmaps", "f_app"],
            {"roi": {0: "B"}, "heatmaps": {0: "B"}, "f_app": {0: "B"}})
    rewrite_initializer(out_dir / "initializer.onnx")
    enc_in = ["f_app"] + ([] if anchor is None else ["anchor"])
    _export(EncoderGraph(den), (f_app,) + (() if anchor is None else (anchor,)), out_dir / "encoder.onnx",
            enc_in, ["f_enc", "cross_kv"], {n: {0: "B"} for n in enc_in + ["f_enc", "cross_kv"]})
    step_in = ["d_k", "k"] + ([] if anchor is None else ["f_enc"]) + ["cross_kv"]
    _export(StepGraph(den, anchor is not None),
            (torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"])) + (() if anchor is None else (f_enc,)) + (kv,),
            out_dir / "step.onnx", step_in, ["d0_hat"],
            {**{n: {0: "B"} for n in step_in}, "d_k": {0: "B", 1: "M"}, "d0_hat": {0: "B", 1: "M"}})
    rep = parity(init, den, out_dir, cfg)
    worst = max(v for r in rep.values() for v in r.values())
    if not worst <= PARITY_TOL:
        for n in ("initializer", "encoder", "step"):
            (out_dir / f"{n}.onnx").unlink(missing_ok=True)
        raise ExportError(f"ONNX parity check failed: max abs diff {worst:.2e} > {PARITY_TOL:.0e} ({rep})")
    recipe = ck.get("recipe") or meta.get("recipe", {})
    manifest = {
        "format": BUNDLE_FORMAT, "version": BUNDLE_VERSION,
        "obj_id": obj_id, "obj_name": meta.get("obj_name", str(obj_id)),
        "units": "mm",
        "keypoints_3d": np.asarray(keypoints_3d).round(5).tolist(),
        "diameter": float(meta["diameter"]),
        "symmetries_discrete": meta.get("symmetries_discrete", []),
        "symmetries_continuous": meta.get("symmetries_continuous", []),
        "bbox_3d": meta["bbox_3d"],
        "roi_size": cfg.roi_size, "heatmap_size": cfg.heatmap_size, "feat_size": cfg.feat_size,
        "pad_ratio": cfg.pad_ratio, "n_keypoints": cfg.n_keypoints,
        "feat_channels": int(f_app.shape[1]), "d_model": cfg.d_model,
        "moc": {"n_kernels": cfg.n_kernels, "n_iter": cfg.moc_iters},
        "condition": cfg.condition,
        "default_mode": default_mode,
        "diffusion": {**schedule_metadata(cfg.diffusion_steps, cfg.clip), "ddim_steps": cfg.ddim_steps,
                      "n_samples": cfg.n_samples},
        "graphs": {n: {"file": f"{n}.onnx", "sha256": _sha256(out_dir / f"{n}.onnx")}
                   for n in ("initializer", "encoder", "step")},
        "parity_max_abs_diff": rep,
        "precision": {g: "fp32" for g in ("initializer", "encoder", "step")},
        "model_config": {**ck["model_cfg"], "n_objects": 1},
        "network_objects": ids,
        "recipe": {"train_cfg": ck["train_cfg"], "stage1_train_cfg": ck.get("stage1_train_cfg"),
                   "stage1_iters": ck.get("stage1_iters"), "stage2_iters": ck["iteration"],
                   "stage1_wall_s": round(ck.get("stage1_wall_s", 0.0), 1), "stage2_wall_s": round(ck.get("wall_s", 0.0), 1),
                   "n_train_instances": ck.get("n_instances"), "init_from": ck.get("init_from"), **recipe},
        "accuracy": accuracy or {},
    }
    (out_dir / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest
