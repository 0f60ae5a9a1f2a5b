"""The J01 dipole profile R_d(r), its closed-form total and its numerical guards."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole

NAMES = sorted(dipole.presets)
JENSEN = [n for n in NAMES if dipole.presets[n].table == "jensen2001"]
STACK = {
    field: np.stack([np.asarray(getattr(dipole.presets[n], field)) for n in NAMES])
    for field in ("sigma_a", "sigma_s", "g", "eta")
}

profile = jax.jit(dipole.profile, static_argnames="fdr")
total_rd = jax.jit(dipole.total_diffuse_reflectance, static_argnames="fdr")
coefficients = jax.jit(dipole.dipole_coefficients, static_argnames="fdr")


@functools.partial(jax.jit, static_argnames=("points", "fdr"))
def _integrated_profile(sigma_a, sigma_s, g, eta, points=20_001, fdr="exact"):
    # int_0^inf R_d(r) 2 pi r dr on a log grid r = e^u from 1e-7 z_r to 60/sigma_tr
    # (dipole.md sec. 2.6 unit test), trapezoid in u with dr = r du. For sigma_tr = 0 the
    # tail is a power law; integrate to 1e9 z_v (tail left out < 1e-9 relative).
    c = dipole.dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr)
    lo = 1e-7 * c.z_r
    hi = jnp.where(c.sigma_tr > 0, 60 / jnp.where(c.sigma_tr > 0, c.sigma_tr, 1), 1e9 * c.z_v)
    hi = jnp.minimum(hi, 1e9 * c.z_v)
    u = jnp.linspace(0.0, 1.0, points)[:, None]
    r = lo * (hi / lo) ** u  # (points, 3)
    rd = jax.vmap(lambda rr: dipole.profile(rr, sigma_a, sigma_s, g, eta, fdr=fdr))(r)
    integrand = 2 * jnp.pi * r * r * rd
    du = jnp.log(hi / lo) / (points - 1)
    return du * (jnp.sum(integrand, axis=0) - 0.5 * (integrand[0] + integrand[-1]))


def test_closed_form_matches_numerical_integral_for_every_preset():
    numeric = jax.vmap(_integrated_profile)(*(jnp.asarray(STACK[k]) for k in ("sigma_a", "sigma_s", "g", "eta")))
    closed = jax.vmap(total_rd)(*(jnp.asarray(STACK[k]) for k in ("sigma_a", "sigma_s", "g", "eta")))
    alpha_prime = np.asarray(jax.vmap(coefficients)(*(jnp.asarray(STACK[k]) for k in ("sigma_a", "sigma_s", "g", "eta"))).alpha_prime)
    numeric, closed = np.asarray(numeric), np.asarray(closed)
    scattering = alpha_prime > 0
    assert scattering.sum() >= 3 * len(NAMES) - 8
    # Relative error < 1e-3 wherever anything scatters (all Jensen rows included) ...
    rel = np.abs(numeric - closed)[scattering] / closed[scattering]
    assert rel.max() < 1e-3, [NAMES[i] for i in np.nonzero(np.abs(numeric - closed) / np.maximum(closed, 1e-300) >= 1e-3)[0]]
    # ... and both exactly zero without scattering (e.g. merlot G and B: sigma_s = 0).
    assert np.all(numeric[~scattering] == 0) and np.all(closed[~scattering] == 0)


def test_closed_form_matches_numerical_integral_with_fit():
    p = dipole.preset("skimmilk")
    numeric = _integrated_profile(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="fit")
    np.testing.assert_allclose(numeric, total_rd(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="fit"), rtol=1e-6)


@pytest.mark.parametrize("fdr", ["fit", "exact"])
def test_marble_total_reflectance(fdr):
    # dipole.md sec. 2.6: marble at eta 1.5 gives (0.830, 0.791, 0.753), matching J01's
    # printed (0.83, 0.79, 0.75). The sheet used the J01 F_dr fit (0.8302, 0.7910, 0.7526);
    # with the exact F_dr it is (0.8303, 0.7911, 0.7528): the same to 3 decimals.
    p = dipole.preset("marble")
    np.testing.assert_allclose(total_rd(p.sigma_a, p.sigma_s, p.g, 1.5, fdr=fdr), [0.830, 0.791, 0.753], atol=5e-4)


@pytest.mark.parametrize("fdr", ["fit", "exact"])
def test_wholemilk_profile_values(fdr):
    # dipole.md sec. 2.5: Wholemilk R at eta 1.3: R_d(0) = 0.543, R_d(1 mm) = 0.0418,
    # R_d(10 mm) = 1.25e-4 mm^-2. Computed with the fit (0.54296, 0.041767, 1.2516e-4);
    # the exact F_dr gives 0.54299, 0.041780: both round to the sheet's digits.
    p = dipole.preset("wholemilk")
    values = [float(profile(r, p.sigma_a, p.sigma_s, p.g, 1.3, fdr=fdr)[0]) for r in (0.0, 1.0, 10.0)]
    np.testing.assert_allclose(values[0], 0.543, atol=5e-4)
    np.testing.assert_allclose(values[1], 0.0418, atol=5e-5)
    np.testing.assert_allclose(values[2], 1.25e-4, atol=5e-7)


def test_profile_positive_and_decreasing():
    r = jnp.concatenate([jnp.zeros(1), jnp.logspace(-4, 3, 400)])
    for name in NAMES:
        p = dipole.preset(name)
        rd = np.asarray(jax.vmap(lambda rr: profile(rr, p.sigma_a, p.sigma_s, p.g, p.eta))(r))
        c = coefficients(p.sigma_a, p.sigma_s, p.g, p.eta)
        assert np.all(np.diff(rd, axis=0) <= 0), name
        for ch in range(3):
            if float(c.alpha_prime[ch]) > 0:
                near = np.asarray(r) <= 10 / max(float(c.sigma_tr[ch]), 1e-3)
                assert np.all(rd[near, ch] > 0), (name, ch)
                assert np.all(np.diff(rd[near, ch]) < 0), (name, ch)


def test_coefficients_definitions():
    # J01 / dipole.md sec. 2.1-2.4, with Narasimhan's regular milk (sigma_s, g given):
    # the reduced coefficients must be used (errata B3-B5).
    p = dipole.preset("regular_milk")
    c = coefficients(p.sigma_a, p.sigma_s, p.g, p.eta)
    s_prime = p.sigma_s * (1 - p.g)
    t_prime = p.sigma_a + s_prime
    np.testing.assert_allclose(c.sigma_s_prime, s_prime, rtol=1e-14)
    np.testing.assert_allclose(c.sigma_t_prime, t_prime, rtol=1e-14)
    np.testing.assert_allclose(c.alpha_prime, s_prime / t_prime, rtol=1e-14)
    np.testing.assert_allclose(c.one_minus_alpha_prime, p.sigma_a / t_prime, rtol=1e-14)
    np.testing.assert_allclose(c.sigma_tr, np.sqrt(3 * p.sigma_a * t_prime), rtol=1e-13)
    np.testing.assert_allclose(c.D, 1 / (3 * t_prime), rtol=1e-14)
    np.testing.assert_allclose(c.z_r, 1 / t_prime, rtol=1e-14)
    np.testing.assert_allclose(c.z_v, c.z_r + 4 * c.A * c.D, rtol=1e-14)
    np.testing.assert_allclose(c.A, dipole.boundary_term(1.33), rtol=1e-14)
    np.testing.assert_allclose(c.sigma_t, p.sigma_a + p.sigma_s, rtol=1e-14)
    np.testing.assert_allclose(c.alpha, p.sigma_s / (p.sigma_a + p.sigma_s), rtol=1e-14)
    # sigma_tr from the TOML (computed there from sigma_s', pbrt digits): Narasimhan's
    # sigma_t is ~4x sigma_t', so using unreduced values would be far off.
    np.testing.assert_allclose(c.sigma_tr, [0.14472, 0.28374, 0.65415], rtol=2e-3)


# Extreme materials: (sigma_a, sigma_s, g, eta) per channel.
EXTREMES = {
    "alpha_prime_to_one": ([1e-7 * 2.0, 1e-7 * 3.0, 1e-7 * 4.0], [2.0, 3.0, 4.0], [0.0, 0.5, 0.9], 1.3),
    "alpha_prime_to_zero": ([1.0, 2.0, 3.0], [1e-9, 1e-12, 0.0], [0.0, 0.0, 0.0], 1.3),
    "no_absorption": ([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.3, 0.8], 1.3),
    "huge_sigma_t": ([1e2, 1.0, 1e5], [1e5, 1e5, 1e2], [0.0, 0.9, 0.0], 1.5),
    "tiny_sigma_t": ([1e-7, 1e-6, 1e-5], [1e-5, 1e-5, 1e-6], [0.0, 0.5, 0.0], 1.33),
    "eta_one": ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 1.0),
    "eta_below_one": ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.7, 0.7, 0.7], 0.9),
}


def _extreme_functions(fdr):
    def functions(sigma_a, sigma_s, g, eta):
        out = [dipole.total_diffuse_reflectance(sigma_a, sigma_s, g, eta, fdr=fdr)]
        for r in (0.0, 0.5, 10.0):
            out.append(dipole.profile(r, sigma_a, sigma_s, g, eta, fdr=fdr))
        return jnp.stack(out)  # (4, 3)

    return functions


@pytest.mark.parametrize(
    "dtype, fdr", [(jnp.float32, "exact"), (jnp.float64, "exact"), (jnp.float64, "fit")]
)
def test_extremes_finite_values_and_gradients(dtype, fdr):
    functions = _extreme_functions(fdr)
    jac = jax.jit(jax.jacrev(functions, argnums=(0, 1, 2, 3)))
    values = jax.jit(functions)
    for name, args in EXTREMES.items():
        args = [jnp.asarray(a, dtype) for a in args]
        v = values(*args)
        assert v.dtype == dtype
        assert np.all(np.isfinite(v)) and np.all(np.asarray(v) >= 0), (name, v)
        assert np.all(np.asarray(v[0]) <= 1), name
        for arg_name, g in zip(("sigma_a", "sigma_s", "g", "eta"), jac(*args)):
            assert g.dtype == dtype
            assert np.all(np.isfinite(g)), (name, arg_name, g)


def test_limits_have_the_right_values():
    # alpha' = 1 (sigma_a = 0): R_d = (1/2)(1 + 1) = 1, all light comes back.
    np.testing.assert_allclose(total_rd([0.0] * 3, [1.0, 2.0, 3.0], [0.0] * 3, 1.3), 1.0, rtol=1e-15)
    # alpha' = 0: nothing scatters back.
    np.testing.assert_array_equal(total_rd([1.0] * 3, [0.0] * 3, [0.0] * 3, 1.3), 0.0)
    # float32 near alpha' = 1 keeps 1 - alpha' (computed as sigma_a / sigma_t').
    c = coefficients(np.float32([2e-7] * 3), np.float32([2.0] * 3), np.float32([0.0] * 3), np.float32(1.3))
    np.testing.assert_allclose(c.one_minus_alpha_prime, 1e-7, rtol=1e-6)


def test_gradients_match_finite_differences():
    p = dipole.preset("skimmilk")
    args = [jnp.asarray(p.sigma_a), jnp.asarray(p.sigma_s), jnp.asarray([0.1, 0.2, 0.3]), jnp.asarray(1.3)]

    def scalar(sigma_a, sigma_s, g, eta):
        w = jnp.array([0.3, 0.5, 0.2])
        return jnp.sum(w * (dipole.total_diffuse_reflectance(sigma_a, sigma_s, g, eta) + dipole.profile(2.0, sigma_a, sigma_s, g, eta)))

    grads = jax.jit(jax.grad(scalar, argnums=(0, 1, 2, 3)))(*args)
    f = jax.jit(scalar)
    for i, grad in enumerate(grads):
        base = np.asarray(args[i], dtype=np.float64)
        for j in np.ndindex(base.shape):
            h = 1e-6 * max(abs(float(base[j])), 1e-3)
            up, down = base.copy(), base.copy()
            up[j] += h
            down[j] -= h
            a_up, a_down = list(args), list(args)
            a_up[i], a_down[i] = jnp.asarray(up), jnp.asarray(down)
            fd = (float(f(*a_up)) - float(f(*a_down))) / (2 * h)
            np.testing.assert_allclose(float(np.asarray(grad)[j]), fd, rtol=1e-5, atol=1e-8)
