"""Exact dielectric Fresnel: identities, Snell invariants and gradient safety."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole

# Jitted once per shape and dtype (eager dispatch compiles every primitive separately).
fresnel = jax.jit(dipole.fresnel_reflectance)
fresnel_dielectric = jax.jit(dipole.fresnel_dielectric)

ETAS = [1.3, 1.5, 0.9, 2.0, 1 / 1.5]


@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_normal_incidence(eta, side):
    # Normal incidence F = ((n1 - n2)/(n1 + n2))^2 (Born & Wolf sec. 1.5.2;
    # dipole.md sec. 1.4: 0.0170 for 1.3, 0.0400 for 1.5). Same from both sides.
    expected = ((eta - 1) / (eta + 1)) ** 2
    np.testing.assert_allclose(fresnel(side, eta), expected, rtol=1e-12)


def test_normal_incidence_reference_values():
    # dipole.md sec. 1.4 prints 0.0170 (eta 1.3) and 0.0400 (eta 1.5).
    np.testing.assert_allclose(fresnel(1.0, 1.3), 0.0170, atol=5e-5)
    np.testing.assert_allclose(fresnel(1.0, 1.5), 0.0400, atol=5e-5)


@pytest.mark.parametrize("eta", ETAS)
def test_brewster(eta):
    # At Brewster's angle tan(theta_B) = n2/n1, r_p = 0 and theta_i + theta_t = 90 deg,
    # so r_s = (n1^2 - n2^2)/(n1^2 + n2^2) and F = r_s^2 / 2 (Born & Wolf sec. 1.5.3).
    # From outside n2/n1 = eta; from inside n2/n1 = 1/eta (negative cosine).
    for ratio, sign in [(eta, 1.0), (1 / eta, -1.0)]:
        cos_b = 1 / np.sqrt(1 + ratio**2)
        r_s = (1 - ratio**2) / (1 + ratio**2)
        value = fresnel(sign * cos_b, eta)
        np.testing.assert_allclose(value, 0.5 * r_s**2, rtol=1e-10)


@pytest.mark.parametrize("eta", [1.3, 1.5, 2.0])
def test_total_internal_reflection(eta):
    # Beyond theta_c = arcsin(n2/n1) (dipole.md sec. 1.1), going to the lower index.
    theta_c = np.arcsin(1 / eta)
    for theta in np.linspace(theta_c + 1e-6, np.pi / 2, 7):
        # From inside an optically denser object.
        assert float(fresnel(-np.cos(theta), eta)) == 1.0
        # From outside into an optically thinner object (eta' = 1/eta < 1).
        assert float(fresnel(np.cos(theta), 1 / eta)) == 1.0
    # Just below the critical angle it is not total.
    assert float(fresnel(-np.cos(theta_c - 1e-3), eta)) < 1.0


@pytest.mark.parametrize("eta", ETAS)
def test_reciprocity(eta):
    # F_r is the same for the pair (theta_i, theta_t) seen from either side (Stokes
    # relations). Light from outside at cos_i refracts to cos_t; light from inside at
    # cos_t must have the same reflectance.
    rng = np.random.default_rng(1)
    cos_i = rng.uniform(0.0, 1.0, 200)
    f_out, cos_t, _ = fresnel_dielectric(cos_i, eta)
    passes = np.asarray(f_out) < 1  # no TIR
    f_in = fresnel(-np.asarray(cos_t), eta)
    np.testing.assert_allclose(np.asarray(f_in)[passes], np.asarray(f_out)[passes], atol=1e-10)


@pytest.mark.parametrize("eta", ETAS)
def test_snell_invariants(eta):
    # Build t = eta_rel i + (eta_rel cos_i - cos_t) n (pbrt-v3 Refract; dipole.md sec. 1.2)
    # with n the normal on the incident side and eta_rel = n1/n2, from fresnel_dielectric's
    # cos_t, for seeded random directions and normals.
    rng = np.random.default_rng(7)
    normal = rng.normal(size=(500, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cos_theta = -np.sum(d * normal, axis=1)  # convention: against the outward normal
    f, cos_t, eta_seen = (np.asarray(x) for x in fresnel_dielectric(cos_theta, eta))
    incident_normal = np.where(cos_theta[:, None] >= 0, normal, -normal)
    cos_i = np.abs(cos_theta)
    eta_rel = 1 / eta_seen  # n1 / n2
    t = eta_rel[:, None] * d + (eta_rel * cos_i - cos_t)[:, None] * incident_normal
    ok = f < 1  # a refracted ray exists
    assert ok.sum() > 200
    t, d, n_i = t[ok], d[ok], incident_normal[ok]
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1, atol=1e-12)
    # n1 sin(theta_i) = n2 sin(theta_t), i.e. |d x n| = eta_seen |t x n|.
    sin_i = np.linalg.norm(np.cross(d, n_i), axis=1)
    sin_t = np.linalg.norm(np.cross(t, n_i), axis=1)
    np.testing.assert_allclose(sin_i, eta_seen[ok] * sin_t, atol=1e-12)
    # cos_t is the cosine with the normal on the far side; t, d, n coplanar.
    np.testing.assert_allclose(-np.sum(t * n_i, axis=1), cos_t[ok], atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(np.stack([d, n_i, t], axis=1)), 0, atol=1e-12)


def _critical_cosines(eta):
    c = np.sqrt(1 - 1 / eta**2)  # light from inside, eta > 1
    return [-c, -c - 1e-7, -c + 1e-7]


_value_and_grads = jax.jit(
    jax.vmap(jax.value_and_grad(dipole.fresnel_reflectance, argnums=(0, 1)), in_axes=(0, None))
)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("eta", [1.3, 1.5, 1.0, 0.9])
def test_finite_values_and_gradients_at_edges(dtype, eta):
    # Grazing incidence (exactly, and +-tiny from either side), normal incidence, and the
    # critical angle exactly and +-1e-7 (from inside for eta > 1; from outside for eta < 1).
    cosines = [0.0, 1e-30, -1e-30, 1e-7, -1e-7, 1.0, -1.0]
    if eta > 1:
        cosines += _critical_cosines(eta)
    if eta < 1:
        cosines += [-c for c in _critical_cosines(1 / eta)]
    value, (g_c, g_e) = _value_and_grads(jnp.asarray(cosines, dtype), jnp.asarray(eta, dtype))
    assert value.dtype == dtype and g_c.dtype == dtype
    assert np.all((value >= 0) & (value <= 1))
    assert np.all(np.isfinite(g_c)) and np.all(np.isfinite(g_e)), (cosines, g_c, g_e)


def test_eta_one_is_transparent():
    # r_s = r_p = 0 at eta = 1 (dipole.md sec. 1.4), away from exactly grazing incidence
    # (where 1 - (1 - c^2) loses c^2 to round-off and F_r falls back to 1).
    cos = np.concatenate([np.linspace(-1, -1e-3, 50), np.linspace(1e-3, 1, 50)])
    np.testing.assert_allclose(fresnel(cos, 1.0), 0, atol=1e-12)


def test_gradient_matches_finite_differences():
    # Central differences in float64 with step ~ eps^(1/3) (optimistix tests/helpers.py idea).
    grad = jax.jit(jax.grad(dipole.fresnel_reflectance, argnums=(0, 1)))
    h = 1e-6
    for cos, eta in [(0.3, 1.3), (-0.9, 1.5), (0.7, 0.9), (-0.2, 0.8)]:
        g_c, g_e = grad(cos, eta)
        fd_c = (fresnel(cos + h, eta) - fresnel(cos - h, eta)) / (2 * h)
        fd_e = (fresnel(cos, eta + h) - fresnel(cos, eta - h)) / (2 * h)
        np.testing.assert_allclose(g_c, fd_c, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(g_e, fd_e, rtol=1e-6, atol=1e-9)
