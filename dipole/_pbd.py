"""Photon beam diffusion (PBD): a tabulated profile between the J01 dipole and exact transport.

Habel, Christensen & Jarosz 2013, "Photon Beam Diffusion: A Hybrid Monte Carlo Method
for Subsurface Scattering", as tabulated by pbrt-v3 (``BeamDiffusionMS``,
``BeamDiffusionSS``, ``ComputeBeamDiffusionBSSRDF``, ``TabulatedBSSRDF::Sr`` in
src/core/bssrdf.cpp; pbrt book 3rd ed. sec. 15.5). For a semi-infinite medium lit by a
beam at normal incidence, the light that leaves at radius r is

* multiple scattering: the "better dipole" (Grosjean's D_G = (2 sigma_a + sigma_s') /
  (3 sigma_t'^2), the Fresnel-moment boundary z_e = -2 D_G (1 + 3 FM_2) / (1 - 2 FM_1),
  exitance c_phi phi + c_E (-D grad phi . n) with c_phi = (1 - 2 FM_1)/4,
  c_E = (1 - 3 FM_2)/2) integrated over real sources at depths z_r along the beam,
  with density sigma_t' e^(-sigma_t' z_r) and the factor
  kappa = 1 - e^(-2 sigma_t' (d_r + z_r)) (Habel et al. eq. 11-13);
* single scattering: the beam scattered once at depth t, straight to the exit point,
  with the Fresnel transmittance leaving and, for eta > 1, only depths below the
  critical-angle cone t >= t_crit = r sqrt(eta^2 - 1) (Habel et al. sec. 5).

Both integrals over depth are evaluated with `N_DEPTH` = 100 stratified samples of the
exponential depth distribution (pbrt's scheme; `beam_diffusion_ms` / `_ss` take any
count, and the tests compare them with dense quadrature).

The table (`pbd_table`) holds 2 pi r_opt S(r_opt) over unreduced single-scattering
albedo rho = sigma_s / sigma_t (`N_RHO` values, dense near 1) and optical radius
r_opt = sigma_t r (`N_RADIUS` values, geometric from 2.5e-3 to ~200), for one (eta, g),
in units where sigma_t = 1. The profile of a medium in mm follows by scaling:

    S(r) = sigma_t^2 * T(rho, sigma_t r) / (2 pi sigma_t r)     [1/mm^2],

with T interpolated by Catmull-Rom splines in rho and r_opt (pbrt's tensor spline), so
S is differentiable in sigma_a, sigma_s (through rho and the scaling) and, since the
table is built from traced (eta, g) in JAX, in g and eta too.

Normalisation. pbrt's separable BSSRDF is S = F_t(theta_o) S_r(r) F_t(theta_i) / (c pi)
with c = 1 - 2 FM_1(1/eta) (dipole.md sec. 2.7). The renderer's diffusion estimate is
F_t(x_o)/pi * int R(r) E_t dA, E_t the Fresnel-transmitted irradiance; so the profile
that plays the role of J01's R_d is S_r / c: `pbd_profile` returns that, per part
(multiple, single).

Sampling the radius (`pbd_sample_radius`, `pbd_radius_pdf`, `pbd_max_radius`): for
one channel, the tabulated radial density q(r_opt) = T_ms + T_ss at the table's radii,
interpolated in rho, is taken piecewise linear in r_opt; that density is sampled
exactly (a quadratic per segment) and its pdf is what `pbd_radius_pdf` returns, so the
two agree exactly whatever the spline of the value does. It is truncated at the
`RADIUS_CDF_MAX` quantile, as the dipole's sampler is.

Units: coefficients 1/mm, radii mm, profiles and area densities 1/mm^2.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._fresnel import fresnel_moment, fresnel_reflectance
from ._numerics import as_float
from ._sampling import RADIUS_CDF_MAX
from ._single import henyey_greenstein

N_RHO = 100
N_RADIUS = 64
N_DEPTH = 100


def _rho_grid() -> np.ndarray:
    i = np.arange(N_RHO)
    return (1 - np.exp(-8 * i / (N_RHO - 1))) / (1 - np.exp(-8))


def _radius_grid() -> np.ndarray:
    r = np.empty(N_RADIUS)
    r[0] = 0.0
    r[1] = 2.5e-3
    for i in range(2, N_RADIUS):
        r[i] = r[i - 1] * 1.2
    return r


RHO_GRID = _rho_grid()
"""Albedo samples of the table: (1 - e^(-8 i/(n-1))) / (1 - e^(-8)), dense near 1."""
RADIUS_GRID = _radius_grid()
"""Optical radii of the table: 0, 2.5e-3, then x1.2 per step (up to ~203)."""


class PBDTable(NamedTuple):
    """PBD profile table for one (eta, g) in optical units (sigma_t = 1).

    - `ms`, `ss`: (N_RHO, N_RADIUS) radial densities 2 pi r_opt S(r_opt) of multiple and
      single scattering [-], before the 1/c normalisation.
    - `c`: 1 - 2 FM_1(1/eta), the normalisation of the entry lobe [-].
    """

    ms: Array
    ss: Array
    c: Array


def beam_diffusion_ms(
    sigma_s: Float[ArrayLike, "*b"],
    sigma_a: Float[ArrayLike, "*b"],
    g: Float[ArrayLike, "*b"],
    eta: Float[ArrayLike, "*b"],
    r: Float[ArrayLike, "*b"],
    n_depth: int = N_DEPTH,
) -> Float[Array, "*b"]:
    """Multiple-scattering PBD exitance at radius r for a unit beam at normal incidence.

    E_d(r) = int_0^inf sigma_t' e^(-sigma_t' z) kappa(z) rho'^2 E_dipole(r, z) dz,
    midpoint samples z_i = -ln(1 - (i + 1/2)/n) / sigma_t' (Habel et al. 2013 eq. 11-13;
    pbrt-v3 ``BeamDiffusionMS``). Units: [1/length^2] of the coefficients' length.
    """
    sigma_s, sigma_a, g, eta, r = as_float(sigma_s, sigma_a, g, eta, r)
    sps = sigma_s * (1 - g)
    spt = sigma_a + sps
    rhop = sps / spt
    D = (2 * sigma_a + sps) / (3 * spt * spt)
    sigma_tr = jnp.sqrt(sigma_a / D)
    fm1, fm2 = fresnel_moment(eta, 1), fresnel_moment(eta, 2)
    ze = -2 * D * (1 + 3 * fm2) / (1 - 2 * fm1)
    c_phi, c_e = 0.25 * (1 - 2 * fm1), 0.5 * (1 - 3 * fm2)
    u = (jnp.arange(n_depth, dtype=r.dtype) + 0.5) / n_depth
    sh = (n_depth,) + (1,) * r.ndim
    zr = -jnp.log1p(-u).reshape(sh) / spt
    zv = -zr + 2 * ze
    dr = jnp.sqrt(r * r + zr * zr)
    dv = jnp.sqrt(r * r + zv * zv)
    phi = (jnp.exp(-sigma_tr * dr) / dr - jnp.exp(-sigma_tr * dv) / dv) / (4 * math.pi * D)
    edn = (zr * (1 + sigma_tr * dr) * jnp.exp(-sigma_tr * dr) / dr**3
           - zv * (1 + sigma_tr * dv) * jnp.exp(-sigma_tr * dv) / dv**3) / (4 * math.pi)
    e = phi * c_phi + edn * c_e
    kappa = 1 - jnp.exp(-2 * spt * (dr + zr))
    return jnp.mean(kappa * rhop * rhop * e, axis=0)


def beam_diffusion_ss(
    sigma_s: Float[ArrayLike, "*b"],
    sigma_a: Float[ArrayLike, "*b"],
    g: Float[ArrayLike, "*b"],
    eta: Float[ArrayLike, "*b"],
    r: Float[ArrayLike, "*b"],
    n_depth: int = N_DEPTH,
) -> Float[Array, "*b"]:
    """Single-scattering PBD exitance at radius r for a unit beam at normal incidence.

    E_ss(r) = int_{t_c}^inf sigma_s e^(-sigma_t t) e^(-sigma_t d) p(-t/d) F_t(out) (t/d) / d^2 dt,
    d = sqrt(r^2 + t^2), t_c = r sqrt(eta^2 - 1) for eta > 1 (0 otherwise), sampled at
    t_i = t_c - ln(1 - (i + 1/2)/n) / sigma_t (pbrt-v3 ``BeamDiffusionSS``). The phase
    function's argument is the cosine between the beam (down) and the scattered light
    (up towards the exit point), -t/d, in this module's propagation convention.
    """
    sigma_s, sigma_a, g, eta, r = as_float(sigma_s, sigma_a, g, eta, r)
    sigma_t = sigma_a + sigma_s
    rho = sigma_s / sigma_t
    t_crit = r * jnp.sqrt(jnp.maximum(eta * eta - 1, 0))
    u = (jnp.arange(n_depth, dtype=r.dtype) + 0.5) / n_depth
    sh = (n_depth,) + (1,) * r.ndim
    t = t_crit - jnp.log1p(-u).reshape(sh) / sigma_t
    d = jnp.sqrt(r * r + t * t)
    cos_o = t / d
    ft = 1 - fresnel_reflectance(-cos_o, eta)
    f = rho * jnp.exp(-sigma_t * (d + t_crit)) / (d * d) * henyey_greenstein(-cos_o, g) * ft * cos_o
    return jnp.mean(f, axis=0)


def pbd_table(eta: Float[ArrayLike, ""], g: Float[ArrayLike, ""]) -> PBDTable:
    """Tabulate the PBD profile for one relative index eta = n_inside/n_outside and one
    HG mean cosine g (pbrt-v3 ``ComputeBeamDiffusionBSSRDF``), in JAX (traceable and
    differentiable in eta and g): (N_RHO, N_RADIUS) radial densities in optical units."""
    eta, g = as_float(eta, g)
    rho = jnp.asarray(RHO_GRID, eta.dtype)[:, None]
    r = jnp.asarray(RADIUS_GRID, eta.dtype)[None, :]
    rho, r = jnp.broadcast_arrays(rho, r)
    two_pi_r = 2 * math.pi * r
    ms = two_pi_r * beam_diffusion_ms(rho, 1 - rho, g, eta, r)
    # r = 0: the single-scattering density 2 pi r S_ss tends to a finite limit but the
    # sampled integrand is 0 * inf there; the radial density is 0 at r = 0 anyway
    pos = r > 0
    ss = jnp.where(pos, two_pi_r * beam_diffusion_ss(rho, 1 - rho, g, eta, jnp.where(pos, r, 1.0)), 0.0)
    ms = jnp.where(pos, ms, 0.0)
    return PBDTable(ms=ms, ss=ss, c=1 - 2 * fresnel_moment(1 / eta, 1))


_LOG_RATIO = math.log(1.2)


def _radius_interval(x: Array) -> Array:
    """Index j of the radius-grid interval [r_j, r_j+1) holding x >= 0 (clamped to the
    grid), from the grid's geometric law instead of a search."""
    xs = jnp.asarray(RADIUS_GRID, x.dtype)
    pos = x > RADIUS_GRID[1]
    j = jnp.where(pos, jnp.floor(jnp.log(jnp.where(pos, x, 1.0) / RADIUS_GRID[1]) / _LOG_RATIO).astype(jnp.int32) + 1, 0)
    j = jnp.clip(j, 0, N_RADIUS - 2)
    j = jnp.where((j < N_RADIUS - 2) & (xs[jnp.minimum(j + 1, N_RADIUS - 1)] <= x), j + 1, j)  # rounding of the log
    j = jnp.where((j > 0) & (xs[j] > x), j - 1, j)
    return j


