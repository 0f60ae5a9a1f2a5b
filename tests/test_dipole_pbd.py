"""Photon beam diffusion: the depth integrals against adaptive quadrature, the table against
direct evaluation, the tail against the diffusion closed form and the J01 dipole, the
radius sampler against its pdf, and gradients against finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

import dipole
from dipole._pbd import RADIUS_GRID, RHO_GRID

tables_of = jax.jit(dipole.pbd_tables)
profile = jax.jit(jax.vmap(dipole.pbd_profile, in_axes=(0, None, None, None)))
pdf = jax.jit(jax.vmap(dipole.pbd_radius_pdf, in_axes=(0, None, None, None)))
sample = jax.jit(jax.vmap(dipole.pbd_sample_radius, in_axes=(0, None, None, None)))
max_radius = jax.jit(dipole.pbd_max_radius)


def _material(name):
    p = dipole.preset(name)
    return jnp.asarray(p.sigma_a), jnp.asarray(p.sigma_s), jnp.asarray(p.g), float(p.eta)


MATERIALS = ("wholemilk", "skimmilk", "marble", "ketchup")


def _hg(cos, g):
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos) ** 1.5)


def _fresnel_out(cos_inside, eta):
    """Exact unpolarised Fresnel reflectance for light leaving a medium of relative index
    eta (written out here, independently of dipole._fresnel)."""
    n1, n2 = eta, 1.0
    sin_t = n1 / n2 * math.sqrt(max(0.0, 1 - cos_inside**2))
    if sin_t >= 1:
        return 1.0
    cos_t = math.sqrt(1 - sin_t**2)
    rs = (n1 * cos_inside - n2 * cos_t) / (n1 * cos_inside + n2 * cos_t)
    rp = (n2 * cos_inside - n1 * cos_t) / (n2 * cos_inside + n1 * cos_t)
    return 0.5 * (rs * rs + rp * rp)


def _moment(eta, k):
    f = lambda mu: _fresnel_out(mu, eta) * mu**k
    mu_c = math.sqrt(1 - 1 / eta**2) if eta > 1 else 0.0
    return mu_c ** (k + 1) / (k + 1) + integrate.quad(f, mu_c, 1, limit=200)[0]


def _ms_quad(rho, g, eta, r):
    """Habel et al.'s multiple-scattering integral over the beam by adaptive quadrature."""
    sigma_s, sigma_a = rho, 1 - rho
    sps = sigma_s * (1 - g)
    spt = sigma_a + sps
    rhop = sps / spt
    D = (2 * sigma_a + sps) / (3 * spt**2)
    s_tr = math.sqrt(sigma_a / D)
    fm1, fm2 = _moment(eta, 1), _moment(eta, 2)
    ze = -2 * D * (1 + 3 * fm2) / (1 - 2 * fm1)

    def f(zr):
        zv = -zr + 2 * ze
        dr, dv = math.hypot(r, zr), math.hypot(r, zv)
        phi = (math.exp(-s_tr * dr) / dr - math.exp(-s_tr * dv) / dv) / (4 * math.pi * D)
        edn = (zr * (1 + s_tr * dr) * math.exp(-s_tr * dr) / dr**3 - zv * (1 + s_tr * dv) * math.exp(-s_tr * dv) / dv**3) / (4 * math.pi)
        e = phi * 0.25 * (1 - 2 * fm1) + edn * 0.5 * (1 - 3 * fm2)
        return spt * math.exp(-spt * zr) * (1 - math.exp(-2 * spt * (dr + zr))) * rhop**2 * e

    return integrate.quad(f, 0, np.inf, limit=400)[0]


def _ss_quad(rho, g, eta, r):
    t_c = r * math.sqrt(max(eta * eta - 1, 0))

    def f(t):
        d = math.hypot(r, t)
        c = t / d
        return rho * math.exp(-t) * math.exp(-d) * _hg(-c, g) * (1 - _fresnel_out(c, eta)) * c / d**2

    return integrate.quad(f, t_c, np.inf, limit=400)[0]


