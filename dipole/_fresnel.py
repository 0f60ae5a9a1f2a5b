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
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._numerics import as_float, check_fdr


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
    # Under TIR the denominators can be ~c (tiny at grazing incidence): mask them too, so
    # the unselected branch cannot send inf - inf = NaN back through the where.
    ok = positive & (den_s > 0) & (den_p > 0)
    r_s = (c - eta_seen * cos_t) / jnp.where(ok, den_s, 1)
    r_p = (eta_seen * c - cos_t) / jnp.where(ok, den_p, 1)
    reflectance = jnp.where(ok, 0.5 * (r_s * r_s + r_p * r_p), 1)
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


# ---------------------------------------------------------------------------------------
# Diffuse Fresnel reflectance F_dr and the dipole boundary term A.
# ---------------------------------------------------------------------------------------

# Gauss-Legendre rule on [0, 1] in t, with mu = t^2 (nodes cluster at grazing incidence,
# where the external reflectance has a near-kink of width sqrt(n^2 - 1) when n -> 1).
# Weights absorb the Jacobian and the cosine: 2 mu dmu = 4 t^3 dt. Computed once in
# float64 numpy; cast to the input dtype at call time.
_GL_POINTS = 64
_gl_x, _gl_w = np.polynomial.legendre.leggauss(_GL_POINTS)
_gl_t = 0.5 * (_gl_x + 1)
_GL_MU = _gl_t**2
_GL_WEIGHT = 4 * (0.5 * _gl_w) * _gl_t**3
del _gl_x, _gl_w, _gl_t


def _external_reflectance(mu: Array, n: Array) -> Array:
    """Exact F_r for light going from index 1 into index n >= 1, cosine mu > 0.

    Same r_s, r_p as `fresnel_dielectric`, rewritten so that the common factor
    (n^2 - 1) is explicit: with q = n cos_t = sqrt(mu^2 + n^2 - 1),
    r_s = -(n^2 - 1) / (mu + q)^2 and r_p = (n^2 - 1)(mu^2 (n^2 + 1) - 1) / (n^2 mu + q)^2.
    Hence F_r = 0 exactly at n = 1 and no cancellation near n = 1. Needs mu > 0.
    """
    n2m1 = (n - 1) * (n + 1)
    q = jnp.sqrt(mu * mu + n2m1)
    r_s = -n2m1 / (mu + q) ** 2
    r_p = n2m1 * (mu * mu * (n * n + 1) - 1) / (n * n * mu + q) ** 2
    return 0.5 * (r_s * r_s + r_p * r_p)


def _external_diffuse_reflectance(n: Array) -> Array:
    """E(n) = 2 int_0^1 F_r,ext(mu, n) mu dmu for n >= 1, by 64-point Gauss-Legendre."""
    mu = jnp.asarray(_GL_MU, dtype=n.dtype)
    weight = jnp.asarray(_GL_WEIGHT, dtype=n.dtype)
    return jnp.sum(weight * _external_reflectance(mu, n[..., None]), axis=-1)


