"""Mixture of Cauchy: fit, sampling, densities and heatmap argmax against independent truth.

Truth used here: samples of a known Cauchy mixture drawn by radial inverse-CDF (not the z/|w| construction
that sample_moc uses), histogrammed to heatmaps; Gaussian blobs at known off-grid centres; the closed-form
radial CDF of the bivariate Cauchy, P(R <= r) = 1 - gamma / sqrt(r^2 + gamma^2) (median sqrt(3) gamma,
and each coordinate is a 1D Cauchy, median |x - mu| = gamma); scipy's multivariate t where available.
"""
import numpy as np
import pytest

from sixd_infer.moc import (MoC, cauchy2d_logpdf, cauchy2d_noise, cell_centres, fit_moc, heatmap_argmax,
                            moc_logpdf, moc_mode, sample_kernels, sample_moc)

H = 64
CELL = 2.0 / H


def gaussian_heatmaps(centres, sigma_cells, h=H):
    """centres (K, 2) normalised -> (1, K, h, h) Gaussian blobs, sigma in cells."""
    xs, ys = cell_centres(h, h)
    c = np.asarray(centres, dtype=np.float64)
    s = sigma_cells * 2.0 / h
    gx = np.exp(-(xs[None, :] - c[:, :1]) ** 2 / (2 * s ** 2))
    gy = np.exp(-(ys[None, :] - c[:, 1:]) ** 2 / (2 * s ** 2))
    return (gy[:, :, None] * gx[:, None, :])[None].astype(np.float32)


def cauchy_mixture_samples(rng, pi, mu, gamma, n):
    """Samples (n, 2) and labels (n,) by inverse radial CDF: r = gamma sqrt(1/V^2 - 1), V ~ U(0, 1]."""
    lab = rng.choice(len(pi), size=n, p=pi)
    v = 1.0 - rng.random(n)
    r = np.asarray(gamma)[lab] * np.sqrt(1.0 / v ** 2 - 1.0)
    th = rng.uniform(0, 2 * np.pi, n)
    return np.asarray(mu)[lab] + r[:, None] * np.stack([np.cos(th), np.sin(th)], -1), lab


def histogram_heatmap(xy, h=H):
    """(n, 2) normalised points -> (h, h) counts, row = v (second coord), col = u."""
    hist, _, _ = np.histogram2d(xy[:, 1], xy[:, 0], bins=h, range=[[-1, 1], [-1, 1]])
    return hist.astype(np.float32)


TRUE_PI = np.array([0.5, 0.3, 0.2])
TRUE_MU = np.array([[-0.40, -0.30], [0.35, 0.10], [0.00, 0.55]])
TRUE_GAMMA = np.array([0.04, 0.06, 0.05])


@pytest.fixture(scope="module")
def mixture_heatmap():
    rng = np.random.default_rng(123)
    xy, lab = cauchy_mixture_samples(rng, TRUE_PI, TRUE_MU, TRUE_GAMMA, 400_000)
    inside = np.all(np.abs(xy) < 1, axis=1)
    w_in = np.bincount(lab[inside], minlength=3) / inside.sum()       # weights of the mass inside the ROI
    return histogram_heatmap(xy)[None, None], w_in


# ------------------------------------------------------------------------------------------ densities
def test_logpdf_closed_form_radial_cdf_and_scipy():
    g, mu = 0.07, np.array([0.1, -0.2])
    r = np.linspace(0, 3.0, 300_001)
    th = 0.3                                               # isotropic: any direction
    pts = mu + r[:, None] * np.array([np.cos(th), np.sin(th)])
    dens = np.exp(cauchy2d_logpdf(pts, mu, g))
    f = 2 * np.pi * r * dens
    cdf = np.concatenate([[0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(r))])
    np.testing.assert_allclose(cdf, 1 - g / np.sqrt(r ** 2 + g ** 2), atol=1e-6)
    stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(0).normal(size=(50, 2))
    ref = stats.multivariate_t(loc=mu, shape=g ** 2 * np.eye(2), df=1).logpdf(x)
    np.testing.assert_allclose(cauchy2d_logpdf(x, mu, g), ref, rtol=1e-10)


