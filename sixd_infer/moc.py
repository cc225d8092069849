"""Mixture of Cauchy (MoC) model of keypoint heatmaps (6D-Diff, Xu et al., CVPR 2024, Sec. 3.2).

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
_DEBUG = None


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


def moc_mode(moc: MoC) -> np.ndarray:
    """Mean of the highest-weight kernel per keypoint: (B, N, 2) float32 (the "no diffusion" variant)."""
    u = np.argmax(moc.pi, axis=-1)                                              # (B, N)
    return np.take_along_axis(moc.mu, u[..., None, None], axis=-2)[..., 0, :].astype(np.float32)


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


def _compress(a: np.ndarray, h: int, w: int, n_cells: int, n_coarse: int):
    """Weighted point set per heatmap: the n_cells heaviest cells exactly, plus the remaining mass of
    each of n_coarse x n_coarse blocks as one point at its centroid (mass and first moment preserved).

    a: (M, h*w) weights summing to 1 -> X (M, P, 2) float32, wts (M, P) float32, dens (M, P) float64
    (weight per cell, used to rank initial centres). The first n_cells points are sorted by weight.
    """
    M, hw = a.shape
    xs, ys = cell_centres(h, w)
    k = n_cells
    idx = np.argpartition(a, hw - k, axis=1)[:, hw - k:]                       # (M, k) the top k
    a_top = np.take_along_axis(a, idx, axis=1)
    order = np.argsort(-a_top, axis=1, kind="stable")
    idx = np.take_along_axis(idx, order, axis=1)
    a_top = np.take_along_axis(a_top, order, axis=1).astype(np.float64)
    ti, tj = np.divmod(idx, w)

    nbh, nbw = min(n_coarse, h), min(n_coarse, w)
    rs, cs = (np.arange(nbh) * h) // nbh, (np.arange(nbw) * w) // nbw          # block starts
    rblk, cblk = np.repeat(np.arange(nbh), np.diff(np.r_[rs, h])), np.repeat(np.arange(nbw), np.diff(np.r_[cs, w]))
    a3 = a.reshape(M, h, w)
    rb = np.add.reduceat(a3, rs, axis=1)                                        # (M, nbh, w)
    cb = np.add.reduceat(a3, cs, axis=2)                                        # (M, h, nbw)
    mass = np.add.reduceat(rb, cs, axis=2).astype(np.float64).reshape(M, -1)
    mx = np.add.reduceat(rb * xs.astype(np.float32), cs, axis=2).astype(np.float64).reshape(M, -1)
    my = np.add.reduceat(cb * ys.astype(np.float32)[:, None], rs, axis=1).astype(np.float64).reshape(M, -1)
    nb = nbh * nbw
    flat = (np.arange(M)[:, None] * nb + rblk[ti] * nbw + cblk[tj]).ravel()
    tx, ty = xs[tj], ys[ti]

    def sub(v):
        return np.bincount(flat, weights=v.ravel(), minlength=M * nb).reshape(M, nb)

    rmass = np.maximum(mass - sub(a_top), 0.0)
    ncell = (np.diff(np.r_[rs, h])[:, None] * np.diff(np.r_[cs, w])[None, :]).reshape(1, nb)
    nfree = np.maximum(ncell - sub(np.ones_like(a_top)), 1.0)
    ok = rmass > 1e-7
    safe = np.where(ok, rmass, 1.0)
    # block extents, to keep the residual centroid inside its block (float32 cancellation)
    x_lo, x_hi = xs[cs] - 1.0 / w, xs[np.r_[cs[1:], w] - 1] + 1.0 / w             # half a cell = 1/w
    y_lo, y_hi = ys[rs] - 1.0 / h, ys[np.r_[rs[1:], h] - 1] + 1.0 / h
    bx_lo, bx_hi = np.tile(x_lo, nbh), np.tile(x_hi, nbh)
    by_lo, by_hi = np.repeat(y_lo, nbw), np.repeat(y_hi, nbw)
    cx = np.where(ok, np.clip((mx - sub(a_top * tx)) / safe, bx_lo, bx_hi), 0.5 * (bx_lo + bx_hi))
    cy = np.where(ok, np.clip((my - sub(a_top * ty)) / safe, by_lo, by_hi), 0.5 * (by_lo + by_hi))
    rmass = np.where(ok, rmass, 0.0)

    X = np.empty((M, k + nb, 2), dtype=np.float32)
    X[:, :k, 0], X[:, :k, 1], X[:, k:, 0], X[:, k:, 1] = tx, ty, cx, cy
    wts = np.concatenate([a_top, rmass], axis=1)
    wts /= wts.sum(axis=1, keepdims=True)
    dens = np.concatenate([a_top, rmass / nfree], axis=1)
    return X, wts.astype(np.float32), dens


def _init_centres(X: np.ndarray, dens: np.ndarray, U: int, radius: float) -> np.ndarray:
    """Deterministic greedy picks with soft non-maximum suppression (no RNG).

    Centre u = argmax_i dens_i * prod_{v<u} (1 - exp(-|x_i - c_v|^2 / (2 radius^2))): the densest cell
    first, then the densest cells away from those already chosen (ties -> lowest index).
    X (M or 1, P, 2), dens (M, P) -> centres (M, U, 2) float64.
    """
    M = dens.shape[0]
    Xb = np.broadcast_to(X, (M,) + X.shape[1:]).astype(np.float64)
    score = dens.astype(np.float64).copy()
    rows = np.arange(M)
    mu = np.empty((M, U, 2))
    for u in range(U):
        c = Xb[rows, np.argmax(score, axis=1)]                                  # (M, 2)
        mu[:, u] = c
        score *= -np.expm1(-np.sum((Xb - c[:, None]) ** 2, axis=-1) / (2.0 * radius ** 2))
    return mu


def fit_moc(heatmaps: np.ndarray, n_kernels: int = 9, n_iter: int = 20, min_gamma: float | None = None,
            max_gamma: float = 2.0, n_cells: int | None = 128, n_coarse: int = 8, tol: float = 1e-4) -> MoC:
    """Fit a U-kernel Mixture of Cauchy to each heatmap by weighted EM.

    heatmaps: (B, N, h, w), any float; clamped >= 0 (NaN/inf -> 0) and normalised to sum 1, giving
    weights a_i on the cell centres x_i (all-zero -> uniform). Returns MoC with pi (B,N,U), mu (B,N,U,2),
    gamma (B,N,U), float32, kernels sorted by descending pi. Deterministic (no RNG) and per-heatmap
    independent (a heatmap's fit does not depend on the rest of the batch).

    EM for t mixtures via the latent scale (Peel & McLachlan, "Robust mixture modelling using the t
    distribution", Stat. Comput. 10:339-348, 2000), here nu = 1, d = 2, scale gamma_u^2 I:
      E: r_iu ∝ pi_u p_u(x_i),  w_iu = (nu + d) / (nu + |x_i - mu_u|^2 / gamma_u^2) = 3 gamma_u^2 / (gamma_u^2 + |x_i - mu_u|^2)
      M: mu_u = Σ a r w x / Σ a r w,  gamma_u^2 = Σ a r w |x - mu_u|^2 / (2 Σ a r),  pi_u = Σ a r.
    Init: greedy densest cells with soft non-maximum suppression (radius 2 cells), gamma = 2 cells,
    pi = 1/U. gamma is clamped to [min_gamma, max_gamma]; min_gamma defaults to a quarter cell.

    Work cap: with n_cells set and h*w > n_cells + n_coarse^2, EM runs on the n_cells heaviest cells
    plus one residual-mass centroid per block of an n_coarse x n_coarse grid (total mass and per-block
    first moments preserved); n_cells=None runs on every cell. A heatmap stops updating once no
    parameter moves by more than tol (normalised units) in one iteration; tol=0 always runs n_iter.
    """
    U = int(n_kernels)
    if U < 1 or n_iter < 0:
        raise SixdError(f"n_kernels must be >= 1 and n_iter >= 0, got {n_kernels}, {n_iter}")
    a, B, N, h, w = _normalise(heatmaps)
    M, hw = a.shape
    cell = 2.0 / max(h, w)
    g_lo = 0.25 * cell if min_gamma is None else float(min_gamma)
    g_hi = max(float(max_gamma), g_lo)

    if n_cells is not None and hw > int(n_cells) + min(n_coarse, h) * min(n_coarse, w) and n_cells >= 1:
        X, wts, dens = _compress(a, h, w, int(n_cells), int(n_coarse))
    else:
        xs, ys = cell_centres(h, w)
        X = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).reshape(1, hw, 2).astype(np.float32)
        wts, dens = a, a
    shared = X.shape[0] == 1
    # Layout (M, U, P): sums over U and P are then contiguous reductions (fast in numpy).
    XT = X.transpose(0, 2, 1).copy()                                             # (M or 1, 2, P)
    XX = (X ** 2).sum(-1)[:, None, :]                                            # (M or 1, 1, P)
    X4 = np.concatenate([X, XX.transpose(0, 2, 1), np.ones_like(X[..., :1])], axis=-1)  # (., P, 4)
    wts = wts[:, None, :]                                                        # (M, 1, P)

    mu = _init_centres(X, dens, U, 2.0 * cell)                                   # (M, U, 2) float64
    g2 = np.full((M, U), np.clip(2.0 * cell, g_lo, g_hi) ** 2)
    pi = np.full((M, U), 1.0 / U)
    s_floor = np.float32(0.5 * g_lo ** 2)

    act = np.arange(M)                                                           # rows still updating
    for _ in range(int(n_iter)):
        if act.size == 0:
            break
        XTa, XXa, X4a = (XT, XX, X4) if shared else (XT[act], XX[act], X4[act])
        mu_a, g2_a, pi_a = mu[act], g2[act], pi[act]
        # E-step. s = |x - mu|^2 + gamma^2 = |x|^2 + (|mu|^2 + gamma^2) - 2 mu.x        (Ma, U, P)
        s = np.matmul((-2.0 * mu_a).astype(np.float32), XTa)
        s += XXa
        s += ((mu_a ** 2).sum(-1) + g2_a).astype(np.float32)[:, :, None]
        np.maximum(s, s_floor, out=s)
        p = np.sqrt(s)
        p *= s
        np.divide((pi_a * np.sqrt(g2_a)).astype(np.float32)[:, :, None], p, out=p)  # ∝ pi_u p_u(x_i)
        den = p.sum(axis=1, keepdims=True)                                       # (Ma, 1, P), > 0
        np.divide(wts[act], den, out=den)
        p *= den                                                                 # a_i r_iu
        sR = p.sum(axis=2).astype(np.float64)                                    # (Ma, U)
        np.divide((3.0 * g2_a).astype(np.float32)[:, :, None], s, out=s)         # w_iu
        s *= p                                                                   # a_i r_iu w_iu
        S = np.matmul(s, X4a).astype(np.float64)                                 # (Ma, U, 4)
        # M-step
        sw = S[..., 3]
        live = (sw > 1e-20) & (sR > 1e-20)
        sw_s = np.where(live, sw, 1.0)
        mu_n = np.where(live[..., None], S[..., :2] / sw_s[..., None], mu_a)
        var = (S[..., 2] - sw * (mu_n ** 2).sum(-1)) / (2.0 * np.where(live, sR, 1.0))
        g2_n = np.where(live, np.clip(var, g_lo ** 2, g_hi ** 2), g2_a)
        tot = sR.sum(axis=1, keepdims=True)
        pi_n = np.where(tot > 0, sR / np.where(tot > 0, tot, 1.0), pi_a)
        step = np.maximum.reduce([np.abs(mu_n - mu_a).max(axis=(1, 2)),
                                  np.abs(np.sqrt(g2_n) - np.sqrt(g2_a)).max(axis=1),
                                  np.abs(pi_n - pi_a).max(axis=1)])
        mu[act], g2[act], pi[act] = mu_n, g2_n, pi_n
        act = act[step > tol]
        if _DEBUG is not None: _DEBUG.append((act.size, float(np.median(step))))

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
def heatmap_argmax(heatmaps: np.ndarray) -> np.ndarray:
    """Peak of each heatmap with sub-cell refinement: (B, N, h, w) -> (B, N, 2) float32 normalised coords.

    Per axis through the argmax cell, the vertex of the parabola through the logs of the three values
    (exact for a Gaussian blob; Gaussian sub-pixel peak interpolation), clipped to +-0.5 cell; where a
    value is <= 0 or the cell is on the border, the weighted centroid of the available three values.
    Heatmaps are clamped >= 0 (NaN -> 0); an all-zero heatmap gives (0, 0).
    """
    hm = np.asarray(heatmaps)
    if hm.ndim != 4:
        raise SixdError(f"heatmaps must have shape (B, N, h, w), got {hm.shape}; pass one map per keypoint")
    B, N, h, w = hm.shape
    a = np.fmax(hm.reshape(B * N, h * w), 0.0, dtype=np.float32)
    a[~np.isfinite(a)] = np.finfo(np.float32).max
    idx = np.argmax(a, axis=1)
    rows = np.arange(B * N)
    i, j = np.divmod(idx, w)
    a3 = a.reshape(B * N, h, w)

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
    out = np.stack([(j + 0.5 + ox) / w * 2.0 - 1.0, (i + 0.5 + oy) / h * 2.0 - 1.0], axis=-1)
    out[f0 <= 0] = 0.0
    return out.reshape(B, N, 2).astype(np.float32)
