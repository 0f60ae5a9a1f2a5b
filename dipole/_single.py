"""Single scattering: Henyey-Greenstein phase function and the J01 single-scattering integrand.

Uses the UNREDUCED sigma_s, sigma_t = sigma_a + sigma_s and g (dipole.md sec. 2.8).
Coefficients in 1/mm, distances in mm, phase function in 1/sr.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._fresnel import fresnel_transmittance
from ._numerics import as_float


def henyey_greenstein(
    cos_theta: Float[ArrayLike, "*batch"], g: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Henyey-Greenstein phase function p(cos_theta) [1/sr].

    p = (1/4pi) (1 - g^2) / (1 + g^2 - 2 g cos_theta)^(3/2), with cos_theta the cosine
    between the PROPAGATION directions before and after scattering, so g > 0 favours
    forward scattering (cos_theta near +1). pbrt-v3 ``PhaseHG`` and Mitsuba ``hg`` take
    the dot product of directions pointing away from the point and write +2g cos; this
    is the same function (dipole.md sec. 2.8). Normalised: int p dOmega = 1, mean cosine g.

    **Arguments:**

    - `cos_theta`: cosine between incoming and outgoing propagation directions [-].
    - `g`: mean cosine [-], |g| < 1 (the denominator is floored at the smallest normal
      float, so g = +-1 gives a finite spike instead of inf/NaN).

    **Returns:** p [1/sr].
    """
    cos_theta, g = as_float(cos_theta, g)
    cos_theta = jnp.clip(cos_theta, -1, 1)
    denom = jnp.maximum(1 + g * g - 2 * g * cos_theta, jnp.finfo(cos_theta.dtype).tiny)
    return (1 - g * g) / (4 * math.pi * denom * jnp.sqrt(denom))


