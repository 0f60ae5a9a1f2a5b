"""Single scattering: Henyey-Greenstein, distance sampling, exit distance and the integrand."""

import jax
import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
import pytest

import dipole

hg = jax.jit(dipole.henyey_greenstein)
sample_hg = jax.jit(dipole.sample_henyey_greenstein)
exit_distance = jax.jit(dipole.refracted_exit_distance)
single = jax.jit(dipole.single_scattering)

G_VALUES = [-0.9, -0.3, 0.0, 1e-4, 0.5, 0.9, 0.99]


def _mu_grid(g, points=400_001):
    # Cosine grid clustered at the forward (g > 0) or backward (g < 0) peak: for
    # g = 0.99 the peak has width (1 - g)^2 = 1e-4 in mu.
    t = np.linspace(0.0, 1.0, points)
    one_minus = 2 * t**4  # 1 - mu in [0, 2], dense near mu = 1
    mu = 1 - one_minus
    return mu[::-1] if g >= 0 else -mu


@pytest.mark.parametrize("g", G_VALUES)
def test_hg_normalised_with_mean_cosine_g(g):
    # int p dOmega = 1 and int cos p dOmega = g (Henyey & Greenstein 1941; pbrt-v3 PhaseHG).
    mu = np.sort(_mu_grid(g))
    p = np.asarray(hg(jnp.asarray(mu), g))
    np.testing.assert_allclose(2 * np.pi * np.trapezoid(p, mu), 1.0, atol=2e-6)
    np.testing.assert_allclose(2 * np.pi * np.trapezoid(mu * p, mu), g, atol=2e-6)


def test_hg_sign_convention():
    # cos_theta between PROPAGATION directions: g > 0 favours forward propagation
    # (dipole.md sec. 2.8), e.g. p(+1) / p(-1) = ((1 + g)/(1 - g))^3.
    g = 0.8
    forward, backward = float(hg(1.0, g)), float(hg(-1.0, g))
    np.testing.assert_allclose(forward / backward, ((1 + g) / (1 - g)) ** 3, rtol=1e-12)
    # Building an outgoing direction from a sampled cosine: mean w_in . w_out = g > 0.
    rng = np.random.default_rng(3)
    xi = rng.random((2, 100_000))
    mu = np.asarray(sample_hg(jnp.asarray(xi[0]), g))
    phi = 2 * np.pi * xi[1]
    sin = np.sqrt(1 - mu * mu)
    w_in = np.array([0.0, 0.0, 1.0])
    w_out = np.stack([sin * np.cos(phi), sin * np.sin(phi), mu], axis=1)
    mean = np.mean(w_out @ w_in)
    assert mean > 0.7
    np.testing.assert_allclose(mean, g, atol=4 * np.std(mu) / np.sqrt(mu.size))


@pytest.mark.parametrize("g", [-0.7, 0.0, 0.3, 0.9])
def test_hg_sampler_chi_square(g):
    # 200k samples in 30 equiprobable bins against the CDF obtained by integrating the
    # pdf numerically (independent of the closed-form inversion).
    mu = np.sort(_mu_grid(g))
    p = 2 * np.pi * np.asarray(hg(jnp.asarray(mu), g))
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(mu))])
    cdf /= cdf[-1]
    n, bins = 200_000, 30
    edges = np.interp(np.linspace(0, 1, bins + 1), cdf, mu)
    edges[0], edges[-1] = -1.0, 1.0
    expected = n * np.diff(np.interp(edges, mu, cdf))
    samples = np.asarray(sample_hg(jnp.asarray(np.random.default_rng(11).random(n)), g))
    assert np.all(np.abs(samples) <= 1)
    observed, _ = np.histogram(samples, bins=edges)
    stat = np.sum((observed - expected) ** 2 / expected)
    assert float(jsp.gammaincc((bins - 1) / 2, stat / 2)) > 1e-3, stat


