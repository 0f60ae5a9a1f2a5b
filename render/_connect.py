"""Next-event estimation from inside a medium, through its smooth refractive boundary.

A vertex x inside a homogeneous medium (index n_in) bounded by a smooth dielectric
surface cannot see a light outside (index n_out) along a straight shadow ray: light
reaches it along x -> p -> y, refracted at the boundary point p where Snell's law holds.
This module finds p (manifold next-event estimation, Hanika, Droske, Hanika &
Dachsbacher, "Manifold Next Event Estimation", EGSR 2015) and the generalized geometry
term G of the refracted connection, for a sphere, a plane (half-space) and a capped
cylinder boundary, and for a light at a point y or at infinity (a direction).

Fermat: the connection x -> p -> y is a stationary point of the optical path
``n_in |p - x| + n_out |y - p|`` over p on the surface; its gradient along the surface
vanishes exactly when the tangential parts of ``eta d_in`` and ``d_out`` agree
(``eta sin theta_in = sin theta_out``, coplanarity included), ``eta = n_in / n_out``.
On a sphere and a plane the stationary point lies in the plane of x, y and the centre
(the normal), so p is a 1-D root found by a bracketed, safeguarded Newton iteration
(`_newton_bracketed`) with a fixed number of steps. On the side of a capped cylinder it
is a 2-D stationary point (Newton with the Hessian); each cap is a plane.

Functions (one sample each; ``eta = n_inside / n_outside``):

* `sphere_point(x, y, center, radius, eta)`, `sphere_direction(x, light_direction,
  center, radius, eta)`: the minimum of the optical path; `sphere_point_all` /
  `sphere_direction_all` add the second refracted ray (a maximum) found near the
  caustic of grazing entry, stacked on a leading axis of 2.
* `plane_point(x, y, point, normal, eta)`, `plane_direction(...)`: the half-space
  behind `normal` (the unique solution).
* `cylinder_point(x, y, base, axis, radius, height, eta)`, `cylinder_direction(...)`:
  side, bottom cap, top cap stacked on a leading axis of 3.

Where a function returns several connections (a leading axis), each valid one is a
separate path of light: the caller sums their contributions.

Units and conventions (the geometry term)
-----------------------------------------
``G`` is *physical*: it conserves flux along the refracted ray tube.

* Point light of intensity I (W/sr) at y: the irradiance at x on a surface
  perpendicular to the arriving direction is ``E = I * T * G`` with
  ``G = d omega_y / dA_x_perp`` (1/length^2), the solid angle at y of a thin tube of
  rays per unit cross-section it has when it arrives at x. ``eta = 1``: ``1 / |x-y|^2``.
* Directional light of irradiance E (on a surface facing it): ``E_x = E * T * G`` with
  ``G = dA_beam_perp / dA_x_perp`` (dimensionless). ``eta = 1``: 1.
* A point y on an area light with unit normal n_y and radiance L_e: a patch dA_y of it
  is a point source of intensity ``L_e cos(theta_y) dA_y``, so
  ``dE_x = L_e * T * G * cos(theta_y) * dA_y`` (`area_factor` returns ``G cos(theta_y)``).

``T = dipole.fresnel_transmittance(conn.cos_out, eta)``: the light arrives from outside,
``cos_out`` is the cosine between the outward normal and the direction back towards the
light (positive), which is the convention of dipole/_fresnel.py.

The renderer does not rescale radiance by n^2 at interfaces: a path refracted out of
the medium carries ``L_e * F_t``, not ``L_e * F_t * (n_in/n_out)^2``, so the radiance it
carries inside the medium is the physical one times ``(n_out / n_in)^2``. For the
in-scattered radiance at x the caller multiplies ``I T G``, ``E T G`` or
``L_e T G cos(theta_y)`` by **``(n_out / n_in)^2 = 1 / eta^2``** (`RENDER_SCALE` doc).
Derivation: étendue is conserved through a refraction,
``n_in^2 dA_x_perp d omega_x = n_out^2 dA_y_perp d omega_y`` (Born & Wolf sec. 4.8.3),
so the solid angle at x that a patch dA_y of the light fills is
``d omega_x / dA_y = cos(theta_y) (n_out/n_in)^2 d omega_y / dA_x_perp
= cos(theta_y) G / eta^2``. A random-walk path that scatters at x and reaches the
light by itself contributes ``L_e F_t d omega_x``, hence ``L_e T G cos(theta_y) / eta^2``
per unit light area; the point and directional forms follow as the limits of a small
or distant sphere light (``I = L_e pi rho^2``).

G is computed exactly (no finite difference) as ``1 / |det J|``, J the 2x2 Jacobian,
taken with `jax.jacfwd`, of the map from a 2-D parameter of the light's ray (the
emission direction at y in an orthonormal tangent frame, or the ray's transverse
offset for a directional light) to its transverse position where it crosses the plane
through x perpendicular to ``d_in``, the ray being intersected with the surface and
refracted there (`_tube_G`).

Every function is written for one sample (arrays of shape (3,) and scalars) and lifts
with `jax.vmap`; no Python branch looks at a value, so it traces once under `jax.jit`.
Derivatives: the root is found under `jax.lax.stop_gradient` and one Newton step with
gradients on is taken from it, which gives the implicit-function derivative
``d phi / d theta = -g_theta / g_phi`` exactly at the root. Square roots and
divisions use the double-where pattern, so values and gradients are finite wherever a
connection is invalid too (there G = 0 and ``valid`` is False).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _staging
from ._geometry import dot, normalize, safe_div, safe_sqrt
from ._sampling import onb

N_GRID = 32  # intervals of the bracketing grid over the lit arc (sphere)
N_NEWTON = 12  # safeguarded Newton steps after bracketing


class Connection(NamedTuple):
    """A refracted connection x -> p -> y (or towards a direction).

    All fields are finite whatever ``valid`` says; G is 0 where ``valid`` is False.
    """

    p: jnp.ndarray  # (3,) the refraction point on the surface
    normal: jnp.ndarray  # (3,) unit outward normal at p
    d_in: jnp.ndarray  # (3,) unit direction x -> p (inside the medium)
    d_out: jnp.ndarray  # (3,) unit direction p -> y (outside; towards the light)
    dist_in: jnp.ndarray  # () |p - x|
    dist_out: jnp.ndarray  # () |y - p|, inf for a directional light
    cos_in: jnp.ndarray  # () dot(normal, d_in) > 0
    cos_out: jnp.ndarray  # () dot(normal, d_out) > 0; Fresnel: T(cos_out, eta)
    G: jnp.ndarray  # () generalized geometry term (physical; module docstring)
    valid: jnp.ndarray  # () bool


def area_factor(conn: Connection, light_normal) -> jnp.ndarray:
    """``G cos(theta_y)``: turns the radiance L_e of an area light at y (unit normal
    `light_normal`, emitting on its side) into physical irradiance at x per unit
    light area (times T); 0 where the light faces away or the connection is invalid."""
    cos_y = -dot(light_normal, conn.d_out)
    return jnp.where(conn.valid & (cos_y > 0), conn.G * cos_y, 0.0)


def render_scale(eta) -> jnp.ndarray:
    """``(n_out / n_in)^2 = 1 / eta^2``: the factor the renderer's radiance convention
    (no n^2 rescaling at interfaces) applies to ``I T G`` (module docstring)."""
    return 1 / (eta * eta)


# -- helpers ---------------------------------------------------------------------------
def _tol(dtype) -> float:
    return float(np.sqrt(np.finfo(dtype).eps))


def _norm(v):
    return safe_sqrt(dot(v, v))


def _perp(e):
    """A unit vector perpendicular to unit e (smooth except where e = -z)."""
    return onb(e)[0]


def _refract_in(w, n, eta):
    """Direction of the ray travelling along w (unit, dot(w, n) < 0) after it enters
    through a surface with outward unit normal n; eta = n_in / n_out."""
    cos_o = -dot(w, n)
    sin2_i = (1 - cos_o * cos_o) / (eta * eta)
    cos_i = safe_sqrt(1 - sin2_i)
    return w / eta + (cos_o / eta - cos_i) * n


def _newton_bracketed(g, lo, hi, x0, n_iter=N_NEWTON):
    """Root of the increasing-through-zero g in [lo, hi] (g(lo) <= 0 < g(hi)): Newton
    steps, replaced by bisection whenever they leave the current bracket. g is a
    dimensionless residual of order 1; the iterate with the smallest |g| is returned,
    and an iterate with |g| at the rounding level is kept (no step from it)."""
    eps = jnp.finfo(jnp.result_type(x0)).eps

    def body(_, st):
        x, lo, hi, best, gbest = st
        gx, dg = jax.jvp(g, (x,), (jnp.ones_like(x),))
        better = jnp.abs(gx) < gbest
        best = jnp.where(better, x, best)
        gbest = jnp.where(better, jnp.abs(gx), gbest)
        neg = gx < 0
        lo = jnp.where(neg, x, lo)
        hi = jnp.where(neg, hi, x)
        ok = dg > 0
        xn = x - gx / jnp.where(ok, dg, 1)
        inside = ok & (xn >= lo) & (xn <= hi)
        xn = jnp.where(inside, xn, 0.5 * (lo + hi))
        done = jnp.abs(gx) <= 16 * eps
        return jnp.where(done, x, xn), lo, hi, best, gbest

    init = (x0, lo + 0 * x0, hi + 0 * x0, x0, jnp.full_like(x0, jnp.inf))
    *_, best, _ = _staging.fori_loop(0, n_iter, body, init)
    return best


def _ift_step(g, x_star):
    """One Newton step from the (stop-gradient) root: the same value, with the
    implicit-function derivative -g_theta / g_x."""
    x_star = jax.lax.stop_gradient(x_star)
    gx, dg = jax.jvp(g, (x_star,), (jnp.ones_like(x_star),))
    return x_star - safe_div(gx, dg, 0.0)


def _tube_G(ray, hit, x, d_in, eta):
    """1 / |det d(transverse position at x) / d(ray parameter)| at parameter 0.

    `ray(uv)` gives (origin, unit direction) of the light's ray for a 2-D parameter;
    `hit(o, w)` the point where it enters the surface and the outward normal there.
    The ray is refracted into the medium and cut with the plane through x
    perpendicular to d_in; J is taken with jax.jacfwd (exact)."""
    ea, eb = onb(d_in)

    def landing(uv):
        o, w = ray(uv)
        q, n = hit(o, w)
        r = _refract_in(w, n, eta)
        s = safe_div(dot(x - q, d_in), dot(r, d_in), 0.0)
        rel = q + s * r - x
        return jnp.stack([dot(rel, ea), dot(rel, eb)])

    J = jax.jacfwd(landing)(jnp.zeros((2,), x.dtype))
    det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
    return safe_div(1.0, jnp.abs(det), 0.0)


def _stack(conns):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *conns)


def _point_ray(y, w0):
    a, b = onb(w0)
    return lambda uv: (y, normalize(w0 + uv[0] * a + uv[1] * b))


def _beam_ray(p, w):
    a, b = onb(w)
    return lambda uv: (p + uv[0] * a + uv[1] * b, w)


def _finish(x, p, n, d_out, dist_out, eta, ok, ray, hit):
    """Assemble a Connection: directions, cosines, checks and G."""
    v = p - x
    dist_in = _norm(v)
    d_in = normalize(v)
    cos_in = dot(n, d_in)
    cos_out = dot(n, d_out)
    resid = _norm(jnp.cross(n, eta * d_in - d_out))  # tangential Snell mismatch
    tol = _tol(x.dtype)
    valid = ok & (cos_in > 0) & (cos_out > tol) & (resid <= tol * (1 + eta)) & (dist_in > 0)
    G = _tube_G(ray, hit, x, d_in, eta)
    G = jnp.where(valid & jnp.isfinite(G), G, 0.0)
    return Connection(p, n, d_in, d_out, dist_in, dist_out, cos_in, cos_out, G, valid)


# -- sphere ----------------------------------------------------------------------------
def _sphere_hit(center, radius):
    def hit(o, w):
        f = o - center
        b = dot(f, w)
        perp = f - b * w
        disc = radius * radius - dot(perp, perp)
        c = dot(f, f) - radius * radius
        sq = safe_sqrt(disc)
        q = -(b + jnp.where(b >= 0, sq, -sq))
        t = jnp.minimum(q, safe_div(c, q, 0.0))  # the entry root of the line
        pt = o + t * w
        return pt, normalize(pt - center)

    return hit


def _sphere_solve(x, center, radius, eta, e1, y2, distant, branch=0):
    """The refraction point on a sphere in the plane of x, the centre and e1 (the
    unit direction from the centre towards the light, or the light's direction).

    In that plane p = R (cos phi, sin phi), x = (a, b) with b >= 0, the light at
    (y2, 0) or at infinity along (1, 0). The lit arc is |phi| <= alpha
    (cos alpha = R / y2; pi/2 for a distant light); g = dL/dphi / R, the derivative
    of the optical path, is sampled on a grid over it; of the brackets where g goes
    from negative to positive (the local minima of the optical path) the one with the
    smallest path is refined; with ``branch=1`` the same for the local maxima (g from
    positive to negative). Returns (phi, e2, found)."""
    rel = x - center
    a = dot(rel, e1)
    perp = rel - a * e1
    b2 = dot(perp, perp)
    has_perp = b2 > (jnp.finfo(x.dtype).eps * radius) ** 2
    e2 = jnp.where(has_perp, perp / jnp.sqrt(jnp.where(has_perp, b2, 1)), _perp(e1))
    b = jnp.where(has_perp, dot(perp, e2), 0.0)

    def path_and_slope(phi, prm):
        a, b, y2, radius, eta = prm
        cp, sp = jnp.cos(phi), jnp.sin(phi)
        P = radius * jnp.stack([cp, sp])
        X = jnp.stack([a, b])
        vi = P - X
        li = safe_sqrt(dot(vi, vi))
        d_in = vi / jnp.where(li > 0, li, 1)
        if distant:
            d_out = jnp.stack([jnp.ones_like(cp), jnp.zeros_like(cp)])
            L = eta * li - P[0]
        else:
            vo = jnp.stack([y2 - P[0], -P[1]])
            lo = safe_sqrt(dot(vo, vo))
            d_out = vo / jnp.where(lo > 0, lo, 1)
            L = eta * li + lo
        tang = jnp.stack([-sp, cp])
        return L, dot(tang, eta * d_in - d_out)

    prm = (a, b, y2, radius, eta)
    prm_s = jax.lax.stop_gradient(prm)

    if distant:
        alpha = jnp.asarray(jnp.pi / 2, x.dtype)
    else:
        ratio = jnp.clip(safe_div(radius, y2, 1.0), 0.0, 1.0)
        alpha = jnp.arccos(jax.lax.stop_gradient(ratio))
    alpha_s = jax.lax.stop_gradient(alpha)
    grid = alpha_s * jnp.linspace(-1.0, 1.0, N_GRID + 1, dtype=x.dtype)
    # the Newton iteration wants g increasing; branch may be traced (`sphere_point_all`
    # maps over both: one copy of the solve in the program)
    sign = jnp.asarray(1 - 2 * branch, x.dtype)

    def path_and_slope(phi, prm, _f=path_and_slope):
        L, g = _f(phi, prm)
        return L, sign * g

    Ls, gs = jax.vmap(lambda t: path_and_slope(t, prm_s))(grid)
    brk = (gs[:-1] <= 0) & (gs[1:] > 0)
    score = jnp.where(brk, jnp.minimum(Ls[:-1], Ls[1:]), jnp.inf)
    k = jnp.argmin(score)
    found = jnp.any(brk)
    lo, hi = grid[k], grid[k + 1]
    g_lo, g_hi = gs[k], gs[k + 1]
    x0 = lo + safe_div(-g_lo, g_hi - g_lo, 0.5) * (hi - lo)  # secant start
    phi_star = _newton_bracketed(lambda t: path_and_slope(t, prm_s)[1], lo, hi, x0)
    phi = _ift_step(lambda t: path_and_slope(t, prm)[1], phi_star)
    return phi, e2, found


def sphere_point(x, y, center, radius, eta, branch: int = 0) -> Connection:
    """Refracted connection from x inside a sphere to a point light at y outside.

    **Arguments:** `x` (3,) inside (|x - c| < R); `y` (3,) outside; `center` (3,),
    `radius` () of the sphere (scene units); `eta` () = n_inside / n_outside.

    **Returns:** a `Connection`; G in 1/length^2 (``E_x = I T G``, module docstring).

    The solution taken is the local minimum of the optical path with the smallest
    path over the arc of the sphere that y sees. Two or more refracted rays from y can
    reach one x only close to the caustic of rays entering near grazing incidence;
    there the other ones are not returned (and two roots closer together than the
    grid spacing, 2 alpha / N_GRID, may be missed, giving valid=False). No solution
    exists (valid=False) where x lies in the refraction shadow of the sphere: every
    stationary point is on the far side of the sphere seen from y. Total internal
    reflection never blocks a solution that exists: at a root with cos_out > 0 the
    tangential Snell condition gives sin(theta_out) = eta sin(theta_in) < 1.
    `branch=1` (static, or a traced 0/1) returns instead a local maximum of the optical path, the
    second refracted ray where two reach x (`sphere_point_all` returns both).
    """
    v = y - center
    y2 = _norm(v)
    e1 = normalize(v)
    phi, e2, found = _sphere_solve(x, center, radius, eta, e1, y2, False, branch)
    n = jnp.cos(phi) * e1 + jnp.sin(phi) * e2
    p = center + radius * n
    vo = y - p
    d_out = normalize(vo)
    rel = x - center
    ok = found & (dot(rel, rel) < radius * radius) & (y2 > radius)
    return _finish(x, p, n, d_out, _norm(vo), eta, ok, _point_ray(y, -d_out), _sphere_hit(center, radius))


def sphere_direction(x, light_direction, center, radius, eta, branch: int = 0) -> Connection:
    """Refracted connection from x inside a sphere to a directional light.

    **Arguments:** `light_direction` (3,) unit, the way the light travels
    (`DirectionalLights.direction`); the others as `sphere_point`.

    **Returns:** a `Connection` with ``dist_out = inf``; G dimensionless
    (``E_x = E T G``). Same choice of solution as `sphere_point`, over the lit
    hemisphere.
    """
    w = light_direction
    e1 = -w
    phi, e2, found = _sphere_solve(x, center, radius, eta, e1, jnp.asarray(jnp.inf, x.dtype), True, branch)
    n = jnp.cos(phi) * e1 + jnp.sin(phi) * e2
    p = center + radius * n
    rel = x - center
    ok = found & (dot(rel, rel) < radius * radius)
    return _finish(x, p, n, e1, jnp.asarray(jnp.inf, x.dtype), eta, ok, _beam_ray(p, w), _sphere_hit(center, radius))


def sphere_point_all(x, y, center, radius, eta) -> Connection:
    """Both refracted connections of `sphere_point`, stacked on a leading axis of 2:
    the path's minimum (index 0, the same as `sphere_point`) and a maximum (index 1,
    valid only near the caustic of grazing entry, where two rays from y reach x).
    The irradiance at x is the sum over the valid ones."""
    return jax.vmap(lambda b: sphere_point(x, y, center, radius, eta, b))(jnp.arange(2))


def sphere_direction_all(x, light_direction, center, radius, eta) -> Connection:
    """Both connections of `sphere_direction` (see `sphere_point_all`)."""
    return jax.vmap(lambda b: sphere_direction(x, light_direction, center, radius, eta, b))(jnp.arange(2))


# -- plane -----------------------------------------------------------------------------
def _plane_hit(point, normal):
    def hit(o, w):
        t = safe_div(dot(point - o, normal), dot(w, normal), 0.0)
        return o + t * w, normal + 0 * o

    return hit


def plane_point(x, y, point, normal, eta) -> Connection:
    """Refracted connection from x inside a half-space to a point light at y.

    The medium is the half-space behind `normal` (unit, outward; as `Planes`):
    ``dot(x - point, normal) < 0 < dot(y - point, normal)``. With depth h_x, height
    h_y and lateral distance D between x and y, p = x + h_x n + s e (e the unit
    lateral direction), s in [0, D] the unique root of
    ``eta s / sqrt(h_x^2 + s^2) = (D - s) / sqrt(h_y^2 + (D - s)^2)`` (the optical
    path is strictly convex in s, so it always exists and TIR never occurs).

    **Returns:** a `Connection`; G in 1/length^2.
    """
    hx = -dot(x - point, normal)
    hy = dot(y - point, normal)
    v = y - x
    lat = v - dot(v, normal) * normal
    D = _norm(lat)
    e = jnp.where(D > 0, lat / jnp.where(D > 0, D, 1), _perp(normal))

    ok = (hx > 0) & (hy > 0)
    # invalid configurations get harmless numbers (their result is discarded)
    prm = (jnp.where(ok, hx, 1.0), jnp.where(ok, hy, 1.0), D, eta)

    def slope(s, prm):
        hx, hy, D, eta = prm
        return eta * s * jax.lax.rsqrt(hx * hx + s * s) - (D - s) * jax.lax.rsqrt(hy * hy + (D - s) ** 2)

    prm_s = jax.lax.stop_gradient(prm)
    hxs, hys, Ds, _ = prm_s
    s0 = Ds * hxs / (hxs + hys)  # the straight line's crossing (exact for eta = 1)
    s_star = _newton_bracketed(lambda t: slope(t, prm_s), jnp.zeros_like(Ds), Ds, s0)
    s = _ift_step(lambda t: slope(t, prm), s_star)
    p = x + hx * normal + s * e
    vo = y - p
    d_out = normalize(vo)
    return _finish(x, p, normal, d_out, _norm(vo), eta, ok, _point_ray(y, -d_out), _plane_hit(point, normal))


def plane_direction(x, light_direction, point, normal, eta) -> Connection:
    """Refracted connection from x inside a half-space to a directional light
    travelling along `light_direction` (unit). Closed form: the refracted direction is
    fixed, p = x + h_x / cos(theta_in) d_in. Invalid where the light travels away from
    the surface or (eta < 1) is totally reflected entering the medium.

    **Returns:** a `Connection` with dist_out = inf; G = cos(theta_out) / cos(theta_in).
    """
    w = light_direction
    hx = -dot(x - point, normal)
    cos_o = -dot(w, normal)
    sin2_i = (1 - cos_o * cos_o) / (eta * eta)
    d_in = -_refract_in(w, normal, eta)
    cos_i = safe_sqrt(1 - sin2_i)
    ok = (hx > 0) & (cos_o > 0) & (sin2_i < 1)
    p = x + safe_div(hx, cos_i, 0.0) * d_in
    return _finish(x, p, normal, -w, jnp.asarray(jnp.inf, x.dtype), eta, ok, _beam_ray(p, w), _plane_hit(point, normal))


# -- capped cylinder -------------------------------------------------------------------
def _cylinder_hit(base, axis, radius):
    """Entry of a line into the infinite cylinder (the side), and the side's normal."""

    def hit(o, w):
        rel = o - base
        op = rel - dot(rel, axis) * axis
        dp = w - dot(w, axis) * axis
        A = dot(dp, dp)
        B = dot(op, dp)
        cr = jnp.cross(op, dp)
        disc = A * radius * radius - dot(cr, cr)
        C = dot(op, op) - radius * radius
        sq = safe_sqrt(disc)
        q = -(B + jnp.where(B >= 0, sq, -sq))
        t = jnp.minimum(safe_div(q, A, 0.0), safe_div(C, q, 0.0))
        pt = o + t * w
        r = pt - base
        return pt, normalize(r - dot(r, axis) * axis)

    return hit