def sample_henyey_greenstein(
    xi: Float[ArrayLike, "*batch"], g: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Sample cos_theta (propagation-direction convention) from Henyey-Greenstein.

    Inverts the CDF P(mu) = (1 - g^2)/(2g) [(1 + g^2 - 2g mu)^(-1/2) - 1/(1 + g)] = xi.
    pbrt-v3 (``medium.cpp`` HenyeyGreenstein::Sample_p) writes the solution as
    mu = (1 + g^2 - ((1 - g^2)/(1 - g + 2 g xi))^2) / (2g) with a separate g ~ 0 branch;
    we use the algebraically identical form without the 1/g cancellation,

        mu = [2 xi (1 + g^2)(1 - g + g xi) - (1 - g)^2] / (1 - g + 2 g xi)^2,

    valid for all g in (-1, 1) without branches (mu = 2 xi - 1 at g = 0). The azimuth is
    uniform and left to the caller. Density of mu: 2 pi `henyey_greenstein`(mu, g).

    **Arguments:**

    - `xi`: uniform random number in [0, 1] (xi = 1 gives mu = 1, forward).
    - `g`: mean cosine [-], in (-1, 1).

    **Returns:** cos_theta in [-1, 1] between incoming and outgoing propagation directions.
    """
    xi, g = as_float(xi, g)
    s = 1 - g + 2 * g * xi
    s2 = jnp.maximum(s * s, jnp.finfo(s.dtype).tiny)
    mu = (2 * xi * (1 + g * g) * (1 - g + g * xi) - (1 - g) ** 2) / s2
    return jnp.clip(mu, -1, 1)


def sample_scatter_distance(
    xi: Float[ArrayLike, "*batch"], sigma_t: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Distance to the scatter point along the refracted view ray, s = -ln(1 - xi)/sigma_t [mm].

    Exponential sampling with density `scatter_distance_pdf` (J01 sampling section;
    dipole.md sec. 2.8 estimator 2; fixes the seed's sign error, errata B7).

    **Arguments:**

    - `xi`: uniform random number in [0, 1) (xi = 1 gives inf).
    - `sigma_t`: unreduced extinction sigma_a + sigma_s [1/mm], > 0.

    **Returns:** s >= 0 [mm].
    """
    xi, sigma_t = as_float(xi, sigma_t)
    return -jnp.log1p(-xi) / sigma_t


def scatter_distance_pdf(
    s: Float[ArrayLike, "*batch"], sigma_t: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Density of `sample_scatter_distance`: sigma_t e^(-sigma_t s) [1/mm], for s >= 0 [mm].

    **Arguments:** `s` [mm] >= 0, `sigma_t` [1/mm] unreduced extinction.

    **Returns:** the density [1/mm].
    """
    s, sigma_t = as_float(s, sigma_t)
    return sigma_t * jnp.exp(-sigma_t * s)


def refracted_exit_distance(
    s_i: Float[ArrayLike, "*batch"],
    cos_i: Float[ArrayLike, "*batch"],
    eta: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch"]:
    """Refraction-corrected path length toward the light, s_i' [mm].

    s_i' = s_i |cos_i| / sqrt(1 - (1/eta)^2 (1 - cos_i^2)) (J01 single-scattering
    section, dipole.md sec. 2.8): for a planar surface and a distant light, the scatter
    point lies at depth s_i |cos_i| and the refracted light ray inside travels at the
    cosine sqrt(...). s_i' = s_i at normal incidence.

    Clamp: for eta < 1 the radicand is negative beyond the critical angle (no refracted
    ray enters; the light is totally reflected, and F_t(eta, cos_i) = 0 there). The
    square root is floored at the machine epsilon of the dtype, so s_i' stays finite,
    s_i' <= s_i / eps (8e6 s_i in float32, 4.5e15 s_i in float64), with finite
    gradients; the single-scattering integrand is 0 there through F_t anyway.

    **Arguments:**

    - `s_i`: straight distance from the scatter point to the exit point x_i [mm].
    - `cos_i`: cosine of the OUTSIDE light direction with the surface normal at x_i [-].
    - `eta`: n_inside / n_outside [-].

    **Returns:** s_i' [mm].
    """
    s_i, cos_i, eta = as_float(s_i, cos_i, eta)
    c = jnp.clip(jnp.abs(cos_i), 0, 1)
    radicand = 1 - (1 - c * c) / (eta * eta)
    eps = jnp.finfo(radicand.dtype).eps
    ok = radicand > eps * eps
    # Double where: the clamped branch is the constant eps, so no inf * 0 flows back.
    root = jnp.where(ok, jnp.sqrt(jnp.where(ok, radicand, 1)), eps)
    return s_i * c / root


def single_scattering(
    s_o: Float[ArrayLike, ""],
    s_i: Float[ArrayLike, ""],
    cos_o: Float[ArrayLike, ""],
    cos_i: Float[ArrayLike, ""],
    cos_phase: Float[ArrayLike, ""],
    sigma_a: Float[ArrayLike, "3"],
    sigma_s: Float[ArrayLike, "3"],
    g: Float[ArrayLike, "3"],
    eta: Float[ArrayLike, ""],
) -> Float[Array, "3"]:
    """Integrand of J01 single scattering for one scatter point and one light direction.

    f = sigma_s e^(-sigma_t s_o) F_t(eta, cos_o) F_t(eta, cos_i) p_HG(cos_phase, g)
        e^(-sigma_t s_i')

    (J01 single-scattering equation as in dipole.md sec. 2.8, estimator 2), with
    s_i' = `refracted_exit_distance`(s_i, cos_i, eta) and sigma_t = sigma_a + sigma_s.
    This is the integrand, NOT divided by any pdf: the renderer divides by the pdf of
    s_o (`scatter_distance_pdf`, sigma_t e^(-sigma_t s_o)) and by the light-direction
    pdf, giving alpha F p e^(-sigma_t s_i') L_i / p(omega_i). Each leg is attenuated
    exactly once: s_o is the view leg, s_i the light leg only (errata B8/B9); do not
    also apply sigma_tc or a 1/sigma_tc prefactor.

    **Arguments:**

    - `s_o`: distance along the refracted view ray to the scatter point [mm].
    - `s_i`: straight distance from the scatter point to the exit point x_i [mm].
    - `cos_o`: cosine of the OUTSIDE view direction with the normal at x_o [-], >= 0.
    - `cos_i`: cosine of the OUTSIDE light direction with the normal at x_i [-], >= 0.
      (Absolute values are taken; both Fresnel factors are for light crossing from
      outside, which by reciprocity equals the exiting one.)
    - `cos_phase`: cosine between the propagation directions of the refracted light
      (travelling in) and of the refracted view ray reversed (travelling out) [-].
    - `sigma_a`: absorption [1/mm]; `sigma_s`: unreduced scattering [1/mm];
      `g`: unreduced HG mean cosine [-]; `eta`: n_inside / n_outside [-].

    **Returns:** f [1/(mm sr)] per channel, per unit incident radiance.
    """
    s_o, s_i, cos_o, cos_i, cos_phase, sigma_a, sigma_s, g, eta = as_float(
        s_o, s_i, cos_o, cos_i, cos_phase, sigma_a, sigma_s, g, eta
    )
    sigma_t = sigma_a + sigma_s
    transmit = fresnel_transmittance(jnp.abs(cos_o), eta) * fresnel_transmittance(
        jnp.abs(cos_i), eta
    )
    s_i_prime = refracted_exit_distance(s_i, cos_i, eta)
    phase = henyey_greenstein(cos_phase, g)
    return sigma_s * jnp.exp(-sigma_t * (s_o + s_i_prime)) * transmit * phase
