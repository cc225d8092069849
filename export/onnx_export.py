"""Export a trained checkpoint to a model bundle: three ONNX graphs + manifest, with a parity check.

One bundle serves every object of the network; each graph takes `obj` (B,) int64, the ROI's
object index in the manifest's object list. No random ops (the runtime feeds noise in); the
head's transposed convolutions are written as sub-pixel convolutions and attention as
onnxruntime's fused MultiHeadAttention, for speed:
  initializer: roi (B,3,R,R) float32 RGB [0,1], obj -> heatmaps (B,N,h,h), f_app (B,C,s,s)
               [, log_size (B,) scale-invariant depth, with a size head]
               [, mask (B,h,h) visible-pixel probabilities in the ROI's heatmap grid, with a mask head]
  encoder:     f_app (B,C,s,s) [, anchor (B,N,2) heatmap argmax], obj -> f_enc (B,T,d),
               cross_kv (B,L,T,2d) (the L decoder layers' cross-attention keys/values, once per ROI)
  step:        d_k (B,M,N,2), k (B,) float32, [f_enc (B,T,d) when anchored,] cross_kv,
               [anchor (B,N,2) with step_anchor,] obj -> d0_hat (B,M,N,2)
"""
from __future__ import annotations

import copy
import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch

from sixd_infer.bundle import GRAPHS, MANIFEST, MODES, TRANSLATIONS, Manifest, ObjectSpec, clear_index
from sixd_infer.diffusion import schedule_metadata
from sixd_infer.errors import SixdError
from sixd_infer.roi import check_views
from sixd_models.train import checkpoint_objects, load_checkpoint, models_from_checkpoint

from .graph_rewrite import rewrite_initializer

PARITY_TOL = 1e-4


class ExportError(SixdError):
    """The exported graphs do not reproduce torch."""


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _export(module, args, path: Path, inputs, outputs, dynamic) -> None:
    """torch.onnx.export of a copy: the TorchScript exporter folds BatchNorms into the weights of
    the module it is given, in place (seen with torch 2.13 on EfficientNet-Lite)."""
    module = copy.deepcopy(module)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic, opset_version=17, do_constant_folding=True)


class InitializerGraph(torch.nn.Module):
    """The initializer graph: each ROI's own object's heatmaps, f_app [and log_size]."""

    def __init__(self, init):
        super().__init__()
        self.init = init

    def forward(self, roi, obj):
        hm, f_app, ls, mask = self.init.forward_all(roi, obj)
        return (hm, f_app) + (() if ls is None else (ls,)) + (() if mask is None else (torch.sigmoid(mask),))


class EncoderGraph(torch.nn.Module):
    """The encoder graph: f_enc and the step's cross-attention keys/values, computed once per ROI."""

    def __init__(self, den):
        super().__init__()
        self.encoder, self.step = den.encoder, den.step

    def forward(self, f_app, *rest):
        anchor, obj = rest if len(rest) == 2 else (None, rest[0])
        f_enc = self.encoder(f_app, anchor, obj)
        return f_enc, self.step.cross_kv(f_enc)


class StepGraph(torch.nn.Module):
    """The step graph: d_k, k, [f_enc,] cross_kv, [anchor,] obj -> d0_hat (f_enc only for the anchor
    tokens, anchor only when the step starts from the heatmap argmax: cfg.step_anchor)."""

    def __init__(self, den, anchored: bool):
        super().__init__()
        self.step, self.anchored = den.step, anchored

    def forward(self, d_k, k, *rest):
        rest = list(rest)
        f_enc = rest.pop(0) if self.anchored else None
        anchor = rest.pop(1) if self.step.step_anchor else None
        kv, obj = rest
        return self.step(d_k, k, f_enc, obj, cross_kv=kv, anchor=anchor)


