"""Mixture of Cauchy (MoC) model of keypoint heatmaps (6D-Diff, Xu et al., CVPR 2024).

numpy only: used by the torch training (stage 2 forward process) and by the torch-free runtime.
Everything is vectorised over the batch B and the keypoints N; there is no Python loop over heatmaps.

Coordinates are normalised ROI coordinates (u first), ROI extent [-1, 1]; an h x w heatmap has cell
(row i, col j) centred at n = ((j + 0.5)/w*2 - 1, (i + 0.5)/h*2 - 1) (docs/CONVENTIONS.md).

Kernel: isotropic bivariate Cauchy = multivariate t with nu = 1, d = 2, scale matrix gamma^2 I:
    p(x | mu, gamma) = gamma / (2 pi (|x - mu|^2 + gamma^2)^(3/2)).
Its radius R = |x - mu| has P(R <= r) = 1 - gamma / sqrt(r^2 + gamma^2), so median(R) = sqrt(3) gamma;
each coordinate is a 1D Cauchy(mu_c, gamma) (median absolute deviation gamma).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sixd_infer.errors import SixdError

__all__ = ["MoC", "fit_moc", "sample_moc", "sample_kernels", "cauchy2d_noise", "cauchy2d_logpdf",
           "moc_logpdf", "moc_mode", "heatmap_argmax", "cell_centres"]

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass
class MoC:
    """A Mixture of Cauchy per keypoint heatmap.

    pi:    (B, N, U) float32 kernel weights, summing to 1 over U (fit_moc sorts them descending).
    mu:    (B, N, U, 2) float32 kernel centres, normalised ROI coords (u first).
    gamma: (B, N, U) float32 kernel scales (> 0), normalised ROI units.
    """

    pi: np.ndarray
    mu: np.ndarray
    gamma: np.ndarray


def cell_centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cell-centre coordinates: (x (w,), y (h,)) float64, x_j = (j+0.5)/w*2-1."""
    return (np.arange(w) + 0.5) / w * 2.0 - 1.0, (np.arange(h) + 0.5) / h * 2.0 - 1.0


