"""The two training stages of 6D-Diff, with checkpoints and resume.

Stage 1: the initializer, L2 to Gaussian ground-truth heatmaps (paper Sec. 3.2).
Stage 2: the denoiser on the frozen initializer's heatmaps: MoC fit per keypoint, the MoC
forward process (sixd_infer.diffusion.forward_sample), loss ||M_diff(d_k, f_app, k) - d_0||^2
(x0 parameterisation of the paper's L_diff, Sec. 3.4).
"""
from __future__ import annotations

import json
import multiprocessing
import pickle
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn import functional as F

from sixd_infer.errors import SixdError
from sixd_infer.diffusion import cosine_alpha_bar, forward_sample
from sixd_infer.moc import fit_moc, heatmap_argmax, sample_moc

from .config import ModelConfig, TrainConfig, config_from_dict
from .datasets import RoiSampler, load_instances
from .networks import build, upgrade_state

BN_CALIBRATION_BATCHES = 8         # training batches that give a bundle-imported network its BN statistics

Progress = Callable[[str, int, int, float], None]   # (stage, iteration, total, loss)


def _log(run_dir: Path, rec: dict) -> None:
    with open(run_dir / "log.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")


def _optimise(opt, loss, clip_params=None) -> None:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if clip_params is not None:
        torch.nn.utils.clip_grad_norm_(clip_params, 1.0)
    opt.step()


def _report(run_dir: Path, stage: int, it: int, total: int, loss: float, opt, wall_s: float, tcfg: TrainConfig,
            progress: Progress | None) -> None:
    if progress:
        progress(f"stage{stage}", it, total, loss)
    if it % tcfg.log_every == 0:
        _log(run_dir, {"stage": stage, "iter": it, "loss": loss, "lr": opt.param_groups[0]["lr"], "wall_s": wall_s})


def _lr(base: float, it: int, total: int, warmup: int = 100) -> float:
    """Linear warm-up then cosine decay to 5% of base."""
    if it < warmup:
        return base * (it + 1) / warmup
    p = (it - warmup) / max(1, total - warmup)
    return base * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(p, 1.0))))


def heatmap_loss(pred, target, peak_weight: float = 20.0):
    """Weighted L2 to Gaussian heatmaps (paper eq. 1): w = 1 + peak_weight * target, so the sparse
    peaks are not drowned by the background (which otherwise stalls early training at hm = 0)."""
    return ((1.0 + peak_weight * target) * (pred - target) ** 2).mean() * 100.0


def save_checkpoint(path: Path, **state) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def _numpy_globals() -> list:
    """The numpy reconstructors a checkpoint's keypoint arrays and scalars need: plain arrays of
    numeric dtypes, nothing that runs code (torch.load's weights_only allowlist)."""
    import numpy._core.multiarray as ma
    return [ma._reconstruct, ma.scalar, np.ndarray, np.dtype] + \
        [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]