def _cylinder_side(x, target, base, axis, radius, height, eta, distant):
    """Refraction point on the side of a capped cylinder: a 2-D stationary point of
    the optical path over (R phi, z), by Newton's method with the Hessian (a step
    along -gradient where the Hessian is not positive definite; steps capped at
    R/2), from the point where the straight line x -> light leaves the side and from
    the side's line facing the light; the converged end is kept (the shorter optical
    path if both converge)."""
    u, v = onb(axis)

    def point(q, prm):
        base, axis, u, v, radius = prm[:5]
        phi = q[0] / radius
        n = jnp.cos(phi) * u + jnp.sin(phi) * v
        return base + q[1] * axis + radius * n, n

    def path(q, prm):
        x, target, eta = prm[5:]
        p, _ = point(q, prm)
        li = _norm(p - x)
        lo = -dot(p, -target) if distant else _norm(target - p)
        return eta * li + lo

    prm = (base, axis, u, v, radius, x, target, eta)
    prm_s = jax.lax.stop_gradient(prm)
    grad = jax.grad(path)
    hess = jax.jacfwd(grad)

    # start: where the straight line from x towards the light leaves the side
    d0 = -target if distant else normalize(target - x)
    rel = x - base
    op = rel - dot(rel, axis) * axis
    dp = d0 - dot(d0, axis) * axis
    A = dot(dp, dp)
    B = dot(op, dp)
    Cc = dot(op, op) - radius * radius
    t1 = safe_div(-B + safe_sqrt(B * B - A * Cc), A, 0.0)
    p0 = x + t1 * d0 - base
    r0 = p0 - dot(p0, axis) * axis
    q0 = jnp.stack([radius * jnp.arctan2(dot(r0, v), dot(r0, u)), jnp.clip(dot(p0, axis), 0.0, height)])
    # second start: the side's line facing the light, halfway up from x towards it
    toward = -target if distant else target - base
    rt = toward - dot(toward, axis) * axis
    z_light = dot(rel, axis) if distant else jnp.clip(dot(toward, axis), 0.0, height)
    q1 = jnp.stack([radius * jnp.arctan2(dot(rt, v), dot(rt, u)), 0.5 * (dot(rel, axis) + z_light)])
    starts = jax.lax.stop_gradient(jnp.stack([q0, q1]))

    def step(q, prm):
        g = grad(q, prm)
        H = hess(q, prm)
        det = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
        pd = (det > 0) & (H[0, 0] > 0)
        newton = -jnp.stack([H[1, 1] * g[0] - H[0, 1] * g[1], H[0, 0] * g[1] - H[1, 0] * g[0]]) / jnp.where(pd, det, 1)
        return jnp.where(pd, newton, -g * radius), g, H, det

    def body(_, q):
        dq, _, _, _ = step(q, prm_s)
        size = _norm(dq)
        cap = 0.5 * radius
        return q + dq * jnp.where(size > cap, cap / jnp.where(size > cap, size, 1), 1.0)

    ends = jax.vmap(lambda q: _staging.fori_loop(0, N_NEWTON, body, q))(starts)

    def quality(q):
        """(converged on the side where the light sees it, optical path)."""
        pt, nq = point(q, prm_s)
        g = grad(q, prm_s)
        d_out = -prm_s[6] if distant else normalize(prm_s[6] - pt)
        good = (_norm(g) < _tol(x.dtype)) & (q[1] > 0) & (q[1] < height) & (dot(nq, d_out) > 0)
        return good, path(q, prm_s)

    good, L = jax.vmap(quality)(ends)
    pick = jnp.where(good[0] & good[1], jnp.where(L[1] < L[0], 1, 0), jnp.where(good[0], 0, jnp.where(good[1], 1, 0)))
    q_star = jax.lax.stop_gradient(ends[pick])
    # one Newton step with gradients on: the implicit-function derivative
    g = grad(q_star, prm)
    H = hess(q_star, prm)
    det = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
    ok_h = jnp.abs(det) > 0
    dq = -jnp.stack([H[1, 1] * g[0] - H[0, 1] * g[1], H[0, 0] * g[1] - H[1, 0] * g[0]]) / jnp.where(ok_h, det, 1)
    q = q_star + jnp.where(ok_h, dq, 0.0)
    p, n = point(q, prm)
    inside_z = (q[1] > 0) & (q[1] < height)
    return p, n, inside_z


