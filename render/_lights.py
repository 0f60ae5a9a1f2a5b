"""Next-event estimation: light samples and shadow rays.

`sample_lights` returns, for one shading point, every light sample as a direction, a
distance and ``li`` = incident radiance / (pdf in solid angle x samples per light), so
that irradiance is ``sum(li * cos) * visibility``: point and directional lights are
deltas (one sample each; a directional light with a beam lights only the points inside
it, `beam_mask`); sphere lights are sampled uniformly in the cone they subtend;
the environment is sampled cosine-weighted about the normal (``env="cosine"``) or
uniformly over the sphere (``env="sphere"``, for points inside a medium).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

import dipole

from . import _media
from ._geometry import (INF, all_hits, dot, inside_media, layout, nearest_hit, normalize, safe_div, slot_normal,
                        sphere_hits)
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


def beam_mask(dl, p):
    """(K,) 1 where point p lies inside directional light k's beam (within `beam_radius` of
    the axis through `beam_origin` along `direction`), 0 outside; None for a scene without
    beams (every directional light lights everything). The beam is a cylinder, so the
    mask is the same at every point of a line along the light's direction: a shadow ray
    towards the light starts inside the beam exactly where it arrives inside it."""
    if dl.beam_radius is None:
        return None
    v = p[None, :] - dl.beam_origin
    along = dot(v, dl.direction)
    perp = v - along[:, None] * dl.direction
    return jnp.where(dot(perp, perp) < dl.beam_radius**2, 1.0, 0.0).astype(p.dtype)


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
        mask = beam_mask(dl, p)
        lis.append(dl.irradiance if mask is None else dl.irradiance * mask[:, None])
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


def snell_cos(cos_light, n_light, n):
    """The cosine in a medium of index n of the ray whose direction in the light's medium
    (index n_light) makes |cos_light| with the normal, and whether that ray exists.

    Across parallel interfaces n sin(theta) is the same in every layer (Snell), so
    sin(theta) = (n_light / n) sin(theta_light); no ray exists where that exceeds 1 (the
    light's medium is denser than this one and the angle is past their critical angle).
    A shadow ray is not refracted: its straight direction is taken as the direction in
    the light's medium, and this gives the angle it would have in each medium it crosses,
    exact for a flat wall, an approximation wherever the interfaces are curved or not
    parallel. Finite value and gradients everywhere (double where; cos = 0 where no ray).

    **Arguments:** `cos_light` [-] (sign ignored), `n_light` and `n` [-], indices.

    **Returns:** `(cos_theta, exists)`, cos_theta in [0, 1].
    """
    c = jnp.clip(jnp.abs(cos_light), 0, 1)
    r = n_light / n
    cos2 = 1 - r * r * (1 - c * c)
    ok = cos2 > jnp.finfo(cos2.dtype).tiny
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, cos2, 1)), 0.0), ok


def visible(scene: Scene, p, wi, dist, slot, inward, light, table: _media.MediaTable | None = None, inside=None):
    """True if nothing blocks the segment from p (on shape `slot`) along wi for dist.

    Every shape blocks, except the surface of a dielectric solid that is no interface
    for the straight ray: inside a solid of higher priority (see `_media`), or with the
    same index and the same extinction on both sides (an air cavity poking out of its
    glass into the room). `table` and `inside` (the media around p) default to the
    scene's media table and the solids that contain p.
    """
    if not scene.structure.has("dielectric"):
        hit = nearest_hit(scene, p, wi, slot, inward, exclude_light=light)
        return hit.t >= dist
    if table is None:
        table = _media.media_table(scene)
    if inside is None:
        inside = inside_media(scene, p)
    if layout(scene.structure).n_media == 1:  # one solid in the room: it is matched or not
        cr = _crossings(scene, table, p, wi, dist, slot, inward, inside, light, states=False)
        matched = (table.ior[0] == 1) & jnp.all(table.extinction[0] == 0)
        return ~cr.blocked & ~(jnp.any(cr.on) & ~matched)
    cr = _crossings(scene, table, p, wi, dist, slot, inward, inside, light)
    # at a true interface the solid's own medium is the current one on its inside; the
    # other side's is the current one of the remaining media
    own = jnp.clip(jnp.asarray(layout(scene.structure).medium, jnp.int32)[cr.slot], 0, None)
    others = cr.before & (jnp.arange(cr.before.shape[1])[None, :] != own[:, None])
    n_o, e_o = jax.vmap(lambda m: _media.current(table, m))(others)
    changes = (table.ior[own] != n_o) | jnp.any(table.extinction[own] != e_o, axis=-1)
    return ~cr.blocked & ~jnp.any(cr.on & cr.iface & changes)


class _Crossings(NamedTuple):
    """The dielectric surfaces a straight shadow ray crosses, each slot's two roots in a
    row (C = 2 x slots); rows that are not a crossing have ``on`` False."""

    on: jnp.ndarray  # (C,) a dielectric surface crossed between p and the light
    t: jnp.ndarray  # (C,) distance from p (0 where not on)
    slot: jnp.ndarray  # (C,) shape slot
    part: jnp.ndarray  # (C,) surface part (cylinder side or cap)
    before: jnp.ndarray  # (C, M) media on p's side of the crossing
    after: jnp.ndarray  # (C, M) media on the light's side
    iface: jnp.ndarray  # (C,) a true interface (not inside a higher-priority solid)
    at_light: jnp.ndarray  # (M,) media at the light's end of the segment
    blocked: jnp.ndarray  # () an opaque or translucent shape, or another sphere light, on the way


def _crossings(scene: Scene, table: _media.MediaTable, p, wi, dist, slot, inward, inside, light,
               states: bool = True) -> _Crossings:
    """Intersect the segment once with every shape and say, for every crossing, which
    media lie on either side. The media on p's side of a crossing are `inside` toggled
    by the crossings nearer to p (a parity count per medium), so no sorting or sequential
    scan is needed. With ``states=False`` only `on`, `t`, `slot`, `part` and `blocked`
    are filled in (the rest are None)."""
    lay = layout(scene.structure)
    S = lay.n_slots
    M = lay.n_media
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
    on = on_path & diel
    t = jnp.where(on, ts, 0.0)
    if not states:
        return _Crossings(on, t, ids, parts, None, None, None, None, blocked)
    med = jnp.asarray(lay.medium, jnp.int32)[ids] if S else jnp.zeros((0,), jnp.int32)
    crossed = on[:, None] & (med[:, None] == jnp.arange(M, dtype=jnp.int32)[None, :])  # (C, M)
    nearer = on[None, :] & (t[None, :] < t[:, None])  # [j, k]: crossing k lies between p and j
    flips = jnp.sum(nearer[:, :, None] & crossed[None, :, :], axis=1) % 2 == 1  # (C, M)
    before = inside[None, :] ^ flips
    after = before ^ crossed
    at_light = inside ^ (jnp.sum(crossed, axis=0) % 2 == 1)
    iface = jax.vmap(lambda m, k: _media.is_interface(table, m, k))(before, med) if S else jnp.zeros((0,), bool)
    return _Crossings(on, t, ids, parts, before, after, iface, at_light, blocked)


def transmittance_to_light(scene: Scene, table: _media.MediaTable, p, wi, dist, slot, inward, inside, light):
    """(fraction of light reaching p from the light along wi through dielectrics (3,),
    index of the medium the light is in).

    Each true dielectric interface on the way multiplies by its Fresnel transmittance
    (1 - F_r), and each medium crossed by its Beer-Lambert attenuation; any opaque or
    translucent shape, and any other sphere light, blocks.

    The shadow ray is not refracted (the usual approximation for lighting a translucent
    object inside glass). Its straight direction is taken as the light's direction in
    the light's own medium, and each interface's Fresnel transmittance is evaluated at
    the angle the refracted ray would have there (`snell_cos`: Snell's invariant
    n sin(theta) carried from the light's medium, with the angle measured against that
    interface's own normal). For a flat wall (parallel interfaces, a distant light) this
    is the exact transmittance; through curved glass it is an approximation. With the
    lights in the least dense medium (air) it never gives a total internal reflection;
    from a light inside a denser medium it does where a flat wall would.

    The line is intersected once with every shape; the media on either side of each
    crossing follow from a parity count (`_crossings`), and the optical depth from the
    crossings' distances: sum_j t_j (ext_before_j - ext_after_j) + ext_light x dist (for
    a light at infinity, up to the last crossing only, as if the last medium ended there).
    """
    lay = layout(scene.structure)
    S = lay.n_slots
    dt = p.dtype
    cr = _crossings(scene, table, p, wi, dist, slot, inward, inside, light)
    n_light, ext_light = _media.current(table, cr.at_light)
    T = jnp.ones((3,), dt)
    if S and lay.n_media:
        q = p[None, :] + cr.t[:, None] * wi[None, :]
        nrm = jax.vmap(lambda x, s, k: slot_normal(scene, x, s, k))(q, cr.slot, cr.part)
        n_b, e_b = jax.vmap(lambda m: _media.current(table, m))(cr.before)
        n_a, e_a = jax.vmap(lambda m: _media.current(table, m))(cr.after)
        # light arrives from the light's side (index n_a) and goes on towards p (n_b)
        cos_a, exists = snell_cos(dot(wi[None, :], nrm), n_light, n_a)
        ft = jnp.where(exists, dipole.fresnel_transmittance(cos_a, n_b / n_a), 0.0)
        ft = jnp.where(cr.on & cr.iface, ft, 1.0)
        t_last = jnp.max(cr.t)
        tail = jnp.where(jnp.isfinite(dist), dist, t_last)
        depth = jnp.sum(cr.t[:, None] * (e_b - e_a), axis=0) + ext_light * tail
        T = jnp.prod(ft) * jnp.exp(-depth)
    return jnp.where(cr.blocked, 0.0, T), n_light


def transmittance(scene: Scene, table: _media.MediaTable, p, wi, dist, slot, inward, inside, light):
    """Fraction of light reaching p from the light along wi, through dielectrics (3,):
    the first part of `transmittance_to_light`."""
    return transmittance_to_light(scene, table, p, wi, dist, slot, inward, inside, light)[0]
