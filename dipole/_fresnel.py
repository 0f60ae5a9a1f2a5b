"""Fresnel terms of a smooth dielectric boundary: the one place they live.

Convention, used at every call site of the project:

* ``eta = n_inside / n_outside``, the relative index of the medium the normal points
  away from (inside) with respect to the medium it points into (outside).
* ``cos_theta_i`` is the cosine between the outward normal and the direction pointing
  *back* along the incident light (towards where the light comes from). A positive
  cosine means the light arrives from outside and goes in; a negative cosine means it
  arrives from inside and goes out, in which case the relative index seen by the light
  is ``1 / eta`` (pbrt-v4 ``FrDielectric`` does the same).

The functions are written for one sample (scalars, or arrays that broadcast) and lift
with ``jax.vmap``. Every square root and division is guarded with the double-where
pattern, so values *and* gradients are finite at grazing incidence, at the critical
angle and under total internal reflection.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def _orient(cos_theta_i: ArrayLike, eta: ArrayLike):
    """Return (|cos_theta_i| clipped to [0, 1], the relative index seen by the light)."""
    cos_theta_i = jnp.asarray(cos_theta_i)
    eta = jnp.asarray(eta, dtype=jnp.result_type(cos_theta_i, float))
    leaving = cos_theta_i < 0
    eta_seen = jnp.where(leaving, 1 / eta, eta)
    c = jnp.clip(jnp.abs(cos_theta_i), 0, 1)
    return c, eta_seen


def fresnel_dielectric(
    cos_theta_i: Float[ArrayLike, "*batch"], eta: Float[ArrayLike, "*batch"]
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"], Float[Array, "*batch"]]:
    """Exact unpolarised Fresnel reflectance, with the transmitted cosine.

    r_s = (n1 cos_i - n2 cos_t) / (n1 cos_i + n2 cos_t),
    r_p = (n2 cos_i - n1 cos_t) / (n2 cos_i + n1 cos_t),
    F_r = (r_s^2 + r_p^2) / 2, and F_r = 1 under total internal reflection
    (Born & Wolf, Principles of Optics, sec. 1.5.2; pbrt-v3 ``FrDielectric``).

    **Arguments:**

    - `cos_theta_i`: cosine of the angle of incidence against the outward normal
      (dimensionless; sign says which side the light comes from, see module docstring).
    - `eta`: relative index n_inside / n_outside (dimensionless, > 0).

    **Returns:**

    `(F_r, cos_theta_t, eta_seen)`: the reflectance in [0, 1]; the cosine of the
    refraction angle, >= 0 (0 under total internal reflection); and the relative
    index n_transmitted / n_incident that the light actually sees.
    """
    c, eta_seen = _orient(cos_theta_i, eta)
    sin2_t = (1 - c * c) / (eta_seen * eta_seen)
    cos2_t = 1 - sin2_t
    tiny = jnp.finfo(cos2_t.dtype).tiny
    positive = cos2_t > tiny
    cos_t = jnp.where(positive, jnp.sqrt(jnp.where(positive, cos2_t, 1)), 0)
    den_s = c + eta_seen * cos_t
    den_p = eta_seen * c + cos_t
    ok = (den_s > 0) & (den_p > 0)
    r_s = (c - eta_seen * cos_t) / jnp.where(ok, den_s, 1)
    r_p = (eta_seen * c - cos_t) / jnp.where(ok, den_p, 1)
    reflectance = jnp.where(positive & ok, 0.5 * (r_s * r_s + r_p * r_p), 1)
    return reflectance, cos_t, eta_seen


def fresnel_reflectance(
    cos_theta_i: Float[ArrayLike, "*batch"], eta: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """Exact unpolarised Fresnel reflectance F_r of a smooth dielectric boundary.

    See `fresnel_dielectric` for the formula and the sign convention.

    **Arguments:**

    - `cos_theta_i`: cosine of incidence against the outward normal (dimensionless).
    - `eta`: n_inside / n_outside (dimensionless, > 0).

    **Returns:** F_r in [0, 1] (dimensionless); 1 under total internal reflection.
    """
    return fresnel_dielectric(cos_theta_i, eta)[0]


def fresnel_transmittance(
    cos_theta_i: Float[ArrayLike, "*batch"], eta: Float[ArrayLike, "*batch"]
) -> Float[Array, "*batch"]:
    """F_t = 1 - F_r, the transmitted fraction of energy (dimensionless)."""
    return 1 - fresnel_reflectance(cos_theta_i, eta)
