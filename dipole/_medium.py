"""A homogeneous participating medium on plain arrays: free flights and Henyey-Greenstein
scattering for a volumetric random walk with RGB coefficients.

Chromatic media (sigma_t differs per channel) are sampled with channel MIS, as Mitsuba 3's
``volpathmis`` and pbrt-v4's ``VolPathIntegrator`` do: a channel c is chosen uniformly, a
distance is drawn from sigma_t[c] e^(-sigma_t[c] t), and the estimate is divided by the
balance-heuristic density over the three channels (one-sample MIS, Veach 1997 sec. 9.2.4),

    p_scatter(t) = mean_c sigma_t[c] e^(-sigma_t[c] t)   (a scattering event at t)
    P_pass(t)    = mean_c e^(-sigma_t[c] t)              (the flight passes t)

so the per-channel weights sigma_s e^(-sigma_t t) / p_scatter and e^(-sigma_t t) / P_pass
stay bounded by 3 sigma_s / sigma_t and 3 (never the exponential ratios that single-channel
sampling gives). The same scheme samples the phase function when g differs per channel.

Over a whole walk the channel is chosen once and the balance heuristic is taken over the
densities of the whole sub-path (Mitsuba's ``volpathmis``): the weight f / mean_k P_k,
with P_k the product of channel k's densities of every flight and direction, stays
bounded by 3 times the channel's albedo product, where a product of per-event weights
(each bounded) is not. `balance_step` carries the ratios P_k / mean P from event to
event, so nothing underflows.

Units: coefficients per unit length, distances in the same unit (the renderer passes
coefficients per scene unit). Every function is for one sample; lift with `jax.vmap`.
The sampling side (which distance, which direction) never needs a gradient: pass
stop-gradient (or frozen) coefficients as the `*_sampling` arguments and the current ones
as the others, and the weights are the ratio of the two.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from ._numerics import as_float
from ._single import henyey_greenstein, sample_henyey_greenstein


def sample_channel(xi: Float[ArrayLike, ""]) -> Int[Array, ""]:
    """The channel 0, 1 or 2 chosen uniformly by xi in [0, 1)."""
    (xi,) = as_float(xi)
    return jnp.clip(jnp.floor(xi * 3).astype(jnp.int32), 0, 2)


def sample_free_flight(
    xi_channel: Float[ArrayLike, ""], xi: Float[ArrayLike, ""], sigma_t: Float[ArrayLike, "3"]
) -> Float[Array, ""]:
    """A free-flight distance t = -ln(1 - xi) / sigma_t[c], c = `sample_channel`(xi_channel).

    Its density is `free_flight_pdf` and P(t > s) = `free_flight_pass_probability`(s). A
    channel with sigma_t[c] = 0 gives t = inf (the flight passes every boundary).

    **Arguments:** `xi_channel`, `xi` uniform in [0, 1); `sigma_t` (3,) extinction >= 0
    [1/length].

    **Returns:** t >= 0 [length], possibly inf.
    """
    xi_channel, xi, sigma_t = as_float(xi_channel, xi, sigma_t)
    s = sigma_t[sample_channel(xi_channel)]
    ok = s > 0
    return jnp.where(ok, -jnp.log1p(-xi) / jnp.where(ok, s, 1.0), jnp.inf)


def free_flight_pdf(t: Float[ArrayLike, ""], sigma_t: Float[ArrayLike, "3"]) -> Float[Array, ""]:
    """Density of `sample_free_flight`: mean_c sigma_t[c] e^(-sigma_t[c] t) [1/length]."""
    t, sigma_t = as_float(t, sigma_t)
    return jnp.mean(sigma_t * jnp.exp(-sigma_t * t))


def free_flight_pass_probability(t: Float[ArrayLike, ""], sigma_t: Float[ArrayLike, "3"]) -> Float[Array, ""]:
    """Probability that a flight of `sample_free_flight` goes past t: mean_c e^(-sigma_t[c] t)."""
    t, sigma_t = as_float(t, sigma_t)
    return jnp.mean(jnp.exp(-sigma_t * t))


def scatter_weight(
    t: Float[ArrayLike, ""],
    sigma_s: Float[ArrayLike, "3"],
    sigma_t: Float[ArrayLike, "3"],
    sigma_t_sampling: Float[ArrayLike, "3"],
) -> Float[Array, "3"]:
    """Path weight of a scattering event at distance t: sigma_s e^(-sigma_t t) / p_scatter(t),
    with p_scatter the density of flights drawn with `sigma_t_sampling` (`free_flight_pdf`).

    Equal coefficients give sigma_s e^(-sigma_t t) / mean_c(...) <= 3 sigma_s / sigma_t per
    channel (the single-scattering albedo for a grey medium).

    **Arguments:** `t` [length]; `sigma_s`, `sigma_t` (3,) the medium's coefficients
    [1/length]; `sigma_t_sampling` (3,) those the distance was drawn with.

    **Returns:** (3,) weight [-].
    """
    t, sigma_s, sigma_t, sigma_t_sampling = as_float(t, sigma_s, sigma_t, sigma_t_sampling)
    pdf = free_flight_pdf(t, sigma_t_sampling)
    ok = pdf > 0
    return jnp.where(ok, sigma_s * jnp.exp(-sigma_t * t) / jnp.where(ok, pdf, 1.0), 0.0)


def pass_weight(
    t: Float[ArrayLike, ""], sigma_t: Float[ArrayLike, "3"], sigma_t_sampling: Float[ArrayLike, "3"]
) -> Float[Array, "3"]:
    """Path weight of a flight that passes a boundary at distance t: the transmittance
    e^(-sigma_t t) over `free_flight_pass_probability`(t, sigma_t_sampling) (<= 3)."""
    t, sigma_t, sigma_t_sampling = as_float(t, sigma_t, sigma_t_sampling)
    p = free_flight_pass_probability(t, sigma_t_sampling)
    ok = p > 0
    return jnp.where(ok, jnp.exp(-sigma_t * t) / jnp.where(ok, p, 1.0), 0.0)


def sample_phase_cosine(
    xi_channel: Float[ArrayLike, ""], xi: Float[ArrayLike, ""], g: Float[ArrayLike, "3"]
) -> Float[Array, ""]:
    """cos_theta between the propagation directions before and after a scattering event,
    drawn from Henyey-Greenstein with g[c], c = `sample_channel`(xi_channel).

    Propagation convention (`henyey_greenstein`): g > 0 is forward scattering, mean cos g.
    pbrt writes HG with the dot product of the direction back towards the previous vertex
    and the new one, cos' = -cos_theta, and 1 + g^2 + 2 g cos': the same law. The azimuth
    is uniform and left to the caller. Density of cos_theta: 2 pi `phase_pdf`.

    **Arguments:** `xi_channel`, `xi` uniform in [0, 1); `g` (3,) with |g| < 1.

    **Returns:** cos_theta in [-1, 1].
    """
    xi_channel, xi, g = as_float(xi_channel, xi, g)
    return sample_henyey_greenstein(xi, g[sample_channel(xi_channel)])


def phase_pdf(cos_theta: Float[ArrayLike, ""], g: Float[ArrayLike, "3"]) -> Float[Array, ""]:
    """Solid-angle density of `sample_phase_cosine`'s direction: mean_c p_HG(cos_theta, g[c]) [1/sr]."""
    cos_theta, g = as_float(cos_theta, g)
    return jnp.mean(henyey_greenstein(cos_theta, g))


