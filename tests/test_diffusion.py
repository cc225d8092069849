"""The diffusion maths: schedule, forward process, DDIM with an oracle denoiser."""
import numpy as np

from sixd_infer.diffusion import cosine_alpha_bar, ddim_sample, ddim_step, ddim_timesteps, forward_sample


def test_schedule_endpoints_and_monotone():
    abar = cosine_alpha_bar(100)
    assert abar.shape == (101,)
    assert abar[0] == 1.0 and abar[-1] == 0.0
    assert np.all(np.diff(abar) <= 0)


def test_forward_endpoints():
    rng = np.random.default_rng(0)
    d0, mu, eps = rng.normal(size=(3, 5, 2))
    assert np.allclose(forward_sample(d0, mu, eps, 1.0), d0)            # k = 0: ground truth
    assert np.allclose(forward_sample(d0, mu, eps, 0.0), mu + eps)      # k = K: the MoC sample


def test_oracle_denoiser_returns_d0():
    """An oracle that returns the true d_0 makes the DDIM loop return d_0 ..."""
    rng = np.random.default_rng(1)
    B, M, N = 2, 5, 16
    d0 = rng.uniform(-0.8, 0.8, (B, 1, N, 2)).astype(np.float32)
    mu = rng.uniform(-0.8, 0.8, (B, M, N, 2)).astype(np.float32)
    d_K = np.clip(mu + 0.05 * rng.standard_cauchy((B, M, N, 2)), -1.5, 1.5).astype(np.float32)
    abar = cosine_alpha_bar(100)
    seen = []

    def oracle(d, k):
        seen.append(k[0])
        return np.broadcast_to(d0, d.shape)
    out = ddim_sample(oracle, d_K, mu, abar, 10, clip=1.5)
    assert np.allclose(out, np.broadcast_to(d0, out.shape), atol=1e-6)
    assert seen == [100, 90, 80, 70, 60, 50, 40, 30, 20, 10]


def test_ddim_step_follows_the_forward_trajectory():
    """... and each intermediate state equals the forward process with the same noise."""
    rng = np.random.default_rng(2)
    d0, mu = rng.uniform(-1, 1, (2, 8, 2))
    eps = 0.1 * rng.standard_cauchy((8, 2))
    abar = cosine_alpha_bar(100)
    d = forward_sample(d0, mu, eps, abar[80])
    for k, kp in ((80, 50), (50, 20), (20, 3)):
        d = ddim_step(d, d0, mu, abar[k], abar[kp])
        assert np.allclose(d, forward_sample(d0, mu, eps, abar[kp]), atol=1e-9)


def test_timesteps():
    assert ddim_timesteps(100, 10)[0] == 100 and ddim_timesteps(100, 10)[-1] == 10
    assert ddim_timesteps(20, 50) == list(range(20, 0, -1))
    assert ddim_timesteps(100, 1) == [100]