def load_checkpoint(path: Path) -> dict:
    """A checkpoint loaded with torch.load(weights_only=True): tensors, containers, numbers and plain
    numpy arrays only, so a crafted file cannot run code. A file that needs more is refused."""
    from torch.serialization import safe_globals
    try:
        with safe_globals(_numpy_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise SixdError(f"checkpoint {path} holds objects other than tensors and arrays; refusing to load it "
                        f"({str(e).splitlines()[-1][:120] if str(e) else 'unpickling error'})") from None


def models_from_checkpoint(ck: dict):
    """(cfg, initializer, denoiser) in eval mode from a stage-1 or stage-2 checkpoint."""
    cfg = config_from_dict(ck["model_cfg"])
    init, den = build(cfg)
    init.load_state_dict(ck["initializer"])
    if "denoiser" in ck:
        den.load_state_dict(upgrade_state(ck["denoiser"]))
    return cfg, init.eval(), den.eval()


def checkpoint_objects(ck: dict) -> list[tuple[int, np.ndarray, dict]]:
    """[(BOP obj_id, keypoints_3d (N,3) mm, object meta)] in the network's object order."""
    if "obj_ids" not in ck:                       # single-object checkpoints of the first format
        return [(int(ck["obj_id"]), np.asarray(ck["keypoints_3d"]), ck["meta"])]
    kp = np.asarray(ck["keypoints_3d"])
    return [(int(o), kp[i], m) for i, (o, m) in enumerate(zip(ck["obj_ids"], ck["metas"]))]


def _autocast(tcfg: TrainConfig):
    return torch.autocast(torch.device(tcfg.device).type, dtype=torch.bfloat16, enabled=tcfg.bf16)


def train_device(name: str) -> torch.device:
    """The device that `--device NAME` trains on: "cpu", or "cuda" / "cuda:I" where torch sees a
    CUDA GPU (a SixdError naming the problem otherwise)."""
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise SixdError(f"--device {name}: this torch ({torch.__version__}) sees no CUDA GPU; "
                            "train with --device cpu, or install a CUDA build of torch")
        return torch.device(name)
    raise SixdError(f"--device {name!r}: use cpu or cuda")


def to_device(batch: dict, device, keys=None) -> dict:
    """The named numpy arrays of a training batch (default: all of them) as torch tensors on device
    (the rest kept as they are)."""
    keys = batch if keys is None else keys
    return {**batch, **{k: torch.from_numpy(batch[k]).to(device) for k in keys if k in batch}}


def _freeze_early(init, n_blocks: int) -> list:
    """Freeze a pretrained backbone's stem and first n_blocks blocks (weights and BN statistics);
    -> the frozen modules, to be kept in eval mode."""
    from .efficientnet import EfficientNetLite
    bb = init.backbone
    if not isinstance(bb, EfficientNetLite) or n_blocks < 0:
        return []
    frozen = [bb._conv_stem, bb._bn0] + list(bb._blocks[:n_blocks])
    for m in frozen:
        for p in m.parameters():
            p.requires_grad_(False)
    return frozen


def prepare_training(net, tcfg, recipe: dict, train_part: str = "all"):
    """Freeze the pretrained backbone's first tcfg.freeze_blocks blocks, or with train_part
    "size-head" every module but the size head (noted in recipe), go
    channels-last (faster in fp32 too: 1.2-1.6x a training step on a 2-core AVX2 EPYC), and build
    AdamW over the trainable parameters; the net moves to tcfg.device first -> (net, frozen, opt)."""
    if train_part in ("size-head", "mask-head"):
        head = train_part.replace("-", "_")
        if getattr(net, head, None) is None:
            raise SixdError(f"--train-part {train_part}: this config has no {train_part.replace('-', ' ')} "
                            f"(use --config {'lite' if head == 'size_head' else 'lite-mask'})")
        frozen = [m for name, m in net.named_children() if name != head]
        for m in frozen:
            for p in m.parameters():
                p.requires_grad_(False)
        # the head's BatchNorms keep the start's statistics (eval mode; their affine parameters train):
        # updated by momentum from the last few batches they are noise that the frozen part never sees
        frozen += [m for m in getattr(net, head).modules() if isinstance(m, torch.nn.BatchNorm2d)]
        recipe["frozen"] = f"all but the {train_part.replace('-', ' ')} (its BatchNorm statistics too)"
    else:
        frozen = _freeze_early(net, tcfg.freeze_blocks)
        if frozen:
            recipe["frozen"] = f"stem + blocks 0-{tcfg.freeze_blocks - 1}"
    net = net.to(train_device(tcfg.device), memory_format=torch.channels_last)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=tcfg.lr,
                            weight_decay=tcfg.weight_decay)
    return net, frozen, opt


def _train_mode(init, frozen: list) -> None:
    init.train()
    for m in frozen:
        m.eval()


def mask_loss(logits, target):
    """Binary cross-entropy of the visible-mask logits (B,h,h) against each cell's visible share (B,h,h)."""
    return torch.nn.functional.binary_cross_entropy_with_logits(logits.float(), target)


def size_loss(pred, target):
    """L1 on the log size (scale-invariant depth): |log(z_true / z_pred)|."""
    return (pred.float() - target).abs().mean()


def prefetch(sampler: RoiSampler, batch: int, rng: np.random.Generator):
    """Endless training batches, the next one drawn in a background thread while the step runs
    (the same sequence as drawing them in turn)."""
    with ThreadPoolExecutor(1) as ex:
        fut = ex.submit(sampler.sample, batch, rng)
        while True:
            b = fut.result()
            fut = ex.submit(sampler.sample, batch, rng)
            yield b


_WORKER_SAMPLER = None        # the sampler a batch process draws from


def _worker_init(sampler) -> None:
    """A batch process: its sampler (pickled without its image cache) and one OpenCV thread."""
    global _WORKER_SAMPLER
    import cv2
    cv2.setNumThreads(1)
    _WORKER_SAMPLER = sampler


def _worker_batch(args):
    batch, seed = args
    return _WORKER_SAMPLER.sample(batch, np.random.default_rng(seed))


