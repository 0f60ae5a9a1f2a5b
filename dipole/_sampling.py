"""Importance sampling of the dipole profile by exact inversion, truncated at r_max.

Per channel c (sigma = sigma_tr,c), R_d(r) is a mixture of two monopoles with weights
e^(-sigma z_r) : e^(-sigma z_v) (their shares of the total reflectance). One monopole at
depth z has the in-plane radial CDF P_z(R) = 1 - S_z(R), S_z(R) = (z/d) e^(-sigma (d - z)),
d = sqrt(R^2 + z^2) (MoonRay ``lib/rendering/shading/bssrdf/Dipole.cc`` sampleLocal /
pdfLocal; dipole.md sec. 3.1). Inverting means solving, for u = d/z >= 1,

    sigma z (u - 1) + ln u = L,   L = -ln(1 - xi),

which we do with a fixed number of Newton steps on v = ln u (no while loop).

Truncation: r_max (`max_radius`) is the radius where the *virtual* monopole's CDF
reaches `RADIUS_CDF_MAX` = 0.999 (pbrt-v3 also uses the 0.999 quantile). The virtual
source is the wider one (R grows with z at a fixed quantile), so the real monopole's
CDF and the mixture CDF are >= 0.999 there too. The sampled distribution, `radius_pdf`
and `radius_cdf` are the mixture *restricted to [0, r_max] and renormalised*, so they
agree exactly; an estimator f/p covers the profile inside r_max only, which loses at
most 0.1 % of R_d.

All radii in mm, coefficients in 1/mm, area densities in 1/mm^2.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._numerics import as_float, safe_log, safe_sqrt
from ._profile import DipoleCoefficients, _monopole, dipole_coefficients

RADIUS_CDF_MAX = 0.999
"""Quantile of the virtual monopole's radial CDF that defines r_max."""

_NEWTON_STEPS = 8


def _newton_step(v: Array, a: Array, big_l: Array) -> Array:
    h = a * jnp.expm1(v) + v - big_l
    return v - h / (a * jnp.exp(v) + 1)


def _solve_u_minus_one(a: Array, big_l: Array) -> Array:
    """w = u - 1 >= 0 solving a w + ln(1 + w) = L (a = sigma z >= 0, L >= 0).

    Newton on v = ln u: h(v) = a (e^v - 1) + v - L is increasing and convex, so Newton
    started from an upper bound of the root decreases monotonically onto it. Upper bounds:
    v <= L / (1 + a) (as e^v - 1 >= v) and v <= ln(1 + L/a) (as v >= 0). Eight steps reach
    float64 round-off for a in [0, 1e4], L in [0, 80] (6 suffice; checked here).

    Gradients: the first steps run under `stop_gradient` and only the last step is
    differentiated. At the converged root that last step's derivative is exactly the
    implicit-function one, dv/dtheta = -(dh/dtheta) / h'(v), and it keeps the
    differentiated graph (and compile time) small; forward and reverse mode both work.
    """
    a0, l0 = jax.lax.stop_gradient(a), jax.lax.stop_gradient(big_l)
    use_log = a0 > 1e-6
    log_bound = jnp.where(use_log, jnp.log1p(l0 / jnp.where(use_log, a0, 1)), l0)
    v = jnp.minimum(l0 / (1 + a0), log_bound)
    for _ in range(_NEWTON_STEPS - 1):
        v = _newton_step(v, a0, l0)
    v = _newton_step(jax.lax.stop_gradient(v), a, big_l)
    return jnp.expm1(jnp.maximum(v, 0))


def _radius(z: Array, w: Array) -> Array:
    """R = z sqrt(u^2 - 1) = z sqrt(w (w + 2)) with w = u - 1 (no cancellation near u = 1)."""
    return z * safe_sqrt(w * (w + 2))


def _log_survival(r: Array, z: Array, sigma: Array) -> Array:
    """ln S_z(r) = ln(z/d) - sigma (d - z), the log of 1 - P_z(r) of one monopole.

    Written as -log1p((r/z)^2)/2 - sigma r^2/(d + z): no cancellation for r << z.
    """
    d = jnp.sqrt(r * r + z * z)
    x = r / z
    return -0.5 * jnp.log1p(x * x) - sigma * (r * r) / (d + z)


class _Truncation(NamedTuple):
    """The truncated two-monopole mixture of one material (private)."""

    c: DipoleCoefficients
    r_max: Array
    log_s_r: Array  # ln S_r(r_max), real monopole
    log_s_v: Array  # ln S_v(r_max), virtual monopole
    virtual_weight: Array  # e^(-sigma_tr (z_v - z_r)) <= 1: virtual weight relative to real
    mass_r: Array  # P_r(r_max): truncated real mass, scaled by e^(+sigma_tr z_r)
    mass_v: Array  # virtual_weight * P_v(r_max), same scaling


