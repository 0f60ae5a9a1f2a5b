"""Exact-inversion radius sampling of the dipole profile: pdf, cdf and sampler agree."""

import jax
import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
import pytest

import dipole

# Jitted and vmapped over the leading axis of r (rows of shape (3,), one radius per
# channel, or scalars); eager dispatch would compile every primitive separately.
_ROWS = (0, None, None, None, None)
sample = jax.jit(jax.vmap(dipole.sample_radius, in_axes=(0, 0, None, None, None, None)))
pdf = jax.jit(jax.vmap(dipole.radius_pdf, in_axes=_ROWS))
cdf = jax.jit(jax.vmap(dipole.radius_cdf, in_axes=_ROWS))
profile = jax.jit(jax.vmap(dipole.profile, in_axes=_ROWS))
r_max_of = jax.jit(dipole.max_radius)
truncated = jax.jit(dipole.truncated_diffuse_reflectance)
total = jax.jit(dipole.total_diffuse_reflectance)
coefficients = jax.jit(dipole.dipole_coefficients)


def _material(name):
    p = dipole.preset(name)
    return tuple(jnp.asarray(x, jnp.float64) for x in (p.sigma_a, p.sigma_s, p.g, p.eta))


MATERIALS = {
    name: _material(name)
    for name in ("wholemilk", "skimmilk", "marble", "regular_milk", "ketchup", "spectralon", "espresso")
}
MATERIALS["milk_in_glass"] = MATERIALS["regular_milk"][:3] + (jnp.asarray(1.35 / 1.5, jnp.float64),)
MATERIALS["merlot"] = _material("merlot")  # alpha' = 0 in G and B