def test_moc_logpdf_mixture_and_shapes():
    rng = np.random.default_rng(1)
    B, N, U = 2, 3, 4
    pi = rng.dirichlet(np.ones(U), size=(B, N)).astype(np.float32)
    moc = MoC(pi, rng.uniform(-0.5, 0.5, (B, N, U, 2)).astype(np.float32),
              rng.uniform(0.02, 0.2, (B, N, U)).astype(np.float32))
    x = rng.uniform(-1, 1, (B, 5, N, 2))
    ref = np.log(sum(pi[:, None, :, u] * np.exp(cauchy2d_logpdf(x, moc.mu[:, None, :, u],
                                                                moc.gamma[:, None, :, u])) for u in range(U)))
    np.testing.assert_allclose(moc_logpdf(moc, x), ref, rtol=1e-5)
    assert moc_logpdf(moc, x[:, 0]).shape == (B, N)


def test_moc_mode_ascends_the_mixture_density():
    rng = np.random.default_rng(2)
    B, N, U = 4, 16, 5
    moc = MoC(rng.dirichlet(np.ones(U), size=(B, N)).astype(np.float32),
              rng.uniform(-0.3, 0.3, (B, N, U, 2)).astype(np.float32),
              rng.uniform(0.02, 0.2, (B, N, U)).astype(np.float32))
    lps = [moc_logpdf(moc, moc_mode(moc, refine=k)) for k in (0, 1, 3, 10, 50)]
    assert all(np.all(b >= a - 1e-5) for a, b in zip(lps, lps[1:]))
    # at the end it is a stationary point: no direction improves the density
    x = moc_mode(moc, refine=200).astype(np.float64)
    for dx in ([1e-3, 0], [0, 1e-3], [-1e-3, 0], [0, -1e-3]):
        assert np.all(moc_logpdf(moc, x + np.array(dx)) <= moc_logpdf(moc, x) + 1e-7)


# ------------------------------------------------------------------------------------------------ fit
def _near(moc_b, mu, radius):
    d = np.linalg.norm(moc_b.mu[0, 0] - mu, axis=-1)
    return d < radius


def test_fit_recovers_known_cauchy_mixture(mixture_heatmap):
    hm, w_in = mixture_heatmap
    moc = fit_moc(hm)                                                  # U = 9
    assert moc.pi.shape == (1, 1, 9) and moc.mu.shape == (1, 1, 9, 2) and moc.gamma.shape == (1, 1, 9)
    for k in range(3):
        near = _near(moc, TRUE_MU[k], 0.05)
        assert moc.pi[0, 0][near].max() > 0.05, f"no substantial kernel near true mu {k}"
        nearest = np.argmin(np.linalg.norm(moc.mu[0, 0] - TRUE_MU[k], axis=-1))
        assert np.linalg.norm(moc.mu[0, 0, nearest] - TRUE_MU[k]) < 0.5 * CELL
        # the weight the fit puts around each true kernel (within 4 gamma) matches its share of the ROI mass
        assert abs(moc.pi[0, 0][_near(moc, TRUE_MU[k], 4 * TRUE_GAMMA[k])].sum() - w_in[k]) < 0.03
    # with U = 3 the parameters themselves come back
    m3 = fit_moc(hm, n_kernels=3)
    order = [int(np.argmin(np.linalg.norm(m3.mu[0, 0] - TRUE_MU[k], axis=-1))) for k in range(3)]
    assert sorted(order) == [0, 1, 2]
    np.testing.assert_allclose(m3.mu[0, 0, order], TRUE_MU, atol=0.2 * CELL)
    np.testing.assert_allclose(m3.pi[0, 0, order], w_in, atol=0.02)
    np.testing.assert_allclose(m3.gamma[0, 0, order], TRUE_GAMMA, rtol=0.15)