def _catmull_rom_weights(nodes: np.ndarray, x: Array) -> tuple[Array, Array, Array]:
    """pbrt-v3 ``CatmullRomWeights`` on non-uniform `nodes`: (offset, weights (4,), inside).

    The value at x is sum_k w_k f[offset + k]; weights of nodes outside the grid are
    zero (their terms folded into the neighbours as pbrt does). `inside` is False for
    x outside [nodes[0], nodes[-1]]."""
    n = nodes.shape[0]
    xs = jnp.asarray(nodes, x.dtype)
    inside = (x >= xs[0]) & (x <= xs[-1])
    if nodes is RADIUS_GRID:
        i = _radius_interval(x)
    else:
        i = jnp.clip(jnp.searchsorted(xs, x, side="right", method="compare_all") - 1, 0, n - 2)
    x0, x1 = xs[i], xs[i + 1]
    t = jnp.clip((x - x0) / (x1 - x0), 0, 1)
    t2, t3 = t * t, t * t * t
    w0 = jnp.zeros_like(t)
    w1 = 2 * t3 - 3 * t2 + 1
    w2 = -2 * t3 + 3 * t2
    w3 = jnp.zeros_like(t)
    has_prev = i > 0
    xm = xs[jnp.maximum(i - 1, 0)]
    wp = (t3 - 2 * t2 + t) * (x1 - x0) / jnp.where(has_prev, x1 - xm, 1.0)
    w0 = jnp.where(has_prev, -wp, 0.0)
    w2 = jnp.where(has_prev, w2 + wp, w2)
    w1 = jnp.where(has_prev, w1, w1 - (t3 - 2 * t2 + t))
    w2 = jnp.where(has_prev, w2, w2 + (t3 - 2 * t2 + t))
    has_next = i + 2 < n
    xp = xs[jnp.minimum(i + 2, n - 1)]
    wn = (t3 - t2) * (x1 - x0) / jnp.where(has_next, xp - x0, 1.0)
    w1 = jnp.where(has_next, w1 - wn, w1 - (t3 - t2))
    w3 = jnp.where(has_next, wn, 0.0)
    w2 = jnp.where(has_next, w2, w2 + (t3 - t2))
    return i - 1, jnp.stack([w0, w1, w2, w3]), inside