def phase_weight(
    cos_theta: Float[ArrayLike, ""], g: Float[ArrayLike, "3"], g_sampling: Float[ArrayLike, "3"]
) -> Float[Array, "3"]:
    """Per-channel weight p_HG(cos_theta, g) / `phase_pdf`(cos_theta, g_sampling) of a
    direction drawn with `g_sampling` (1 when g is grey and equal to the sampling g)."""
    cos_theta, g, g_sampling = as_float(cos_theta, g, g_sampling)
    return henyey_greenstein(cos_theta, g) / phase_pdf(cos_theta, g_sampling)


def channel_densities(
    t: Float[ArrayLike, ""], sigma_t: Float[ArrayLike, "3"], scattered: Float[ArrayLike, ""]
) -> Float[Array, "3"]:
    """Per channel k the density of a flight drawn with sigma_t[k]: sigma_t[k] e^(-sigma_t[k] t)
    for a flight that ends in a scattering event at t (`scattered` true), e^(-sigma_t[k] t)
    (the probability of passing t) for one that reaches a boundary at t."""
    t, sigma_t = as_float(t, sigma_t)
    e = jnp.exp(-sigma_t * t)
    return jnp.where(scattered, sigma_t * e, e)


def balance_step(ratios: Float[ArrayLike, "3"], densities: Float[ArrayLike, "3"]):
    """One event of the path-level balance heuristic.

    With ratios r_k = P_k / mean_j P_j of the sub-path so far (mean 1; ones at the start)
    and the event's per-channel densities p_k (flight times direction), returns
    (mean_k r_k p_k, the new ratios r_k p_k / mean_j r_j p_j). The path weight is updated
    as thr <- thr f / mean_k r_k p_k, f the event's per-channel integrand, which keeps
    thr = f_path / mean_k P_k. A zero denominator returns itself and the old ratios."""
    ratios, densities = as_float(ratios, densities)
    rp = ratios * densities
    m = jnp.mean(rp)
    ok = m > 0
    return m, jnp.where(ok, rp / jnp.where(ok, m, 1.0), ratios)