@pytest.mark.parametrize("eta", [1.3, 1.5, 1 / 1.3])
def test_fresnel_moments_against_quadrature(eta):
    for k in (0, 1, 2):
        np.testing.assert_allclose(float(dipole.fresnel_moment(eta, k)), _moment(eta, k), rtol=1e-9, atol=1e-12)
    # FM_1 is half the exact diffuse Fresnel reflectance
    np.testing.assert_allclose(2 * float(dipole.fresnel_moment(eta, 1)), float(dipole.diffuse_fresnel_reflectance(eta)), rtol=1e-10)


@pytest.mark.parametrize("rho,g,eta", [(0.99, 0.0, 1.3), (0.8, 0.0, 1.5), (0.999, 0.5, 1.3), (0.9, 0.0, 1 / 1.2)])
def test_depth_integrals_against_adaptive_quadrature(rho, g, eta):
    """The 100-sample stratified depth integral (pbrt's scheme) against scipy's adaptive
    quadrature of the same integrand: a 100-point midpoint rule in the exponential
    variable is accurate to well under 1 % where the table is used."""
    for r in (0.05, 0.5, 2.0, 8.0):
        ms = float(dipole.beam_diffusion_ms(rho, 1 - rho, g, eta, r))
        np.testing.assert_allclose(ms, _ms_quad(rho, g, eta, r), rtol=5e-3)
        ss = float(dipole.beam_diffusion_ss(rho, 1 - rho, g, eta, r))
        ref = _ss_quad(rho, g, eta, r)
        np.testing.assert_allclose(ss, ref, rtol=2e-2, atol=1e-12 + 1e-3 * abs(ref))


def test_table_interpolates_the_direct_values_at_its_nodes():
    eta, g = 1.3, jnp.zeros(3)
    tab = tables_of(eta, g)
    prof = jax.jit(dipole.pbd_profile)
    for i in (40, 90, 99):
        rho = RHO_GRID[i]
        sigma_a, sigma_s = jnp.full(3, 1 - rho), jnp.full(3, rho)
        for j in (5, 20, 40):
            r = RADIUS_GRID[j]
            ms, ss = prof(r, sigma_a, sigma_s, tab)
            c = 1 - 2 * float(dipole.fresnel_moment(1 / eta, 1))
            np.testing.assert_allclose(float(ms[0]), float(dipole.beam_diffusion_ms(rho, 1 - rho, 0.0, eta, r)) / c, rtol=1e-9)
            np.testing.assert_allclose(float(ss[0]), float(dipole.beam_diffusion_ss(rho, 1 - rho, 0.0, eta, r)) / c, rtol=1e-9, atol=1e-300)


def test_profile_scales_with_extinction():
    """S(r) for sigma_t = k is k^2 S(k r) of sigma_t = 1 (the table's optical units)."""
    eta = 1.3
    tab = tables_of(eta, jnp.zeros(3))
    sa, ss = jnp.asarray([0.01, 0.02, 0.05]), jnp.asarray([0.99, 0.98, 0.95])
    for k in (0.5, 3.0):
        for r in (0.1, 1.0, 4.0):
            a = dipole.pbd_profile(r / k, k * sa, k * ss, tab)
            b = dipole.pbd_profile(r, sa, ss, tab)
            for x, y in zip(a, b):
                np.testing.assert_allclose(np.asarray(x), k * k * np.asarray(y), rtol=1e-10)


@pytest.mark.parametrize("name", ["wholemilk", "marble"])
def test_tail_decays_at_the_diffusion_rate_and_meets_the_dipole(name):
    """Far from the source both PBD and J01 are dipoles near the surface: r^2 R(r) decays
    as e^(-sigma_tr r) with Grosjean's sigma_tr = sqrt(sigma_a / D_G), and the two models
    agree to a few per cent there (not exactly: their boundary conditions differ)."""
    sa, ss, g, eta = _material(name)
    tab = tables_of(eta, g)
    sps = ss * (1 - g)
    spt = sa + sps
    s_tr = np.asarray(jnp.sqrt(sa / ((2 * sa + sps) / (3 * spt**2))))
    r1, r2 = 4.0 / s_tr, 5.0 / s_tr  # per channel
    for c in range(3):
        m1 = float(dipole.pbd_profile(r1[c], sa, ss, tab)[0][c]) * r1[c] ** 2
        m2 = float(dipole.pbd_profile(r2[c], sa, ss, tab)[0][c]) * r2[c] ** 2
        rate = -math.log(m2 / m1) / (r2[c] - r1[c])
        # 1/r^3 corrections to the leading e^(-sigma r)/r^2 tail: (1 + 1/(sigma r)) factors
        np.testing.assert_allclose(rate, s_tr[c], rtol=0.06)
        j01 = float(dipole.profile(r1[c], sa, ss, g, eta)[c])
        pbd = m1 / r1[c] ** 2
        assert abs(pbd / j01 - 1) < 0.05, (name, c, pbd, j01)