def test_compressed_fit_matches_full_fit(mixture_heatmap):
    hm, _ = mixture_heatmap
    blobs = gaussian_heatmaps([[0.1234, -0.2071], [-0.5, 0.61], [0.7, 0.3]], 2.5)
    blobs[0, 2] += 0.6 * gaussian_heatmaps([[-0.3, 0.1]], 2.0)[0, 0]   # a second, weaker mode
    maps = np.concatenate([hm / hm.max(), blobs], axis=1)
    fast, full = fit_moc(maps), fit_moc(maps, n_cells=None)
    np.testing.assert_allclose(moc_mode(fast), moc_mode(full), atol=0.05 * CELL)
    xs, ys = cell_centres(H, H)
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)             # (P, 2)
    x = np.broadcast_to(grid[None, :, None], (1, len(grid), maps.shape[1], 2))
    a = maps[0].reshape(maps.shape[1], -1).T / maps[0].reshape(maps.shape[1], -1).sum(1)
    ll_fast = (a * moc_logpdf(fast, x)[0]).sum(0)                     # expected log-density per map
    ll_full = (a * moc_logpdf(full, x)[0]).sum(0)
    np.testing.assert_allclose(ll_fast, ll_full, atol=0.01)


def _objective(hm, moc):
    """sum_i a_i log sum_u pi_u gamma_u / (2 pi (|x_i - mu_u|^2 + v + gamma_u^2)^1.5), v = cell^2/6."""
    xs, ys = cell_centres(H, H)
    X, Y = np.meshgrid(xs, ys)
    a = np.maximum(hm[0, 0].astype(np.float64), 0)
    a /= a.sum()
    pi, mu, g = (np.asarray(t, np.float64)[0, 0] for t in (moc.pi, moc.mu, moc.gamma))
    r2 = (X[..., None] - mu[:, 0]) ** 2 + (Y[..., None] - mu[:, 1]) ** 2 + CELL ** 2 / 6
    return float((a * np.log((pi * g / (2 * np.pi * (r2 + g ** 2) ** 1.5)).sum(-1))).sum())


def test_em_never_decreases_its_objective(mixture_heatmap):
    hm, _ = mixture_heatmap
    vals = [_objective(hm, fit_moc(hm, n_iter=k, n_cells=None)) for k in (0, 1, 2, 4, 8, 16, 32)]
    assert all(b >= a - 1e-6 for a, b in zip(vals, vals[1:])), vals
    assert vals[-1] > vals[0] + 0.05


@pytest.mark.parametrize("sigma", [1.0, 1.5, 2.0, 3.0])
def test_single_gaussian_peak(sigma):
    rng = np.random.default_rng(int(sigma * 10))
    c = rng.uniform(-0.6, 0.6, (8, 2))
    moc = fit_moc(gaussian_heatmaps(c, sigma))
    assert np.all(np.diff(moc.pi, axis=-1) <= 0)                        # sorted by weight
    err_top = np.linalg.norm(moc.mu[0, :, 0] - c, axis=-1) / CELL        # heaviest kernel
    assert err_top.max() < 0.75, err_top
    err_mode = np.linalg.norm(moc_mode(moc)[0] - c, axis=-1) / CELL      # mode of the mixture
    assert err_mode.max() < 0.2, err_mode
    np.testing.assert_allclose(moc_mode(moc, refine=0, start="weight"), moc.mu[:, :, 0])


