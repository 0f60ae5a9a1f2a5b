"""Next-event estimation: light samples and shadow rays.

`sample_lights` returns, for one shading point, every light sample as a direction, a
distance and ``li`` = incident radiance / (pdf in solid angle x samples per light), so
that irradiance is ``sum(li * cos) * visibility``: point and directional lights are
deltas (one sample each); sphere lights are sampled uniformly in the cone they subtend;
the environment is sampled cosine-weighted about the normal (``env="cosine"``) or
uniformly over the sphere (``env="sphere"``, for points inside a medium).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

import dipole

from . import _media
from ._geometry import INF, all_hits, dot, layout, nearest_hit, normalize, safe_div, slot_normal, sphere_hits
from ._sampling import cosine_hemisphere, uniform_cone, uniform_sphere
from ._scene import Scene


class LightSamples(NamedTuple):
    wi: jnp.ndarray  # (K, 3) unit direction towards the light
    dist: jnp.ndarray  # (K,) distance to the light (inf for directional/environment)
    li: jnp.ndarray  # (K, 3) radiance / (pdf * samples)
    light: jnp.ndarray  # (K,) sphere-light index the sample lands on, -1 otherwise


def n_random_lights(scene: Scene) -> int:
    """How many 2D random samples `sample_lights` consumes."""
    n = scene.sphere_lights.radius.shape[0] + int(scene.has_environment)
    return n * scene.settings.light_samples


def has_lights(scene: Scene) -> bool:
    return (scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
            + n_random_lights(scene)) > 0


def sample_lights(scene: Scene, p, n, u, *, env: str = "cosine") -> LightSamples:
    """All light samples at point p (normal n, used by env="cosine"). u: (K_random, 2)."""
    dt = p.dtype
    ls = scene.settings.light_samples
    wis, dists, lis, ids = [], [], [], []
    pl = scene.point_lights
    if pl.position.shape[0]:
        v = pl.position - p
        d2 = dot(v, v)
        wis.append(normalize(v))
        dists.append(jnp.sqrt(d2))
        lis.append(safe_div(pl.intensity, d2[:, None]))
        ids.append(jnp.full(d2.shape, -1))
    dl = scene.directional_lights
    if dl.direction.shape[0]:
        k = dl.direction.shape[0]
        wis.append(-dl.direction)
        dists.append(jnp.full((k,), jnp.inf, dt))
        lis.append(dl.irradiance)
        ids.append(jnp.full((k,), -1))
    used = 0
    sl = scene.sphere_lights
    ns = sl.radius.shape[0]
    if ns:
        uu = u[: ns * ls].reshape(ns, ls, 2)
        used = ns * ls
        v = sl.center - p
        dc2 = dot(v, v)
        axis = normalize(v)
        sin2 = jnp.clip(safe_div(sl.radius**2, dc2, 1.0), 0, 1)
        one_minus_cos = sin2 / (1 + jnp.sqrt(1 - sin2))  # 1 - cos_max, accurate for small lights
        outside = dc2 > sl.radius**2
        cos_max = jnp.where(outside, 1 - one_minus_cos, -1.0)
        solid = 2 * jnp.pi * jnp.where(outside, one_minus_cos, 2.0)
        wi = jax.vmap(lambda a, c, uv: uniform_cone(uv[:, 0], uv[:, 1], a[None, :], c), in_axes=(0, 0, 0))(axis, cos_max, uu)
        # distance to the sphere along wi (nearest root in front)
        def dist_to(light_c, light_r, w):
            f = p - light_c
            b = dot(f, w)
            perp = f - b[:, None] * w
            disc = light_r**2 - dot(perp, perp)
            sq = jnp.sqrt(jnp.maximum(disc, 0))
            t0 = -b - sq
            t1 = -b + sq
            return jnp.where(t0 > 0, t0, jnp.maximum(t1, 0))
        dist = jax.vmap(dist_to)(sl.center, sl.radius, wi)
        li = (sl.radiance * solid[:, None] / ls)[:, None, :] * jnp.ones((ns, ls, 1), dt)
        wis.append(wi.reshape(-1, 3))
        dists.append(dist.reshape(-1))
        lis.append(li.reshape(-1, 3))
        ids.append(jnp.repeat(jnp.arange(ns), ls))
    if scene.has_environment:
        uu = u[used: used + ls]
        L = scene.environment.radiance
        if env == "cosine":
            wi = cosine_hemisphere(uu[:, 0], uu[:, 1], n[None, :])
            cos = jnp.maximum(dot(wi, n[None, :]), 0)
            li = safe_div(jnp.pi * L[None, :], cos[:, None] * ls, 0.0)
        else:
            wi = uniform_sphere(uu[:, 0], uu[:, 1])
            li = jnp.broadcast_to(4 * jnp.pi * L / ls, (ls, 3))
        wis.append(wi)
        dists.append(jnp.full((ls,), jnp.inf, dt))
        lis.append(li)
        ids.append(jnp.full((ls,), -1))
    if not wis:
        z = jnp.zeros((0, 3), dt)
        return LightSamples(z, jnp.zeros((0,), dt), z, jnp.zeros((0,), jnp.int32))
    return LightSamples(jnp.concatenate(wis), jnp.concatenate(dists), jnp.concatenate(lis),
                        jnp.concatenate(ids).astype(jnp.int32))


def lower_side_eta(eta):
    """The relative index for an unrefracted shadow ray: its angle is taken on the
    lower-index side of the interface, where every angle has a refracted partner, so
    the approximation never produces a spurious total internal reflection (Fresnel
    transmittance is reciprocal: T(theta_1) = T(theta_2) for Snell-related angles)."""
    return jnp.maximum(eta, 1 / eta)


def visible(scene: Scene, p, wi, dist, slot, inward, light):
    """True if nothing blocks the segment from p (on shape `slot`) along wi for dist."""
    hit = nearest_hit(scene, p, wi, slot, inward, exclude_light=light)
    return hit.t >= dist


def transmittance(scene: Scene, table: _media.MediaTable, p, wi, dist, slot, inward, inside, light):
    """Fraction of light reaching p from the light along wi, through dielectrics (3,).

    Each true dielectric interface on the way multiplies by its Fresnel transmittance
    (1 - F_r), and each medium crossed by its Beer-Lambert attenuation; any opaque or
    translucent shape, and any other sphere light, blocks. The shadow ray is not
    refracted: the usual approximation for lighting a translucent object inside glass;
    each interface's transmittance is evaluated with the ray's angle on the interface's
    lower-index side (`lower_side_eta`).

    The line is intersected once with every shape; its crossings are then visited in
    order (at most two per convex solid), so the cost is one intersection test plus a
    short scan, whatever the number of interfaces.
    """
    lay = layout(scene.structure)
    S = lay.n_slots
    dt = p.dtype
    t0, t1, p0, p1 = all_hits(scene, p, wi)
    slots = jnp.arange(S)
    is_last = slots == slot
    t0 = jnp.where(is_last, -INF, t0)  # the start point itself
    t1 = jnp.where(is_last & ~inward, -INF, t1)
    ts = jnp.concatenate([t0, t1])
    parts = jnp.concatenate([p0, p1])
    ids = jnp.concatenate([slots, slots])
    on_path = (ts > 0) & (ts < dist)
    diel = jnp.asarray(lay.mtype)[ids] == 2 if S else jnp.zeros((0,), bool)
    blocked = jnp.any(on_path & ~diel)
    if scene.sphere_lights.radius.shape[0]:
        lt0, lt1, _, _ = sphere_hits(p, wi, scene.sphere_lights)
        lt = jnp.where(lt0 > 0, lt0, lt1)
        others = jnp.arange(lt.shape[0]) != light
        blocked = blocked | jnp.any(others & (lt > 0) & (lt < dist))
    key = jnp.where(on_path & diel, ts, INF)
    order = jnp.argsort(key)
    medium_of = jnp.asarray(lay.medium)

    def cross(carry, j):
        T, ins, t_prev = carry
        t = key[j]
        real = jnp.isfinite(t)
        s = ids[j]
        q = p + jnp.where(real, t, 0.0) * wi
        nrm = slot_normal(scene, q, s, parts[j])
        _, ext = _media.current(table, ins)
        seg = jnp.where(real, t - t_prev, 0.0)
        med = medium_of[s]
        iface = _media.is_interface(table, ins, med)
        n1, _ = _media.current(table, ins)
        ins2 = _media.toggled(ins, med)
        n2, _ = _media.current(table, ins2)
        ft = 1 - dipole.fresnel_reflectance(jnp.abs(dot(wi, nrm)), lower_side_eta(n2 / n1))
        T_new = T * jnp.exp(-ext * seg) * jnp.where(iface, ft, 1.0)
        return (jnp.where(real, T_new, T), jnp.where(real, ins2, ins), jnp.where(real, t, t_prev)), None

    T = jnp.ones((3,), dt)
    if S and lay.n_media:
        (T, ins, t_last), _ = jax.lax.scan(cross, (T, inside, jnp.zeros((), dt)), order)
        _, ext = _media.current(table, ins)
        tail = jnp.where(jnp.isfinite(dist), dist - t_last, 0.0)
        T = T * jnp.exp(-ext * tail)
    return jnp.where(blocked, 0.0, T)