def example_inputs(cfg, batch: int, m: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random inputs of the three graphs at a batch size (B ROIs, M sample sets)."""
    g = np.random.default_rng(seed)
    return {"obj": g.integers(0, cfg.n_objects, batch).astype(np.int64),
            "roi": g.random((batch, 3, cfg.roi_size, cfg.roi_size), dtype=np.float32),
            "anchor": g.uniform(-1, 1, (batch, cfg.n_keypoints, 2)).astype(np.float32),
            "d_k": g.uniform(-1, 1, (batch, m, cfg.n_keypoints, 2)).astype(np.float32),
            "k": g.integers(1, cfg.diffusion_steps + 1, batch).astype(np.float32)}


def parity(init, den, out_dir: Path, cfg, batches=(1, 3), m: int | None = None) -> dict:
    """Max abs difference torch vs onnxruntime on every graph output, per batch size (random
    objects); the step graph gets the torch f_enc / cross_kv, torch runs the step without the cache."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = {n: ort.InferenceSession(str(out_dir / f"{n}.onnx"), so, providers=["CPUExecutionProvider"])
            for n in GRAPHS}
    m = m or cfg.n_samples
    report = {}
    for b in batches:
        x = example_inputs(cfg, b, m, seed=b)
        obj = torch.from_numpy(x["obj"])
        anchor = torch.from_numpy(x["anchor"]) if cfg.condition != "none" else None
        with torch.no_grad():
            hm, f_app = init(torch.from_numpy(x["roi"]), obj)
            f_enc = den.encoder(f_app, anchor, obj)
            d0 = den.step(torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"]), f_enc, obj, anchor=anchor)
            kv = den.step.cross_kv(f_enc)
            ls = init.log_size(f_app, obj) if init.size_head is not None else None
            mask = None if init.mask_head is None else torch.sigmoid(init.forward_all(torch.from_numpy(x["roi"]), obj)[3])
        o_init = sess["initializer"].run(None, {"roi": x["roi"], "obj": x["obj"]})
        enc_feed = {"f_app": f_app.numpy(), "obj": x["obj"]}
        if anchor is not None:
            enc_feed["anchor"] = x["anchor"]
        enc_names = {i.name for i in sess["encoder"].get_inputs()}     # obj is pruned when unused (no anchors)
        o_enc, o_kv = sess["encoder"].run(None, {k: v for k, v in enc_feed.items() if k in enc_names})
        feed = {"d_k": x["d_k"], "k": x["k"], "f_enc": f_enc.numpy(), "cross_kv": kv.numpy(), "obj": x["obj"],
                "anchor": x["anchor"]}
        (o_d0,) = sess["step"].run(None, {i.name: feed[i.name] for i in sess["step"].get_inputs()})
        r = {"heatmaps": float(np.abs(o_init[0] - hm.numpy()).max()),
             "f_app": float(np.abs(o_init[1] - f_app.numpy()).max()),
             "f_enc": float(np.abs(o_enc - f_enc.numpy()).max()),
             "cross_kv": float(np.abs(o_kv - kv.numpy()).max()),
             "step": float(np.abs(o_d0 - d0.numpy()).max())}
        if ls is not None:
            r["log_size"] = float(np.abs(o_init[2] - ls.numpy()).max())
        if mask is not None:
            r["mask"] = float(np.abs(o_init[-1] - mask.numpy()).max())
        report[str(b)] = r
    return report


def write_graphs(init, den, cfg, out_dir: Path, export_batch: int = 2) -> None:
    """Write the three graphs of (init, den) into out_dir (no parity check)."""
    x = example_inputs(cfg, export_batch, max(2, cfg.n_samples))
    roi, obj = torch.from_numpy(x["roi"]), torch.from_numpy(x["obj"])
    anchor = torch.from_numpy(x["anchor"]) if cfg.condition != "none" else None
    with torch.no_grad():
        _, f_app = init(roi, obj)
        f_enc = den.encoder(f_app, anchor, obj)
        kv = den.step.cross_kv(f_enc)
    outs = (["heatmaps", "f_app"] + (["log_size"] if init.size_head is not None else [])
            + (["mask"] if init.mask_head is not None else []))
    _export(InitializerGraph(init), (roi, obj), out_dir / "initializer.onnx", ["roi", "obj"], outs,
            {n: {0: "B"} for n in ["roi", "obj"] + outs})
    rewrite_initializer(out_dir / "initializer.onnx")
    enc_in = ["f_app"] + ([] if anchor is None else ["anchor"]) + ["obj"]
    _export(EncoderGraph(den), (f_app,) + (() if anchor is None else (anchor,)) + (obj,), out_dir / "encoder.onnx",
            enc_in, ["f_enc", "cross_kv"], {n: {0: "B"} for n in enc_in + ["f_enc", "cross_kv"]})
    step_anchor = anchor is not None and den.step.step_anchor
    step_in = ["d_k", "k"] + ([] if anchor is None else ["f_enc"]) + ["cross_kv"] + (["anchor"] if step_anchor else []) + ["obj"]
    _export(StepGraph(den, anchor is not None),
            (torch.from_numpy(x["d_k"]), torch.from_numpy(x["k"])) + (() if anchor is None else (f_enc,)) + (kv,)
            + ((anchor,) if step_anchor else ()) + (obj,),
            out_dir / "step.onnx", step_in, ["d0_hat"],
            {**{n: {0: "B"} for n in step_in}, "d_k": {0: "B", 1: "M"}, "d0_hat": {0: "B", 1: "M"}})


def export_graphs(init, den, cfg, out_dir: Path, export_batch: int = 2) -> dict:
    """Write the three graphs of (init, den) into out_dir; -> the parity report (ExportError > 1e-4)."""
    write_graphs(init, den, cfg, out_dir, export_batch)
    rep = parity(init, den, out_dir, cfg)
    worst = max(v for r in rep.values() for v in r.values())
    if not worst <= PARITY_TOL:
        for n in GRAPHS:
            (out_dir / f"{n}.onnx").unlink(missing_ok=True)
        raise ExportError(f"ONNX parity check failed: max abs diff {worst:.2e} > {PARITY_TOL:.0e} ({rep})")
    return rep


def export_bundle(checkpoint: Path, out_dir: Path, accuracy: dict | None = None, default_mode: str = "diffusion",
                  translation: str | None = None, views: int = 1) -> Manifest:
    """Write initializer.onnx, encoder.onnx, step.onnx and manifest.json for every object of a
    stage-2 checkpoint; fail if parity > 1e-4. accuracy: {obj_name: measured figures};
    translation: "pnp" | "size_head" | "fused" (default: size_head when the network has one);
    views: the heatmap path's test-time views (roi.view_boxes)."""
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if not checkpoint.is_file():
        raise SixdError(f"checkpoint {checkpoint} not found: train with `sixd train` first")
    ck = load_checkpoint(checkpoint)
    if default_mode not in MODES:
        raise SixdError(f"default mode {default_mode!r}: use {' or '.join(MODES)}")
    check_views(views)
    if "denoiser" not in ck:
        raise SixdError(f"{checkpoint} is a stage-1 checkpoint; export needs stage2.pt (run stage 2 of `sixd train`)")
    objects = checkpoint_objects(ck)
    cfg, init, den = models_from_checkpoint(ck)
    translation = translation or ("size_head" if cfg.size_head else "pnp")
    allowed = TRANSLATIONS if cfg.size_head else ("pnp",)
    if translation not in allowed:
        raise SixdError(f"translation {translation!r}: this network allows {' or '.join(allowed)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    rep = export_graphs(init, den, cfg, out_dir)
    recipe = ck.get("recipe") or {}
    manifest = Manifest(
        objects=[ObjectSpec(int(o), m.get("obj_name", str(o)), np.asarray(kp), float(m["diameter"]),
                            m.get("symmetries_discrete", []), m.get("symmetries_continuous", []), m["bbox_3d"])
                 for o, kp, m in objects],
        roi_size=cfg.roi_size, heatmap_size=cfg.heatmap_size, pad_ratio=cfg.pad_ratio, n_keypoints=cfg.n_keypoints,
        condition=cfg.condition, default_mode=default_mode, translation=translation,
        diffusion={**schedule_metadata(cfg.diffusion_steps, cfg.clip), "ddim_steps": cfg.ddim_steps,
                   "n_samples": cfg.n_samples},
        moc={"n_kernels": cfg.n_kernels, "n_iter": cfg.moc_iters},
        graphs={n: {"file": f"{n}.onnx", "sha256": sha256(out_dir / f"{n}.onnx")} for n in GRAPHS},
        precision={g: "fp32" for g in GRAPHS},
        model_config=dict(ck["model_cfg"]),
        recipe={"train_cfg": ck["train_cfg"], "stage1_train_cfg": ck.get("stage1_train_cfg"),
                "stage1_iters": ck.get("stage1_iters"), "stage2_iters": ck["iteration"],
                "stage1_wall_s": round(ck.get("stage1_wall_s", 0.0), 1), "stage2_wall_s": round(ck.get("wall_s", 0.0), 1),
                "n_train_instances": ck.get("n_instances"), "init_from": ck.get("init_from"),
                "checkpoint": str(checkpoint), **recipe},
        accuracy=accuracy or {}, parity=rep, views=views)
    (out_dir / MANIFEST).write_text(manifest.to_json())
    clear_index()
    return manifest