def _gather4(table: Array, offset: Array, axis_len: int) -> tuple[Array, Array]:
    idx = offset + jnp.arange(4)
    ok = (idx >= 0) & (idx < axis_len)
    return jnp.clip(idx, 0, axis_len - 1), ok


def _row(t: Array, rho: Array) -> Array:
    """A table (N_RHO, N_RADIUS) interpolated in albedo: the row (N_RADIUS,) at rho."""
    off, w, _ = _catmull_rom_weights(RHO_GRID, rho)
    idx, ok = _gather4(t, off, N_RHO)
    return jnp.sum(jnp.where(ok, w, 0.0)[:, None] * t[idx], axis=0)


def _albedo_and_extinction(sigma_a, sigma_s):
    sigma_t = sigma_a + sigma_s
    ok = sigma_t > 0
    rho = jnp.where(ok, sigma_s / jnp.where(ok, sigma_t, 1.0), 0.0)
    return rho, sigma_t


class PBDRows(NamedTuple):
    """One medium's tables interpolated at its albedo, per channel (leading axis 3): what
    evaluating the profile needs at any radius. Build with `pbd_rows` once per shading
    point, then evaluate many radii with `pbd_profile_rows`."""

    ms: Array  # (3, N_RADIUS) multiple-scattering radial density at the table's radii
    ss: Array  # (3, N_RADIUS) single-scattering radial density
    sigma_t: Array  # (3,) [1/mm]
    c: Array  # (3,) entry-lobe normalisation