def test_degenerate_heatmaps_are_finite():
    flat = np.ones((1, 1, H, H), np.float32)
    zero = np.zeros_like(flat)
    nan = gaussian_heatmaps([[0.2, 0.3]], 1.5)
    nan[0, 0, 5, 7] = np.nan
    inf = gaussian_heatmaps([[0.2, 0.3]], 1.5)
    inf[0, 0, 40, 40] = np.inf
    delta = np.zeros_like(flat)
    delta[0, 0, 10, 20] = 1.0
    neg = -flat
    maps = np.concatenate([flat, zero, nan, inf, delta, neg], axis=1)
    for kw in ({}, {"n_cells": None}, {"n_kernels": 1}):
        moc = fit_moc(maps, **kw)
        for arr in (moc.pi, moc.mu, moc.gamma):
            assert arr.dtype == np.float32 and np.all(np.isfinite(arr))
        np.testing.assert_allclose(moc.pi.sum(-1), 1, atol=1e-5)
        assert np.all(moc.gamma >= 0.25 * CELL - 1e-7) and np.all(moc.gamma <= 2.0)
        np.testing.assert_array_equal(moc.mu[0, 1], moc.mu[0, 0])      # all-zero = uniform
        np.testing.assert_array_equal(moc.mu[0, 5], moc.mu[0, 0])      # negative clamps to zero = uniform
        assert np.all(np.isfinite(moc_mode(moc)))
        assert np.all(np.isfinite(sample_moc(moc, 3, np.random.default_rng(0))[0]))
    moc = fit_moc(maps)
    assert np.linalg.norm(moc_mode(moc)[0, 4] - [(20.5) / H * 2 - 1, 10.5 / H * 2 - 1]) < 0.5 * CELL
    assert np.linalg.norm(moc_mode(moc)[0, 2] - [0.2, 0.3]) < 0.2 * CELL    # a NaN cell is ignored
    # flat: the kernels cover the ROI, the mixture is broad
    assert np.all(np.abs(fit_moc(flat).mu) <= 1.0)
    for shape in ((2, 3, 1, 1), (1, 2, 2, 3), (1, 1, 5, 7)):
        m = fit_moc(np.random.default_rng(0).random(shape).astype(np.float32))
        assert m.pi.shape == shape[:2] + (9,) and np.all(np.isfinite(m.mu)) and np.all(np.isfinite(m.gamma))


