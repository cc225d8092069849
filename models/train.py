"""The two training stages of 6D-Diff, with checkpoints and resume.

Stage 1: the initializer, L2 to Gaussian ground-truth heatmaps (paper Sec. 3.2).
Stage 2: the denoiser on the frozen initializer's heatmaps: MoC fit per keypoint, the MoC
forward process (sixd_infer.diffusion.forward_sample), loss ||M_diff(d_k, f_app, k) - d_0||^2
(x0 parameterisation of the paper's L_diff, Sec. 3.4).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.nn import functional as F

from sixd_infer.diffusion import cosine_alpha_bar, forward_sample
from sixd_infer.moc import fit_moc, heatmap_argmax, sample_moc

from .config import ModelConfig, TrainConfig, config_from_dict
from .datasets import RoiSampler, load_instances
from .networks import build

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


def load_checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


def models_from_checkpoint(ck: dict):
    """(cfg, initializer, denoiser) in eval mode from a stage-1 or stage-2 checkpoint."""
    cfg = config_from_dict(ck["model_cfg"])
    init, den = build(cfg)
    init.load_state_dict(ck["initializer"])
    if "denoiser" in ck:
        den.load_state_dict(ck["denoiser"])
    return cfg, init.eval(), den.eval()


def stage1(run_dir: Path, data_roots, obj_id: int, keypoints_3d: np.ndarray, cfg: ModelConfig,
           tcfg: TrainConfig, meta: dict, progress: Progress | None = None) -> Path:
    """Train the initializer; writes run_dir/stage1.pt every checkpoint_every iterations."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed)
    ck_path = run_dir / "stage1.pt"
    init, _ = build(cfg)
    opt = torch.optim.AdamW(init.parameters(), lr=tcfg.lr, weight_decay=tcfg.weight_decay)
    it0, wall0 = 0, 0.0
    if ck_path.exists():
        ck = load_checkpoint(ck_path)
        init.load_state_dict(ck["initializer"])
        opt.load_state_dict(ck["opt"])
        it0, wall0 = ck["iteration"], ck.get("wall_s", 0.0)
    sampler = RoiSampler(load_instances(data_roots, obj_id, tcfg.min_visib_fract), keypoints_3d, cfg, tcfg)
    rng = np.random.default_rng([tcfg.seed, 1, it0])
    init.train()
    t0, total = time.time(), tcfg.stage1_iters
    for it in range(it0, total):
        for g in opt.param_groups:
            g["lr"] = _lr(tcfg.lr, it, total)
        b = sampler.sample(tcfg.batch_size, rng)
        hm, _ = init(torch.from_numpy(b["roi"]))
        loss = heatmap_loss(hm, torch.from_numpy(b["heatmaps"]))
        _optimise(opt, loss)
        _report(run_dir, 1, it + 1, total, loss.item(), opt, wall0 + time.time() - t0, tcfg, progress)
        if (it + 1) % tcfg.checkpoint_every == 0 or it + 1 == total:
            save_checkpoint(ck_path, initializer=init.state_dict(), opt=opt.state_dict(), iteration=it + 1,
                            model_cfg=asdict(cfg), train_cfg=asdict(tcfg), obj_id=obj_id,
                            keypoints_3d=keypoints_3d, meta=meta, wall_s=wall0 + time.time() - t0,
                            n_instances=len(sampler.inst))
    return ck_path


def diffusion_batch(init, sampler: RoiSampler, cfg: ModelConfig, tcfg: TrainConfig, abar: np.ndarray,
                    rng: np.random.Generator) -> dict:
    """One stage-2 batch: frozen initializer -> MoC -> forward process. Arrays as torch tensors."""
    b = sampler.sample(tcfg.batch_size, rng)
    with torch.no_grad():
        hm, f_app = init(torch.from_numpy(b["roi"]))
    hm = hm.numpy()
    moc = fit_moc(hm, n_kernels=cfg.n_kernels, n_iter=cfg.moc_iters)
    anchor = torch.from_numpy(heatmap_argmax(hm).astype(np.float32)) if cfg.condition != "none" else None
    m = tcfg.stage2_samples
    d_K, mu = sample_moc(moc, m, rng, clip=cfg.clip)                          # (B,M,N,2)
    eps = d_K - mu
    k = rng.integers(1, cfg.diffusion_steps + 1, size=tcfg.batch_size)
    d0 = np.clip(b["keypoints"], -cfg.clip, cfg.clip)[:, None]                 # (B,1,N,2)
    d_k = forward_sample(d0, mu, eps, abar[k][:, None, None, None])
    d_k = np.clip(d_k, -cfg.clip, cfg.clip).astype(np.float32)
    return {"f_app": f_app, "anchor": anchor, "d_k": torch.from_numpy(d_k), "k": torch.from_numpy(k.astype(np.float32)),
            "d0": torch.from_numpy(np.broadcast_to(d0, d_k.shape).astype(np.float32))}


def stage2(run_dir: Path, data_roots, tcfg: TrainConfig, progress: Progress | None = None) -> Path:
    """Train the denoiser on the frozen stage-1 initializer; writes run_dir/stage2.pt."""
    run_dir = Path(run_dir)
    torch.set_num_threads(tcfg.threads)
    torch.manual_seed(tcfg.seed + 1)
    ck_path = run_dir / "stage2.pt"
    s1 = load_checkpoint(run_dir / "stage1.pt")
    cfg, init, den = models_from_checkpoint(s1)
    opt = torch.optim.AdamW(den.parameters(), lr=tcfg.lr * 0.5, weight_decay=tcfg.weight_decay)
    it0, wall0 = 0, 0.0
    if ck_path.exists():
        ck = load_checkpoint(ck_path)
        den.load_state_dict(ck["denoiser"])
        opt.load_state_dict(ck["opt"])
        it0, wall0 = ck["iteration"], ck.get("wall_s", 0.0)
    sampler = RoiSampler(load_instances(data_roots, s1["obj_id"], tcfg.min_visib_fract), s1["keypoints_3d"],
                         cfg, tcfg)
    abar = cosine_alpha_bar(cfg.diffusion_steps)
    rng = np.random.default_rng([tcfg.seed, 2, it0])
    den.train()
    t0, total = time.time(), tcfg.stage2_iters
    for it in range(it0, total):
        for g in opt.param_groups:
            g["lr"] = _lr(tcfg.lr * 0.5, it, total)
        bt = diffusion_batch(init, sampler, cfg, tcfg, abar, rng)
        pred = den(bt["d_k"], bt["k"], bt["f_app"], bt["anchor"])
        loss = F.mse_loss(pred, bt["d0"])
        _optimise(opt, loss, clip_params=den.parameters())
        _report(run_dir, 2, it + 1, total, loss.item(), opt, wall0 + time.time() - t0, tcfg, progress)
        if (it + 1) % tcfg.checkpoint_every == 0 or it + 1 == total:
            save_checkpoint(ck_path, initializer=init.state_dict(), denoiser=den.state_dict(), opt=opt.state_dict(),
                            iteration=it + 1, model_cfg=s1["model_cfg"], train_cfg=asdict(tcfg),
                            stage1_train_cfg=s1["train_cfg"], stage1_iters=s1["iteration"],
                            stage1_wall_s=s1.get("wall_s", 0.0), obj_id=s1["obj_id"],
                            keypoints_3d=s1["keypoints_3d"], meta=s1["meta"], wall_s=wall0 + time.time() - t0,
                            n_instances=len(sampler.inst))
    return ck_path
