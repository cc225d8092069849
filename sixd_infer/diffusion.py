"""The keypoint diffusion maths, stated once for training (torch) and the runtime (numpy).

Forward process of 6D-Diff (Xu et al., CVPR 2024, eq. 3), per keypoint with kernel u of the
Mixture of Cauchy fitted to its heatmap:

    d_k = sqrt(abar_k) d_0 + (1 - sqrt(abar_k)) mu_u + sqrt(1 - abar_k) eps,  eps ~ Cauchy(0, gamma_u)

At k = K (abar_K = 0) this is a sample of the MoC, at k = 0 the ground truth. The denoiser is
parameterised to predict d_0 ("x0"); the reverse process is deterministic DDIM (Song et al.,
ICLR 2021) with the MoC mean term carried along. The functions below use only arithmetic, so
they work on numpy arrays and torch tensors alike.
"""
from __future__ import annotations

import math

import numpy as np

PARAMETERISATION = "x0"
SCHEDULE = "cosine"


def cosine_alpha_bar(n_steps: int, s: float = 0.008) -> np.ndarray:
    """abar_k for k = 0..K, (K+1,) float64; cosine schedule (Nichol & Dhariwal, ICML 2021).

    abar_0 = 1 (ground truth) and abar_K = 0 (pure MoC sample).
    """
    k = np.arange(n_steps + 1, dtype=np.float64)
    f = np.cos((k / n_steps + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    abar[0], abar[-1] = 1.0, 0.0
    return np.clip(abar, 0.0, 1.0)


def schedule_metadata(n_steps: int, clip: float) -> dict:
    """What the model bundle records so the runtime reproduces the training maths."""
    return {"schedule": SCHEDULE, "cosine_s": 0.008, "K": int(n_steps),
            "parameterisation": PARAMETERISATION, "clip": float(clip)}


def forward_sample(d0, mu, eps, abar_k):
    """d_k = sqrt(abar_k) d0 + (1 - sqrt(abar_k)) mu + sqrt(1 - abar_k) eps (6D-Diff eq. 3).

    d0, mu, eps: (..., 2) normalised ROI coords; abar_k broadcastable to (..., 1).
    """
    a = abar_k ** 0.5
    return a * d0 + (1 - a) * mu + (1 - abar_k) ** 0.5 * eps


def ddim_step(d_k, d0_hat, mu, abar_k, abar_prev):
    """Deterministic DDIM update k -> prev under the MoC forward process.

    eps_hat = (d_k - sqrt(abar_k) d0_hat - (1 - sqrt(abar_k)) mu) / sqrt(1 - abar_k)
    d_prev  = forward_sample(d0_hat, mu, eps_hat, abar_prev)
    """
    a = abar_k ** 0.5
    eps_hat = (d_k - a * d0_hat - (1 - a) * mu) / max(1 - float(abar_k), 1e-12) ** 0.5
    return forward_sample(d0_hat, mu, eps_hat, abar_prev)


def ddim_timesteps(n_steps: int, ddim_steps: int) -> list[int]:
    """Decreasing steps K = k_0 > ... > k_{S-1} >= 1 visited by the reverse process."""
    ddim_steps = max(1, min(int(ddim_steps), n_steps))
    ks = np.linspace(n_steps, 0, ddim_steps + 1)[:-1]
    return [int(round(k)) for k in ks]


def ddim_sample(step_fn, d_K: np.ndarray, mu: np.ndarray, abar: np.ndarray, ddim_steps: int,
                clip: float) -> np.ndarray:
    """Run the reverse process from the MoC samples to d_0.

    step_fn(d_k (B,M,N,2) float32, k (B,) float32) -> d0_hat (B,M,N,2).
    d_K, mu: (B,M,N,2) sampled positions and the means of their kernels. Returns (B,M,N,2).
    """
    n_steps = len(abar) - 1
    ks = ddim_timesteps(n_steps, ddim_steps)
    d = d_K.astype(np.float32)
    for i, k in enumerate(ks):
        k_prev = ks[i + 1] if i + 1 < len(ks) else 0
        kk = np.full((d.shape[0],), k, dtype=np.float32)
        d0_hat = np.clip(step_fn(d, kk), -clip, clip)
        if k_prev == 0:
            return d0_hat.astype(np.float32)
        d = np.clip(ddim_step(d, d0_hat, mu, abar[k], abar[k_prev]), -clip, clip).astype(np.float32)
    return d