class BatchProcesses:
    """Endless training batches drawn by `workers` processes: batch i (i = it0, it0+1, ...) from
    np.random.default_rng([*seed, i]), so the stream depends on the seed and the iteration alone (a
    resumed run draws what an unbroken one would); 2 x workers batches are in flight. The processes
    are spawned, not forked (a fork copies the parent's OpenMP and OpenCV thread pools mid-use and
    hangs in them); close() ends them."""

    def __init__(self, sampler, batch: int, workers: int, seed, it0: int):
        self._pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init,
                                                               initargs=(sampler,))
        self._args = lambda i: (batch, [int(x) for x in seed] + [int(i)])
        self._next = it0
        self._queue = deque()
        for _ in range(2 * workers):
            self._submit()

    def _submit(self) -> None:
        self._queue.append(self._pool.apply_async(_worker_batch, (self._args(self._next),)))
        self._next += 1

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        b = self._queue.popleft().get()
        self._submit()
        return b

    def close(self) -> None:
        """Let the batches in flight finish, then end the processes: Pool.terminate() can deadlock when it
        kills a process while the pool's task thread is writing to it (seen in CI on 2 cores)."""
        self._pool.close()
        self._pool.join()


def batch_stream(sampler, tcfg, rng: np.random.Generator, stage: int, it0: int):
    """Training batches for tcfg.workers: 1 (or fewer), `prefetch` from rng; more, `BatchProcesses`
    seeded by [tcfg.seed, stage] and the iteration. Close it when done (a generator's close is a no-op)."""
    if tcfg.workers <= 1:
        return prefetch(sampler, tcfg.batch_size, rng)
    return BatchProcesses(sampler, tcfg.batch_size, tcfg.workers, (tcfg.seed, stage), it0)


def resumed_recipe(ck: dict, recipe: dict, total: int) -> dict:
    """The recipe of a run resumed from checkpoint ck with this invocation's recipe: the run's own,
    its data roots joined with the new ones, and a "resumed" entry per resume (from which
    iteration, to which total, on which data and hardware), so the manifest names the whole run."""
    old = dict(ck.get("recipe") or recipe)
    data = list(old.get("data", [])) + [d for d in recipe.get("data", []) if d not in old.get("data", [])]
    seg = {"from_iteration": int(ck["iteration"]), "iterations_total": int(total),
           "data": list(recipe.get("data", [])), "hardware": recipe.get("hardware")}
    return {**old, "data": data, "resumed": list(old.get("resumed", [])) + [seg]}


def source_recipe(ck: dict) -> dict:
    """What a warm start came from: the source checkpoint's recipe (its own lineage included),
    iterations and data, so that a bundle's manifest says how every weight was trained."""
    return {**(ck.get("recipe") or {}), "iteration": int(ck["iteration"]),
            "stage1_iters_total": int(ck.get("train_cfg", {}).get("stage1_iters", ck["iteration"]))}


def check_bundle_fits(name: str, verb: str, bundle_ids: list[int], theirs, ids: list[int], ours) -> None:
    """Refuse to start a run from a bundle (name: 'bundle PATH', verb: what it does with its objects)
    made for other objects (BOP ids, in order) or with another config (dataclasses theirs, ours)."""
    if bundle_ids != ids:
        raise SixdError(f"{name} {verb} objects {bundle_ids}, not {ids}: give the same --obj list in the same order "
                        "to start from it")
    if theirs != ours:
        diff = [k for k, v in asdict(ours).items() if asdict(theirs).get(k) != v]
        raise SixdError(f"{name} has config {theirs.name!r}, which differs in {', '.join(diff)}: give its own "
                        "--config to start from it")


def at_roi_size(theirs, ours):
    """A bundle's config as the run's when the run differs from it in roi_size alone (and its name):
    the networks are convolutional up to a global pooling and the denoiser's positional encoding is
    computed from the size, so every tensor fits and the run fine-tunes them at the new resolution."""
    if theirs.roi_size != ours.roi_size:
        return replace(theirs, roi_size=ours.roi_size, name=ours.name)
    return theirs


def with_added_mask_head(theirs, ours):
    """A bundle's config as the run's when the run only adds a mask head to its network (the head
    starts from random weights; everything else must match), else theirs as it is."""
    if ours.mask_head and not theirs.mask_head:
        return replace(theirs, mask_head=True, name=ours.name)
    return theirs


def _check_bundle_keypoints(path: Path, manifest, keypoints_3d) -> None:
    """Refuse a bundle whose keypoints (per object, mm) are not the run's (O,N,3): its heatmap head
    and denoiser are trained for its own."""
    if not all(np.allclose(np.asarray(o.keypoints_3d), kp, atol=1e-3) for o, kp in zip(manifest.objects, keypoints_3d)):
        raise SixdError(f"bundle {path} has other keypoints than this run: start stage 1 from the bundle with "
                        "`sixd train --init-from`, which takes its keypoints")