@pytest.mark.parametrize("name", MATERIALS)
def test_radius_pdf_integrates_to_one_and_matches_the_sampler(name):
    sa, ss, g, eta = _material(name)
    tab = tables_of(eta, g)
    r_max = np.asarray(max_radius(sa, ss, tab))
    rs = np.concatenate([np.geomspace(1e-8, 1e-3, 4000) * r_max.max(), np.linspace(1e-3 * r_max.max(), 1.02 * r_max.max(), 200001)[1:]])
    p = np.asarray(pdf(jnp.asarray(rs), sa, ss, tab))
    np.testing.assert_allclose(np.trapezoid(p * 2 * np.pi * rs[:, None], rs, axis=0), 1.0, rtol=2e-4)
    # chi-square of samples against the pdf, on 20 bins of equal expected count per channel
    u = np.asarray(jax.random.uniform(jax.random.key(7), (60000,), dtype=jnp.float64))
    x = np.asarray(sample(jnp.asarray(u), sa, ss, tab))
    cdf = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (p[1:] + p[:-1]) * 2 * np.pi * (0.5 * (rs[1:] + rs[:-1]))[:, None] * np.diff(rs)[:, None], axis=0)])
    for c in range(3):
        edges = np.interp(np.linspace(0, 1, 21), cdf[:, c] / cdf[-1, c], rs)
        counts, _ = np.histogram(x[:, c], bins=edges)
        pval = stats.chisquare(counts).pvalue
        assert pval > 1e-4, (name, c, counts)
    assert np.all(x <= r_max[None, :] * (1 + 1e-9))


def test_profile_gradients_against_finite_differences():
    sa, ss, g, eta = _material("skimmilk")
    g = jnp.full(3, 0.2)

    def f(params):
        a, s, gg = params[:3], params[3:6], params[6:]
        tab = dipole.pbd_tables(eta, gg)
        ms, s1 = dipole.pbd_profile(0.7, a, s, tab)
        return ms + s1

    f = jax.jit(f)
    x = jnp.concatenate([sa, ss, g])
    jac = jax.jit(jax.jacfwd(f))(x)
    assert np.all(np.isfinite(np.asarray(jac)))
    for k in (0, 3, 6):
        h = 1e-6 * max(float(x[k]), 1e-3)
        e = jnp.zeros_like(x).at[k].set(h)
        fd = (f(x + e) - f(x - e)) / (2 * h)
        np.testing.assert_allclose(np.asarray(jac[:, k]), np.asarray(fd), rtol=1e-5, atol=1e-9 * float(jnp.max(jnp.abs(fd))) + 1e-14)


def test_finite_at_the_table_edges():
    tab = tables_of(1.3, jnp.zeros(3))

    @jax.jit
    def check(r, sa, ss):
        vals = dipole.pbd_profile(r, sa, ss, tab)
        grads = jax.jacfwd(lambda a: sum(dipole.pbd_profile(r, a, ss, tab)))(sa)
        more = dipole.pbd_radius_pdf(r, sa, ss, tab), dipole.pbd_sample_radius(0.5, sa, ss, tab)
        return vals, grads, more

    for sa, ss in (([0.0] * 3, [1.0] * 3), ([1.0] * 3, [0.0] * 3), ([1e-8] * 3, [1.0] * 3)):
        for r in (0.0, 1e-9, 1.0, 500.0):
            out = check(jnp.asarray(r), jnp.asarray(sa), jnp.asarray(ss))
            assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree_util.tree_leaves(out))
