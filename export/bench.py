"""Pipeline benchmark: where each millisecond of a pose goes, on real LM-O ROIs.

    res = run_benchmark(BenchOptions(config="paper", repeats=10))   # dict, JSON-serialisable
    res["single"]["ort"]["stages"]["ddim"]["median"]                 # ms

What is measured, all in one process and one run (so ratios hold on a noisy machine):

* ``sweep``: keypoints (graphs + MoC + DDIM) for B = 1, 2, 4, 8 real ROIs: objects/s vs batch size.
* ``split``: whole-split throughput, objects/s, image read + batched pipeline, image by image.
* ``memory``: peak RSS (``ru_maxrss``) of this process after those two, before torch is imported,
  and after the torch baseline; and of a ``sixd predict`` subprocess (:func:`child_peak_rss`).
* ``single``: one object per call, ``PoseEstimator.predict`` on real ROIs (the bundle's object's
  detections in the LM-O photographs, cycled); per stage roi / initializer / moc / encoder / ddim /
  pnp / total, median and p90 in ms over ``repeats`` calls after one warm-up call.
* ``batched``: all detections of one image (top ``inst_count`` per target, as ``sixd bop`` picks
  them) as one batch through the graphs (``PoseEstimator.keypoints`` with B > 1), then PnP per
  object (:func:`predict_batch`); per batch and per object. Every ROI goes through the benchmark's
  bundle whatever its detected class: a ROI's cost does not depend on the object (PnP aside).
* ``torch``: in ``single`` and ``batched``, the same pipeline code with the three graphs run by torch
  eager on the same checkpoint (``sixd_export.torch_baseline.TorchSession`` stands in for the
  onnxruntime sessions); the two backends take turns call by call, ratio torch / ort per stage.
* ``int8``: with ``int8`` (a bundle from ``sixd quantize``) or ``int8_calib`` (synthetic BOP data to
  build one from the benchmark's bundle), that bundle runs as a third backend everywhere (taking
  turns with the others; sweep, split and ``sixd predict`` memory too); ratio fp32 / int8 per stage.
* ``detector``: the detector bundle (the installed one, or ``detector``) on whole photographs:
  ms per image of prep (letterbox), graph, post (decode + NMS) and total (:func:`detector_timings`).
* ``graphs``: each ONNX graph alone at B = 1 and the median image batch, its FLOPs
  (:func:`count_flops`) and achieved GFLOP/s, beside a float32 numpy matmul peak (2048^3, numpy's
  BLAS on all cores) timed just before and after it; efficiency = GFLOP/s / peak of the same minutes.

Untrained bundles (``config="paper"|"small"``, random weights) give garbage keypoints, so PnP
mostly takes its slow fallback path there: their PnP figures are an upper bound. The graph,
MoC and DDIM costs do not depend on the weights.

This module never imports torch: the torch side (random-weight bundles, the torch eager baseline)
lives in ``sixd_export.torch_baseline`` and is passed in as ``run_benchmark(..., torch_side=...)``.
The FLOP count imports the ``onnx`` package lazily.
"""
from __future__ import annotations

import copy
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from sixd_infer.errors import SixdError
from sixd_infer.images import read_rgb

STAGES = ("roi", "initializer", "moc", "encoder", "ddim", "pnp", "total")   # + "refine" where the bundle refines
GRAPH_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm", "MultiHeadAttention")
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni",
              "avx512_bf16", "avx_vnni", "amx_tile", "amx_bf16", "amx_int8", "neon", "asimd", "sve")
# ../shared/data/lmo beside the checkout (editable install), else relative to the working directory
_CHECKOUT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"
DEFAULT_DATASET = _CHECKOUT_DATA if _CHECKOUT_DATA.is_dir() else Path("..") / "shared" / "data" / "lmo"
DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sixd" / "bench"

Progress = Callable[[str], None]


# ----------------------------------------------------------------------------------- statistics
def stats(values_ms: Sequence[float]) -> dict:
    """{median, p90, mean, min, n} of a list of ms (p90: linear interpolation, numpy default)."""
    v = np.asarray(list(values_ms), dtype=np.float64)
    if v.size == 0:
        return {"median": float("nan"), "p90": float("nan"), "mean": float("nan"), "min": float("nan"), "n": 0}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "mean": float(v.mean()),
            "min": float(v.min()), "n": int(v.size)}


def _stage_stats(runs: list[dict]) -> dict:
    keys = [s for s in STAGES if any(s in r for r in runs)] + sorted({k for r in runs for k in r} - set(STAGES))
    return {k: stats([r[k] for r in runs if k in r]) for k in keys}


# -------------------------------------------------------------------------------------- machine
def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    """Cores, CPU model, SIMD flags (from /proc/cpuinfo), load average and library versions.

    torch's version is read from the installed distribution's metadata (torch is not imported).
    """
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            k, _, v = line.partition(":")
            k = k.strip().lower()
            if k in ("model name", "cpu model") and model in ("", platform.machine(), platform.processor()):
                model = v.strip()
            elif k in ("flags", "features") and not flags:
                flags = set(v.split())
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = os.cpu_count()
    import cv2
    import onnxruntime as ort
    return {"cpu": model, "cores": os.cpu_count(), "cores_usable": affinity,
            "simd": [f for f in SIMD_FLAGS if f in flags], "machine": platform.machine(),
            "python": platform.python_version(), "loadavg_1m": round(os.getloadavg()[0], 2),
            "versions": {"numpy": np.__version__, "onnxruntime": ort.__version__, "opencv": cv2.__version__,
                         "torch": _version("torch"), "onnx": _version("onnx")},
            "ort_providers": ort.get_available_providers()}