def _warm_start(init, path: Path, ids: list[int], cfg: ModelConfig, keypoints_3d) -> dict:
    """Copy every same-named, same-shaped initializer tensor from another run's checkpoint, or all of
    them from a pose bundle folder (its graphs mapped back to torch; same objects in the same order,
    keypoints and config required) -> the recipe of what it came from."""
    path = Path(path)
    if path.is_dir():
        from sixd_export.onnx_import import import_bundle
        theirs, src, _, manifest = import_bundle(path)
        new_mask = cfg.mask_head and not theirs.mask_head              # a mask head added to a bundle's network
        theirs = with_added_mask_head(theirs, cfg)
        resized = theirs.roi_size != cfg.roi_size
        check_bundle_fits(f"bundle {path}", "serves", [o.obj_id for o in manifest.objects],
                          replace(at_roi_size(theirs, cfg), n_objects=cfg.n_objects, step_anchor=cfg.step_anchor),
                          ids, cfg)
        _check_bundle_keypoints(path, manifest, keypoints_3d)          # step_anchor above: stage 2's choice
        missing, _ = init.load_state_dict(src.state_dict(), strict=not new_mask)
        if any(not k.startswith("mask_head.") for k in missing):
            raise SixdError(f"bundle {path}: its graphs lack {', '.join(missing)}")
        return {**(manifest.recipe or {}), "bundle": str(path), "imported_from": "onnx graphs",
                **({"roi_size_from": theirs.roi_size} if resized else {})}
    ck = load_checkpoint(path)
    own = init.state_dict()
    own.update({k: v for k, v in ck["initializer"].items() if k in own and own[k].shape == v.shape})
    init.load_state_dict(own)
    return source_recipe(ck)