def _truncation(c: DipoleCoefficients) -> _Truncation:
    sigma = c.sigma_tr
    big_l = jnp.asarray(-math.log1p(-RADIUS_CDF_MAX), c.z_v.dtype)
    r_max = _radius(c.z_v, _solve_u_minus_one(sigma * c.z_v, big_l))
    log_s_r = _log_survival(r_max, c.z_r, sigma)
    log_s_v = _log_survival(r_max, c.z_v, sigma)
    virtual_weight = jnp.exp(-sigma * (c.z_v - c.z_r))
    return _Truncation(
        c=c,
        r_max=r_max,
        log_s_r=log_s_r,
        log_s_v=log_s_v,
        virtual_weight=virtual_weight,
        mass_r=-jnp.expm1(log_s_r),
        mass_v=virtual_weight * -jnp.expm1(log_s_v),
    )


DipoleSampler = _Truncation
"""What radius sampling needs of one material (its dipole coefficients, truncation radius
r_max and truncated masses): `dipole_sampler`, once per shading point."""


def dipole_sampler(
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> DipoleSampler:
    """The material's `DipoleSampler` (``.r_max`` is `max_radius`), for
    `dipole_sample_radius_rows` and `dipole_radius_pdf_rows`: `sample_radius` and
    `radius_pdf` without recomputing the coefficients at every call."""
    return _truncation(dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr))


def max_radius(
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """Truncation radius r_max per channel [mm].

    r_max is where the virtual monopole's in-plane CDF 1 - (z_v/d) e^(-sigma_tr (d - z_v))
    reaches `RADIUS_CDF_MAX` = 0.999 (inversion as in MoonRay ``Dipole.cc``; quantile as
    pbrt-v3 ``SeparableBSSRDF::Sample_Sp``). The whole profile's CDF is >= 0.999 there.
    For sigma_a = 0 (sigma_tr = 0) the tail is a power law and r_max = z_v sqrt(1e6 - 1).

    **Arguments:** `sigma_a` [1/mm], `sigma_s` [1/mm], `g` [-], `eta` [-], `fdr` as in
    `dipole_coefficients`.

    **Returns:** r_max [mm] per channel.
    """
    return _truncation(dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr)).r_max