# ---------------------------------------------------------------------------------- FLOP count
def count_flops(model, inputs: dict[str, Sequence[int]]) -> dict:
    """FLOPs of one evaluation of an ONNX graph, counting Conv, ConvTranspose, MatMul, Gemm and
    onnxruntime's fused MultiHeadAttention.

    model: path or onnx.ModelProto; inputs: {graph input name: concrete shape} (the dynamic axes
    fixed, e.g. batch). Shapes of every node are resolved by ``onnx.shape_inference.infer_shapes``
    (with ``data_prop``, so Reshape targets computed from Shape ops resolve) on a copy whose inputs
    carry the concrete shapes; any that stay symbolic (e.g. behind an Expand to a computed shape) come
    from one onnxruntime run of the graph on zeros of those shapes. One multiply-add = 2 FLOP; biases, normalisation, activations,
    softmax and elementwise ops are not counted (a few % of a CNN / transformer at most):

    * Conv:          2 * B * Cout * Hout * Wout * (Cin / group) * kh * kw   (any number of spatial dims)
    * ConvTranspose: 2 * B * Cin * Hin * Win * (Cout / group) * kh * kw   (each input pixel scatters)
    * MatMul:        2 * prod(broadcast batch dims) * M * K * N  (1-D operands promoted as numpy does)
    * Gemm:          2 * M * K * N
    * MultiHeadAttention, q (B,S,D), k (B,L,D): 4 * B * S * L * D  (q k^T and att v; any head count)

    -> {"total": FLOP, "by_op": {op: FLOP}, "nodes": {op: count}, "unresolved": [node names]}.
    Raises SixdError when the onnx package is missing.
    """
    try:
        import onnx
        from onnx import shape_inference
    except ImportError:
        raise SixdError("counting graph FLOPs needs the onnx package: pip install onnx") from None
    m = onnx.load(str(model)) if isinstance(model, (str, Path)) else copy.deepcopy(model)
    init_names = {i.name for i in m.graph.initializer}
    for inp in m.graph.input:
        if inp.name in init_names:
            continue
        if inp.name not in inputs:
            raise SixdError(f"count_flops: no shape given for graph input {inp.name!r}")
        shp = [int(v) for v in inputs[inp.name]]
        dims = inp.type.tensor_type.shape.dim
        if len(dims) != len(shp):
            raise SixdError(f"count_flops: input {inp.name!r} has rank {len(dims)}, got shape {shp}")
        for d, v in zip(dims, shp):
            d.Clear()
            d.dim_value = v
    mi = shape_inference.infer_shapes(m, data_prop=True)
    shapes: dict[str, list] = {}
    for v in list(mi.graph.input) + list(mi.graph.value_info) + list(mi.graph.output):
        if v.type.HasField("tensor_type") and v.type.tensor_type.HasField("shape"):
            shapes[v.name] = [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
    for i in mi.graph.initializer:
        shapes[i.name] = list(i.dims)

    def known(name):
        s = shapes.get(name)
        return s if s is not None and all(isinstance(d, int) and d > 0 for d in s) else None

    wanted = {x for n in mi.graph.node if n.op_type in GRAPH_OPS for x in (n.input[0], n.input[1], n.output[0])}
    missing = sorted(x for x in wanted if known(x) is None)
    if missing:
        shapes.update(_shapes_by_running(m, missing, inputs, init_names))
    by_op = {op: 0 for op in GRAPH_OPS}
    nodes = {op: 0 for op in GRAPH_OPS}
    unresolved = []
    for n in mi.graph.node:
        if n.op_type not in GRAPH_OPS:
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        a, b, y = known(n.input[0]), known(n.input[1]), known(n.output[0])
        if a is None or b is None or (y is None and n.op_type not in ("Gemm", "MultiHeadAttention")):
            unresolved.append(n.name or n.op_type)
            continue
        nodes[n.op_type] += 1
        if n.op_type == "Conv":
            g = int(attrs.get("group", 1))
            by_op["Conv"] += 2 * y[0] * y[1] * int(np.prod(y[2:])) * (a[1] // g) * int(np.prod(b[2:]))
        elif n.op_type == "ConvTranspose":
            g = int(attrs.get("group", 1))
            by_op["ConvTranspose"] += 2 * a[0] * a[1] * int(np.prod(a[2:])) * (y[1] // g) * int(np.prod(b[2:]))
        elif n.op_type == "MatMul":
            by_op["MatMul"] += _matmul_flops(a, b)
        elif n.op_type == "MultiHeadAttention":
            by_op["MultiHeadAttention"] += 4 * a[0] * a[1] * b[1] * a[2]
        else:  # Gemm: A (M,K) or transposed, B (K,N) or transposed
            M = a[1] if attrs.get("transA", 0) else a[0]
            K = a[0] if attrs.get("transA", 0) else a[1]
            N = b[0] if attrs.get("transB", 0) else b[1]
            by_op["Gemm"] += 2 * M * K * N
    return {"total": int(sum(by_op.values())), "by_op": {k: int(v) for k, v in by_op.items()},
            "nodes": nodes, "unresolved": unresolved}


def _shapes_by_running(m, names: list[str], inputs: dict, init_names: set) -> dict[str, list]:
    """Shapes of tensors `names` from one onnxruntime run (no graph optimisation) of model m on zeros
    of the given input shapes, with those tensors exposed as graph outputs."""
    import onnx
    import onnxruntime as ort
    m = copy.deepcopy(m)
    have = {o.name for o in m.graph.output}
    m.graph.output.extend(onnx.ValueInfoProto(name=n) for n in names if n not in have)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    feeds = {}
    for inp in m.graph.input:
        if inp.name not in init_names:
            dt = onnx.helper.tensor_dtype_to_np_dtype(inp.type.tensor_type.elem_type)
            feeds[inp.name] = np.zeros([int(v) for v in inputs[inp.name]], dtype=dt)
    outs = [o.name for o in sess.get_outputs()]
    return {n: list(v.shape) for n, v in zip(outs, sess.run(outs, feeds)) if n in set(names)}


def _matmul_flops(a: list, b: list) -> int:
    """2 * batch * M * K * N of numpy-style matmul of shapes a, b."""
    a1, b1 = len(a) == 1, len(b) == 1
    a = [1] + a if a1 else a
    b = b + [1] if b1 else b
    M, K, N = a[-2], a[-1], b[-1]
    batch = np.broadcast_shapes(tuple(a[:-2]), tuple(b[:-2]))
    return 2 * int(np.prod(batch, dtype=np.int64)) * M * K * N


# ---------------------------------------------------------------------------------- real inputs
@dataclass
class Frame:
    """One photograph with the detections the benchmark feeds through the pipeline."""

    scene_id: int
    im_id: int
    path: Path
    K: np.ndarray
    boxes: list            # [x, y, w, h] px, all targets' top detections of the image
    own: list              # indices into boxes of the bundle object's detections


def load_frames(dataset: Path | str, detections: Path | str | None, obj_id: int, limit: int | None = None) -> list[Frame]:
    """The split's images (on disk) with detections, in (scene, im) order; boxes as `sixd bop` picks them:
    per target (obj, inst_count) the top inst_count detections of that object."""
    from sixd_infer.bop import BopDataset, load_detections, top_detections
    ds = BopDataset(dataset)
    if detections is None:
        cands = sorted((ds.root / "detections").glob("*.json")) if (ds.root / "detections").is_dir() else []
        if not cands:
            raise SixdError(f"no detections file under {ds.root / 'detections'}: pass --detections")
        detections = cands[0]
    dets = load_detections(detections)
    by_image: dict[tuple[int, int], list] = {}
    for t in ds.targets():
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    frames = []
    for (scene, im) in sorted(by_image):
        if not ds.has_image(scene, im):
            continue
        boxes, own = [], []
        for tg in by_image[(scene, im)]:
            for d in top_detections(dets, scene, im, tg.obj_id, tg.inst_count):
                if d.bbox[2] >= 2 and d.bbox[3] >= 2:
                    if tg.obj_id == obj_id:
                        own.append(len(boxes))
                    boxes.append(list(d.bbox))
        if boxes:
            frames.append(Frame(scene, im, ds.image_path(scene, im), ds.K(scene, im), boxes, own))
        if limit is not None and len(frames) >= limit:
            break
    if not frames:
        raise SixdError(f"no images with detections under {ds.root}")
    return frames


class ImageCache(dict):
    """path -> (H,W,3) uint8 RGB, read on first use; keeps the `keep` most recently read."""

    def __init__(self, keep: int = 16):
        super().__init__()
        self.keep = keep

    def __missing__(self, path):
        while len(self) >= self.keep:
            del self[next(iter(self))]
        img = self[path] = read_rgb(path)
        return img


# ------------------------------------------------------------------------------------ pipelines
def predict_batch(est, image: np.ndarray, K: np.ndarray, boxes: Sequence, *, steps=None, samples=None,
                  seed: int = 0) -> tuple[list, dict]:
    """All boxes of one image as one batch (PoseEstimator.predict_batch); -> (poses, timings ms)."""
    return est.predict_batch(image, K, boxes, diffusion=True, steps=steps, samples=samples, seed=seed)


def _order(backends: dict, r: int) -> list:
    """Backends in alternating order per repeat, so slow drifts of a shared machine hit them alike."""
    names = list(backends)
    return names if r % 2 == 0 else names[::-1]


def _object_jobs(frames) -> list:
    """[(frame, box)] of the benchmarked object's own detections (every frame's first box if none)."""
    return [(f, f.boxes[i]) for f in frames for i in f.own] or [(f, f.boxes[0]) for f in frames]


def _single(backends: dict, frames, images, repeats, steps, samples) -> tuple[dict, dict]:
    """repeats + 1 (warm-up) predict() calls per backend, cycling over the object's ROIs; the backends
    take turns on each ROI. -> ({backend: result}, {backend: [keypoints_2d per call]})."""
    jobs = _object_jobs(frames)
    runs = {n: [] for n in backends}
    paths = {n: {} for n in backends}
    kps = {n: [] for n in backends}
    for r in range(repeats + 1):
        f, box = jobs[r % len(jobs)]
        for n in _order(backends, r):
            pose = backends[n].predict(images[f.path], f.K, box, diffusion=True, steps=steps, samples=samples, seed=r)
            if r:
                runs[n].append(dict(pose.timings_ms))
                paths[n][pose.pnp_path] = paths[n].get(pose.pnp_path, 0) + 1
            kps[n].append(pose.keypoints_2d)
    out = {n: {"stages": _stage_stats(runs[n]), "pnp_paths": paths[n], "n_rois": len(jobs),
               "objects_per_s": 1e3 / stats([x["total"] for x in runs[n]])["median"]} for n in backends}
    return out, kps


def _heatmap(est, frames, images, repeats) -> dict:
    """The heatmap path, one object per predict() call (repeats + 1 warm-up, cycling over the object's
    ROIs), with one view and with the bundle's views taking turns: {"views_V": stage stats}."""
    jobs = _object_jobs(frames)
    runs = {v: [] for v in sorted({1, est.bundle.manifest.views})}
    for r in range(repeats + 1):
        f, box = jobs[r % len(jobs)]
        for v in _order(runs, r):
            pose = est.predict(images[f.path], f.K, box, diffusion=False, views=v)
            if r:
                runs[v].append(dict(pose.timings_ms))
    return {"bundle_views": est.bundle.manifest.views, **{f"views_{v}": _stage_stats(runs[v]) for v in runs}}


def _batched(backends: dict, frames, images, repeats, steps, samples) -> dict:
    """repeats + 1 (warm-up) images per backend, all their detections as one batch; backends take turns."""
    runs = {n: [] for n in backends}
    per_obj = {n: [] for n in backends}
    paths = {n: {} for n in backends}
    sizes = []
    for r in range(repeats + 1):
        f = frames[r % len(frames)]
        if r:
            sizes.append(len(f.boxes))
        for n in _order(backends, r):
            poses, tm = predict_batch(backends[n], images[f.path], f.K, f.boxes, steps=steps, samples=samples,
                                      seed=r)
            if r:
                runs[n].append(tm)
                per_obj[n].append({k: v / len(f.boxes) for k, v in tm.items()})
                for p in poses:
                    paths[n][p.pnp_path] = paths[n].get(p.pnp_path, 0) + 1
    return {n: {"stages": _stage_stats(runs[n]), "per_object": _stage_stats(per_obj[n]),
                "batch_sizes": stats(sizes), "objects_per_s": 1e3 * sum(sizes) / sum(x["total"] for x in runs[n]),
                "pnp_paths": paths[n]} for n in backends}


def _sweep(est, crops: np.ndarray, batch_sizes, repeats, steps, samples) -> list[dict]:
    """keypoints() (initializer + MoC + encoder + DDIM) for B real ROIs, objects/s per B."""
    out = []
    for B in batch_sizes:
        idx = np.arange(B) % len(crops)
        x = crops[idx]
        ts = []
        for r in range(max(1, repeats) + 1):
            t0 = time.perf_counter()
            est.keypoints(x, diffusion=True, steps=steps, samples=samples, seed=r)
            if r:
                ts.append((time.perf_counter() - t0) * 1e3)
        s = stats(ts)
        out.append({"B": int(B), "batch_ms": s, "ms_per_object": s["median"] / B, "objects_per_s": 1e3 * B / s["median"]})
    return out


def _split(est, frames, steps, samples) -> dict:
    """Image read + batched pipeline over every frame; objects/s over the whole split."""
    n_obj, t0, paths = 0, time.perf_counter(), {}
    for f in frames:
        img = read_rgb(f.path)
        poses, _ = predict_batch(est, img, f.K, f.boxes, steps=steps, samples=samples, seed=0)
        n_obj += len(f.boxes)
        for p in poses:
            paths[p.pnp_path] = paths.get(p.pnp_path, 0) + 1
    wall = time.perf_counter() - t0
    return {"images": len(frames), "objects": n_obj, "wall_s": wall, "objects_per_s": n_obj / wall,
            "pnp_paths": paths}


def _graph_feeds(est, crops: np.ndarray, m: int) -> dict:
    """Real feeds of the three graphs for a batch of crops (B,R,R,3) uint8."""
    from sixd_infer.moc import fit_moc, sample_moc
    from sixd_infer.roi import to_network_input
    roi = to_network_input(crops)
    obj = np.full(len(crops), est.index[est.obj_id], np.int64)
    init_feed = est.with_obj("initializer", {"roi": roi}, obj)
    hm, f_app = est.sessions["initializer"].run(None, init_feed)[:2]
    enc_feed = est.encoder_feed(hm, f_app, obj)
    enc = est.encode(hm, f_app, obj)
    moc = fit_moc(hm, n_kernels=est.n_kernels, n_iter=est.moc_iters)
    d_k, _ = sample_moc(moc, m, np.random.default_rng(0), clip=est.clip)
    k = np.full((len(crops),), est.abar.size // 2, dtype=np.float32)
    return {"initializer": init_feed, "encoder": enc_feed, "step": est.with_obj("step", {"d_k": d_k, "k": k, **enc}, obj)}


def _block(fn, repeats: int, warm_s: float = 0.05) -> list[float]:
    """ms of `repeats` back-to-back calls of fn, after warm-up calls for at least warm_s seconds (so
    the BLAS threads of a preceding matmul have stopped spinning and the caches hold this graph)."""
    t_end = time.perf_counter() + warm_s
    fn()
    while time.perf_counter() < t_end:
        fn()
    ts = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def _graphs(backends: dict, crops, batches, m, repeats, flops_ok: bool, matmul_n: int) -> tuple[list, list]:
    """Each graph alone at each batch size, `repeats` back-to-back runs per backend, between blocks of
    matmul peak samples (before the first graph, between graphs, after the last): a row's efficiency is
    its GFLOP/s over the peak of the blocks just before and after it. -> (rows, all matmul samples ms)."""
    est = backends["ort"]
    rng = np.random.default_rng(0)
    a = rng.standard_normal((matmul_n, matmul_n), dtype=np.float32)
    b = rng.standard_normal((matmul_n, matmul_n), dtype=np.float32)
    c = np.empty_like(a)
    n_mm = max(3, min(int(repeats), 5))

    def mm_block():
        return _block(lambda: np.matmul(a, b, out=c), n_mm, warm_s=0.0)

    mm_flop = 2.0 * matmul_n ** 3
    rows, blocks = [], [mm_block()]
    for B in batches:
        feeds = _graph_feeds(est, crops[np.arange(B) % len(crops)], m)
        for g in ("initializer", "encoder", "step"):
            shapes = {k: list(v.shape) for k, v in feeds[g].items()}
            threads = {n: b.sessions[g].settle(feeds[g]) for n, b in backends.items()     # timed after the
                       if hasattr(b.sessions[g], "settle")}                                 # thread pick
            ts = {n: _block(lambda: backends[n].sessions[g].run(None, feeds[g]), repeats) for n in backends}
            blocks.append(mm_block())
            mm = blocks[-2] + blocks[-1]
            row = {"graph": g, "B": int(B), "M": int(m) if g == "step" else None, "shapes": shapes, "threads": threads,
                   "ort_ms": stats(ts["ort"]), "peak_gflops": mm_flop / np.median(mm) / 1e6}
            if flops_ok:
                fl = count_flops(est.bundle.graph(g), shapes)
                row["flops"], row["flops_by_op"] = fl["total"], fl["by_op"]
                row["gflops_per_s"] = fl["total"] / row["ort_ms"]["median"] / 1e6
                row["efficiency"] = row["gflops_per_s"] / row["peak_gflops"]
                if fl["unresolved"]:
                    row["flops_unresolved"] = fl["unresolved"]
            if "torch" in backends:
                row["torch_ms"] = stats(ts["torch"])
                row["torch_over_ort"] = row["torch_ms"]["median"] / row["ort_ms"]["median"]
            if "int8" in backends:                     # FLOPs of the fp32 graph, against the fp32 peak
                row["int8_ms"] = stats(ts["int8"])
                row["ort_over_int8"] = row["ort_ms"]["median"] / row["int8_ms"]["median"]
                if flops_ok:
                    row["int8_gflops_per_s"] = fl["total"] / row["int8_ms"]["median"] / 1e6
                    row["int8_efficiency"] = row["int8_gflops_per_s"] / row["peak_gflops"]
            rows.append(row)
    return rows, [t for bl in blocks for t in bl]


def _int8_estimator(opt: BenchOptions, est, torch_side, say):
    """The int8 backend: opt.int8, or one built from the benchmark's bundle with opt.int8_calib; else None."""
    from sixd_infer.estimator import PoseEstimator
    path = opt.int8
    if path is None and opt.int8_calib:
        if torch_side is None:
            raise SixdError("--int8-calib builds an int8 bundle and needs the train extras: pip install 'sixd[train]'")
        path = str(torch_side.int8_bundle(est.bundle.path, opt.int8_calib, opt.n_calib, progress=say))
    if path is None:
        return None
    e8 = PoseEstimator.from_bundle(path, opt.model_dir, threads=opt.threads, device=opt.device, precision="int8")
    if e8.bundle.precision != "int8":
        raise SixdError(f"--int8 {path} is an fp32 bundle: give the folder `sixd quantize` wrote")
    if (e8.obj_id, e8.roi_size, len(e8.kp3d)) != (est.obj_id, est.roi_size, len(est.kp3d)):
        raise SixdError(f"--int8 {path} is not a variant of {est.bundle.path} (object, ROI size or keypoints "
                        "differ): build it with `sixd quantize BUNDLE --out DIR`")
    return e8


def maxrss_mb(who: int = resource.RUSAGE_SELF) -> float:
    """Peak resident set size in MB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(who).ru_maxrss / 1024.0


# Runs a command as its child and reports that child's rusage. A process's ru_maxrss starts at the peak RSS
# of the process it was exec'ed from (Linux records the old mm's high-water mark at exec), so a child of
# the (large) benchmark process would report the benchmark's RSS; a grandchild of this small launcher
# reports its own.
_LAUNCHER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
out = p.stdout.read()
_, status, ru = os.wait4(p.pid, 0)
print(json.dumps({"exit_code": os.waitstatus_to_exitcode(status), "maxrss_kb": ru.ru_maxrss,
                  "wall_s": time.perf_counter() - t0, "tail": out.decode(errors="replace")[-400:]}))
"""


def child_peak_rss(cmd: Sequence[str], timeout_s: float = 300.0) -> dict:
    """Run cmd as a subprocess; -> {exit_code, peak_rss_mb (its ru_maxrss, via wait4), wall_s, tail}."""
    try:
        r = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], capture_output=True, text=True,
                           timeout=timeout_s)
        d = json.loads(r.stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        return {"exit_code": None, "peak_rss_mb": float("nan"), "wall_s": timeout_s, "tail": "timed out"}
    except (json.JSONDecodeError, IndexError):
        return {"exit_code": None, "peak_rss_mb": float("nan"), "wall_s": float("nan"), "tail": r.stderr[-400:]}
    return {"exit_code": d["exit_code"], "peak_rss_mb": d["maxrss_kb"] / 1024.0, "wall_s": d["wall_s"],
            "tail": d["tail"]}


def predict_peak_rss(bundle_dir: Path, frame: Frame, box, threads: int, steps=None, samples=None,
                     device: str = "cpu", timeout_s: float = 300.0) -> dict:
    """Peak RSS of `sixd predict` on one real ROI, run as a subprocess (the installed console script when
    on PATH, else the same app through this Python)."""
    import shutil
    K = frame.K
    args = ["predict", str(frame.path), "--model", str(bundle_dir), "--bbox", ",".join(f"{v:.2f}" for v in box),
            "--K", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--threads", str(threads)]
    if steps:
        args += ["--steps", str(steps)]
    if samples:
        args += ["--samples", str(samples)]
    if device != "cpu":
        args += ["--device", device]
    exe = shutil.which("sixd", path=str(Path(sys.executable).parent)) or shutil.which("sixd")
    cmd = [exe] if exe else [sys.executable, "-c", "from sixd_cli.main import app; app()"]
    r = child_peak_rss(cmd + args, timeout_s)
    # a pose that fails its checks exits 1 with "no pose: ..." after the whole pipeline ran: still a measurement
    ran = r["exit_code"] == 0 or (r["exit_code"] == 1 and "no pose" in r["tail"])
    return {"command": "sixd " + shlex.join(args), "peak_rss_mb": r["peak_rss_mb"], "wall_s": r["wall_s"],
            "exit_code": r["exit_code"], "ok": ran, **({} if ran else {"output_tail": r["tail"]})}


# ------------------------------------------------------------------------------------- driver
@dataclass
class BenchOptions:
    """What run_benchmark measures. bundle: name or folder; config: a preset to benchmark untrained."""

    bundle: str = "duck"
    config: str | None = None
    checkpoint: str | None = None       # torch baseline of a named bundle (random bundles bring theirs)
    model_dir: str | None = None
    dataset: str = str(DEFAULT_DATASET)
    detections: str | None = None
    cache: str = str(DEFAULT_CACHE)
    repeats: int = 10
    threads: int = 2
    samples: int | None = None
    steps: int | None = None
    device: str = "cpu"
    split_images: int | None = None     # None: the whole split
    batch_sizes: tuple[int, ...] = (1, 2, 4, 8)
    torch: bool = True
    predict_rss: bool = True
    split: bool = True
    matmul_n: int = 2048
    int8: str | None = None             # an int8 bundle (sixd quantize) of the same network: folder or name
    int8_calib: str | None = None       # synthetic BOP root: build the int8 bundle (needs the train extras)
    n_calib: int = 32
    detector: str | None = "auto"       # a detector bundle folder; "auto": the installed one, if any; None: skip


def bench_estimator(opt: BenchOptions, bdir):
    """The PoseEstimator of bundle folder bdir, for the object --bundle names when it names one (a
    multi-object bundle's own default object otherwise), so `--bundle duck` times the duck's ROIs."""
    from sixd_infer.estimator import PoseEstimator
    return PoseEstimator.from_bundle(bdir if opt.config else opt.bundle, None if opt.config else opt.model_dir,
                                     threads=opt.threads, device=opt.device)


def run_benchmark(opt: BenchOptions, progress: Progress | None = None, torch_side=None) -> dict:
    """Run every measurement of the module docstring; -> a JSON-serialisable dict.

    torch_side: the module ``sixd_export.torch_baseline`` (or None where torch is not installed),
    which builds random-weight bundles for ``opt.config`` and the torch eager baseline.
    """
    from sixd_infer.bundle import bundle_path, read_manifest
    from sixd_infer.estimator import check_options
    say = progress or (lambda s: None)
    if opt.repeats < 1:
        raise SixdError("--repeats must be >= 1")
    if opt.threads < 1:
        raise SixdError("--threads must be >= 1")
    check_options(opt.steps, opt.samples)
    if any(int(b) < 1 for b in opt.batch_sizes):
        raise SixdError("--batch-sizes must be positive integers")
    res: dict = {"options": asdict(opt), "machine": machine_info(), "notes": []}
    if opt.torch and torch_side is not None:
        res["machine"]["torch_omp_wait_policy"] = torch_side.torch_threads_passive()
    checkpoint = opt.checkpoint
    if opt.config:
        if torch_side is None:
            raise SixdError("--config builds a random-weight bundle and needs torch: pip install 'sixd[train]'")
        bdir, ck = torch_side.random_bundle(opt.config, opt.cache, Path(opt.dataset) / "models", progress=say)
        checkpoint = checkpoint or str(ck)
        res["notes"].append(f"untrained {opt.config} bundle (random weights): keypoints are garbage, so PnP "
                            "mostly takes its fallback path; its time is an upper bound")
    else:
        try:
            bdir = bundle_path(opt.bundle, None, opt.model_dir)
            read_manifest(bdir)                         # fails here with the bench's hint; loaded once below
        except SixdError as e:
            raise SixdError(f"{e} (bench: --bundle NAME|DIR, --model-dir DIR, or --config small|paper for an "
                            "untrained bundle)") from None
    est = bench_estimator(opt, bdir)
    est8 = _int8_estimator(opt, est, torch_side, say)
    m = opt.samples or est.default_samples
    steps = opt.steps or est.default_steps
    res["bundle"] = {"path": str(bdir), "obj_id": est.obj_id, "obj_name": est.obj_name, "roi_size": est.roi_size,
                     "n_keypoints": len(est.kp3d), "samples": m, "steps": steps, "checkpoint": checkpoint,
                     "diffusion_views": est.bundle.manifest.diffusion_views,
                     "model_config": est.bundle.manifest.model_config.get("name"),
                     "trained": not est.bundle.manifest.recipe.get("untrained", False),
                     "ort_provider": est.sessions["initializer"].get_providers()[0]}
    ort_backends = {"ort": est, **({"int8": est8} if est8 else {})}
    if est8:
        res["bundle"]["int8"] = {"path": str(est8.bundle.path), "precision": est8.bundle.manifest.precision}
    frames = load_frames(opt.dataset, opt.detections, est.obj_id, opt.split_images)
    say(f"{len(frames)} images, {sum(len(f.boxes) for f in frames)} detections")
    images = ImageCache()
    from sixd_infer.roi import roi_from_bbox
    need, crops = max(16, *opt.batch_sizes), []          # real ROIs for the sweep and the graphs alone
    for f in frames:
        crops += [roi_from_bbox(b, est.roi_size, est.pad_ratio).crop(images[f.path]) for b in f.boxes]
        if len(crops) >= need:
            break
    crops = np.stack(crops[:need])

    # phase 1, onnxruntime only (torch not imported): batch sweep, whole split, memory
    say("batch-size sweep")
    for n, e in ort_backends.items():
        key = "" if n == "ort" else f"_{n}"
        res["sweep" + key] = _sweep(e, crops, opt.batch_sizes, max(1, opt.repeats // 2), opt.steps, opt.samples)
        if opt.split:
            say(f"whole split ({len(frames)} images), {n}")
            res["split" + key] = _split(e, frames, opt.steps, opt.samples)
    res["memory"] = {"bench_ort_peak_rss_mb": maxrss_mb(),      # before torch is imported (unless a
                     "torch_imported_before": "torch" in sys.modules}   # random bundle was just built)
    if opt.predict_rss:
        say("sixd predict peak RSS (subprocess)")
        f = next((f for f in frames if f.own), frames[0])
        for n, e in ort_backends.items():
            res["memory"]["sixd_predict" + ("" if n == "ort" else f"_{n}")] = predict_peak_rss(
                e.bundle.path, f, f.boxes[f.own[0]] if f.own else f.boxes[0], opt.threads, opt.steps, opt.samples,
                opt.device)
    # phase 2: onnxruntime (fp32, int8) and the torch eager baseline taking turns
    backends = dict(ort_backends)
    if opt.torch:
        if checkpoint is None:
            res["notes"].append("no torch baseline: pass --checkpoint stage2.pt of this bundle (or use --config)")
        elif torch_side is None:
            res["notes"].append("no torch baseline: torch is not installed")
        else:
            say("loading the torch eager baseline")
            backends["torch"] = torch_side.torch_estimator(est, checkpoint, opt.threads, opt.device)
            res["machine"]["torch_device"] = backends["torch"].torch_device
    say("one object per call")
    res["single"], kps = _single(backends, frames, images, opt.repeats, opt.steps, opt.samples)
    say("heatmap path, one object per call")
    res["heatmap"] = _heatmap(est, frames, images, opt.repeats)
    say("one image as a batch")
    res["batched"] = _batched(backends, frames, images, opt.repeats, opt.steps, opt.samples)
    if "torch" in backends:
        for mode in ("single", "batched"):
            o, t = res[mode]["ort"]["stages"], res[mode]["torch"]["stages"]
            res[mode]["torch_over_ort"] = {s: t[s]["median"] / o[s]["median"] for s in o
                                           if s in t and o[s]["median"] > 0}
        diff = float(max(np.abs(a - b).max() for a, b in zip(kps["ort"], kps["torch"])))
        res["single"]["keypoints_max_diff_px"] = diff
        if not diff < 0.5:
            res["notes"].append(f"torch and onnxruntime keypoints differ by up to {diff:.2f} px: "
                                f"is {checkpoint} the checkpoint this bundle was exported from?")
    if est8:
        for mode in ("single", "batched"):
            o, q = res[mode]["ort"]["stages"], res[mode]["int8"]["stages"]
            res[mode]["ort_over_int8"] = {s: o[s]["median"] / q[s]["median"] for s in o if s in q and q[s]["median"] > 0}
            if "torch" in backends:
                res[mode]["torch_over_int8_total"] = (res[mode]["torch"]["stages"]["total"]["median"]
                                                      / q["total"]["median"])
        res["single"]["int8_keypoints_max_diff_px"] = float(max(np.abs(a - b).max()
                                                                for a, b in zip(kps["ort"], kps["int8"])))
    say("detector")
    det = _detector(opt, frames, images, est)
    if det is not None:
        res["detector"] = det
    elif opt.detector == "auto":
        res["notes"].append("no detector bundle installed: no detector timings (--detector DIR)")
    flops_ok = _version("onnx") is not None
    if not flops_ok:
        res["notes"].append("onnx is not installed: no FLOP counts (pip install onnx)")
    say("graphs alone, between matmul peak samples")
    med_b = int(round(res["batched"]["ort"]["batch_sizes"]["median"]))
    res["graphs"], mm = _graphs(backends, crops, sorted({1, med_b}), m, opt.repeats, flops_ok, opt.matmul_n)
    flop = 2.0 * opt.matmul_n ** 3
    res["matmul"] = {"n": opt.matmul_n, "gflops": flop / np.median(mm) / 1e6, "gflops_best": flop / min(mm) / 1e6,
                     "ms": float(np.median(mm)), "samples_ms": [round(t, 3) for t in mm]}
    if "torch" in backends:
        res["memory"]["bench_with_torch_peak_rss_mb"] = maxrss_mb()
    res["machine"]["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
    return res


DETECTOR_STAGES = ("prep", "graph", "post", "total")


def detector_timings(det, images: Sequence[np.ndarray], repeats: int, verifiers: dict | None = None,
                     Ks: Sequence[np.ndarray] | None = None) -> dict:
    """Detector.detect on whole photographs, cycled: ms per image of prep (letterbox to the graph's
    input), graph, post (decode + NMS) and total, median / p90 over ``repeats`` calls after a warm-up.
    verifiers ({obj_id: PoseEstimator}): also "verify", the pose network's re-scoring of each object's
    best boxes (sixd_infer.verify), and "verified_total", detection and verification together;
    "verified_boxes_per_image": the median of the boxes it verified (those in doubt). Ks: each image's
    camera K, for the boxes' refinement by the pose (part of "verify"; None: not refined)."""
    from sixd_infer.verify import TOP_K, in_doubt, verify_detections
    keep = TOP_K if verifiers else None
    found = det.detect(images[0], max_per_obj=keep)
    K_of = (lambda r: Ks[r % len(Ks)]) if Ks else (lambda r: None)
    if verifiers:
        verify_detections(found, images[0], verifiers, K=K_of(0))
    runs, n_boxes, n_verified = [], [], []
    for r in range(repeats):
        tm: dict = {}
        img = images[r % len(images)]
        found = det.detect(img, max_per_obj=keep, timings=tm)
        n_boxes.append(len(found))
        if verifiers:
            n_verified.append(len(in_doubt(found, verifiers)[0]))
            t0 = time.perf_counter()
            verify_detections(found, img, verifiers, K=K_of(r))
            tm["verify"] = (time.perf_counter() - t0) * 1e3
            tm["verified_total"] = tm["total"] + tm["verify"]
        runs.append(tm)
    h, w = images[0].shape[:2]
    stages = DETECTOR_STAGES + (("verify", "verified_total") if verifiers else ())
    return {"path": str(det.bundle.path), "input": [det.width, det.height], "image": [w, h],
            "n_images": min(repeats, len(images)), "boxes_per_image": float(np.median(n_boxes)),
            "provider": det.session.get_providers()[0], "verified_objects": sorted(verifiers or ()),
            "verified_boxes_per_image": float(np.median(n_verified)) if n_verified else None,
            "stages": {s: stats([r[s] for r in runs]) for s in stages}}


def _detector(opt: BenchOptions, frames, images, est=None) -> dict | None:
    """detector_timings of opt.detector (None: skipped; "auto": the installed detector, if any),
    with est (the benchmarked PoseEstimator) verifying the boxes of the objects it serves."""
    from sixd_infer.bundle import find_detector
    from sixd_infer.detector import Detector
    if opt.detector is None:
        return None
    if opt.detector == "auto":
        try:
            path = find_detector(opt.model_dir)
        except SixdError:
            return None
    else:
        path = opt.detector
    det = Detector.from_bundle(path, threads=opt.threads, device=opt.device)
    verifiers = {o: est for o in det.obj_ids if o in est.objects} if est is not None else None
    use = frames[:max(1, opt.repeats)]
    return detector_timings(det, [images[f.path] for f in use], opt.repeats, verifiers, [f.K for f in use])


def write_json(res: dict, path: Path | str) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(res, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