@torch.no_grad()
def recalibrate_batchnorm(module, batches, forward=None) -> int:
    """Give every BatchNorm of module the running statistics of its input over batches (an iterable
    of argument tuples for forward(module, *args), default module.forward), keeping its eval-mode
    function: with the old per-channel map y -> a*y + c, the new one has mean mu, variance s2,
    weight a*sqrt(s2 + eps), bias a*mu + c. A module imported from ONNX graphs (BatchNorms at the
    identity) then trains from where it was. forward must reach every BatchNorm (a branch it misses,
    such as a head outside module.forward, would train from batch statistics its eval-mode function
    never saw): a SixdError names those it missed. -> how many BatchNorms. module is left in eval mode."""
    bns = [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    acc = {id(m): [0, 0.0, 0.0] for m in bns}

    def hook(m, inp):
        x = inp[0].detach().double().transpose(0, 1).flatten(1)         # (C, B*H*W)
        a = acc[id(m)]
        a[0] += x.shape[1]
        a[1] = a[1] + x.sum(1)
        a[2] = a[2] + (x * x).sum(1)

    handles = [m.register_forward_pre_hook(hook) for m in bns]
    module.eval()
    forward = forward or (lambda m, *args: m(*args))
    try:
        for args in batches:
            forward(module, *args)
    finally:
        for h in handles:
            h.remove()
    missed = [name for name, m in module.named_modules() if id(m) in acc and not acc[id(m)][0]]
    if missed:
        raise SixdError(f"BatchNorm recalibration: {', '.join(missed)} saw no input; run every branch of the "
                        "network in the calibration forward")
    for m in bns:
        n, s, ss = acc[id(m)]
        mu = s / n
        var = (ss / n - mu * mu).clamp_min(1e-8)
        a = m.weight.double() / torch.sqrt(m.running_var.double() + m.eps)
        c = m.bias.double() - a * m.running_mean.double()
        m.running_mean.copy_(mu)
        m.running_var.copy_(var)
        m.weight.copy_(a * torch.sqrt(var + m.eps))
        m.bias.copy_(a * mu + c)
    return len(bns)


def initializer_forward(init, roi, obj):
    """Every branch of the initializer: heatmaps and f_app, and the size head's log size when it has one."""
    hm, f_app = init(roi, obj)
    return hm, f_app, None if init.size_head is None else init.log_size(f_app, obj)


def average_initializers(paths, weights, out_dir: Path) -> Path:
    """Weight averaging of fine-tunes (WiSE-FT, Wortsman et al., CVPR 2022; "model soups", ICML 2022):
    theta = sum_i w_i theta_i over the initializer tensors of stage-1 checkpoints (BatchNorm running
    statistics included) of one config, object list and keypoint set, such as fine-tunes of one start
    and the start itself; the weights are normalised to sum 1. Writes out_dir/stage1.pt (the last
    checkpoint's settings and optimiser state, so `sixd train --stage 2` and `--resume` take it; its
    recipe names the parts and weights) and out_dir/keypoints.json -> the stage1.pt path."""
    paths = [Path(p) for p in paths]
    w = np.asarray(weights, np.float64)
    if len(paths) < 2 or len(w) != len(paths) or not np.all(np.isfinite(w)) or (w < 0).any() or w.sum() <= 0:
        raise SixdError(f"give two or more checkpoints and one weight >= 0 for each (got {len(paths)} checkpoints, "
                        f"weights {list(weights)})")
    w = w / w.sum()
    cks = [load_checkpoint(p) for p in paths]
    first, last = cks[0], cks[-1]

    def obj_ids(ck):
        return [int(o) for o in ck.get("obj_ids", [ck.get("obj_id")])]
    for p, ck in zip(paths, cks):
        if "initializer" not in ck or "model_cfg" not in ck:
            raise SixdError(f"{p} is not a stage-1 or stage-2 checkpoint of `sixd train`")
        if obj_ids(ck) != obj_ids(first) or config_from_dict(ck["model_cfg"]) != config_from_dict(first["model_cfg"]):
            raise SixdError(f"{p} was trained for other objects or with another config than {paths[0]}: "
                            "only fine-tunes of one network can be averaged")
        if not np.allclose(np.asarray(ck["keypoints_3d"]), np.asarray(first["keypoints_3d"]), atol=1e-3):
            raise SixdError(f"{p} has other keypoints than {paths[0]}: only fine-tunes of one network can be averaged")
    _check_same_frozen_part(paths, cks)
    sd = {}
    for k, v in last["initializer"].items():
        if v.is_floating_point():
            sd[k] = sum(float(wi) * ck["initializer"][k].double() for wi, ck in zip(w, cks)).to(v.dtype)
        else:
            sd[k] = v.clone()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    recipe = {**(last.get("recipe") or {}),
              "averaged": {"method": "weight averaging (WiSE-FT)", "weights": [round(float(x), 6) for x in w],
                           "checkpoints": [str(p) for p in paths],
                           "recipes": [source_recipe(ck) for ck in cks]}}
    ids = obj_ids(last)
    kp = np.asarray(last["keypoints_3d"], np.float64).reshape(len(ids), -1, 3)
    (out_dir / "keypoints.json").write_text(json.dumps({str(o): k.round(5).tolist() for o, k in zip(ids, kp)}))
    path = out_dir / "stage1.pt"
    save_checkpoint(path, **{**last, "initializer": sd, "recipe": recipe})
    return path


def frozen_keys(state: dict, n_blocks: int) -> list[str]:
    """The initializer tensors that `_freeze_early` holds fixed: an EfficientNet-Lite backbone's stem
    and first n_blocks blocks (none for other backbones, or n_blocks < 0)."""
    if n_blocks < 0:
        return []
    pre = ("backbone._conv_stem.", "backbone._bn0.") + tuple(f"backbone._blocks.{i}." for i in range(n_blocks))
    return [k for k in state if k.startswith(pre)]


def _check_same_frozen_part(paths, cks) -> None:
    """Fine-tunes of one start share the frozen stem and blocks exactly. They differ when a start was
    imported from a bundle with other data or another seed: the import recalibrates every BatchNorm
    on the run's first batches (same function, other parameters), and averaging two such
    parameterisations is not averaging the networks."""
    n = min(int((ck.get("train_cfg") or {}).get("freeze_blocks", -1)) for ck in cks)
    first = cks[0]["initializer"]
    keys = [k for k in frozen_keys(first, n) if first[k].is_floating_point()]
    for p, ck in zip(paths[1:], cks[1:]):
        bad = [k for k in keys if not torch.allclose(first[k].double(), ck["initializer"][k].double(), atol=1e-6)]
        if bad:
            raise SixdError(f"{p} and {paths[0]} differ in the frozen stem and first {n} blocks ({bad[0]}): they are "
                            "not fine-tunes of one start. A bundle imported with `sixd train --init-from B --lr 0 "
                            "--stage1-iters 1` gets its BatchNorms recalibrated on its data: import it with the same "
                            "data, --seed, --occlude and --min-visib as the fine-tune")


def check_resumable(ck: dict, ids: list[int], cfg: ModelConfig, path: Path) -> None:
    """Refuse to continue a checkpoint made for other objects (BOP ids, in order) or another config."""
    cfg = replace(cfg, n_objects=len(ids))
    if [int(o) for o in ck.get("obj_ids", [ck.get("obj_id")])] != ids:
        raise SixdError(f"{path} was trained for objects {ck.get('obj_ids', [ck.get('obj_id')])}, not {ids}: "
                        "give the same --obj list in the same order, or another --out")
    theirs = config_from_dict(ck["model_cfg"])
    if theirs != cfg:
        diff = [k for k, v in asdict(cfg).items() if asdict(theirs).get(k) != v]
        raise SixdError(f"{path} was trained with config {theirs.name!r}, which differs from {cfg.name!r} in "
                        f"{', '.join(diff)}: give the run's own --config, or another --out")


def stage1(run_dir: Path, data_roots, obj_ids, keypoints_3d: np.ndarray, cfg: ModelConfig,
           tcfg: TrainConfig, metas, progress: Progress | None = None, recipe: dict | None = None,
           init_from: Path | None = None) -> Path:
    """Train the initializer for one object (obj_ids an int, keypoints_3d (N,3), metas a dict) or
    several (lists, keypoints_3d (O,N,3)); writes run_dir/stage1.pt every checkpoint_every
    iterations. init_from: a checkpoint whose matching initializer tensors start the run."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed)
    ids = [int(obj_ids)] if np.isscalar(obj_ids) else [int(o) for o in obj_ids]
    metas = [metas] if isinstance(metas, dict) else list(metas)
    keypoints_3d = np.asarray(keypoints_3d, np.float64).reshape(len(ids), cfg.n_keypoints, 3)
    cfg = replace(cfg, n_objects=len(ids))
    ck_path = run_dir / "stage1.pt"
    init, _ = build(cfg)
    recipe = dict(recipe or {})
    it0, wall0 = 0, 0.0
    ck = load_checkpoint(ck_path) if ck_path.exists() else None
    if ck is None and init_from is not None:
        recipe["init_from_recipe"] = _warm_start(init, init_from, ids, cfg, keypoints_3d)
    elif ck is None and init.load_pretrained():
        recipe["pretrained"] = f"{cfg.backbone} ImageNet ({cfg.backbone.replace('_', '-')}-pytorch-model)"
    if ck is not None:
        check_resumable(ck, ids, cfg, ck_path)
        it0, wall0 = ck["iteration"], ck.get("wall_s", 0.0)
    syms = {o: m.get("symmetries_discrete", []) for o, m in zip(ids, metas)}
    sampler = RoiSampler(load_instances(data_roots, ids, tcfg.min_visib_fract, syms), keypoints_3d, cfg, tcfg,
                         diameters=[m["diameter"] for m in metas])
    rng = np.random.default_rng([tcfg.seed, 1, it0])
    dev = train_device(tcfg.device)
    calib = ([sampler.sample(tcfg.batch_size, rng) for _ in range(BN_CALIBRATION_BATCHES)]
             if ck is None and init_from is not None and Path(init_from).is_dir() else [])
    batches = batch_stream(sampler, tcfg, rng, 1, it0)
    try:
        init, frozen, opt = prepare_training(init, tcfg, recipe, tcfg.train_part)
        if ck is not None:
            init.load_state_dict(ck["initializer"])
            opt.load_state_dict(ck["opt"])
            recipe = resumed_recipe(ck, recipe, tcfg.stage1_iters)
        if calib:
            recalibrate_batchnorm(init, [(torch.from_numpy(b["roi"]).to(dev), torch.from_numpy(b["obj"]).to(dev))
                                         for b in calib], forward=initializer_forward)
        _train_mode(init, frozen)
        t0, total = time.time(), tcfg.stage1_iters
        for it in range(it0, total):
            for g in opt.param_groups:
                g["lr"] = _lr(tcfg.lr, it, total)
            b = to_device(next(batches), dev, ("roi", "obj", "heatmaps", "log_size", "mask"))
            with _autocast(tcfg):
                loss = stage1_loss(init, b["roi"].contiguous(memory_format=torch.channels_last), b["obj"], b, tcfg)
            _optimise(opt, loss)
            _report(run_dir, 1, it + 1, total, loss.item(), opt, wall0 + time.time() - t0, tcfg, progress)
            if (it + 1) % tcfg.checkpoint_every == 0 or it + 1 == total:
                save_checkpoint(ck_path, initializer=init.state_dict(), opt=opt.state_dict(), iteration=it + 1,
                                model_cfg=asdict(cfg), train_cfg=asdict(tcfg), obj_ids=ids,
                                keypoints_3d=keypoints_3d, metas=metas, recipe=recipe,
                                init_from=str(init_from) if init_from else None, wall_s=wall0 + time.time() - t0,
                                n_instances=[len(p) for p in sampler.by_obj])
    finally:
        batches.close()
    return ck_path


def stage1_loss(init, x, obj, b: dict, tcfg: TrainConfig):
    """Heatmap loss + size_weight * size loss on one batch (x (B,3,R,R), obj (B,); b's "heatmaps" and
    "log_size" tensors on x's device); with train_part "size-head" the size loss alone, the frozen
    backbone run without gradients."""
    if tcfg.train_part == "size-head":
        with torch.no_grad():
            f_app = init.backbone((x - init.mean) / init.std)
        return tcfg.size_weight * size_loss(init.log_size(f_app, obj), b["log_size"])
    if tcfg.train_part == "mask-head":
        with torch.no_grad():
            y = init.head[:-1](init.backbone((x - init.mean) / init.std))
        return tcfg.mask_weight * mask_loss(init.own_mask(y, obj), b["mask"])
    hm, _, ls, mask = init.forward_all(x, obj)
    loss = heatmap_loss(hm.float(), b["heatmaps"])
    if ls is not None:
        loss = loss + tcfg.size_weight * size_loss(ls, b["log_size"])
    if mask is not None:
        loss = loss + tcfg.mask_weight * mask_loss(mask, b["mask"])
    return loss


def diffusion_batch(init, sampler: RoiSampler, cfg: ModelConfig, tcfg: TrainConfig, abar: np.ndarray,
                    rng: np.random.Generator, batch: dict | None = None) -> dict:
    """One stage-2 batch: frozen initializer -> MoC -> forward process, on sampler's next batch drawn
    from rng (or the given one). Arrays as torch tensors on tcfg.device (checked by the caller)."""
    dev = torch.device(tcfg.device)
    b = sampler.sample(tcfg.batch_size, rng) if batch is None else batch
    obj = torch.from_numpy(b["obj"]).to(dev)
    with torch.no_grad(), _autocast(tcfg):
        hm, f_app = init(torch.from_numpy(b["roi"]).to(dev), obj)
        hm = hm.float()
    f_app = f_app.float()
    hm = hm.cpu().numpy()
    moc = fit_moc(hm, n_kernels=cfg.n_kernels, n_iter=cfg.moc_iters)
    anchor = torch.from_numpy(heatmap_argmax(hm).astype(np.float32)) if cfg.condition != "none" else None
    m = tcfg.stage2_samples
    d_K, mu = sample_moc(moc, m, rng, clip=cfg.clip)                          # (B,M,N,2)
    eps = d_K - mu
    k = rng.integers(1, cfg.diffusion_steps + 1, size=tcfg.batch_size)
    if tcfg.stage2_last_fraction > 0:       # (the default draws nothing more: the same stream as before)
        k[rng.random(tcfg.batch_size) < tcfg.stage2_last_fraction] = cfg.diffusion_steps
    d0 = np.clip(b["keypoints"], -cfg.clip, cfg.clip)[:, None]                 # (B,1,N,2)
    d_k = forward_sample(d0, mu, eps, abar[k][:, None, None, None])
    d_k = np.clip(d_k, -cfg.clip, cfg.clip).astype(np.float32)
    out = {"d_k": d_k, "k": k.astype(np.float32), "d0": np.broadcast_to(d0, d_k.shape).astype(np.float32)}
    if anchor is not None:
        anchor = anchor.to(dev)
    return {"f_app": f_app, "anchor": anchor, "obj": obj, **to_device(out, dev)}


def _denoiser_from_bundle(den, path: Path, model_cfg: dict, objects) -> dict:
    """Load a pose bundle's denoiser (its graphs mapped back to torch) into den; the bundle must
    serve the same objects (checkpoint_objects) in the same order, with the same keypoints and
    config. -> the recipe it came from."""
    from sixd_export.onnx_import import import_bundle
    theirs, _, src, manifest = import_bundle(path)
    ours = config_from_dict(model_cfg)
    check_bundle_fits(f"bundle {path}", "serves", [o.obj_id for o in manifest.objects],
                      with_added_mask_head(at_roi_size(theirs, ours), ours), [o for o, _, _ in objects], ours)
    _check_bundle_keypoints(path, manifest, [kp for _, kp, _ in objects])
    den.load_state_dict(src.state_dict())
    return {"bundle": str(path), "stage2_iters": (manifest.recipe or {}).get("stage2_iters"),
            **({"roi_size_from": theirs.roi_size} if theirs.roi_size != ours.roi_size else {})}


def stage2(run_dir: Path, data_roots, tcfg: TrainConfig, progress: Progress | None = None,
           step_anchor: bool | None = None, init_from: Path | None = None) -> Path:
    """Train the denoiser on the frozen stage-1 initializer; writes run_dir/stage2.pt.
    step_anchor: the denoiser's d0 prediction starts from the heatmap argmax (networks.Step);
    None: as the stage-1 network's config says (a resumed stage 2 keeps its own).
    init_from: a pose bundle folder whose denoiser starts a new stage 2 (fine-tuning it to this
    run's initializer instead of training it from random weights)."""
    run_dir = Path(run_dir)
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed + 1)
    ck_path = run_dir / "stage2.pt"
    s1 = load_checkpoint(run_dir / "stage1.pt")
    ck = load_checkpoint(ck_path) if ck_path.exists() else None
    model_cfg = dict((ck or s1)["model_cfg"])
    if step_anchor is not None:
        if ck is not None and bool(model_cfg.get("step_anchor", False)) != step_anchor:
            raise SixdError(f"{ck_path} was trained with step_anchor {not step_anchor}: resume it without "
                            "--step-anchor/--no-step-anchor, or remove it to start stage 2 again")
        model_cfg["step_anchor"] = step_anchor
    if ck is not None and ck["train_cfg"].get("stage2_loss", "mse") != tcfg.stage2_loss:
        raise SixdError(f"{ck_path} was trained with the {ck['train_cfg'].get('stage2_loss', 'mse')} loss: resume it "
                        f"with --stage2-loss {ck['train_cfg'].get('stage2_loss', 'mse')}, or remove it to start stage 2 again")
    cfg, init, den = models_from_checkpoint({**s1, "model_cfg": model_cfg})
    dev = train_device(tcfg.device)
    it0, wall0 = 0, 0.0
    objects = checkpoint_objects(s1)
    recipe = dict(s1.get("recipe", s1.get("meta", {}).get("recipe", {})))
    if ck is not None:
        den.load_state_dict(ck["denoiser"])
        it0, wall0 = ck["iteration"], ck.get("wall_s", 0.0)
        recipe = ck.get("recipe", recipe)
    elif init_from is not None:
        recipe["denoiser_init_from"] = _denoiser_from_bundle(den, Path(init_from), model_cfg, objects)
    syms = {o: m.get("symmetries_discrete", []) for o, _, m in objects}
    sampler = RoiSampler(load_instances(data_roots, [o for o, _, _ in objects], tcfg.min_visib_fract, syms),
                         np.stack([kp for _, kp, _ in objects]), cfg, tcfg, diameters=[m["diameter"] for _, _, m in objects])
    abar = cosine_alpha_bar(cfg.diffusion_steps)
    rng = np.random.default_rng([tcfg.seed, 2, it0])
    # one process draws the ROIs and the MoC noise from rng, as before; with workers the ROIs come
    # from the batch processes and the noise from rng
    batches = BatchProcesses(sampler, tcfg.batch_size, tcfg.workers, (tcfg.seed, 2), it0) if tcfg.workers > 1 else None
    try:
        init, den = init.to(dev), den.to(dev)
        opt = torch.optim.AdamW(den.parameters(), lr=tcfg.lr * 0.5, weight_decay=tcfg.weight_decay)
        if ck is not None:
            opt.load_state_dict(ck["opt"])
        den.train()
        t0, total = time.time(), tcfg.stage2_iters
        for it in range(it0, total):
            for g in opt.param_groups:
                g["lr"] = _lr(tcfg.lr * 0.5, it, total)
            bt = diffusion_batch(init, sampler, cfg, tcfg, abar, rng, None if batches is None else next(batches))
            with _autocast(tcfg):
                pred = den(bt["d_k"], bt["k"], bt["f_app"], bt["anchor"], bt["obj"])
            loss = (F.l1_loss if tcfg.stage2_loss == "l1" else F.mse_loss)(pred.float(), bt["d0"])
            _optimise(opt, loss, clip_params=den.parameters())
            _report(run_dir, 2, it + 1, total, loss.item(), opt, wall0 + time.time() - t0, tcfg, progress)
            if (it + 1) % tcfg.checkpoint_every == 0 or it + 1 == total:
                save_checkpoint(ck_path, initializer=init.state_dict(), denoiser=den.state_dict(), opt=opt.state_dict(),
                                iteration=it + 1, model_cfg=model_cfg, train_cfg=asdict(tcfg),
                                stage1_train_cfg=s1["train_cfg"], stage1_iters=s1["iteration"],
                                stage1_wall_s=s1.get("wall_s", 0.0), obj_ids=[o for o, _, _ in objects],
                                keypoints_3d=np.stack([kp for _, kp, _ in objects]), metas=[m for _, _, m in objects],
                                recipe=recipe,
                                init_from=s1.get("init_from"), wall_s=wall0 + time.time() - t0,
                                n_instances=[len(p) for p in sampler.by_obj])
    finally:
        if batches is not None:
            batches.close()
    return ck_path