class PBDSampler(NamedTuple):
    """The piecewise-linear radial density that radii are drawn from, per channel (leading
    axis 3); `pbd_sampler` builds it, `pbd_sample_radius_rows` / `pbd_radius_pdf_rows` use it."""

    q: Array  # (3, N_RADIUS) density per optical length at the table's radii
    cdf: Array  # (3, N_RADIUS) normalised CDF at the radii
    total: Array  # (3,) mass of q
    r_max: Array  # (3,) truncation radius in optical units
    sigma_t: Array  # (3,) [1/mm]


def pbd_rows(sigma_a: Float[ArrayLike, "3"], sigma_s: Float[ArrayLike, "3"], tables: PBDTable) -> PBDRows:
    """Interpolate the per-channel `tables` (`pbd_tables`) at each channel's albedo
    sigma_s / sigma_t (Catmull-Rom, differentiable)."""
    sigma_a, sigma_s = as_float(sigma_a, sigma_s)
    rho, sigma_t = _albedo_and_extinction(sigma_a, sigma_s)
    ms = jax.vmap(_row)(tables.ms, rho)
    ss = jax.vmap(_row)(tables.ss, rho)
    return PBDRows(ms, ss, sigma_t, tables.c)


def _value(row, r_opt):
    off, w, inside = _catmull_rom_weights(RADIUS_GRID, r_opt)
    idx, ok = _gather4(row, off, N_RADIUS)
    return jnp.where(inside, jnp.sum(jnp.where(ok, w, 0.0) * row[idx]), 0.0)


