"""int8 variant of a bundle: static QDQ initializer calibrated on synthetic ROIs, and dynamic int8
matmuls in the encoder and step graphs.

Dynamic int8 slows convolutions down on this kind of CPU; static QDQ with per-channel weights is
what speeds the CNN up (DESIGN.md), once the head's transposed convolutions are written as
convolutions (graph_rewrite.phase_deconv; applied here too to bundles exported before it). The
transformer's matmuls take dynamic int8 (per-tensor activation scales computed at run time, so no
calibration of d_k or f_enc); attention itself (the fused MultiHeadAttention node) stays fp32.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from sixd_infer.bundle import GRAPHS, MANIFEST, clear_index, load_bundle
from sixd_infer.errors import SixdError

from .graph_rewrite import rewrite_initializer


class RoiReader:
    """onnxruntime CalibrationDataReader over ROIs (B,3,R,R) float32 in [0,1] [and their object
    indices obj (B,) int64, for graphs that take them]."""

    def __init__(self, rois: np.ndarray, obj: np.ndarray | None = None, batch: int = 8):
        self.batches = [{"roi": rois[i:i + batch], **({} if obj is None else {"obj": obj[i:i + batch]})}
                        for i in range(0, len(rois), batch)]
        self.i = 0

    def get_next(self):
        if self.i >= len(self.batches):
            return None
        self.i += 1
        return self.batches[self.i - 1]

    def rewind(self):
        self.i = 0


def calibration_rois(data_roots, bundle, n: int = 64, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n ROIs (B,3,R,R) of the bundle's objects (drawn uniformly) cropped around GT visible boxes
    of synthetic BOP scenes, and their object indices (B,) int64."""
    from dataclasses import replace

    from sixd_models.config import TrainConfig, config_from_dict
    from sixd_models.datasets import RoiSampler, load_instances
    m = bundle.manifest
    cfg = replace(config_from_dict(m.model_config), n_objects=len(m.objects))
    syms = {o.obj_id: o.symmetries_discrete for o in m.objects}
    s = RoiSampler(load_instances(data_roots, m.obj_ids, 0.3, syms), np.stack([o.keypoints_3d for o in m.objects]),
                   cfg, TrainConfig(), cache_images=False, diameters=[o.diameter for o in m.objects])
    b = s.sample(n, np.random.default_rng(seed), augment=True)
    return b["roi"], b["obj"]


def fresh_copy(src: Path, out_dir: Path) -> Path:
    """out_dir (emptied first) as a copy of the bundle folder src; SixdError when they are the same."""
    out_dir = Path(out_dir)
    if out_dir.resolve() == Path(src).resolve():
        raise SixdError("--out must differ from the source bundle")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    shutil.copytree(src, out_dir)
    return out_dir


def quantize_static_qdq(graph: Path, reader, reduce_range: bool) -> None:
    """graph (.onnx) replaced, in place, by its static QDQ int8 version: per-channel int8 weights (7-bit
    with reduce_range), uint8 activations, MinMax calibration on reader's batches."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process
    pre = graph.with_suffix(".pre.onnx")
    quant_pre_process(str(graph), str(pre), skip_symbolic_shape=True)
    quantize_static(str(pre), str(graph), reader, quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=True, reduce_range=reduce_range,
                    calibrate_method=CalibrationMethod.MinMax)
    pre.unlink()


def quantize_denoiser_graph(src: Path, dst: Path, reduce_range: bool = False) -> None:
    """Dynamic int8 (per-tensor uint8 activations, int8 weights; 7-bit with reduce_range) for a
    graph's MatMul/Gemm nodes."""
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process
    pre = dst.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    quantize_dynamic(str(pre), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"],
                     reduce_range=reduce_range)
    pre.unlink()


def quantize_bundle(bundle_dir: Path, out_dir: Path, data_roots, n_calib: int = 64, denoiser: bool = True,
                    accuracy: dict | None = None, reduce_range: bool = False):
    """Copy a bundle, replace initializer.onnx by a static QDQ int8 version and (denoiser) the
    encoder and step graphs by dynamic-int8 ones; update the manifest's hashes and precision.
    accuracy: the int8 bundle's own measured figures {obj_name: ...} (the fp32 record is dropped).
    reduce_range: 7-bit weights, for CPUs without VNNI, whose u8s8 int8 kernels saturate otherwise
    (onnxruntime's quantizer option of that name)."""
    b = load_bundle(bundle_dir)
    if b.precision == "int8":
        raise SixdError(f"{b.path} is already an int8 bundle: quantize its fp32 bundle")
    out_dir = fresh_copy(b.path, out_dir)
    rois, obj = calibration_rois(data_roots, b, n_calib)
    import onnxruntime as ort
    takes_obj = "obj" in {i.name for i in ort.InferenceSession(str(b.graph("initializer")),
                                                               providers=["CPUExecutionProvider"]).get_inputs()}
    rewrite_initializer(out_dir / "initializer.onnx")          # bundles exported before the rewrite
    quantize_static_qdq(out_dir / "initializer.onnx", RoiReader(rois, obj if takes_obj else None), reduce_range)
    bits = ", 7-bit weights (reduce_range)" if reduce_range else ""
    precision = {"initializer": "int8 static QDQ (per-channel weights, uint8 activations, MinMax calibration "
                                f"on {len(rois)} synthetic ROIs{bits})", "encoder": "fp32", "step": "fp32"}
    if denoiser:
        for g in ("encoder", "step"):
            quantize_denoiser_graph(b.graph(g), out_dir / f"{g}.onnx", reduce_range)
            precision[g] = f"int8 dynamic MatMul (int8 weights, uint8 activations{bits}); attention fp32"
    from .onnx_export import sha256
    m = b.manifest
    m.graphs = {g: {"file": f"{g}.onnx", "sha256": sha256(out_dir / f"{g}.onnx")} for g in GRAPHS}
    m.precision = precision
    m.recipe = {**m.recipe, "quantize": {"from": str(b.path), "n_calib": len(rois), "denoiser": denoiser,
                                         "reduce_range": reduce_range, "data": [str(d) for d in data_roots]}}
    m.accuracy = accuracy or {}                       # an int8 bundle's accuracy is measured anew
    (out_dir / MANIFEST).write_text(m.to_json())
    clear_index()
    return m