def sample_radius(
    xi1: Float[ArrayLike, ""],
    xi2: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """Sample an exit radius per channel from the truncated dipole profile (exact inversion).

    For every channel, the same `xi1` picks the real monopole if
    xi1 < m_r / (m_r + m_v) (m = each monopole's share of the truncated reflectance)
    and the virtual one otherwise; the same `xi2` then inverts that monopole's radial CDF
    restricted to [0, r_max]: solve sigma z (u - 1) + ln u = -ln(1 - xi2 P_z(r_max)) for
    u = d/z by 8 Newton steps, r = z sqrt(u^2 - 1) (MoonRay ``Dipole.cc`` sampleLocal,
    dipole.md sec. 3.1). Computed in log space: no overflow or NaN in float32 for xi in
    [0, 1], including xi2 = 1. The density of the result is `radius_pdf`.

    The caller stops gradients through sampling if it wants estimator (a) of dipole.md
    sec. 3.4; values and gradients here are finite either way.

    **Arguments:**

    - `xi1`: uniform random number in [0, 1): real vs virtual source.
    - `xi2`: uniform random number in [0, 1]: position along the radial CDF.
    - `sigma_a` [1/mm], `sigma_s` [1/mm], `g` [-], `eta` [-], `fdr`: as in
      `dipole_coefficients`.

    **Returns:** radii r_c in [0, r_max,c] [mm], one per channel.
    """
    xi1, xi2, sigma_a, sigma_s, g, eta = as_float(xi1, xi2, sigma_a, sigma_s, g, eta)
    return dipole_sample_radius_rows(xi1, xi2, dipole_sampler(sigma_a, sigma_s, g, eta, fdr=fdr))


def dipole_sample_radius_rows(xi1: Float[ArrayLike, ""], xi2: Float[ArrayLike, ""], t: DipoleSampler) -> Float[Array, "3"]:
    """`sample_radius` from a material's `dipole_sampler` (computed once per shading
    point, shared by every sample and pdf evaluation there)."""
    xi1, xi2, _ = as_float(xi1, xi2, t.r_max)
    c = t.c
    real = xi1 * (t.mass_r + t.mass_v) < t.mass_r
    z = jnp.where(real, c.z_r, c.z_v)
    log_s = jnp.where(real, t.log_s_r, t.log_s_v)
    # ln(1 - xi2 P_z(r_max)) = ln((1 - xi2) + xi2 S_z(r_max)).
    log_one_minus = jnp.logaddexp(safe_log(1 - xi2), safe_log(xi2) + log_s)
    big_l = jnp.maximum(-log_one_minus, 0)
    r = _radius(z, _solve_u_minus_one(c.sigma_tr * z, big_l))
    return jnp.clip(r, 0, t.r_max)


def radius_pdf(
    r: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """In-plane AREA density p_c(r) of `sample_radius` per channel [1/mm^2].

    p_c(r) = R_d,c(r) / R_trunc,c for r <= r_max,c and 0 beyond, where
    R_trunc,c = int_0^r_max R_d,c 2 pi r dr (`truncated_diffuse_reflectance`), so that
    int_0^r_max p_c(r) 2 pi r dr = 1 exactly (MoonRay ``Dipole.cc`` pdfLocal, with the
    truncation renormalised). Evaluated with alpha' cancelled and all exponents <= 0, so
    it is finite (no 0/0) even for alpha' = 0 and in float32. For a one-sample MIS
    over channels the renderer forms sum_c q_c p_c(r) itself (dipole.md sec. 3.2).

    **Arguments:**

    - `r`: radius [mm], >= 0.
    - `sigma_a` [1/mm], `sigma_s` [1/mm], `g` [-], `eta` [-], `fdr`: as in
      `dipole_coefficients`.

    **Returns:** p_c(r) [1/mm^2] per channel.
    """
    r, sigma_a, sigma_s, g, eta = as_float(r, sigma_a, sigma_s, g, eta)
    return dipole_radius_pdf_rows(r, dipole_sampler(sigma_a, sigma_s, g, eta, fdr=fdr))


def dipole_radius_pdf_rows(r: Float[ArrayLike, ""], t: DipoleSampler) -> Float[Array, "3"]:
    """`radius_pdf` from a material's `dipole_sampler`."""
    r, _ = as_float(r, t.r_max)
    c = t.c
    d_r = jnp.sqrt(r * r + c.z_r * c.z_r)
    d_v = jnp.sqrt(r * r + c.z_v * c.z_v)
    density = _monopole(c.z_r, d_r, c.sigma_tr, c.z_r) + _monopole(c.z_v, d_v, c.sigma_tr, c.z_r)
    pdf = density / (2 * math.pi * (t.mass_r + t.mass_v))
    return jnp.where(r <= t.r_max, pdf, 0)


def radius_cdf(
    r: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """Radial CDF of `sample_radius` per channel: int_0^r p_c(s) 2 pi s ds (dimensionless).

    [P_r(r) + e^(-sigma (z_v - z_r)) P_v(r)] / [P_r(r_max) + e^(-sigma (z_v - z_r)) P_v(r_max)]
    with P_z(r) = 1 - (z/d) e^(-sigma (d - z)) (dipole.md sec. 3.1), clamped to 1 for
    r >= r_max.

    **Arguments:** `r` [mm] and the material as in `radius_pdf`.

    **Returns:** CDF in [0, 1] per channel.
    """
    r, sigma_a, sigma_s, g, eta = as_float(r, sigma_a, sigma_s, g, eta)
    t = _truncation(dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr))
    c = t.c
    r = jnp.minimum(r, t.r_max)
    part_r = -jnp.expm1(_log_survival(r, c.z_r, c.sigma_tr))
    part_v = t.virtual_weight * -jnp.expm1(_log_survival(r, c.z_v, c.sigma_tr))
    return jnp.clip((part_r + part_v) / (t.mass_r + t.mass_v), 0, 1)


def truncated_diffuse_reflectance(
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """R_trunc = int_0^r_max R_d(r) 2 pi r dr per channel (dimensionless).

    Equals R_d(r) / `radius_pdf`(r) for every r <= r_max, i.e. the weight of one
    single-channel sample; at least 0.999 of `total_diffuse_reflectance`.
    = (alpha'/2) e^(-sigma_tr z_r) [P_r(r_max) + e^(-sigma_tr (z_v - z_r)) P_v(r_max)]
    (dipole.md sec. 2.6 and 3.1).

    **Arguments:** `sigma_a` [1/mm], `sigma_s` [1/mm], `g` [-], `eta` [-], `fdr` as in
    `dipole_coefficients`.

    **Returns:** R_trunc in [0, 1] per channel.
    """
    t = _truncation(dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr))
    c = t.c
    return 0.5 * c.alpha_prime * jnp.exp(-c.sigma_tr * c.z_r) * (t.mass_r + t.mass_v)