def test_hg_sampler_matches_pbrt_form():
    # pbrt-v3 medium.cpp: cos = (1 + g^2 - ((1 - g^2)/(1 - g + 2 g xi))^2) / (2g) for
    # |g| >= 1e-3 (written here for the propagation convention), 1 - 2 xi otherwise.
    xi = np.linspace(0, 1, 101)
    for g in [-0.95, -0.5, 0.2, 0.7, 0.99]:
        pbrt = (1 + g * g - ((1 - g * g) / (1 - g + 2 * g * xi)) ** 2) / (2 * g)
        np.testing.assert_allclose(sample_hg(jnp.asarray(xi), g), pbrt, atol=1e-12)
    np.testing.assert_allclose(sample_hg(jnp.asarray(xi), 0.0), 2 * xi - 1, atol=1e-15)
    # Ends: xi = 0 backward, xi = 1 forward, for any g.
    for g in [-0.999, 0.0, 0.999]:
        np.testing.assert_allclose(sample_hg(jnp.asarray([0.0, 1.0]), g), [-1.0, 1.0], atol=1e-12)


def test_scatter_distance_sampling():
    # s = -ln(1 - xi)/sigma_t, density sigma_t e^(-sigma_t s) (J01; errata B7 sign fix).
    sigma_t = jnp.asarray([0.5, 2.0, 30.0])
    xi = jnp.asarray(np.random.default_rng(5).random((100_000, 1)))
    s = np.asarray(jax.jit(dipole.sample_scatter_distance)(xi, sigma_t))
    assert np.all(s >= 0)
    np.testing.assert_allclose(s.mean(axis=0), 1 / np.asarray(sigma_t), rtol=0.02)
    assert float(dipole.sample_scatter_distance(0.0, 2.0)) == 0.0
    grid = np.linspace(0, 40, 400_001)[:, None]
    pdf = np.asarray(jax.jit(dipole.scatter_distance_pdf)(jnp.asarray(grid), sigma_t))
    np.testing.assert_allclose(np.trapezoid(pdf, grid[:, 0], axis=0), 1.0, atol=1e-6)
    # The sampled distance has that density: P(s < x) = 1 - e^(-sigma_t x).
    np.testing.assert_allclose((s < 0.3).mean(axis=0), 1 - np.exp(-0.3 * np.asarray(sigma_t)), atol=4e-3)


def test_refracted_exit_distance():
    # s_i' = s_i |cos_i| / sqrt(1 - (1/eta)^2 (1 - cos_i^2)) (J01; dipole.md sec. 2.8).
    for eta in [0.8, 0.9, 1.0, 1.3, 1.5]:
        np.testing.assert_allclose(exit_distance(2.5, 1.0, eta), 2.5, rtol=1e-15)
    # Planar geometry: depth s_i cos_i, refracted cosine from Snell's law.
    cos_i, eta, s_i = 0.6, 1.3, 1.7
    cos_t = np.sqrt(1 - (1 - cos_i**2) / eta**2)
    np.testing.assert_allclose(exit_distance(s_i, cos_i, eta), s_i * cos_i / cos_t, rtol=1e-14)
    # eta < 1: beyond the critical angle the root is clamped: large but finite, and the
    # gradient stays finite; F_t = 0 there so single scattering vanishes.
    cos = jnp.linspace(0.0, 1.0, 101)
    for dtype in (jnp.float32, jnp.float64):
        d = exit_distance(jnp.asarray(1.0, dtype), cos.astype(dtype), jnp.asarray(0.9, dtype))
        assert d.dtype == dtype and np.all(np.isfinite(d)) and np.all(d >= 0)
        grads = jax.jit(jax.vmap(jax.grad(dipole.refracted_exit_distance, argnums=(0, 1, 2)), in_axes=(None, 0, None)))(
            jnp.asarray(1.0, dtype), cos.astype(dtype), jnp.asarray(0.9, dtype)
        )
        assert all(np.all(np.isfinite(g)) for g in grads)


def _fresnel_r_numpy(cos_i, n):
    # Independent exact unpolarised Fresnel, light from index 1 into index n (Born & Wolf).
    sin_t2 = (1 - cos_i**2) / n**2
    cos_t = np.sqrt(1 - sin_t2)
    r_s = (cos_i - n * cos_t) / (cos_i + n * cos_t)
    r_p = (n * cos_i - cos_t) / (n * cos_i + cos_t)
    return 0.5 * (r_s**2 + r_p**2)