def test_fit_deterministic_and_per_heatmap(mixture_heatmap):
    hm, _ = mixture_heatmap
    rng = np.random.default_rng(5)
    maps = np.concatenate([hm / hm.max(), gaussian_heatmaps(rng.uniform(-0.7, 0.7, (5, 2)), 1.5)], axis=1)
    maps = np.clip(maps + 0.02 * rng.standard_normal(maps.shape), 0, None).astype(np.float32)
    maps = np.concatenate([maps, maps[:, ::-1]], axis=0)                # (2, 6, H, H)
    a, b = fit_moc(maps), fit_moc(maps)
    for f in ("pi", "mu", "gamma"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    single = fit_moc(maps[1:, 2:3])                                      # alone vs inside the batch
    chunked = fit_moc(maps, chunk=3)
    for f in ("pi", "mu", "gamma"):
        np.testing.assert_allclose(getattr(single, f)[0, 0], getattr(a, f)[1, 2], atol=1e-6)
        np.testing.assert_allclose(getattr(chunked, f), getattr(a, f), atol=1e-6)
    np.testing.assert_allclose(getattr(a, "mu")[0], getattr(a, "mu")[1][::-1], atol=1e-6)


# ------------------------------------------------------------------------------------------- sampling
def _one_kernel(mu, g, N=2):
    return MoC(np.ones((1, N, 1), np.float32), np.tile(np.float32(mu), (1, N, 1, 1)),
               np.full((1, N, 1), g, np.float32))


def test_sample_one_kernel_matches_cauchy_theory():
    mu, g = np.array([0.2, -0.1]), 0.05
    d, mu_sel = sample_moc(_one_kernel(mu, g), 100_000, np.random.default_rng(0), clip=None)
    assert d.shape == (1, 100_000, 2, 2) and d.dtype == np.float32 and mu_sel.shape == d.shape
    np.testing.assert_allclose(mu_sel, np.broadcast_to(mu, d.shape), atol=1e-7)
    x = d.reshape(-1, 2).astype(np.float64)
    # median of a 1D Cauchy(mu, g) has s.e. pi g / (2 sqrt(n)) ~ 2e-4 here
    np.testing.assert_allclose(np.median(x, axis=0), mu, atol=2e-3)
    np.testing.assert_allclose(np.median(np.abs(x - mu), axis=0), g, rtol=0.02)      # 1D marginal MAD
    np.testing.assert_allclose(np.median(np.linalg.norm(x - mu, axis=1)), np.sqrt(3) * g, rtol=0.02)
    # radial CDF at a few radii
    r = np.linalg.norm(x - mu, axis=1)
    for q in (0.5, 1, 3, 10):
        np.testing.assert_allclose((r <= q * g).mean(), 1 - 1 / np.sqrt(q ** 2 + 1), atol=0.005)


def test_sample_clip_seed_and_kernel_choice():
    pi = np.array([[[0.7, 0.3, 0.0]]], np.float32)
    mu = np.array([[[[-0.5, 0.0], [0.5, 0.2], [0.9, 0.9]]]], np.float32)
    moc = MoC(pi, mu, np.full((1, 1, 3), 0.3, np.float32))
    d, mu_sel = sample_moc(moc, 20_000, np.random.default_rng(3), clip=0.4)
    assert np.abs(d).max() <= 0.4 + 1e-7 and np.isclose(np.abs(d).max(), 0.4)
    first = np.all(mu_sel == mu[0, 0, 0], axis=-1)
    second = np.all(mu_sel == mu[0, 0, 1], axis=-1)
    assert np.all(first | second)                                                   # never the pi = 0 kernel
    assert abs(first.mean() - 0.7) < 0.015
    d2, m2 = sample_moc(moc, 20_000, np.random.default_rng(3), clip=0.4)
    np.testing.assert_array_equal(d, d2)
    np.testing.assert_array_equal(mu_sel, m2)
    assert not np.array_equal(d, sample_moc(moc, 20_000, np.random.default_rng(4), clip=0.4)[0])
    # the documented draw order: sample_kernels then cauchy2d_noise
    rng = np.random.default_rng(3)
    _, ms, gs = sample_kernels(moc, 20_000, rng)
    ref = np.clip(ms + gs[..., None] * cauchy2d_noise(rng, gs.shape), -0.4, 0.4)
    np.testing.assert_allclose(d, ref, atol=1e-6)


def test_sample_shapes_batch():
    rng = np.random.default_rng(0)
    moc = fit_moc(gaussian_heatmaps(rng.uniform(-0.5, 0.5, (4, 2)), 1.5, h=16).repeat(3, axis=0))
    d, mu_sel = sample_moc(moc, 5, rng, clip=1.5)
    assert d.shape == (3, 5, 4, 2) and mu_sel.shape == (3, 5, 4, 2) and np.abs(d).max() <= 1.5


# --------------------------------------------------------------------------------------------- argmax
def test_heatmap_argmax_subcell():
    rng = np.random.default_rng(7)
    c = rng.uniform(-0.9, 0.9, (40, 2))
    for sigma in (0.8, 1.5, 3.0):
        est = heatmap_argmax(gaussian_heatmaps(c, sigma))
        assert est.shape == (1, 40, 2) and est.dtype == np.float32
        assert (np.abs(est[0] - c) / CELL).max() < 0.2, sigma
    # non-square maps, a border peak, all-zero and NaN maps stay finite
    hm = np.zeros((1, 3, 16, 24), np.float32)
    hm[0, 0, 0, 23] = 1.0
    hm[0, 2, 3, 4] = np.nan
    hm[0, 2, 8, 9] = 2.0
    est = heatmap_argmax(hm)
    np.testing.assert_allclose(est[0, 0], [23.5 / 24 * 2 - 1, 0.5 / 16 * 2 - 1], atol=1e-6)
    np.testing.assert_allclose(est[0, 1], [0, 0])
    np.testing.assert_allclose(est[0, 2], [9.5 / 24 * 2 - 1, 8.5 / 16 * 2 - 1], atol=1e-6)
