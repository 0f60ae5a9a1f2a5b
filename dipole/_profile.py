"""Jensen et al. 2001 dipole: derived coefficients, R_d(r) and the total diffuse reflectance.

Units: every coefficient is in 1/mm, every distance in mm, R_d(r) in 1/mm^2. Per-channel
parameters are arrays of shape (3,) (RGB) or anything that broadcasts. Classical diffusion
coefficient D = 1/(3 sigma_t') throughout (J01; the closed form of the total reflectance
holds only for it, dipole.md sec. 2.2).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._fresnel import boundary_term
from ._numerics import as_float, safe_sqrt


class DipoleCoefficients(NamedTuple):
    """Derived dipole quantities, all per channel (J01; dipole.md sec. 2.1, 2.2, 2.4).

    - `sigma_s_prime`: reduced scattering sigma_s (1 - g) [1/mm].
    - `sigma_t_prime`: reduced extinction sigma_a + sigma_s' [1/mm].
    - `alpha_prime`: reduced albedo sigma_s' / sigma_t' [-].
    - `one_minus_alpha_prime`: sigma_a / sigma_t', computed directly (not 1 - alpha') [-].
    - `sigma_tr`: effective transport coefficient sqrt(3 sigma_a sigma_t') [1/mm].
    - `D`: classical diffusion coefficient 1 / (3 sigma_t') [mm].
    - `z_r`: depth of the real source 1 / sigma_t' [mm].
    - `z_v`: height of the virtual source z_r + 4 A D = z_r (1 + 4A/3) [mm].
    - `A`: boundary term (1 + F_dr) / (1 - F_dr) [-].
    - `sigma_t`: unreduced extinction sigma_a + sigma_s [1/mm] (single scattering).
    - `alpha`: unreduced albedo sigma_s / sigma_t [-] (single scattering).
    """

    sigma_s_prime: Array
    sigma_t_prime: Array
    alpha_prime: Array
    one_minus_alpha_prime: Array
    sigma_tr: Array
    D: Array
    z_r: Array
    z_v: Array
    A: Array
    sigma_t: Array
    alpha: Array


def _ratio(num: Array, den: Array, fallback: float) -> tuple[Array, Array]:
    """(num / den, 1 / den) for den > 0; (fallback, 1) where den <= 0 (double-where)."""
    ok = den > 0
    inv = 1 / jnp.where(ok, den, 1)
    return jnp.where(ok, num * inv, fallback), jnp.where(ok, inv, 1)


def dipole_coefficients(
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> DipoleCoefficients:
    """All derived dipole coefficients, recomputed inside the traced function.

    sigma_s' = sigma_s (1 - g), sigma_t' = sigma_a + sigma_s', alpha' = sigma_s'/sigma_t',
    sigma_tr = sqrt(3 sigma_a sigma_t') = sigma_t' sqrt(3 (1 - alpha')), D = 1/(3 sigma_t'),
    z_r = 1/sigma_t', z_v = z_r (1 + 4A/3) (J01 dipole section; Mitsuba 0.6
    ``src/subsurface/dipole.cpp`` configure; MoonRay ``Dipole.cc`` finishInit).

    Guards: the square root has a finite (zero) gradient at sigma_a = 0 (the exact one
    is infinite there: optimise log sigma_a with a floor of ~1e-6 1/mm). A channel with
    sigma_t' = 0 (no medium at all) gets alpha' = 0 (so R_d = 0) and placeholder
    z_r = 1 mm instead of NaN.

    **Arguments:**

    - `sigma_a`: absorption coefficient [1/mm], >= 0.
    - `sigma_s`: unreduced scattering coefficient [1/mm], >= 0.
    - `g`: Henyey-Greenstein mean cosine [-], in (-1, 1). Data that give only the
      reduced sigma_s' (Jensen's table) pass sigma_s = sigma_s' and g = 0.
    - `eta`: relative index n_inside / n_outside [-], > 0.
    - `fdr`: ``"exact"`` (quadrature, default) or ``"fit"`` (J01 polynomial); static.

    **Returns:** a `DipoleCoefficients` with the broadcast shape of the inputs.
    """
    sigma_a, sigma_s, g, eta = as_float(sigma_a, sigma_s, g, eta)
    sigma_s_prime = sigma_s * (1 - g)
    sigma_t_prime = sigma_a + sigma_s_prime
    alpha_prime, inv_t_prime = _ratio(sigma_s_prime, sigma_t_prime, 0.0)
    one_minus_alpha_prime, _ = _ratio(sigma_a, sigma_t_prime, 1.0)
    sigma_t = sigma_a + sigma_s
    alpha, _ = _ratio(sigma_s, sigma_t, 0.0)
    sigma_t_prime_safe = jnp.where(sigma_t_prime > 0, sigma_t_prime, 1)
    sigma_tr = sigma_t_prime_safe * safe_sqrt(3 * one_minus_alpha_prime)
    big_a = boundary_term(eta, fdr=fdr)
    z_r = inv_t_prime
    z_v = z_r * (1 + (4 / 3) * big_a)
    return DipoleCoefficients(
        sigma_s_prime=sigma_s_prime,
        sigma_t_prime=sigma_t_prime,
        alpha_prime=alpha_prime,
        one_minus_alpha_prime=one_minus_alpha_prime,
        sigma_tr=sigma_tr,
        D=inv_t_prime / 3,
        z_r=z_r,
        z_v=z_v,
        A=jnp.broadcast_to(big_a, jnp.shape(z_r)),
        sigma_t=sigma_t,
        alpha=alpha,
    )


def _monopole(z: Array, d: Array, sigma_tr: Array, shift: Array) -> Array:
    """z (1 + sigma_tr d) exp(-sigma_tr (d - shift)) / d^3 [1/mm^2], written to avoid overflow."""
    return (z / d) * (1 + sigma_tr * d) * jnp.exp(-sigma_tr * (d - shift)) / (d * d)


def profile(
    r: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """Diffuse reflectance profile R_d(r) of the classical dipole, per channel.

    R_d(r) = alpha'/(4 pi) [ z_r (1 + sigma_tr d_r) e^(-sigma_tr d_r) / d_r^3
                            + z_v (1 + sigma_tr d_v) e^(-sigma_tr d_v) / d_v^3 ],
    d_r = sqrt(r^2 + z_r^2), d_v = sqrt(r^2 + z_v^2): J01's dipole in the corrected form
    with both monopole terms positive (dipole.md sec. 2.5; MoonRay ``Dipole.cc`` Rd, which
    notes the equation as printed in J01 is wrong). Flux-only exitance. It integrates
    exactly to `total_diffuse_reflectance`. Finite at r = 0 (d_r >= z_r > 0).

    **Arguments:**

    - `r`: distance |x_i - x_o| between entry and exit points [mm], >= 0.
    - `sigma_a`, `sigma_s`, `g`, `eta`, `fdr`: as in `dipole_coefficients`
      ([1/mm], [1/mm], [-], [-]).

    **Returns:** R_d(r) [1/mm^2] per channel.
    """
    r, sigma_a, sigma_s, g, eta = as_float(r, sigma_a, sigma_s, g, eta)
    c = dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr)
    d_r = jnp.sqrt(r * r + c.z_r * c.z_r)
    d_v = jnp.sqrt(r * r + c.z_v * c.z_v)
    zero = jnp.zeros_like(c.z_r)
    total = _monopole(c.z_r, d_r, c.sigma_tr, zero) + _monopole(c.z_v, d_v, c.sigma_tr, zero)
    return c.alpha_prime / (4 * math.pi) * total


def total_diffuse_reflectance(
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
    *,
    fdr: str = "exact",
) -> Float[Array, "3"]:
    """Total diffuse reflectance R_d = int_0^inf R_d(r) 2 pi r dr, closed form, per channel.

    R_d = (alpha'/2) (e^(-sigma_tr z_r) + e^(-sigma_tr z_v))
        = (alpha'/2) (1 + e^(-(4/3) A sqrt(3(1 - alpha')))) e^(-sqrt(3(1 - alpha')))
    (J01 albedo formula; MoonRay ``Dipole.cc`` totalDiffuseReflectance; derived and
    checked in dipole.md sec. 2.6). Gradient finite at alpha' = 1 (sigma_a = 0).

    Note materials.toml's ``Rd_closed_form`` column uses the J01 F_dr fit: reproduce it
    with ``fdr="fit"`` (the exact F_dr changes R_d by at most 2e-4 for the presets).

    **Arguments:** `sigma_a` [1/mm], `sigma_s` [1/mm], `g` [-], `eta` [-], `fdr` as in
    `dipole_coefficients`.

    **Returns:** R_d in [0, 1] (dimensionless) per channel.
    """
    c = dipole_coefficients(sigma_a, sigma_s, g, eta, fdr=fdr)
    s = safe_sqrt(3 * c.one_minus_alpha_prime)
    return 0.5 * c.alpha_prime * (1 + jnp.exp(-(4 / 3) * c.A * s)) * jnp.exp(-s)
