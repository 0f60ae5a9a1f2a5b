"""Diffuse Fresnel reflectance F_dr (quadrature and fits) and the boundary term A."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole

# Jitted once per shape and dtype: eager dispatch of each primitive is slower to compile.
fdr_exact = jax.jit(dipole.diffuse_fresnel_reflectance)
fdr_fit = jax.jit(dipole.diffuse_fresnel_reflectance_fit)
boundary = jax.jit(dipole.boundary_term, static_argnames="fdr")
fresnel = jax.jit(dipole.fresnel_reflectance)


def _dense_fdr(eta, points=200_001):
    # Independent reference: F_dr = 2 int_0^1 F_r(mu) mu dmu (dipole.md sec. 2.3) with the
    # exact fresnel_reflectance for light going inside -> outside (negative cosine), by
    # the numpy trapezoid rule on 200k points over the whole hemisphere (kink included).
    mu = np.linspace(0.0, 1.0, points)
    f = np.asarray(fresnel(-mu, eta))
    return np.trapezoid(2 * f * mu, mu)


@pytest.mark.parametrize("eta", [0.7, 0.8, 0.9, 0.95, 1.05, 1.1, 1.3, 1.33, 1.5, 1.8, 2.0])
def test_quadrature_matches_dense_integral(eta):
    np.testing.assert_allclose(fdr_exact(eta), _dense_fdr(eta), atol=2e-7)


def test_reference_values():
    # dipole.md sec. 2.3 ("checked here"): exact 0.44446 (1.3), 0.59635 (1.5), and
    # 0.06113 at eta = 1/1.3 (external reflectance at 1.3); J01 fit 0.44476, 0.59673.
    exact = fdr_exact(jnp.array([1.3, 1.5, 1 / 1.3]))
    np.testing.assert_allclose(exact, [0.44446, 0.59635, 0.06113], atol=6e-6)
    fit = fdr_fit(jnp.array([1.3, 1.5]))
    np.testing.assert_allclose(fit, [0.44476, 0.59673], atol=6e-6)
    # d'Eon-Irving branch at 1/1.3: 0.06112 (dipole.md sec. 2.3 (b)).
    np.testing.assert_allclose(fdr_fit(1 / 1.3), 0.06112, atol=6e-6)


def test_boundary_term_reference_values():
    # A(1.3) = 2.6021, A(1.33) = 2.7904, A(1.5) = 3.9595 in dipole.md sec. 2.3 come from
    # the J01 F_dr fit; with the exact F_dr they are 2.6001, 2.7880 (not printed there),
    # 3.9547 (computed from the sheet's exact F_dr 0.44446, 0.59635).
    etas = jnp.array([1.3, 1.33, 1.5])
    np.testing.assert_allclose(boundary(etas, fdr="fit"), [2.6021, 2.7904, 3.9595], atol=6e-5)
    f = np.array([0.44446, 0.59635])
    np.testing.assert_allclose(
        boundary(jnp.array([1.3, 1.5])), (1 + f) / (1 - f), atol=1e-4
    )
    assert float(boundary(1.0)) == 1.0


# The error table stated in diffuse_fresnel_reflectance_fit's docstring.
FIT_ERRORS = [
    ((0.5, 0.9), 5e-5, 1.5e-3),
    ((0.9, 0.9999), 2.2e-4, None),
    ((1.0, 1.2), 1.6e-3 + 1e-9, None),
    ((1.2, 2.0), 5.1e-4, 1e-3),
    ((2.0, 3.0), 1.6e-2, 1.8e-2),
]


@pytest.mark.parametrize("interval, max_abs, max_rel", FIT_ERRORS)
def test_fit_within_stated_error(interval, max_abs, max_rel):
    eta = jnp.linspace(*interval, 301)
    exact = np.asarray(fdr_exact(eta))
    fit = np.asarray(fdr_fit(eta))
    assert np.max(np.abs(fit - exact)) <= max_abs
    if max_rel is not None:
        assert np.max(np.abs(fit - exact) / exact) <= max_rel


def test_eta_one_continuity_and_kink():
    f = fdr_exact
    assert float(f(1.0)) == 0.0
    below, above = float(f(1 - 1e-6)), float(f(1 + 1e-6))
    assert 0 < below < 1e-6 and 0 < above < 3e-6
    assert abs(above - below) < 3e-6
    # One-sided slopes: F_dr(1 + d) ~ 7d/3 (TIR part 2d plus E(1 + d) ~ d/3) and
    # F_dr(1 - d) ~ d/3 (derived from F_dr = 1 - (1 - E)/eta^2; documented kink).
    h = 1e-4
    np.testing.assert_allclose(float(f(1 + h)) / h, 7 / 3, rtol=2e-3)
    np.testing.assert_allclose(float(f(1 - h)) / h, 1 / 3, rtol=2e-3)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("fdr", ["exact", "fit"])
def test_finite_gradients(dtype, fdr):
    etas = jnp.asarray([0.5, 0.9, 1 - 1e-6, 1.0, 1 + 1e-6, 1.3, 1.5, 3.0], dtype)

    def both(x):
        return dipole.diffuse_fresnel(x, fdr=fdr) + dipole.boundary_term(x, fdr=fdr)

    value, grad = jax.jit(jax.vmap(jax.value_and_grad(both)))(etas)
    assert value.dtype == dtype and grad.dtype == dtype
    assert np.all(np.isfinite(value)) and np.all(np.isfinite(grad)), (value, grad)
    # At eta = 1 nothing reflects: exact F_dr = 0 and A = 1. The fit has no such zero;
    # its value there is F + (1 + F)/(1 - F) with F the J01 fit evaluated in numpy.
    if fdr == "exact":
        np.testing.assert_allclose(value[3], 1.0, rtol=1e-6)
    else:
        f = -1.440 + 0.710 + 0.668 + 0.0636  # -1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta at 1
        np.testing.assert_allclose(value[3], f + (1 + f) / (1 - f), rtol=1e-4 if dtype == jnp.float64 else 1e-3)


def test_gradient_matches_finite_differences():
    eta = jnp.array([0.6, 0.9, 1.2, 1.5, 2.5])
    h = 1e-6
    fd = (fdr_exact(eta + h) - fdr_exact(eta - h)) / (2 * h)
    grad = jax.jit(jax.vmap(jax.grad(dipole.diffuse_fresnel_reflectance)))
    np.testing.assert_allclose(grad(eta), fd, rtol=1e-6)


def test_float32_close_to_float64():
    eta = np.linspace(0.5, 3.0, 51)
    f64 = fdr_exact(eta)
    f32 = fdr_exact(eta.astype(np.float32))
    assert f32.dtype == jnp.float32
    np.testing.assert_allclose(f32, f64, atol=2e-6)


def test_unknown_fdr_option():
    with pytest.raises(ValueError, match="fdr"):
        dipole.boundary_term(1.3, fdr="J01")