def pbd_profile_rows(r: Float[ArrayLike, ""], rows: PBDRows) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """(multiple, single) profiles R(r) [1/mm^2] per channel from `pbd_rows`."""

    def one(ms, ss, sigma_t, c):
        r_opt = r * sigma_t
        pos = r_opt > 0
        scale = jnp.where(pos, sigma_t * sigma_t / (2 * math.pi * jnp.where(pos, r_opt, 1.0) * c), 0.0)
        return jnp.maximum(_value(ms, r_opt), 0.0) * scale, jnp.maximum(_value(ss, r_opt), 0.0) * scale

    return jax.vmap(one)(rows.ms, rows.ss, rows.sigma_t, rows.c)


def pbd_profile(
    r: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    tables: PBDTable,
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """(multiple, single) PBD profiles R(r) [1/mm^2] per channel, normalised for the
    renderer's F_t(x_o)/pi * int R E_t dA (module docstring), with `tables` the per-channel
    tables (leaves with a leading axis 3: `pbd_tables`). sigma_a, sigma_s unreduced [1/mm]."""
    r, sigma_a, sigma_s = as_float(r, sigma_a, sigma_s)
    return pbd_profile_rows(r, pbd_rows(sigma_a, sigma_s, tables))


def pbd_tables(eta: Float[ArrayLike, ""], g: Float[ArrayLike, "3"]) -> PBDTable:
    """One `pbd_table` per RGB channel (leaves with a leading axis 3)."""
    eta, g = as_float(eta, g)
    return jax.vmap(pbd_table, in_axes=(None, 0))(eta, jnp.broadcast_to(g, (3,)))


def _quantile(q, cdf, xi):
    """r_opt at CDF value xi of the piecewise-linear density with node values q."""
    r = jnp.asarray(RADIUS_GRID, q.dtype)
    j = jnp.clip(jnp.searchsorted(cdf, xi, side="right", method="compare_all") - 1, 0, N_RADIUS - 2)
    dr = r[j + 1] - r[j]
    m = cdf[j + 1] - cdf[j]
    a = q[j]
    b = (q[j + 1] - q[j]) / dr  # density a + b s on s in [0, dr]
    f = jnp.where(m > 0, (xi - cdf[j]) / jnp.where(m > 0, m, 1.0), 0.0)  # fraction of the segment's mass
    target = f * 0.5 * (a + q[j + 1]) * dr  # un-normalised mass to reach within the segment
    root = jnp.sqrt(jnp.maximum(a * a + 2 * b * target, 0.0))
    lin = jnp.abs(b) * dr < 1e-6 * jnp.maximum(a, 1e-30)
    s_quad = 2 * target / jnp.where(a + root > 0, a + root, 1.0)
    s_lin = jnp.where(a > 0, target / jnp.where(a > 0, a, 1.0), f * dr)
    s = jnp.where(lin, s_lin, s_quad)
    return r[j] + jnp.clip(s, 0, dr)


def pbd_sampler(sigma_a: Float[ArrayLike, "3"], sigma_s: Float[ArrayLike, "3"], tables: PBDTable) -> PBDSampler:
    """The radial densities radii are drawn from: per channel, q = T_ms + T_ss at the
    channel's albedo (interpolated in albedo), piecewise linear in optical radius, and its
    `RADIUS_CDF_MAX` quantile. Never differentiated by the renderer (sampling rule)."""
    sigma_a, sigma_s = as_float(sigma_a, sigma_s)
    rho, sigma_t = _albedo_and_extinction(sigma_a, sigma_s)
    grid = jnp.asarray(RADIUS_GRID, sigma_t.dtype)

    def one(ms, ss, rho):
        q = jnp.maximum(_row(ms + ss, rho), 0.0)
        mass = 0.5 * (q[1:] + q[:-1]) * (grid[1:] - grid[:-1])
        cdf = jnp.concatenate([jnp.zeros(1, q.dtype), jnp.cumsum(mass)])
        total = cdf[-1]
        ok = total > 0
        cdf = jnp.where(ok, cdf / jnp.where(ok, total, 1.0), jnp.linspace(0, 1, N_RADIUS, dtype=q.dtype))
        return q, cdf, total, _quantile(q, cdf, jnp.asarray(RADIUS_CDF_MAX, q.dtype))

    q, cdf, total, r_max = jax.vmap(one)(tables.ms, tables.ss, rho)
    return PBDSampler(q, cdf, total, r_max, sigma_t)


def pbd_sample_radius_rows(xi: Float[ArrayLike, ""], smp: PBDSampler) -> Float[Array, "3"]:
    """A radius [mm] per channel drawn with one uniform xi (the caller picks the channel)."""
    return jax.vmap(lambda q, cdf, st: _quantile(q, cdf, xi * RADIUS_CDF_MAX) / st)(smp.q, smp.cdf, smp.sigma_t)


def pbd_radius_pdf_rows(r: Float[ArrayLike, ""], smp: PBDSampler) -> Float[Array, "3"]:
    """In-plane area density [1/mm^2] per channel of `pbd_sample_radius_rows` at radius r:
    q(sigma_t r) sigma_t^2 / (RADIUS_CDF_MAX Q 2 pi sigma_t r) inside r_max, 0 beyond."""
    grid = jnp.asarray(RADIUS_GRID, smp.q.dtype)

    def one(q, total, r_max, sigma_t):
        r_opt = r * sigma_t
        j = _radius_interval(r_opt)
        s = (r_opt - grid[j]) / (grid[j + 1] - grid[j])
        dens = q[j] + (q[j + 1] - q[j]) * jnp.clip(s, 0, 1)  # radial density per optical length
        # dens / r_opt; in the first segment the density is q_1 r_opt / r_1 (q_0 = 0), so
        # the ratio is q_1 / r_1 there, also at r = 0 (where probe rays along the normal
        # find points; in float32 their projected radius often rounds to 0)
        pos = r_opt > 0
        ratio = jnp.where(j == 0, q[1] / grid[1], dens / jnp.where(pos, r_opt, 1.0))
        ok = (total > 0) & (r_opt <= r_max)
        area = ratio * sigma_t * sigma_t / (RADIUS_CDF_MAX * jnp.where(ok, total, 1.0) * 2 * math.pi)
        return jnp.where(ok, area, 0.0)

    return jax.vmap(one)(smp.q, smp.total, smp.r_max, smp.sigma_t)


def pbd_max_radius(sigma_a: Float[ArrayLike, "3"], sigma_s: Float[ArrayLike, "3"], tables: PBDTable) -> Float[Array, "3"]:
    """Truncation radius r_max [mm] per channel: the `RADIUS_CDF_MAX` quantile of the
    sampled radial density."""
    smp = pbd_sampler(sigma_a, sigma_s, tables)
    return smp.r_max / smp.sigma_t


def pbd_sample_radius(
    xi: Float[ArrayLike, ""], sigma_a: Float[ArrayLike, "3"], sigma_s: Float[ArrayLike, "3"], tables: PBDTable
) -> Float[Array, "3"]:
    """A radius [mm] per channel drawn with one uniform xi from the channel's truncated
    piecewise-linear radial density (the caller picks the channel)."""
    (xi,) = as_float(xi)
    return pbd_sample_radius_rows(xi, pbd_sampler(sigma_a, sigma_s, tables))


def pbd_radius_pdf(
    r: Float[ArrayLike, ""], sigma_a: Float[ArrayLike, "3"], sigma_s: Float[ArrayLike, "3"], tables: PBDTable
) -> Float[Array, "3"]:
    """In-plane area density [1/mm^2] per channel of `pbd_sample_radius` at radius r."""
    (r,) = as_float(r)
    return pbd_radius_pdf_rows(r, pbd_sampler(sigma_a, sigma_s, tables))