def cauchy2d_logpdf(x: np.ndarray, mu: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """log p(x | mu, gamma) of the isotropic bivariate Cauchy; x, mu (..., 2), gamma (...) -> (...).

    log p = log gamma - log(2 pi) - 3/2 log(|x - mu|^2 + gamma^2)   (t density, nu = 1, d = 2).
    """
    x, mu, gamma = np.asarray(x), np.asarray(mu), np.asarray(gamma)
    r2 = np.sum((x - mu) ** 2, axis=-1)
    return np.log(gamma) - _LOG_2PI - 1.5 * np.log(r2 + gamma ** 2)


def moc_logpdf(moc: MoC, x: np.ndarray) -> np.ndarray:
    """Mixture log-density log sum_u pi_u p(x | mu_u, gamma_u).

    x: (B, N, 2) -> (B, N), or (B, m, N, 2) -> (B, m, N). Float64.
    """
    x = np.asarray(x, dtype=np.float64)
    pi, mu, gamma = (np.asarray(a, dtype=np.float64) for a in (moc.pi, moc.mu, moc.gamma))
    if x.ndim == 4:
        pi, mu, gamma = pi[:, None], mu[:, None], gamma[:, None]
    with np.errstate(divide="ignore"):
        lp = np.log(pi) + cauchy2d_logpdf(x[..., None, :], mu, gamma)          # (..., U)
    top = lp.max(axis=-1, keepdims=True)
    return (top + np.log(np.exp(lp - top).sum(axis=-1, keepdims=True)))[..., 0]


def moc_mode(moc: MoC, refine: int = 10, start: str = "density") -> np.ndarray:
    """Point estimate per keypoint from the MoC: (B, N, 2) float32 (the "no diffusion" variant).

    start="weight": the mean of the highest-weight kernel; start="density": the kernel mean at which the
    mixture density is highest. Then `refine` fixed-point ascent steps towards the mixture's mode,
        x <- sum_u c_u(x) mu_u / sum_u c_u(x),   c_u(x) = pi_u p_u(x) / (gamma_u^2 + |x - mu_u|^2),
    i.e. grad p(x) = 0 rearranged: mean shift (Comaniciu & Meer, PAMI 2002); each kernel is convex in
    |x - mu_u|^2, so every step is a minorise-maximise step and p(x) never decreases.
    refine=0, start="weight" is the plain highest-weight kernel mean. (With U > 1 kernels fitted to one peak, EM spreads them around it,
    so the heaviest kernel alone can sit about half a cell off; the mixture mode does not.)
    """
    pi, mu, gamma = (np.asarray(v, dtype=np.float64) for v in (moc.pi, moc.mu, moc.gamma))
    g2 = gamma ** 2
    if start == "weight":
        u = np.argmax(pi, axis=-1)
    elif start == "density":
        r2 = ((mu[..., :, None, :] - mu[..., None, :, :]) ** 2).sum(-1)           # (B, N, U, U)
        dens = (pi * gamma)[..., None, :] * (r2 + g2[..., None, :]) ** -1.5
        u = np.argmax(dens.sum(-1), axis=-1)
    else:
        raise SixdError(f"moc_mode start must be 'weight' or 'density', got {start!r}")
    x = np.take_along_axis(mu, u[..., None, None], axis=-2)[..., 0, :]          # (B, N, 2)
    for _ in range(int(refine)):
        q = g2 + ((x[..., None, :] - mu) ** 2).sum(-1)                          # (B, N, U)
        wgt = pi * gamma * q ** -2.5                                             # pi_u p_u(x) / q (x 2pi)
        x = (wgt[..., None] * mu).sum(-2) / np.maximum(wgt.sum(-1), 1e-300)[..., None]
    return x.astype(np.float32)


# --------------------------------------------------------------------------------------------- fit
def _normalise(heatmaps: np.ndarray) -> tuple[np.ndarray, int, int, int, int]:
    """Heatmaps (B, N, h, w) -> weights a (B*N, h*w) float32, clamped >= 0, summing to 1.

    Non-finite values count as 0; an all-zero heatmap becomes uniform.
    """
    hm = np.asarray(heatmaps)
    if hm.ndim != 4 or hm.shape[2] < 1 or hm.shape[3] < 1:
        raise SixdError(f"heatmaps must have shape (B, N, h, w), got {hm.shape}; pass one map per keypoint")
    B, N, h, w = hm.shape
    a = np.fmax(hm.reshape(B * N, h * w), 0.0, dtype=np.float32)               # NaN -> 0
    tot = a.sum(axis=1, dtype=np.float64)
    bad = ~np.isfinite(tot)
    if bad.any():                                                               # +inf entries (or overflow)
        sub = a[bad]
        sub[~np.isfinite(sub)] = 0.0
        a[bad] = sub
        tot[bad] = sub.sum(axis=1, dtype=np.float64)
    zero = tot <= 1e-30
    if zero.any():
        a[zero] = 1.0
        tot[zero] = h * w
    a *= (1.0 / tot).astype(np.float32)[:, None]
    return a, B, N, h, w


def _compress(a: np.ndarray, h: int, w: int, n_cells: int, n_coarse: int, tile: int):
    """Weighted point set per heatmap: every cell of the heaviest tile x tile tiles (about n_cells cells),
    plus, per block of an n_coarse x n_coarse grid, the mass of its other tiles as one point at their
    centroid, carrying their spread (mass, first and second moments of each block preserved).

    a: (M, h*w) weights summing to 1 -> x, y (M, P) float32 coords, wts (M, P) float32 summing to 1,
    v (M, P) float32 mean squared distance of a point's mass from the point (cells: (du^2 + dv^2)/12),
    peak (M, P) float32: a cell's weight where it is a local maximum of the heatmap, else 0.
    """
    M = a.shape[0]
    t = max(1, min(tile, h, w))
    th, tw = -(-h // t), -(-w // t)
    cb = max(1, -(-max(th, tw) // n_coarse))                                    # tiles per block side
    ch, cw = -(-th // cb), -(-tw // cb)
    th, tw = ch * cb, cw * cb
    H, W = th * t, tw * t
    a3 = a.reshape(M, h, w)
    if (H, W) != (h, w):                                                        # zero padding
        a3 = np.pad(a3, ((0, 0), (0, H - h), (0, W - w)))
    xs, ys = (np.arange(W) + 0.5) / w * 2.0 - 1.0, (np.arange(H) + 0.5) / h * 2.0 - 1.0     # padded grid
    v_cell = ((2.0 / w) ** 2 + (2.0 / h) ** 2) / 12.0
    # per-tile moments [sum a, sum a x, sum a y, sum a |x|^2] as two matmuls over the heatmap:
    # q[m, ti, r, tj, :] = sum_{c in tile tj} a [1, x_c, x_c^2]
    # mom[m, ti, :, tj, :] = sum_{r in tile ti} [1, y_r, y_r^2] q
    wx = np.zeros((W, tw, 3))
    wx[np.arange(W), np.arange(W) // t] = np.stack([np.ones(W), xs, xs ** 2], 1)
    wy = np.stack([np.ones(H), ys, ys ** 2], 0).reshape(3, th, t).transpose(1, 0, 2)   # (th, 3, t)
    # (one small matmul per heatmap, not one big one: BLAS keeps it single-threaded, which is faster here)
    q = np.matmul(a3, wx.reshape(W, tw * 3).astype(np.float32)).reshape(M, th, t, tw * 3)
    mom = np.matmul(wy.astype(np.float32), q).reshape(M, th, 3, tw, 3)
    tm = mom[:, :, 0, :, 0]                                                     # tile masses (M, th, tw)
    tmom = np.stack([tm, mom[:, :, 0, :, 1], mom[:, :, 1, :, 0], mom[:, :, 0, :, 2] + mom[:, :, 2, :, 0]])

    T = th * tw
    k = max(1, min(n_cells // (t * t), T))
    sel = np.argpartition(-tm.reshape(M, T), k - 1, axis=1)[:, :k]               # (M, k) heaviest tiles
    si, sj = np.divmod(sel, tw)
    rows = np.arange(M)[:, None]
    rr = np.clip(si[:, :, None] * t - 1 + np.arange(t + 2), 0, H - 1)           # tile + 1-cell halo
    cc = np.clip(sj[:, :, None] * t - 1 + np.arange(t + 2), 0, W - 1)
    win = a3[rows[:, :, None, None], rr[:, :, :, None], cc[:, :, None, :]]       # (M, k, t+2, t+2)
    fa = win[..., 1:-1, 1:-1]                                                   # (M, k, t, t)
    fx = np.broadcast_to(xs[sj[:, :, None, None] * t + np.arange(t)], fa.shape)
    fy = np.broadcast_to(ys[si[:, :, None, None] * t + np.arange(t)[:, None]], fa.shape)

    keep = np.ones((M, T), dtype=np.float32)
    keep[rows, sel] = 0.0
    tmom *= keep.reshape(M, th, tw)

    # sums over each block's unselected tiles, as pooling matmuls: (4, M, th, tw) -> (4, M, ch*cw)
    ph = np.kron(np.eye(ch), np.ones((1, cb))).astype(np.float32)               # (ch, th)
    pw = np.kron(np.eye(cw), np.ones((1, cb))).T.astype(np.float32)             # (tw, cw)
    rm, rmx, rmy, rmr = (ph @ tmom @ pw).reshape(4, M, ch * cw).astype(np.float64)
    bx = (np.arange(cw) + 0.5) * (cb * t) / w * 2.0 - 1.0                      # block centres (no mass)
    by = (np.arange(ch) + 0.5) * (cb * t) / h * 2.0 - 1.0
    ok = rm > 1e-12
    safe = np.where(ok, rm, 1.0)
    cx = np.where(ok, rmx / safe, np.tile(bx, ch))
    cy = np.where(ok, rmy / safe, np.repeat(by, cw))
    cv = np.where(ok, np.maximum(rmr / safe - cx ** 2 - cy ** 2, 0.0), 0.0) + v_cell

    n_f = k * t * t
    x = np.concatenate([fx.reshape(M, n_f), cx], axis=1).astype(np.float32)
    y = np.concatenate([fy.reshape(M, n_f), cy], axis=1).astype(np.float32)
    v = np.concatenate([np.full((M, n_f), v_cell), cv], axis=1).astype(np.float32)
    wts = np.concatenate([fa.reshape(M, n_f), np.where(ok, rm, 0.0).astype(np.float32)], axis=1)
    wts /= wts.sum(axis=1, keepdims=True)
    peak = np.concatenate([(fa * _is_peak(win)).reshape(M, n_f), np.zeros((M, ch * cw), np.float32)], axis=1)
    return x, y, wts, v, peak


def _is_peak(win: np.ndarray) -> np.ndarray:
    """Local maxima: (..., r+2, c+2) window with a 1-cell halo -> (..., r, c) bool, value >= its 8 neighbours."""
    r, c = win.shape[-2] - 2, win.shape[-1] - 2
    mid = win[..., 1:-1, 1:-1]
    out = np.ones(mid.shape, dtype=bool)
    for di in range(3):
        for dj in range(3):
            if (di, dj) != (1, 1):
                out &= mid >= win[..., di:di + r, dj:dj + c]
    return out


def _init_kernels(x, y, peak, U: int, cell: float, peak_rel: float):
    """Deterministic initial centres and scales (no RNG): (mu (M, U, 2) float64, gamma (M, U) float64).

    Centres: greedy picks among the heatmap's local maxima (peak > 0), by value with soft non-maximum
    suppression, score_i = peak_i * prod_{v<u} (1 - exp(-|x_i - c_v|^2 / (2 (2 cells)^2))), keeping
    picks with score >= peak_rel * the highest peak (ties -> lowest index). Kernels left over are placed
    concentric on the picks, round-robin, each with 1.5 x the scale of the previous one at that centre
    (first: 1 cell): a single peak starts as a scale mixture centred on it, not as a ring around it.
    x, y (M or 1, P), peak (M, P).
    """
    M = peak.shape[0]
    score = peak.astype(np.float32)                                             # a copy
    rows = np.arange(M)
    xr = np.zeros(M, dtype=np.intp) if x.shape[0] == 1 else rows
    top = score.max(axis=1)
    picks = np.empty((M, U, 2))
    nv = np.zeros(M, dtype=np.intp)                                             # valid picks so far
    k = np.float32(-0.5 / (2.0 * cell) ** 2)
    for u in range(U):
        i = np.argmax(score, axis=1)
        best = score[rows, i]
        ok = ((best >= peak_rel * top) & (best > 0) & (nv == u)) | (u == 0)     # the first pick always counts
        cx, cy = x[xr, i].astype(np.float64), y[xr, i].astype(np.float64)
        picks[:, u, 0], picks[:, u, 1] = cx, cy
        nv += ok
        if u + 1 < U:
            d2 = np.square(x - cx[:, None].astype(np.float32))
            d2 += np.square(y - cy[:, None].astype(np.float32))
            d2 *= k
            score *= -np.expm1(d2)
    uu = np.arange(U)[None, :]
    q = uu - nv[:, None]
    src = np.where(q < 0, uu, q % nv[:, None])                                   # (M, U) which pick
    rank = np.where(q < 0, 0, 1 + q // nv[:, None])                              # how many before it there
    mu = np.take_along_axis(picks, src[..., None], axis=1)
    return mu, cell * 1.5 ** rank


def _em(R4, wts, mu, g2, pi, n_iter: int, g_lo: float, g_hi: float, floor: float, buf) -> None:
    """n_iter weighted EM iterations for one chunk of heatmaps; mu (Mc,U,2), g2 (Mc,U), pi (Mc,U) in place.

    R4 (Mc or 1, 4, P) float32 rows [x, y, |x|^2 + v, 1]; wts (Mc, P) summing to 1; buf: work arrays
    (T, Q (>= Mc, U, P), den (>= Mc, 1, P), R4d (>= Mc, 4, P)) float32, reused (no large allocations).
    """
    Mc, U = pi.shape
    T, Q, den, R4d = (b[:Mc] for b in buf)
    L = np.empty((Mc, U, 4), dtype=np.float32)
    L[..., 2] = 1.0
    lo2, hi2 = g_lo ** 2, g_hi ** 2
    wts = wts[:, None, :]
    for _ in range(n_iter):
        # E-step. s_ui = |x_i - mu_u|^2 + v_i + gamma_u^2
        #              = [-2 mu_u, 1, |mu_u|^2 + gamma_u^2] . [x_i, |x_i|^2 + v_i, 1]
        L[..., :2] = -2.0 * mu
        L[..., 3] = (mu * mu).sum(-1) + g2
        np.matmul(L, R4, out=T)                                                 # s          (Mc, U, P)
        if floor:
            np.maximum(T, floor, out=T)
        np.reciprocal(T, out=T)                                                 # 1/s
        np.sqrt(T, out=Q)
        Q *= T                                                                  # s^-3/2
        c = (pi * np.sqrt(g2)).astype(np.float32)                               # pi_u p_u(x_i) = c_u Q_ui / (2 pi)
        np.matmul(c[:, None, :], Q, out=den)                                    # sum_u       (Mc, 1, P)
        np.divide(wts, den, out=den)                                            # a_i / sum_u pi_u p_u(x_i)
        sR = np.matmul(Q, den.transpose(0, 2, 1))[..., 0] * c                   # sum_i a_i r_iu
        T *= Q                                                                  # s^-5/2 ∝ r_iu w_iu / a_i
        np.multiply(R4, den, out=R4d)
        S = np.matmul(R4d, T.transpose(0, 2, 1)).astype(np.float64)            # (Mc, 4, U)
        S *= (3.0 * g2 * c)[:, None, :]                                         # sum_i a r w [x, y, |x|^2+v, 1]
        # M-step (float64, (Mc, U))
        sR = sR.astype(np.float64)
        sw = S[:, 3]
        live = sw > 1e-30
        mu[...] = np.where(live[..., None], (S[:, :2] / np.where(live, sw, 1.0)[:, None]).transpose(0, 2, 1), mu)
        var = (S[:, 2] - sw * (mu * mu).sum(-1)) / (2.0 * np.maximum(sR, 1e-300))
        g2[...] = np.where(live, np.clip(var, lo2, hi2), g2)
        pi[...] = sR / sR.sum(axis=1, keepdims=True)


def fit_moc(heatmaps: np.ndarray, n_kernels: int = 9, n_iter: int = 20, min_gamma: float | None = None,
            max_gamma: float = 2.0, n_cells: int | None = 128, n_coarse: int = 8, tile: int = 4,
            peak_rel: float = 0.1, chunk: int = 64) -> MoC:
    """Fit a U-kernel Mixture of Cauchy to each heatmap by weighted EM.

    heatmaps: (B, N, h, w), any float; clamped >= 0 (NaN/inf -> 0) and normalised to sum 1, giving
    weights a_i on the cell centres x_i (all-zero -> uniform). Returns MoC with pi (B,N,U), mu (B,N,U,2),
    gamma (B,N,U), float32, kernels sorted by descending pi. Deterministic (no RNG) and per-heatmap
    independent (a heatmap's fit does not depend on the rest of the batch).

    EM for t mixtures via the latent scale (Peel & McLachlan, "Robust mixture modelling using the t
    distribution", Stat. Comput. 10:339-348, 2000), here nu = 1, d = 2, scale gamma_u^2 I:
      E: r_iu ∝ pi_u p_u(x_i),
         w_iu = (nu + d) / (nu + |x_i - mu_u|^2 / gamma_u^2) = 3 gamma_u^2 / (gamma_u^2 + |x_i - mu_u|^2)
      M: mu_u = Σ a r w x / Σ a r w,  gamma_u^2 = Σ a r w |x - mu_u|^2 / (2 Σ a r),  pi_u = Σ a r.
    Init (_init_kernels): centres on the heatmap's local maxima down to peak_rel x the highest (refined to
    the sub-cell peak), the other kernels concentric on them with growing scales; pi = 1/U. gamma is
    clamped to [min_gamma, max_gamma]; min_gamma defaults to a quarter of the smaller cell side.

    Cells are squares, not points: |x_i - mu|^2 is its average over the cell, |x_i - mu|^2 + v_i with
    v_i = (du^2 + dv^2)/12 (du, dv: cell size), in the density and the M-step alike, so the iteration is
    an exact EM (minorise-maximise) step for  sum_i a_i log sum_u pi_u gamma_u / (2 pi (|x_i - mu_u|^2 +
    v_i + gamma_u^2)^(3/2)) and never decreases it; it keeps kernels from collapsing onto single cells.

    Work cap: unless n_cells is None, EM runs on every cell of the heaviest tile x tile tiles (about
    n_cells cells) plus, per block of an n_coarse x n_coarse grid, one point carrying the mass, centroid
    and spread (v) of the block's other tiles - when that is fewer points than h*w. chunk heatmaps are
    processed at a time (cache size; does not change the result).
    """
    U = int(n_kernels)
    if U < 1 or n_iter < 0:
        raise SixdError(f"n_kernels must be >= 1 and n_iter >= 0, got {n_kernels}, {n_iter}")
    a, B, N, h, w = _normalise(heatmaps)
    M, hw = a.shape
    cell = 2.0 / max(h, w)
    g_lo = 0.25 * cell if min_gamma is None else float(min_gamma)
    g_hi = max(float(max_gamma), g_lo)

    t = max(1, min(tile, h, w))
    n_pts = max(1, int(n_cells or 0) // (t * t)) * t * t + min(n_coarse, -(-h // t)) * min(n_coarse, -(-w // t))
    if n_cells is not None and hw > n_pts:
        x, y, wts, v, peak = _compress(a, h, w, int(n_cells), int(n_coarse), t)
    else:
        xs, ys = cell_centres(h, w)
        x = np.broadcast_to(xs[None, :], (h, w)).reshape(1, hw).astype(np.float32)
        y = np.broadcast_to(ys[:, None], (h, w)).reshape(1, hw).astype(np.float32)
        wts = a
        v = np.float32(((2.0 / w) ** 2 + (2.0 / h) ** 2) / 12.0)
        a3 = a.reshape(M, h, w)
        peak = (a * _is_peak(np.pad(a3, ((0, 0), (1, 1), (1, 1)), mode="edge")).reshape(M, hw))
    mu, gamma0 = _init_kernels(x, y, peak, U, cell, float(peak_rel))            # (M, U, 2), (M, U)
    ci = np.clip(np.round((mu[..., 1] + 1.0) * (h / 2.0) - 0.5), 0, h - 1).astype(np.intp)
    cj = np.clip(np.round((mu[..., 0] + 1.0) * (w / 2.0) - 0.5), 0, w - 1).astype(np.intp)
    ox, oy, _ = _subcell(a.reshape(M, h, w), ci, cj)                            # start on the sub-cell peak
    mu[..., 0] += ox * (2.0 / w)
    mu[..., 1] += oy * (2.0 / h)
    if x.shape[0] == M:                                                          # coordinates relative to the
        c0 = mu[:, :1, :].copy()                                                 # first pick (float32 accuracy)
        x = x - c0[:, :, 0].astype(np.float32)
        y = y - c0[:, :, 1].astype(np.float32)
        mu -= c0
    else:
        c0 = np.zeros((M, 1, 2))
    R4 = np.stack([x, y, x * x + y * y + v, np.ones_like(x)], axis=1)           # (M or 1, 4, P)
    g2 = np.clip(gamma0, g_lo, g_hi) ** 2
    pi = np.full((M, U), 1.0 / U)
    shared = x.shape[0] == 1
    vmin = float(np.min(v))
    floor = 0.0 if vmin + g_lo ** 2 > 1e-4 else 0.5 * (vmin + g_lo ** 2)        # float32 rounding guard
    step = max(1, min(int(chunk), M))
    P = R4.shape[2]
    buf = (np.empty((step, U, P), np.float32), np.empty((step, U, P), np.float32),
           np.empty((step, 1, P), np.float32), np.empty((step, 4, P), np.float32))
    for i in range(0, M, step):
        sl = slice(i, i + step)
        _em(R4 if shared else R4[sl], wts[sl], mu[sl], g2[sl], pi[sl], int(n_iter), g_lo, g_hi, floor, buf)
    mu += c0

    pi = pi / pi.sum(axis=1, keepdims=True)
    order = np.argsort(-pi, axis=1, kind="stable")
    pi = np.take_along_axis(pi, order, axis=1)
    gamma = np.sqrt(np.take_along_axis(g2, order, axis=1))
    mu = np.take_along_axis(mu, order[..., None], axis=1)
    return MoC(pi=pi.reshape(B, N, U).astype(np.float32), mu=mu.reshape(B, N, U, 2).astype(np.float32),
               gamma=np.clip(gamma, g_lo, g_hi).reshape(B, N, U).astype(np.float32))


# ---------------------------------------------------------------------------------------- sampling
def sample_kernels(moc: MoC, m: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample set and keypoint draw a kernel u ~ pi (one rng.random((B, m, N)) call).

    -> (u (B, m, N) int64, mu_sel (B, m, N, 2) float64, gamma_sel (B, m, N) float64).
    """
    pi = np.asarray(moc.pi, dtype=np.float64)
    B, N, U = pi.shape
    cdf = np.cumsum(pi, axis=-1)
    cdf /= cdf[..., -1:]
    r = rng.random((B, m, N))
    u = np.minimum((r[..., None] >= cdf[:, None]).sum(axis=-1), U - 1)
    bi, ni = np.arange(B)[:, None, None], np.arange(N)[None, None, :]
    return u, np.asarray(moc.mu, dtype=np.float64)[bi, ni, u], np.asarray(moc.gamma, dtype=np.float64)[bi, ni, u]


def cauchy2d_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard isotropic bivariate Cauchy samples z / |w|, z ~ N(0, I2), w ~ N(0, 1): shape + (2,) float64.

    (A multivariate t with nu = 1 is a Gaussian divided by sqrt(chi^2_1); draws normal(shape+(2,)) then
    normal(shape).)
    """
    z = rng.standard_normal(tuple(shape) + (2,))
    w = np.abs(rng.standard_normal(tuple(shape)))
    return z / np.maximum(w, 1e-300)[..., None]


def sample_moc(moc: MoC, m: int, rng: np.random.Generator, clip: float | None = 1.5
               ) -> tuple[np.ndarray, np.ndarray]:
    """m sample sets from the MoC: d = mu_u + gamma_u * z / |w| with u ~ pi per keypoint.

    -> (d (B, m, N, 2) float32 clipped to [-clip, clip] (clip=None: no clipping),
        mu_sel (B, m, N, 2) float32, the chosen kernel means). Reproducible for a seeded rng:
    draws sample_kernels then cauchy2d_noise((B, m, N)).
    """
    _, mu_sel, g_sel = sample_kernels(moc, int(m), rng)
    d = mu_sel + g_sel[..., None] * cauchy2d_noise(rng, g_sel.shape)
    if clip is not None:
        d = np.clip(d, -clip, clip)
    return d.astype(np.float32), mu_sel.astype(np.float32)


# ------------------------------------------------------------------------------------------ argmax
def _subcell(a3: np.ndarray, i: np.ndarray, j: np.ndarray):
    """Sub-cell peak offsets at cells (i, j): a3 (M, h, w) >= 0, i, j int (M, ...) -> (ox, oy, value), cells.

    Per axis, the vertex of the parabola through the logs of the cell and its two neighbours (exact for
    a Gaussian blob), clipped to +-0.5 cell; where a value is <= 0 or the cell is on the border, the
    weighted centroid of the (available) three values.
    """
    M, h, w = a3.shape
    rows = np.arange(M).reshape((M,) + (1,) * (i.ndim - 1))

    def refine(f0, fm, fp, has_m, has_p):
        fm, fp = np.where(has_m, fm, 0.0), np.where(has_p, fp, 0.0)
        tot = fm + f0 + fp
        cen = np.where(tot > 0, (fp - fm) / np.where(tot > 0, tot, 1.0), 0.0)
        ok = has_m & has_p & (fm > 0) & (fp > 0) & (f0 > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lm, l0, lp = np.log(fm), np.log(f0), np.log(fp)
            den = lm - 2.0 * l0 + lp
            par = 0.5 * (lm - lp) / den
        ok &= (den < 0) & np.isfinite(par)
        return np.clip(np.where(ok, par, cen), -0.5, 0.5)

    f0 = a3[rows, i, j].astype(np.float64)
    ox = refine(f0, a3[rows, i, np.maximum(j - 1, 0)], a3[rows, i, np.minimum(j + 1, w - 1)], j > 0, j < w - 1)
    oy = refine(f0, a3[rows, np.maximum(i - 1, 0), j], a3[rows, np.minimum(i + 1, h - 1), j], i > 0, i < h - 1)
    return ox, oy, f0


def heatmap_argmax(heatmaps: np.ndarray) -> np.ndarray:
    """Peak of each heatmap with sub-cell refinement: (B, N, h, w) -> (B, N, 2) float32 normalised coords.

    Per axis through the argmax cell, the vertex of the parabola through the logs of the three values
    (Gaussian sub-pixel peak interpolation, exact for a Gaussian blob; a plain 3x3 centroid is biased
    by ~0.2 cell for a blob of sigma 1.5 cells), clipped to +-0.5 cell; where a value is <= 0 or the
    cell is on the border, the weighted centroid of the available three values.
    Heatmaps are clamped >= 0 (NaN -> 0); an all-zero heatmap gives (0, 0).
    """
    hm = np.asarray(heatmaps)
    if hm.ndim != 4:
        raise SixdError(f"heatmaps must have shape (B, N, h, w), got {hm.shape}; pass one map per keypoint")
    B, N, h, w = hm.shape
    a = np.fmax(hm.reshape(B * N, h * w), 0.0, dtype=np.float32)
    a[~np.isfinite(a)] = np.finfo(np.float32).max
    idx = np.argmax(a, axis=1)
    i, j = np.divmod(idx, w)
    ox, oy, f0 = _subcell(a.reshape(B * N, h, w), i, j)
    out = np.stack([(j + 0.5 + ox) / w * 2.0 - 1.0, (i + 0.5 + oy) / h * 2.0 - 1.0], axis=-1)
    out[f0 <= 0] = 0.0
    return out.reshape(B, N, 2).astype(np.float32)
