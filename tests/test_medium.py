"""Free-flight and phase sampling of a homogeneous RGB medium (dipole._medium): the
samplers against their densities (chi-square, moments), densities that integrate to 1,
and bounded channel-MIS weights."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats  # noqa: F401  (scipy comes with colour-science)

import dipole

N = 200_000
SIGMA_T = [(0.5, 2.0, 7.0), (1.0, 1.0, 1.0), (0.05, 3.0, 0.3)]
G = [(0.0, 0.0, 0.0), (0.8, 0.8, 0.8), (-0.6, -0.6, -0.6), (0.9, 0.1, -0.5)]


def _uniforms(seed, n, k):
    return np.asarray(jax.random.uniform(jax.random.key(seed), (n, k), jnp.float64))


def _chi2_pvalue(counts, expected):
    keep = expected > 5
    chi2 = np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep])
    return stats.chi2.sf(chi2, np.sum(keep) - 1)


@pytest.mark.parametrize("sigma_t", SIGMA_T)
def test_free_flight_density_integrates_to_one(sigma_t):
    st = jnp.asarray(sigma_t, jnp.float64)
    t = np.concatenate([[0.0], np.geomspace(1e-9, 60 / min(sigma_t), 600_000)])
    p = np.asarray(jax.vmap(lambda x: dipole.free_flight_pdf(x, st))(jnp.asarray(t)))
    np.testing.assert_allclose(np.trapezoid(p, t), 1.0, atol=1e-6)
    # the pass probability is the tail integral of the density
    tail = np.asarray(jax.vmap(lambda x: dipole.free_flight_pass_probability(x, st))(jnp.asarray(t)))
    cdf = np.concatenate([[0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t))])
    np.testing.assert_allclose(tail, 1 - cdf, atol=1e-6)


@pytest.mark.parametrize("sigma_t", SIGMA_T)
def test_free_flight_sampler_matches_its_density(sigma_t):
    st = jnp.asarray(sigma_t, jnp.float64)
    u = _uniforms(1, N, 2)
    t = np.asarray(jax.vmap(lambda a, b: dipole.sample_free_flight(a, b, st))(u[:, 0], u[:, 1]))
    # chi-square over bins equiprobable under the density (edges from its tail function)
    P = jax.vmap(lambda x: dipole.free_flight_pass_probability(x, st))
    grid = np.concatenate([np.linspace(0, 40 / min(sigma_t), 200_001)])
    tail = np.asarray(P(jnp.asarray(grid)))
    edges = np.interp(np.linspace(0, 1, 41)[1:-1], 1 - tail, grid)
    edges = np.concatenate([[0.0], edges, [np.inf]])
    counts, _ = np.histogram(t, edges)
    probs = -np.diff(np.concatenate([[1.0], np.asarray(P(jnp.asarray(edges[1:-1]))), [0.0]]))
    assert _chi2_pvalue(counts, probs * N) > 1e-3
    # moments: E[t] = mean_c 1/sigma_t[c]; E[1 / pdf(t)] over t < T is T (importance sampling)
    np.testing.assert_allclose(np.mean(t), np.mean(1 / np.asarray(sigma_t)), rtol=4 * np.std(t) / np.mean(t) / np.sqrt(N))
    T = 1.5 / max(sigma_t)
    pdf = np.asarray(jax.vmap(lambda x: dipole.free_flight_pdf(x, st))(jnp.asarray(t)))
    est = np.where(t < T, 1 / pdf, 0.0)
    assert abs(np.mean(est) - T) < 5 * np.std(est) / np.sqrt(N)


def test_free_flight_wrong_density_is_caught():
    # single-channel density instead of the channel mixture: the chi-square sees it
    st = np.asarray(SIGMA_T[0])
    u = _uniforms(2, N, 2)
    t = np.asarray(jax.vmap(lambda a, b: dipole.sample_free_flight(a, b, jnp.asarray(st)))(u[:, 0], u[:, 1]))
    edges = np.concatenate([[0.0], -np.log(1 - np.linspace(0, 1, 41)[1:-1]) / st[1], [np.inf]])
    counts, _ = np.histogram(t, edges)
    assert _chi2_pvalue(counts, np.full(40, N / 40)) < 1e-6


@pytest.mark.parametrize("sigma_t", SIGMA_T)
def test_channel_mis_weights_are_bounded_and_unbiased(sigma_t):
    # E[scatter weight] over flights inside [0, T) is the per-channel probability of a
    # collision there, sigma_s/sigma_t (1 - e^(-sigma_t T)); E[pass weight] 1{t > T} is
    # e^(-sigma_t T): the estimate of each channel is unbiased whatever channel was drawn.
    st = np.asarray(sigma_t)
    ss = 0.7 * st
    u = _uniforms(3, N, 2)
    t = jax.vmap(lambda a, b: dipole.sample_free_flight(a, b, jnp.asarray(st)))(u[:, 0], u[:, 1])
    T = 1.0 / np.mean(st)
    w_s = np.asarray(jax.vmap(lambda x: dipole.scatter_weight(x, jnp.asarray(ss), jnp.asarray(st), jnp.asarray(st)))(t))
    w_p = np.asarray(jax.vmap(lambda x: dipole.pass_weight(jnp.asarray(T), jnp.asarray(st), jnp.asarray(st)))(t))
    t = np.asarray(t)
    assert np.all(w_s <= 3 * 0.7 + 1e-12) and np.all(w_p <= 3 + 1e-12)
    col = np.where((t < T)[:, None], w_s, 0.0)
    pas = np.where((t >= T)[:, None], w_p, 0.0)
    for est, want in ((col, 0.7 * (1 - np.exp(-st * T))), (pas, np.exp(-st * T))):
        tol = 5 * np.std(est, axis=0) / np.sqrt(N) + 1e-12
        assert np.all(np.abs(np.mean(est, axis=0) - want) < tol), (np.mean(est, axis=0), want)


@pytest.mark.parametrize("g", G)
def test_phase_density_integrates_to_one_with_mean_cosine(g):
    mu = np.linspace(-1, 1, 2_000_001)
    p = np.asarray(jax.vmap(lambda c: dipole.phase_pdf(c, jnp.asarray(g)))(jnp.asarray(mu)))
    np.testing.assert_allclose(2 * np.pi * np.trapezoid(p, mu), 1.0, atol=1e-4)
    np.testing.assert_allclose(2 * np.pi * np.trapezoid(mu * p, mu), np.mean(g), atol=1e-4)


@pytest.mark.parametrize("g", G)
def test_phase_sampler_matches_its_density(g):
    u = _uniforms(4, N, 2)
    gg = jnp.asarray(g)
    mu = np.asarray(jax.vmap(lambda a, b: dipole.sample_phase_cosine(a, b, gg))(u[:, 0], u[:, 1]))
    # propagation convention: g > 0 is forward scattering, E[cos] = mean g
    np.testing.assert_allclose(np.mean(mu), np.mean(g), atol=5 * np.std(mu) / np.sqrt(N))
    edges = np.linspace(-1, 1, 41)
    fine = np.linspace(-1, 1, 400_001)
    p = np.asarray(jax.vmap(lambda c: dipole.phase_pdf(c, gg))(jnp.asarray(fine)))
    cdf = np.concatenate([[0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(fine))]) * 2 * np.pi
    probs = np.diff(np.interp(edges, fine, cdf))
    counts, _ = np.histogram(mu, edges)
    assert _chi2_pvalue(counts, probs * N) > 1e-3


def test_phase_sign_is_forward_for_positive_g():
    u = _uniforms(5, 20_000, 2)
    mu = np.asarray(jax.vmap(lambda a, b: dipole.sample_phase_cosine(a, b, jnp.full(3, 0.7)))(u[:, 0], u[:, 1]))
    assert np.mean(mu) > 0.65


def test_phase_weight_is_one_for_equal_grey_g_and_ratio_otherwise():
    c = jnp.linspace(-1, 1, 7)
    w = jax.vmap(lambda x: dipole.phase_weight(x, jnp.full(3, 0.3), jnp.full(3, 0.3)))(c)
    np.testing.assert_allclose(np.asarray(w), 1.0, rtol=1e-12)
    w2 = jax.vmap(lambda x: dipole.phase_weight(x, jnp.full(3, 0.5), jnp.full(3, 0.3)))(c)
    want = np.asarray(dipole.henyey_greenstein(c, 0.5) / dipole.henyey_greenstein(c, 0.3))
    np.testing.assert_allclose(np.asarray(w2), np.broadcast_to(want[:, None], (7, 3)), rtol=1e-12)


def test_zero_extinction_channel_passes_everything():
    t = dipole.sample_free_flight(0.1, 0.5, jnp.asarray([0.0, 1.0, 1.0]))
    assert np.isinf(float(t))
    w = dipole.pass_weight(jnp.asarray(2.0), jnp.asarray([0.0, 1.0, 1.0]), jnp.asarray([0.0, 1.0, 1.0]))
    assert np.all(np.isfinite(np.asarray(w)))