class ImageReader(RoiReader):
    """onnxruntime CalibrationDataReader over letterboxed photos (B,3,H,W) float32 in [0,1]."""

    def __init__(self, images: np.ndarray, batch: int = 1):
        self.batches = [{"image": images[i:i + batch]} for i in range(0, len(images), batch)]
        self.i = 0


def calibration_images(data_roots, width: int, height: int, n: int = 64) -> np.ndarray:
    """n photos (B,3,H,W) float32 in [0,1], evenly spaced over the sorted rgb images of BOP scenes
    under data_roots (their train/ or test/ splits), letterboxed to the detector's input as the
    runtime does (sixd_infer.detector.letterbox)."""
    from sixd_infer.detector import letterbox
    from sixd_infer.images import read_rgb
    paths = sorted(p for r in data_roots for p in Path(r).glob("*/*/rgb/*") if p.suffix.lower() in (".png", ".jpg"))
    if not paths:
        raise SixdError(f"no calibration images under {[str(r) for r in data_roots]} (expected ROOT/train/SCENE/rgb/*.png "
                        "from `sixd synth`)")
    pick = [paths[int(i)] for i in np.linspace(0, len(paths) - 1, min(n, len(paths)))]
    return np.stack([letterbox(read_rgb(p), width, height)[0].transpose(2, 0, 1) for p in pick]).astype(np.float32) / 255.0


def quantize_detector(bundle_dir: Path, out_dir: Path, data_roots, n_calib: int = 64, accuracy: dict | None = None,
                      reduce_range: bool = False):
    """int8 variant of a detector bundle: detector.onnx as static QDQ (per-channel int8 weights, uint8
    activations, MinMax calibration on n_calib letterboxed synthetic photos); the manifest's hash,
    precision, recipe and parity (the int8 graph's heatmaps against the fp32 graph's on 8 of the
    calibration photos) updated. accuracy: the int8 bundle's own measured figures (the fp32 record is
    dropped). reduce_range: 7-bit weights, for CPUs without VNNI."""
    import onnxruntime as ort

    from sixd_infer.bundle import load_detector_bundle

    from .onnx_export import sha256
    b = load_detector_bundle(bundle_dir)
    m = b.manifest
    if m.precision == "int8":
        raise SixdError(f"{b.path} is already an int8 detector: quantize its fp32 bundle")
    out_dir = fresh_copy(b.path, out_dir)
    images = calibration_images(data_roots, m.input_width, m.input_height, n_calib)
    graph = out_dir / m.graph["file"]
    quantize_static_qdq(graph, ImageReader(images), reduce_range)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    ref, q = (ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"]) for p in (b.graph, graph))
    x = images[np.linspace(0, len(images) - 1, min(8, len(images))).astype(int)]
    diff = np.concatenate([np.abs(ref.run(["heatmap"], {"image": x[i:i + 1]})[0] - q.run(["heatmap"], {"image": x[i:i + 1]})[0]).ravel()
                           for i in range(len(x))])
    bits = ", 7-bit weights (reduce_range)" if reduce_range else ""
    m.graph = {"file": m.graph["file"], "sha256": sha256(graph)}
    m.precision = "int8"
    m.recipe = {**m.recipe, "quantize": {"from": str(b.path), "from_sha256": sha256(b.graph),
                                         "n_calib": len(images), "reduce_range": reduce_range,
                                         "scheme": f"static QDQ, per-channel int8 weights, uint8 activations, MinMax{bits}",
                                         "data": [str(d) for d in data_roots]}}
    m.parity = {"int8_vs_fp32_heatmap": {"max_abs": float(diff.max()), "mean_abs": float(diff.mean()), "images": len(x)}}
    m.accuracy = accuracy or {}
    (out_dir / MANIFEST).write_text(m.to_json())
    clear_index()
    return m