def _log_grid(lo, hi, points):
    # (points, 3) grid per channel, from lo to hi (both (3,)).
    u = np.linspace(0.0, 1.0, points)[:, None]
    return jnp.asarray(lo * (hi / lo) ** u)


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_pdf_integrates_to_one(name):
    args = MATERIALS[name]
    r_max = np.asarray(r_max_of(*args))
    z_r = np.asarray(coefficients(*args).z_r)
    r = _log_grid(1e-8 * z_r, r_max, 40_001)
    p = np.asarray(pdf(r, *args))
    integrand = 2 * np.pi * np.asarray(r) ** 2 * p  # p 2 pi r dr with dr = r du
    du = np.log(r_max / (1e-8 * z_r)) / (r.shape[0] - 1)
    integral = du * (integrand.sum(axis=0) - 0.5 * (integrand[0] + integrand[-1]))
    np.testing.assert_allclose(integral, 1.0, atol=1e-6)


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_pdf_is_the_normalised_profile(name):
    args = MATERIALS[name]
    r_max = np.asarray(r_max_of(*args))
    rows = _log_grid(1e-3 * r_max, (1 - 1e-9) * r_max, 50)
    weight = np.asarray(truncated(*args))
    p = np.asarray(pdf(rows, *args))
    rd = np.asarray(profile(rows, *args))
    np.testing.assert_allclose(p * weight, rd, rtol=1e-10, atol=1e-300)
    # Zero beyond r_max; the truncated total keeps >= 99.9 % of the total (r_max definition).
    beyond = np.asarray(pdf(jnp.asarray(r_max)[None] * 1.0001, *args))
    assert np.all(beyond == 0)
    full = np.asarray(total(*args))
    assert np.all(weight <= full * (1 + 1e-12))
    assert np.all(weight >= dipole.RADIUS_CDF_MAX * full)


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_cdf_consistent_with_pdf(name):
    args = MATERIALS[name]
    r_max = np.asarray(r_max_of(*args))
    ends = np.asarray(cdf(jnp.stack([jnp.zeros(3), jnp.asarray(r_max)]), *args))
    np.testing.assert_allclose(ends[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(ends[1], 1.0, rtol=1e-12)
    rows = _log_grid(1e-4 * r_max, 0.999 * r_max, 40)
    c = np.asarray(cdf(rows, *args))
    assert np.all(np.diff(c, axis=0) > 0)
    # dCDF/dr = 2 pi r p(r), per channel (central differences in float64; the step 1e-5 r
    # balances round-off where the CDF is close to 1 against truncation error).
    h = 1e-5 * rows
    slope = (np.asarray(cdf(rows + h, *args)) - np.asarray(cdf(rows - h, *args))) / (2 * np.asarray(h))
    p = np.asarray(pdf(rows, *args))
    np.testing.assert_allclose(slope, 2 * np.pi * np.asarray(rows) * p, rtol=1e-6)


@pytest.mark.parametrize("name", ["wholemilk", "skimmilk", "marble"])
def test_sampler_chi_square(name):
    # Histogram of 200k samples in 30 bins of equal probability per channel against
    # radius_cdf (mitsuba chi2 test idea; STYLE.md "chi^2-test samplers against their pdf").
    args = MATERIALS[name]
    n, bins = 200_000, 30
    rng = np.random.default_rng(12345)
    xi = rng.random((2, n))
    r = np.asarray(sample(jnp.asarray(xi[0]), jnp.asarray(xi[1]), *args))
    r_max = np.asarray(r_max_of(*args))
    assert np.all(r >= 0) and np.all(r <= r_max)
    grid = np.asarray(_log_grid(1e-6 * r_max, r_max, 20_000))
    c_grid = np.asarray(cdf(jnp.asarray(grid), *args))
    for ch in range(3):
        edges = np.interp(np.linspace(0, 1, bins + 1)[1:-1], c_grid[:, ch], grid[:, ch])
        edges = np.concatenate([[0.0], edges, [r_max[ch]]])
        c_edges = np.asarray(cdf(jnp.asarray(np.repeat(edges[:, None], 3, 1)), *args))[:, ch]
        expected = n * np.diff(c_edges)
        observed, _ = np.histogram(r[:, ch], bins=edges)
        stat = np.sum((observed - expected) ** 2 / expected)
        p_value = float(jsp.gammaincc((bins - 1) / 2, stat / 2))
        assert p_value > 1e-3, (name, ch, stat)


@pytest.mark.parametrize("name", ["wholemilk", "marble", "spectralon", "ketchup", "milk_in_glass"])
def test_sampler_inverts_each_monopole(name):
    # xi1 = 0 always picks the real source, xi1 -> 1 the virtual one; the radius must then
    # satisfy P_z(r) = xi2 P_z(r_max), with P_z(R) = 1 - (z/d) e^(-sigma_tr (d - z))
    # (dipole.md sec. 3.1), to round-off: checks the fixed-step Newton solve.
    args = MATERIALS[name]
    c = coefficients(*args)
    r_max = np.asarray(r_max_of(*args))
    xi2 = np.linspace(0.0, 1.0, 41)
    for xi1, z in [(0.0, c.z_r), (1 - 1e-12, c.z_v)]:
        z, sigma = np.asarray(z), np.asarray(c.sigma_tr)
        r = np.asarray(sample(jnp.full(41, xi1), jnp.asarray(xi2), *args))

        def p_z(rr):
            d = np.sqrt(rr * rr + z * z)
            return -np.expm1(np.log(z / d) - sigma * (d - z))

        np.testing.assert_allclose(p_z(r) / p_z(r_max), np.repeat(xi2[:, None], 3, 1), atol=1e-12)


def test_r_max_definition():
    # r_max is the 0.999 quantile of the virtual monopole's CDF.
    for name in ("wholemilk", "marble", "spectralon", "espresso"):
        args = MATERIALS[name]
        c = coefficients(*args)
        z, sigma, r_max = (np.asarray(x) for x in (c.z_v, c.sigma_tr, r_max_of(*args)))
        d = np.sqrt(r_max**2 + z**2)
        np.testing.assert_allclose(1 - (z / d) * np.exp(-sigma * (d - z)), 0.999, rtol=1e-12)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_extreme_random_numbers_and_gradients(dtype):
    eps = float(jnp.finfo(dtype).eps)
    xis = jnp.asarray([0.0, eps, 0.5, 1 - eps, 1.0], dtype)
    xi1, xi2 = (x.ravel() for x in jnp.meshgrid(xis, xis))
    extremes = [
        MATERIALS["wholemilk"],
        MATERIALS["spectralon"],
        MATERIALS["merlot"],
        ([1e-7, 1.0, 1e2], [1e5, 1e-9, 1e5], [0.0, 0.0, 0.9], 1.5),  # huge sigma_t
        ([1e-7, 1e-6, 1e-5], [1e-5, 1e-5, 1e-6], [0.0, 0.5, 0.0], 1.33),  # tiny sigma_t
        ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 1.0),  # eta = 1
        ([0.01, 0.02, 0.03], [1.0, 2.0, 3.0], [0.7, 0.7, 0.7], 3.0),  # large A
    ]

    def radius_and_density(params, a, b):
        # radius_pdf and sample_radius both go through max_radius (the truncation).
        r = dipole.sample_radius(a, b, *params)
        return jnp.stack([r, dipole.radius_pdf(r, *params)])

    def values_and_grads(params, a, b):
        return jax.vmap(radius_and_density, in_axes=(None, 0, 0))(params, a, b), jax.vmap(
            jax.jacfwd(radius_and_density), in_axes=(None, 0, 0)
        )(params, a, b)

    values_and_grads = jax.jit(values_and_grads)
    for params in extremes:
        params = tuple(jnp.asarray(x, dtype) for x in params)
        r = sample(xi1, xi2, *params)
        assert r.dtype == dtype
        r_max = r_max_of(*params)
        assert np.all(np.isfinite(r)) and np.all(r >= 0) and np.all(r <= r_max), (params, r)
        value, grads = values_and_grads(params, xi1, xi2)
        assert np.all(np.isfinite(value)), params
        for g in grads:
            assert g.dtype == dtype
            assert np.all(np.isfinite(g)), (params, grads)