def test_single_scattering_by_hand():
    s_o, s_i, cos_o, cos_i, cos_phase, eta = 0.4, 0.9, 0.8, 0.6, 0.3, 1.3
    sigma_a = np.array([0.002, 0.004, 0.02])
    sigma_s = np.array([18.0, 20.0, 22.0])
    g = np.array([0.75, 0.7, 0.65])
    sigma_t = sigma_a + sigma_s
    s_i_prime = s_i * cos_i / np.sqrt(1 - (1 - cos_i**2) / eta**2)
    phase = (1 - g**2) / (4 * np.pi * (1 + g**2 - 2 * g * cos_phase) ** 1.5)
    transmit = (1 - _fresnel_r_numpy(cos_o, eta)) * (1 - _fresnel_r_numpy(cos_i, eta))
    expected = sigma_s * np.exp(-sigma_t * s_o) * transmit * phase * np.exp(-sigma_t * s_i_prime)
    args = (s_o, s_i, cos_o, cos_i, cos_phase, sigma_a, sigma_s, g, eta)
    value = np.asarray(single(*args))
    np.testing.assert_allclose(value, expected, rtol=1e-12)
    # Estimator 2 of dipole.md sec. 2.8: dividing by the s_o pdf leaves
    # alpha F p e^(-sigma_t s_i') -- attenuation along s_o is counted exactly once (B8/B9).
    ratio = value / np.asarray(dipole.scatter_distance_pdf(s_o, sigma_t))
    np.testing.assert_allclose(
        ratio, sigma_s / sigma_t * transmit * phase * np.exp(-sigma_t * s_i_prime), rtol=1e-12
    )


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_single_scattering_extremes_finite(dtype):
    geometry = [  # s_o, s_i, cos_o, cos_i, cos_phase
        (0.0, 0.0, 1.0, 1.0, 1.0),
        (0.0, 1.0, 0.0, 1.0, -1.0),  # grazing view
        (1.0, 0.0, 1.0, 0.0, 1.0),  # grazing light
        (3.0, 5.0, 1e-8, 1e-8, 0.0),
        (1e3, 1e3, 0.5, 0.3, 0.99),
        (0.5, 0.5, 0.2, 0.3, 1.0),  # eta < 1: beyond the critical angle from outside
    ]
    materials = [
        ([0.0, 1e-7, 0.01], [10.0, 1e-9, 0.0], [0.0, 0.99, -0.99], 1.33),
        ([1e5, 1.0, 1e-5], [1e5, 1e5, 1e-5], [0.9, 0.0, 0.5], 1.5),
        ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.7, 0.7, 0.7], 0.9),
        ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.7, 0.7, 0.7], 1.0),
    ]
    grad = jax.jit(jax.jacrev(dipole.single_scattering, argnums=tuple(range(9))))
    for geo in geometry:
        for mat in materials:
            args = [jnp.asarray(x, dtype) for x in (*geo, *mat)]
            value = single(*args)
            assert value.dtype == dtype
            assert np.all(np.isfinite(value)) and np.all(value >= 0), (geo, mat, value)
            for g in grad(*args):
                assert np.all(np.isfinite(g)), (geo, mat)
    # TIR on entry for eta < 1 (cos_i = 0.3 < sqrt(1 - 0.81)): the integrand is zero.
    assert np.all(single(0.5, 0.5, 0.9, 0.3, 1.0, *materials[2]) == 0)


def test_hg_extremes_finite():
    hg_grad = jax.jit(jax.vmap(jax.grad(dipole.henyey_greenstein, argnums=(0, 1)), in_axes=(0, None)))
    for dtype in (jnp.float32, jnp.float64):
        cos = jnp.asarray([-1.0, 0.0, 1.0], dtype)
        for g in (-0.999, 0.0, 0.999):
            v = hg(cos, jnp.asarray(g, dtype))
            d = hg_grad(cos, jnp.asarray(g, dtype))
            assert v.dtype == dtype and np.all(np.isfinite(v)) and np.all(v > 0)
            assert all(np.all(np.isfinite(x)) for x in d)
            xi = jnp.asarray([0.0, float(jnp.finfo(dtype).eps), 0.5, 1 - float(jnp.finfo(dtype).eps), 1.0], dtype)
            mu = sample_hg(xi, jnp.asarray(g, dtype))
            assert mu.dtype == dtype and np.all(np.abs(mu) <= 1)