def _inside_cylinder(x, base, axis, radius, height):
    rel = x - base
    z = dot(rel, axis)
    r = rel - z * axis
    return (z > 0) & (z < height) & (dot(r, r) < radius * radius)


def _cap_connections(x, target, base, axis, radius, height, eta, distant):
    out = []
    for cap_point, cap_normal in ((base, -axis), (base + height * axis, axis)):
        if distant:
            c = plane_direction(x, target, cap_point, cap_normal, eta)
        else:
            c = plane_point(x, target, cap_point, cap_normal, eta)
        rel = c.p - cap_point
        on_disc = dot(rel, rel) < radius * radius
        ok = c.valid & on_disc
        out.append(c._replace(valid=ok, G=jnp.where(ok, c.G, 0.0)))
    return out


def cylinder_point(x, y, base, axis, radius, height, eta) -> Connection:
    """Refracted connections from x inside a capped cylinder to a point light at y.

    **Arguments:** `x` (3,) inside; `y` (3,) outside; `base` (3,), unit `axis` (3,),
    `radius` (), `height` () of the cylinder (as `Cylinders`); `eta` () =
    n_inside / n_outside.

    **Returns:** a `Connection` whose fields have a leading axis of 3: through the
    side, the bottom cap and the top cap. Light can reach x through more than one of
    them; each valid one is a separate contribution (sum them). Caps: `plane_point`
    on the cap's plane, valid where p lies on the disc. Side: a 2-D Newton solve
    (`_cylinder_side`) from two starts; valid where it converged to a Snell point on
    the side between the caps. Where the side holds several stationary points only
    one is returned.
    """
    p, n, inside_z = _cylinder_side(x, y, base, axis, radius, height, eta, False)
    vo = y - p
    d_out = normalize(vo)
    ok = inside_z & _inside_cylinder(x, base, axis, radius, height)
    side = _finish(x, p, n, d_out, _norm(vo), eta, ok, _point_ray(y, -d_out), _cylinder_hit(base, axis, radius))
    return _stack([side, *_cap_connections(x, y, base, axis, radius, height, eta, False)])


def cylinder_direction(x, light_direction, base, axis, radius, height, eta) -> Connection:
    """As `cylinder_point` for a directional light travelling along `light_direction`
    (unit); G dimensionless, dist_out = inf."""
    w = light_direction
    p, n, inside_z = _cylinder_side(x, w, base, axis, radius, height, eta, True)
    ok = inside_z & _inside_cylinder(x, base, axis, radius, height)
    side = _finish(x, p, n, -w, jnp.asarray(jnp.inf, x.dtype), eta, ok, _beam_ray(p, w), _cylinder_hit(base, axis, radius))
    return _stack([side, *_cap_connections(x, w, base, axis, radius, height, eta, True)])