def diffuse_fresnel_reflectance(
    eta: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch"]:
    """Exact diffuse Fresnel reflectance F_dr for light hitting the boundary from inside.

    Definition (J01 sec. 2; dipole.md sec. 2.3): F_dr = 2 int_0^1 F_r(mu) mu dmu, with F_r
    the exact unpolarised reflectance for light going inside -> outside across a boundary
    of relative index eta = n_inside / n_outside, mu the cosine inside.

    Evaluation (no fit): let E(n) = 2 int_0^1 F_r,ext(c, n) c dc be the diffuse
    reflectance for light arriving from the optically thinner side (no total internal
    reflection, smooth integrand), computed by 64-point Gauss-Legendre quadrature in
    t = sqrt(c) (absolute error < 1e-12 in float64 for n in [1, 3]).

    - eta < 1: light inside goes into the denser medium, F_dr(eta) = E(1/eta).
    - eta >= 1: split at the critical cosine mu_c = sqrt(1 - 1/eta^2). The TIR part is
      exactly 2 int_0^mu_c mu dmu = 1 - 1/eta^2; on the rest substitute the outside
      cosine c (mu dmu = c dc / eta^2, F_r symmetric in the two angles), which removes
      the square-root kink at the critical angle: F_dr(eta) = 1 - (1 - E(eta)) / eta^2.

    F_dr(1) = 0 exactly. F_dr is continuous at eta = 1 but has a kink there (physics,
    not numerics): F_dr(1 + d) ~ 7d/3 and F_dr(1 - d) ~ d/3, i.e. one-sided slopes 7/3
    and -1/3. At eta = 1 exactly `jax.grad` returns 2 (the TIR part's slope; a valid
    subgradient, inside [-1/3, 7/3]); gradients are finite for all eta > 0.

    **Arguments:**

    - `eta`: relative index n_inside / n_outside (dimensionless, > 0). Accurate for any
      eta in [0.5, 3] (tested), and beyond.

    **Returns:** F_dr in [0, 1) (dimensionless), in the dtype of `eta`.
    """
    (eta,) = as_float(eta)
    eta = jnp.where(eta > 0, eta, 1)
    above = eta >= 1
    n = jnp.where(above, eta, 1 / eta)
    e = _external_diffuse_reflectance(n)
    with_tir = ((eta - 1) * (eta + 1) + e) / (eta * eta)
    return jnp.where(above, with_tir, e)


def diffuse_fresnel_reflectance_fit(
    eta: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch"]:
    """Polynomial fits of F_dr (light hitting the boundary from inside), as used by J01.

    - eta >= 1: Groenhuis et al. 1983 / Egan & Hilgeman, as printed in J01:
      F_dr = -1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta.
    - eta < 1: d'Eon & Irving 2011 external-reflectance fit at x = 1/eta > 1 (Mitsuba 0.6
      ``util.cpp`` fresnelDiffuseReflectance): 0.919317 - 3.4793/x + 6.75335/x^2
      - 7.80989/x^3 + 4.98554/x^4 - 1.36881/x^5.

    Error against the exact `diffuse_fresnel_reflectance` (measured on a grid, tested in
    tests/test_dipole_fresnel_moments.py):

    | eta        | max abs error | max rel error |
    |------------|---------------|---------------|
    | [0.5, 0.9] | 5e-5          | 0.15 %        |
    | (0.9, 1)   | 2.2e-4        | large (F_dr -> 0) |
    | [1, 1.2]   | 1.6e-3 (at 1) | large near 1  |
    | [1.2, 2]   | 5.1e-4        | 0.1 %         |
    | [2, 3]     | 1.6e-2        | 1.8 %         |

    The fits are not 0 at eta = 1 (0.0016 from the right, 0.0002 from the left) and jump
    by 0.0014 there; prefer the exact function near eta = 1.

    **Arguments:**

    - `eta`: relative index n_inside / n_outside (dimensionless, > 0).

    **Returns:** F_dr (dimensionless), in the dtype of `eta`.
    """
    (eta,) = as_float(eta)
    eta = jnp.where(eta > 0, eta, 1)
    inv = 1 / eta
    j01 = -1.440 * inv * inv + 0.710 * inv + 0.668 + 0.0636 * eta
    # d'Eon-Irving in x = 1/eta is a polynomial in eta.
    deon = 0.919317 + eta * (
        -3.4793 + eta * (6.75335 + eta * (-7.80989 + eta * (4.98554 - 1.36881 * eta)))
    )
    return jnp.where(eta >= 1, j01, deon)


def fresnel_moment(eta: Float[ArrayLike, "*batch"], k: int) -> Float[Array, "*batch"]:
    """Exact k-th Fresnel moment of light hitting the boundary from inside,

        FM_k(eta) = int_0^1 F_r,inside(mu) mu^k dmu,

    the quantities pbrt-v3 fits with polynomials (``FresnelMoment1``, ``FresnelMoment2``;
    dipole.md sec. 2.3): FM_1(eta) = F_dr(eta) / 2, and FM_1(1/eta) is half the diffuse
    reflectance of light arriving from outside. For eta > 1 the inside light is totally
    reflected below mu_c = sqrt(1 - 1/eta^2): that part is integrated in closed form,
    mu_c^(k+1) / (k+1), and the rest by 64-point Gauss-Legendre in t with
    mu = mu_c + (1 - mu_c) t^2 (the nodes cluster at the critical angle, where F_r has a
    square-root kink). Differentiable in eta.

    **Arguments:**

    - `eta`: n_inside / n_outside (dimensionless, > 0).
    - `k`: the moment (a Python int >= 0).

    **Returns:** FM_k (dimensionless).
    """
    (eta,) = as_float(eta)
    e = eta[..., None]
    mu_c = jnp.where(e > 1, jnp.sqrt(jnp.where(e > 1, 1 - 1 / (e * e), 0.0)), 0.0)
    t = jnp.asarray(_GL_T, eta.dtype)
    w = jnp.asarray(_GL_W, eta.dtype)
    mu = mu_c + (1 - mu_c) * t * t
    f = fresnel_reflectance(-mu, e)
    rest = jnp.sum(w * 2 * (1 - mu_c) * t * f * mu**k, axis=-1)
    return mu_c[..., 0] ** (k + 1) / (k + 1) + rest


_gl_x, _gl_w = np.polynomial.legendre.leggauss(_GL_POINTS)
_GL_T = 0.5 * (_gl_x + 1)
_GL_W = 0.5 * _gl_w
del _gl_x, _gl_w


def diffuse_fresnel(eta: Float[ArrayLike, "*batch"], *, fdr: str = "exact") -> Float[Array, "*batch"]:
    """F_dr by the chosen method: ``fdr="exact"`` (quadrature, default) or ``"fit"``.

    See `diffuse_fresnel_reflectance` and `diffuse_fresnel_reflectance_fit`. `fdr` is a
    static Python string. Dimensionless in, dimensionless out.
    """
    check_fdr(fdr)
    if fdr == "fit":
        return diffuse_fresnel_reflectance_fit(eta)
    return diffuse_fresnel_reflectance(eta)


def boundary_term(eta: Float[ArrayLike, "*batch"], *, fdr: str = "exact") -> Float[Array, "*batch"]:
    """Dipole boundary term A = (1 + F_dr) / (1 - F_dr) (J01 dipole section; dipole.md sec. 2.3).

    The extrapolated boundary lies at height 2 A D above the surface. A = 1 exactly at
    eta = 1 with the exact F_dr. Reference values with the J01 fit: A(1.3) = 2.6021,
    A(1.5) = 3.9595; with the exact F_dr: A(1.3) = 2.6001, A(1.5) = 3.9547.

    **Arguments:**

    - `eta`: relative index n_inside / n_outside (dimensionless, > 0).
    - `fdr`: ``"exact"`` (default) or ``"fit"``; static. Which F_dr to use.

    **Returns:** A >= 1 (dimensionless).
    """
    f = diffuse_fresnel(eta, fdr=fdr)
    return (1 + f) / (1 - f)
