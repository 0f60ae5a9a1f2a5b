"""The random-walk model of a translucent material: a homogeneous participating medium
(sigma_a, sigma_s per RGB channel, Henyey-Greenstein g) behind a smooth dielectric
boundary of its ior, solved by volumetric path tracing (exact radiative transfer).

A camera path meets the material's surface as it meets a dielectric (`interact`: Fresnel
reflection or refraction, total internal reflection, nested media and priorities). Once
it is inside a random-walk medium (the highest-priority solid around it is one), its walk
(`walk_batch`, over a batch of paths) runs before the path's next bounce step and follows
it until it leaves:

* one channel is chosen uniformly per walk; every free-flight distance
  (`dipole.sample_free_flight`) and every Henyey-Greenstein direction
  (`dipole.sample_phase_cosine`) is drawn with that channel's sampling coefficients,
  and the path weight is the balance heuristic over the three channels' densities of
  the whole walk (`dipole.balance_step`, Mitsuba's ``volpathmis``): f / mean_k P_k,
  bounded by 3 for a non-absorbing medium, where per-event weights multiply into
  fireflies;
* a flight shorter than the distance to the nearest surface scatters there (integrand
  sigma_s e^(-sigma_t t) p_HG);
* a flight that reaches the surface (integrand e^(-sigma_t t)) meets
  the surface exactly as the camera path does (`interact`): Fresnel reflection back
  into the medium (the walk goes on), refraction out (the walk ends and the camera path
  continues in the scene: lights, environment, glass, diffuse surfaces), a pass-through
  surface inside the medium, a light or an opaque object inside it;
* Russian roulette after every scattering event with survival probability
  min(1, max_c w_c) on the walk's own sampling weight w (unbiased: the survivors are
  divided by it);
* at most `settings.walk_events` scattering events per path: a path that reaches the
  cap is dropped and its throughput added to the `walk_capped` AOV (the energy the cap
  drops, in expectation exactly the radiance it would have carried is bounded by it
  times the brightest light; the measured effect is in docs/benchmarks.md).

Light reaches the medium along the camera path (paths that leave it find sphere lights
and the environment by themselves) and by next-event estimation at every scattering
vertex through the refracting boundary (`_nee`; a straight shadow ray through a smooth
dielectric would be wrong): from point and directional lights, which no path can hit,
by manifold next-event estimation on spheres and planes; and, with ``[render] walk_nee``
(default true), from sphere lights (a point sampled on the light, the same refracted
connection) and the environment (a direction sampled from the phase function, straight
to the boundary and refracted out), in media bounded by a sphere or a plane. The paths
that this estimate covers (straight from the scattering vertex to the boundary, out,
and on to the light through nothing but index-matched or pass-through surfaces) add
nothing when they arrive; a flag carried with the walk state marks them (`exclusion`).
Inside a capped cylinder the walk has no next-event estimate (its paths find sphere
lights and the environment by themselves).

Sampling coefficients: the material's own (stop-gradient), or with
`Scene.with_frozen_sampling` the frozen copy; the path weight carries the ratio to the
current coefficients, so a fixed-key render is a smooth function of sigma_a, sigma_s and
g (Russian roulette uses the frozen weights too). Derivatives: forward mode (`jax.jvp`,
what the fitter uses). The walk is a `lax.while_loop`, which reverse mode (`jax.grad`)
cannot differentiate; memory stays bounded by the chunk whatever the path lengths.
A batch's walks are compacted (`walk_batch`), so that the finished ones stop costing
iterations (the same numbers, path by path): under Whitted transport the running walks
are packed at the front of the batch and stepped in tiles of a few lanes; under path
transport a narrower batch once few run; where the walk's body does next-event
estimation (either transport) a narrow pool fed with the walks still running.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import dipole

from . import _media, _staging
from ._geometry import dot, layout, lookup, nearest_hit, row, safe_sqrt, slot_normal
from ._integrator import Event, Path, _pick, interact
from ._sampling import onb, uniform, uniform_cone, unit_circle
from ._scene import Scene, Structure

DIM_WALK = 1 << 20  # walk iteration k uses dimensions DIM_WALK + 6 k + (1..5); a walk's channel DIM_WALK + 6 k0
DIM_WALK_NEE = 3 << 22  # iteration k's light samples: DIM_WALK_NEE + 2 K k + (0..2K-1), K = n_area_samples


class WalkStats(NamedTuple):
    """Per path: scattering events so far, walk iterations so far (scattering events
    and surface events; they index the random numbers), the throughput dropped by
    the event cap (3,), and the exclusion flag of next-event estimation to sphere lights
    and the environment (`nee`, see `exclusion`)."""

    events: jnp.ndarray
    iters: jnp.ndarray
    capped: jnp.ndarray
    nee: jnp.ndarray  # () bool: the sphere light or environment this path meets next adds nothing


class Media(NamedTuple):
    """Random-walk coefficients per medium solid (M rows; zero where not random walk),
    per scene unit: current ones and those sampling draws from."""

    rw: jnp.ndarray  # (M,) bool (static values)
    slot: jnp.ndarray  # (M,) shape slot of each medium solid (static values)
    ior: jnp.ndarray  # (M,)
    sigma_s: jnp.ndarray  # (M, 3)
    sigma_t: jnp.ndarray  # (M, 3)
    g: jnp.ndarray  # (M, 3)
    sigma_s_sampling: jnp.ndarray
    sigma_t_sampling: jnp.ndarray
    g_sampling: jnp.ndarray


@functools.lru_cache(maxsize=64)
def random_walk_slots(structure: Structure) -> np.ndarray:
    """(S,) bool: which shape slots are made of a random-walk translucent material."""
    lay = layout(structure)
    models = {m.index: m.model for m in structure.materials if m.mtype == "translucent"}
    return np.array([int(lay.mtype[s]) == 3 and models[int(lay.mindex[s])] == "random_walk"
                     for s in range(lay.n_slots)], bool)


def empty_stats(scene: Scene, n: int) -> WalkStats:
    return WalkStats(jnp.zeros((n,), jnp.int32), jnp.zeros((n,), jnp.int32), jnp.zeros((n, 3), scene.dtype),
                     jnp.zeros((n,), bool))


def area_nee(scene: Scene) -> bool:
    """Whether the walk does next-event estimation to sphere lights and the environment
    (static): `walk_nee` is on, the scene has such a light and some random-walk medium
    is bounded by a sphere or a plane (where the refracted connection is found)."""
    if not scene.settings.walk_nee:
        return False
    if scene.sphere_lights.radius.shape[0] == 0 and not scene.has_environment:
        return False
    return _connectable(scene)


def _connectable(scene: Scene) -> bool:
    """Whether some random-walk medium is bounded by a sphere or a plane, where `_nee`
    finds the refracted connection (static)."""
    lay = layout(scene.structure)
    return any(int(lay.kind[s]) in (0, 1) for s in np.flatnonzero(random_walk_slots(scene.structure)))


def n_area_samples(scene: Scene) -> int:
    """Light samples of `_nee` at one scattering vertex: one per sphere light and one for
    the environment (two random numbers each). Not `light_samples`: a walk has many
    vertices (about 20 per path on milk_sphere), which average the light samples already,
    and each sample's refracted connection costs tens of ray queries."""
    if not area_nee(scene):
        return 0
    return scene.sphere_lights.radius.shape[0] + int(scene.has_environment)


def has_nee_lights(scene: Scene) -> bool:
    """Whether a scattering vertex of the walk has any light to estimate (static): a
    point or directional light, or sphere lights and the environment with `walk_nee`
    (`n_area_samples`). Where none, the walk's scattering step has no next-event term
    (`_nee` is not called)."""
    return bool(scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
                or n_area_samples(scene))


def media(scene: Scene) -> Media:
    lay = layout(scene.structure)
    dt = scene.dtype
    rw_slot = random_walk_slots(scene.structure)
    tr = scene.translucent
    fz = scene.frozen_sampling if scene.frozen_sampling is not None else tr
    sg = jax.lax.stop_gradient
    rows = []
    for slot in lay.media:
        if rw_slot[slot]:
            i = int(lay.mindex[slot])
            mm = tr.mm_per_unit[i]
            mm_f = sg(fz.mm_per_unit[i])
            rows.append((tr.sigma_s[i] * mm, (tr.sigma_a[i] + tr.sigma_s[i]) * mm, tr.g[i],
                         sg(fz.sigma_s[i]) * mm_f, sg(fz.sigma_a[i] + fz.sigma_s[i]) * mm_f, sg(fz.g[i])))
        else:
            z = jnp.zeros(3, dt)
            rows.append((z, z + 1, z, z, z + 1, z))
    cols = [jnp.stack(c) for c in zip(*rows)]
    return Media(jnp.asarray(rw_slot[lay.media]), jnp.asarray(lay.media, jnp.int32), _media.media_table(scene).ior, *cols)


def current(med: Media, table: _media.MediaTable, inside):
    """(row of the medium around the path, whether it is a random-walk medium)."""
    i = _media.highest(table, inside)
    return i, jnp.any(inside) & row(med.rw, i)


def _scatter_direction(d, cos_t, u_phi):
    s, t = onb(d)
    sin_t = safe_sqrt(1 - cos_t * cos_t)
    cp, sp = unit_circle(u_phi)
    return sin_t * cp * s + sin_t * sp * t + cos_t * d


def _nee(scene: Scene, table, med: Media, x, d, i, inside, u=None):
    """Next-event estimate at the scattering vertex x inside medium row i, for a path
    travelling along d (3,): the radiance scattered back along -d by the lights through
    the refracting boundary, per unit of the throughput that reaches x times the flight
    weight (sigma_s e^(-sigma_t t) / pdf). Returns (L (3,), armed): `armed` says that
    sphere lights and the environment were estimated here (the path's exclusion flag,
    `exclusion`).

    Point and directional lights (no path can hit them):

        L = sum_lights I T(cos_out) G / eta^2 e^(-sigma_t |p - x|) V(p -> light) p_HG(cos)

    with p the boundary point where x -> p -> light obeys Snell's law and G the
    generalized geometry term of that refracted connection (manifold next-event
    estimation, `_connect`), T the Fresnel transmittance, 1/eta^2 the renderer's
    radiance convention across the boundary (`_connect.render_scale`), V the shadow
    test from p outwards (through dielectrics: their Fresnel transmittance, unrefracted)
    and cos the cosine between the light's propagation direction -d_in and -d. On a
    sphere or a plane (half-space) the connection is exact; inside a cylinder it is not
    found and the estimate is 0 (paths still find sphere lights and the environment by
    themselves; point and directional lights then light nothing inside it). A
    directional light with a beam lights p only inside its cylinder (`_lights.beam_mask`
    at p, where the connection leaves towards the light).

    Sphere lights and the environment (`area_nee`; `u` (K, 2) uniforms, K =
    `n_area_samples`), `light_samples` samples each:

    * a sphere light of radius rho and radiance L_e: a point y uniform in area on the
      cap of the light that faces the boundary (on a sphere of centre c and radius R:
      n_y . (c - c_l) / |c - c_l| > (rho - R) / |c - c_l|, the points whose tangent plane
      leaves some of the boundary in front; the whole light for a plane), pdf 1 / A_cap;
      a patch dA_y of it is a point source of intensity L_e cos_y dA_y towards p, so the
      sample adds L_e A_cap T G cos_y / eta^2 e^(-sigma_t |p - x|) V p_HG (cos_y between
      n_y and y -> p; `_connect.area_factor`);
    * the environment of radiance L_env: a direction w uniform on the sphere (on the
      hemisphere above a plane), connected as a directional light travelling along -w,
      L_env 4 pi (2 pi) T G / eta^2 e^(-sigma_t |p - x|) V p_HG;

    every refracted connection is summed (on a sphere, both stationary points of the
    optical path, `_connect.sphere_point_all`), and V is the shadow ray of path
    transport (`_path.shadow`): blocked by every surface but index-matched and
    pass-through dielectric ones, with their media's Beer-Lambert attenuation. That is
    exactly the path space of a walk that leaves x, flies straight to the boundary,
    refracts out and meets the light or escapes with nothing in between but such
    surfaces: those paths add nothing when they arrive (`exclusion`). Not armed (0)
    inside a cylinder or where the medium beyond the boundary is a random-walk medium
    too."""
    from . import _connect
    from ._lights import transmittance, visible

    dt = scene.dtype
    pl, dl = scene.point_lights, scene.directional_lights
    K = n_area_samples(scene)
    assert has_nee_lights(scene), "_nee is called only where the walk has a light to estimate"
    lay = layout(scene.structure)
    slot = row(med.slot, i)
    kind = lookup(lay.kind, slot, -1)
    kidx = lookup(lay.kind_index, slot, 0)
    outside = _media.toggled(inside, i)
    n_out, _ = _media.current(table, outside)
    eta = row(med.ior, i) / n_out
    s_t, g = row(med.sigma_t, i), row(med.g, i)
    rw_kinds = {int(lay.kind[s]) for s in np.flatnonzero(random_walk_slots(scene.structure))}

    def connect(point_fn_sphere, point_fn_plane, target, width=None, eta=eta):
        """The connection through the boundary of x's medium; with `width` (static) the
        sphere's connections are all of them (a leading axis) and a plane's is padded
        to the same width with invalid copies."""
        conns = []
        if 0 in rw_kinds:
            k = jnp.clip(kidx, 0, lay.counts[0] - 1)
            conns.append((kind == 0, point_fn_sphere(x, target, scene.spheres.center[k], scene.spheres.radius[k], eta)))
        if 1 in rw_kinds:
            k = jnp.clip(kidx, 0, lay.counts[1] - 1)
            c = point_fn_plane(x, target, scene.planes.point[k], scene.planes.normal[k], eta)
            if width is not None:
                c = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *([c] * width))
                c = c._replace(valid=c.valid & (jnp.arange(width) == 0))
            conns.append((kind == 1, c))
        if not conns:
            return None
        on, conn = conns[0]
        conn = conn._replace(valid=conn.valid & on)
        for on2, c2 in conns[1:]:
            conn = _pick(on2, c2._replace(valid=c2.valid & on2), conn)
        return conn

    def arriving(conn, n_light):
        """Fresnel, geometry, attenuation, visibility and phase of one connection (3,) to
        a point or directional light in a medium of index n_light. Between the boundary
        and the light the shadow ray is straight (`transmittance`: each further
        interface's Fresnel at the angle Snell's invariant gives it, as for a flat wall),
        so the connection is solved with the index ratio of the medium to the light's
        medium (the thin-wall geometry: a glass shell around the milk bends the ray back
        as it leaves), the boundary's own Fresnel is taken at the angle in the medium
        just outside it, and the radiance scale is (n_light / n_in)^2. Without another
        medium between (n_light = n_out) this is the single refraction exactly."""
        from ._lights import snell_cos

        cos_o, exists = snell_cos(jnp.clip(conn.cos_out, 0, 1), n_light, n_out)
        T = jnp.where(exists, dipole.fresnel_transmittance(cos_o, eta), 0.0)
        if scene.structure.has("dielectric"):
            V = transmittance(scene, table, conn.p, conn.d_out, conn.dist_out, slot, jnp.asarray(False), outside, -1)
        else:
            V = jnp.where(visible(scene, conn.p, conn.d_out, conn.dist_out, slot, jnp.asarray(False), -1), 1.0, 0.0)
        ph = dipole.henyey_greenstein(dot(conn.d_in, d), g)
        f = T * conn.G * _connect.render_scale(row(med.ior, i) / n_light) * jnp.exp(-s_t * conn.dist_in) * V * ph
        return jnp.where(conn.valid, f, 0.0)

    from ._geometry import inside_media

    L = jnp.zeros(3, dt)
    if pl.position.shape[0] and rw_kinds & {0, 1}:
        n_pl = jax.vmap(lambda y: _media.current(table, inside_media(scene, y))[0])(pl.position)
        conn = jax.vmap(lambda y, n: connect(_connect.sphere_point, _connect.plane_point, y, eta=row(med.ior, i) / n))(
            pl.position, n_pl)
        L = L + jnp.sum(pl.intensity * jax.vmap(arriving)(conn, n_pl), axis=0)
    if dl.direction.shape[0] and rw_kinds & {0, 1}:
        n_far, _ = _media.current(table, jnp.zeros_like(inside))  # directional lights: the outside medium
        conn = jax.vmap(lambda w: connect(_connect.sphere_direction, _connect.plane_direction, w,
                                          eta=row(med.ior, i) / n_far))(dl.direction)
        E = dl.irradiance
        if dl.beam_radius is not None:  # a beam lights the boundary point p only inside it
            from ._lights import beam_mask

            E = E * jax.vmap(lambda c, k: beam_mask(dl, c.p)[k])(conn, jnp.arange(dl.direction.shape[0]))[:, None]
        L = L + jnp.sum(E * jax.vmap(lambda c: arriving(c, n_far))(conn), axis=0)
    if K == 0:
        return L, jnp.asarray(False)

    from ._integrator import _refract
    from ._path import shadow

    armed = ((kind == 0) & (0 in rw_kinds)) | ((kind == 1) & (1 in rw_kinds))
    armed = armed & ~current(med, table, outside)[1]
    width = 2 if 0 in rw_kinds else 1
    false = jnp.asarray(False)

    def first_is_boundary(d_in):
        """Whether the ray from x along d_in meets the medium's own boundary first."""
        h = nearest_hit(scene, x, d_in, jnp.asarray(-1, jnp.int32), false)
        return h.slot == slot, h

    used = 0
    sl = scene.sphere_lights
    ns = sl.radius.shape[0]
    if ns:
        used = ns
        z_axis = jnp.asarray([0.0, 0.0, 1.0], dt)
        cos_max = -jnp.ones((ns,), dt)
        axis = jnp.broadcast_to(z_axis, (ns, 3))
        if 0 in rw_kinds:  # the cap of each light that faces the boundary sphere
            k0 = jnp.clip(kidx, 0, lay.counts[0] - 1)
            c_b, r_b = scene.spheres.center[k0], scene.spheres.radius[k0]
            v = c_b - sl.center
            D = safe_sqrt(dot(v, v))
            ok = D > 0
            cap = jnp.clip(jnp.where(ok, (sl.radius - r_b) / jnp.where(ok, D, 1.0), -1.0), -1.0, 1.0)
            cos_max = jnp.where(kind == 0, cap, cos_max)
            axis = jnp.where((kind == 0) & ok[:, None], v / jnp.where(ok, D, 1.0)[:, None], axis)
        n_y = uniform_cone(u[:ns, 0], u[:ns, 1], axis, cos_max)  # (ns, 3)
        y = sl.center + sl.radius[:, None] * n_y
        area = 2 * jnp.pi * sl.radius**2 * (1 - cos_max)  # (ns,)

        def one_light(yy, nn, j):
            conn = connect(_connect.sphere_point_all, _connect.plane_point, yy, width)

            def arriving_point(c):
                T = dipole.fresnel_transmittance(jnp.clip(c.cos_out, 0, 1), eta)
                V = shadow(scene, table, c.p, c.d_out, c.dist_out, slot, false, outside, j)
                ph = dipole.henyey_greenstein(dot(c.d_in, d), g)
                f = T * _connect.area_factor(c, nn) * _connect.render_scale(eta) * jnp.exp(-s_t * c.dist_in) * V * ph
                return jnp.where(c.valid & first_is_boundary(c.d_in)[0], f, 0.0)

            return jnp.sum(jax.vmap(arriving_point)(conn), axis=0)

        per = jax.vmap(one_light)(y, n_y, jnp.arange(ns))  # (ns, 3)
        L = L + jnp.where(armed, jnp.sum(sl.radiance * area[:, None] * per, axis=0), 0.0)
    if scene.has_environment:
        # a direction from x by Henyey-Greenstein with the (frozen) mean g, straight to
        # the boundary, refracted out (Fresnel transmittance, 0 past the critical angle)
        g_s = jnp.mean(row(med.g_sampling, i))
        ue = u[used]
        cos_th = dipole.sample_phase_cosine(0.0, ue[0], jnp.full((3,), g_s, dt))
        d_in = _scatter_direction(d, cos_th, ue[1])
        own, h = first_is_boundary(d_in)
        p = x + jnp.where(own, h.t, 0.0) * d_in
        nrm = slot_normal(scene, p, slot, h.part)
        cos_i = dot(d_in, nrm)
        n_in = row(med.ior, i)
        R, cos_t, _ = dipole.fresnel_dielectric(jnp.abs(cos_i), n_out / n_in)
        w_out = _refract(d_in, -nrm, n_in / n_out, jnp.abs(cos_i), cos_t)
        V = shadow(scene, table, p, w_out, jnp.asarray(jnp.inf, dt), slot, false, outside, -1)
        ratio = dipole.henyey_greenstein(cos_th, g) / dipole.henyey_greenstein(cos_th, g_s)
        f = (1 - R) * jnp.exp(-s_t * jnp.where(own, h.t, 0.0)) * V * ratio
        L = L + jnp.where(armed & own & (cos_i > 0), scene.environment.radiance * f, 0.0)
    return L, armed


def exclusion(scene: Scene, table, before: Path, after: Path, ws: WalkStats):
    """Apply and update the exclusion flag of next-event estimation across one
    interaction of a path outside random-walk media. Returns (after, ws).

    `_nee` at a scattering vertex x already estimates every path that leaves x, flies
    straight to the medium's boundary (the first surface it meets), refracts out and
    then meets a sphere light or escapes to the environment with nothing in between but
    index-matched or pass-through dielectric surfaces. So that such paths count once, the walk sets ``ws.nee`` at every
    scattering vertex where `_nee` was armed and keeps it only through the refraction out
    of the medium's own boundary (cleared by an internal reflection or any other surface,
    and by a refraction into another random-walk medium). After the walk, a caller's
    bounce step (from `before`, the path as the walk left it, to `after`, the path its
    interaction returns) must then

    1. discard the emission that interaction adds (a sphere light hit or an escape to
       the environment) wherever ``ws.nee`` is set: here ``after.L = before.L``, since
       emission is all that the Whitted step adds to L; path transport would weight its
       emitted term by ``1 - ws.nee`` (also at a diffuse vertex's BSDF-sampled hit, which
       cannot have the flag: the flag is cleared there);
    2. keep the flag only if the surface that interaction meets is an index-matched or a
       pass-through dielectric one (`passes_exclusion`, evaluated on `before`), and the
       path lives on.

    A step outside the walk (no random-walk medium) needs nothing: ``ws.nee`` is False
    there after the first surface."""
    keep = passes_exclusion(scene, table, before)
    after = after._replace(L=jnp.where(ws.nee, before.L, after.L))
    return after, ws._replace(nee=ws.nee & keep & after.alive)


def passes_exclusion(scene: Scene, table, st: Path):
    """Whether the surface the path's ray meets next keeps the exclusion flag: a
    dielectric surface the shadow ray of `_nee` passes (`_path.shadow`): inside a
    higher-priority solid (no interface), or with the same index and extinction on both
    sides. Lights, the environment and every other surface: False."""
    lay = layout(scene.structure)
    S = lay.n_slots
    if not scene.structure.has("dielectric"):
        return jnp.zeros((), bool)
    hit = nearest_hit(scene, st.o, st.d, st.last, st.inward)
    s = jnp.clip(hit.slot, 0, max(S - 1, 0))
    diel = (hit.slot >= 0) & (hit.slot < S) & (lookup(lay.mtype, s, -1) == 2)
    m = lookup(lay.medium, s, -1)
    iface = _media.is_interface(table, st.inside, m)
    n1, e1 = _media.current(table, st.inside)
    n2, e2 = _media.current(table, _media.toggled(st.inside, m))
    return diel & (~iface | ((n1 == n2) & jnp.all(e1 == e2)))


def _walk_fns(scene: Scene, table, med: Media, seed):
    """The walk of one path as (start, active, body, finish, scatter_body, surface_body):
    ``c = start(st, ev, ws, pid)`` is the loop's carry, `body` one iteration (a scattering
    event or a surface event), `active(c)` whether the path still walks, ``finish(c)`` the
    (path, event, stats) it returns; `scatter_body` and `surface_body` are `body` split in
    its two kinds of event (the tiles and the narrowing batch run them apart:
    `SPLIT_EVENTS`). `walk_batch` runs them over a batch of paths, with compaction."""
    sg = jax.lax.stop_gradient
    cap = scene.settings.walk_events
    K = n_area_samples(scene)
    max_iters = 4 * cap + 64  # surface events between scatterings are bounded too

    def in_walk(st):
        return st.alive & current(med, table, st.inside)[1]

    def active(c):
        return in_walk(c[0]) & (c[3] < max_iters)

    def flight(c):
        """What both kinds of event read: the medium's row, the nearest surface, the
        iteration's random numbers and the free flight (`t_s < hit.t`: a scattering
        event)."""
        st, ws, u_ch, pid = c[0], c[2], c[6], c[7]
        i, _ = current(med, table, st.inside)
        hit = nearest_hit(scene, st.o, st.d, st.last, st.inward)
        u = uniform(seed, pid, DIM_WALK + 6 * ws.iters.astype(jnp.uint32) + jnp.arange(1, 6, dtype=jnp.uint32), scene.dtype)
        t_s = dipole.sample_free_flight(u_ch, u[0], row(med.sigma_t_sampling, i))
        return i, hit, u, t_s

    def scattered(c, i, u, t_s):
        """The carry after a scattering event at distance t_s (flight, then a direction,
        both with the walk's channel)."""
        st, ev, ws, k, thr_s, ratios, u_ch, pid, pending = c
        s_s, s_t, g = row(med.sigma_s, i), row(med.sigma_t, i), row(med.g, i)
        s_sf, s_tf, g_f = row(med.sigma_s_sampling, i), row(med.sigma_t_sampling, i), row(med.g_sampling, i)
        x = st.o + t_s * st.d
        cos_t = dipole.sample_phase_cosine(u_ch, u[1], g_f)
        d_new = _scatter_direction(st.d, cos_t, u[2])
        dens_fl = dipole.channel_densities(t_s, s_tf, True)
        p_f = dipole.henyey_greenstein(cos_t, g_f)
        dens = dens_fl * p_f
        m_sc, ratios_sc = dipole.balance_step(ratios, dens)
        f_fl = s_s * jnp.exp(-s_t * t_s)
        m_sc = jnp.where(m_sc > 0, m_sc, 1.0)
        w = f_fl * dipole.henyey_greenstein(cos_t, g) / m_sc
        w_f = dens_fl * (s_sf / s_tf) * p_f / m_sc
        q = jnp.clip(jnp.max(thr_s * w_f), 0.0, 1.0)  # Russian roulette survival
        survive = u[3] < q
        q_safe = jnp.where(q > 0, q, 1.0)
        thr_sc = st.thr * w / sg(q_safe)
        events = ws.events + 1
        capped = survive & (events >= cap)
        # next-event estimation at x: flight weight with the balance over the flight only
        L, armed = st.L, ws.nee
        if has_nee_lights(scene):  # otherwise the walk gathers light only where it leaves the medium
            m_fl = jnp.mean(ratios * dens_fl)
            u_nee = None
            if K:
                dims = DIM_WALK_NEE + jnp.uint32(2 * K) * ws.iters.astype(jnp.uint32) + jnp.arange(2 * K, dtype=jnp.uint32)
                u_nee = uniform(seed, pid, dims, scene.dtype).reshape(K, 2)
            L_nee, armed = _nee(scene, table, med, x, st.d, i, st.inside, u_nee)
            L = L + st.thr * f_fl / jnp.where(m_fl > 0, m_fl, 1.0) * L_nee
        sc = st._replace(o=x, d=d_new, thr=thr_sc, last=jnp.asarray(-1, jnp.int32), inward=jnp.asarray(False),
                         alive=survive & ~capped, L=L)
        ws2 = WalkStats(events, ws.iters + 1, ws.capped + jnp.where(capped, thr_sc, 0.0), armed if K else ws.nee)
        return sc, ev, ws2, k + 1, thr_s * w_f / q_safe, ratios_sc, u_ch, pid, pending

    def surfaced(c, i, hit, u):
        """The carry after the flight reached the surface `hit`: the surface as the
        camera path meets it."""
        st, ev, ws, k, thr_s, ratios, u_ch, pid, pending = c
        s_tf = row(med.sigma_t_sampling, i)
        t_hit = jnp.where(jnp.isfinite(hit.t), hit.t, 0.0)
        dens_p = dipole.channel_densities(t_hit, s_tf, False)
        m_p, ratios_p = dipole.balance_step(ratios, dens_p)
        m_p = jnp.where(m_p > 0, m_p, 1.0)
        # `interact` attenuates by e^(-sigma_t t) (the media table's extinction)
        it = interact(scene, table, st._replace(thr=st.thr / m_p), hit)
        take_r = ~it.branch | (u[3] < it.R)
        w_r = jnp.where(it.branch, 1 / sg(jnp.where(it.R > 0, it.R, 1.0)), 1.0)
        w_t = 1 / sg(jnp.where(it.R < 1, 1 - it.R, 1.0))
        nxt = _pick(take_r, it.r._replace(thr=it.r.thr * w_r, L=it.L), it.t._replace(thr=it.t.thr * w_t, L=it.L))
        # reflections inside the medium are part of the walk, not specular depth
        nxt = nxt._replace(depth=jnp.where(current(med, table, nxt.inside)[1], st.depth, nxt.depth))
        new_ev = it.ev_diffuse | (it.ev_translucent & ~take_r)
        ev_w = jnp.where(it.ev_translucent, it.ev.w * w_t, it.ev.w)
        ev_s = _pick(new_ev, it.ev._replace(w=ev_w), ev)
        # the exclusion flag (`exclusion`): set where _nee estimated sphere lights and the
        # environment, kept only through the refraction out of the medium's own boundary
        # (the first surface on the way: _nee's legs x -> p meet it first) into a medium
        # that is no random walk
        nee2 = ws.nee
        if K:
            out = ~take_r & it.branch & (hit.slot == row(med.slot, i)) & ~current(med, table, nxt.inside)[1]
            nee2 = ws.nee & out
        ws2 = WalkStats(ws.events, ws.iters + 1, ws.capped, nee2)
        return nxt, ev_s, ws2, k + 1, thr_s * dens_p / m_p, ratios_p, u_ch, pid, jnp.zeros_like(pending)

    @_staging.unheld
    def body(c):
        """One iteration: a scattering event or a surface event."""
        i, hit, u, t_s = flight(c)
        scatter = t_s < hit.t
        return _pick(scatter, scattered(c, i, u, jnp.where(scatter, t_s, 0.0)), surfaced(c, i, hit, u))

    @_staging.unheld
    def scatter_body(c):
        """`body` where the iteration scatters; where the flight reaches the surface, the
        carry as it is, marked pending for `surface_body` (the walk waits there, its
        iteration and random numbers not yet used)."""
        i, hit, u, t_s = flight(c)
        # a pending walk's flight is the same again (same carry, same random numbers), so
        # ~c[8] only makes explicit that it stays pending until `surface_body`
        go = (t_s < hit.t) & ~c[8]
        new = scattered(c, i, u, jnp.where(go, t_s, 0.0))
        return _pick(go, new, c[:8] + (c[8] | ~go,))

    @_staging.unheld
    def surface_body(c):
        """`body` for a walk that `scatter_body` left pending at the surface (the same
        nearest surface and random numbers); the carry as it is elsewhere."""
        i, hit, u, _ = flight(c)
        return _pick(c[8], surfaced(c, i, hit, u), c)

    def start(st, ev, ws, pid):
        """The carry: (path, event, stats, iterations, sampling throughput, channel
        ratios, the walk's channel, path index, pending at the surface)."""
        one = jnp.ones(3, scene.dtype)
        u_ch = uniform(seed, pid, DIM_WALK + 6 * ws.iters.astype(jnp.uint32), scene.dtype)  # the walk's channel
        return (st, ev, ws, jnp.asarray(0, jnp.int32), one, one, u_ch, pid, jnp.asarray(False))

    def finish(c):
        st, ev, ws = c[:3]
        # a path still inside after max_iters surface events: dropped and counted
        left = in_walk(st)
        ws = ws._replace(capped=ws.capped + jnp.where(left, st.thr, 0.0))
        return st._replace(alive=st.alive & ~left), ev, ws

    return start, active, body, finish, scatter_body, surface_body


COMPACTION = "auto"
"""How the batched walks (Whitted and path transport) skip the iterations of finished ones
(`walk_batch`; read when a render is traced: benchmarks/random_walk_compaction.py
measures them): "tiles" (the running walks packed at the front and stepped in tiles of
a few lanes), "pool" (one loop at a narrow width, fed with the running walks), "narrow"
(the full width while many run, then a batch `COMPACT_FACTOR` times narrower: two
copies of the walk's body in the program), "off" (the plain batched while_loop), or
"auto" (`auto_compaction`: the fastest for the scene, measured)."""
COMPACTIONS = ("auto", "tiles", "pool", "narrow", "off")
TILE_LANES = 32
"""The lanes of a tile of "tiles" compaction ..."""
TILE_LANES_NEE = 16
"""... and where the walk's body does next-event estimation (measured: 1.8-2x faster
than 32 there, where 32 and 64 are as fast as each other without it)."""
TILE_REFILL = 0.75
""""tiles": the running walks are packed again once no more than this fraction of the
packed prefix's lanes still runs. Packing moves every lane of the batch once, far less
than a sweep of the prefix's tiles costs, so packing often pays: on milk_sphere's walks
the tiles' lanes are busy 0.65 of their iterations at 0.75 against 0.56 at 0.5, and the
render takes 0.91x the time (`python benchmarks/walk_tiles.py`; docs/benchmarks.md "How
busy the tiles are: packing more often")."""
TILE_STEPS = 8
""""tiles": the iterations a tile runs each time it is read from the batch and written
back (a walk that ends within them idles for the rest): reading and writing the carry
cost about as much as an iteration of a 32-lane tile, and 8 steps per visit render
milk_sphere in 0.78x the time of 1 (docs/benchmarks.md "The random walk against
Mitsuba 3") ..."""
TILE_STEPS_NEE = 1
"""... and where the walk's body does next-event estimation (each of its iterations is
dear, and a lane idle in a tile costs one: not measured there)."""
SPLIT_EVENTS = True
""""tiles" and "narrow": the walk's scattering and surface events stepped apart. A tile
visit runs `TILE_STEPS` iterations of the walk's scattering events (`_walk_fns`'s
`scatter_body`), then one of its surface events (`surface_body`) for the
walks whose flight reached the surface meanwhile, which wait there. A walk meets the
surface about twice and scatters dozens of times (milk_sphere), and the surface event (a
whole `interact`) is most of the work of an iteration that may be either: the scattering
iterations alone cost 0.5-0.6x, and the walks are the same, their numbers bit for bit
(docs/benchmarks.md "Surface events apart"). The narrowing batch ("narrow", path
transport's) steps them apart the same way: `TILE_STEPS` masked scattering steps, then
the surface events, per iteration of its loop. False: every iteration either (`body`)."""
POOL_LANES = 64
"""The lanes "pool" compaction iterates at ..."""
POOL_LANES_NEE = 32
"""... and where the walk's body does next-event estimation (each lane's iteration is
then dearer, and the lanes idle in the last iterations cost more than the loop's own
overhead per iteration: docs/benchmarks.md, "Compaction of finished walks")."""
COMPACT_FACTOR = 8
""""narrow": the narrower width is the batch's divided by this factor ..."""
COMPACT_MIN = 8
"""... if it has at least this many lanes (below it saves nothing)."""


def compaction_widths(n: int, factor: int | None = None, least: int | None = None) -> tuple[int, ...]:
    """The batch widths "narrow" compaction iterates at for a batch of n paths: (n, n //
    factor) if n // factor >= least, else (n,) (static; defaults `COMPACT_FACTOR`,
    `COMPACT_MIN`)."""
    factor = COMPACT_FACTOR if factor is None else factor
    least = COMPACT_MIN if least is None else least
    return (n, n // factor) if n // factor >= least else (n,)


def body_does_nee(scene: Scene) -> bool:
    """Whether the walk's body runs next-event estimation (static): to sphere lights and
    the environment (`area_nee`), or to point and directional lights from a medium
    bounded by a sphere or a plane."""
    if area_nee(scene):
        return True
    if scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0] == 0:
        return False
    return _connectable(scene)


def pool_width(scene: Scene, n: int) -> int:
    """The lanes "pool" compaction iterates a batch of n walks at (static)."""
    return min(n, POOL_LANES_NEE if body_does_nee(scene) else POOL_LANES)


def auto_compaction(scene: Scene) -> str:
    """The compaction "auto" picks (static, from benchmarks/random_walk_compaction.py;
    docs/benchmarks.md "Compaction of finished walks"): "pool" where the walk's body does
    next-event estimation (`body_does_nee`: a dear body, whose idle lanes cost more than
    the loop's overhead per iteration, compiled once, where "tiles" and "narrow" compile
    it twice); otherwise "tiles" under Whitted transport (with the large chunks the
    automatic chunk size gives such scenes: `_integrator.AUTO_CHUNK_MIN_WALK_WHITTED`),
    and "narrow" under path transport, whose walks run once per bounce step in the small
    chunks that suit its paths."""
    if body_does_nee(scene):
        return "pool"
    return "narrow" if scene.settings.transport == "path" else "tiles"


def tile_width(scene: Scene, n: int) -> int:
    """The lanes of a tile of "tiles" compaction for a batch of n walks (static)."""
    return min(n, TILE_LANES_NEE if body_does_nee(scene) else TILE_LANES)


def tile_steps(scene: Scene) -> int:
    """The iterations of a tile per visit of "tiles" compaction (static)."""
    return TILE_STEPS_NEE if body_does_nee(scene) else TILE_STEPS


def walk_batch(scene: Scene, table, med: Media, st: Path, ev: Event, ws: WalkStats, seed, pids,
               compaction: str = "auto"):
    """Follow every path of a batch (leading axis R) through the random-walk medium it is
    in (if any) until it leaves it, ends on a surface inside it, is absorbed (Russian
    roulette) or reaches the event cap, with compaction of finished walks. Returns
    (paths, events, stats); a path not in a random-walk medium is returned as it is.

    One path's walk (`_walk_fns`) under `vmap` is a batched `lax.while_loop` (``compaction="off"``):
    every lane runs as many iterations as the batch's longest walk (hundreds of events
    on milk_sphere, where the mean is about 20), computing and discarding the finished
    lanes' iterations. With ``"pool"`` one while_loop iterates a narrow batch
    (`pool_width`, 32 or 64 lanes): each iteration gathers that many running walks
    (their carries, unchanged), steps them and scatters them back, until none runs; the
    lanes are busy until fewer walks run than the narrow batch holds. With ``"narrow"``
    the loop runs at the full width while more walks run than fit in the narrower
    batch, then on those gathered into it (two copies of the walk's body to compile).
    Every path gets exactly the iterations, and so the random numbers, of its own walk (they
    are indexed by path and iteration): only the discarded work of finished lanes is
    skipped; values agree to rounding (the programs are fused differently). Forward-mode
    derivatives pass (the gathers' indices depend on the primal paths only). With
    ``"tiles"`` (`_tiled_loop`) the running walks are packed at the front of the batch
    and stepped in tiles of `tile_width` lanes (16 or 32) over the packed prefix, which
    shrinks as walks end: the tail of a long walk costs a tile's iteration, not the
    batch's, so large batches pay off. ``"auto"`` is `auto_compaction`."""
    if compaction not in COMPACTIONS:
        raise ValueError(f"compaction must be one of {COMPACTIONS}, got {compaction!r}")
    if compaction == "auto":
        compaction = auto_compaction(scene)
    start, active, body, finish, scatter_body, surface_body = _walk_fns(scene, table, med, seed)
    vstart, vactive, vbody, vfinish = (jax.vmap(f) for f in (start, active, body, finish))

    vscatter, vsurface = jax.vmap(scatter_body), jax.vmap(surface_body)
    if SPLIT_EVENTS and compaction == "narrow":
        def masked(c):  # `TILE_STEPS` scattering steps, then the surface events
            c = _staging.fori_loop(0, TILE_STEPS, lambda _, c: _select(vactive(c), vscatter(c), c), c)
            return vsurface(c)
    else:
        def masked(c):
            return _select(vactive(c), vbody(c), c)

    c = vstart(st, ev, ws, pids)
    R = pids.shape[0]
    if compaction == "pool":
        c = _pool_loop(c, vactive, masked, pool_width(scene, R))
    elif compaction == "tiles":
        c = _tiled_loop(c, vactive, vscatter if SPLIT_EVENTS else vbody, tile_width(scene, R), steps=tile_steps(scene),
                        vsurface=vsurface if SPLIT_EVENTS else None)
    else:
        c = _narrowing_loop(c, vactive, masked, compaction_widths(R) if compaction == "narrow" else (R,))
    return vfinish(c)


def _select(on, new, old):
    """The batch `new` where the lane mask on (leading axis) is set, `old` elsewhere."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(on.reshape(on.shape + (1,) * (x.ndim - 1)), x, y), new, old)


def _narrowing_loop(c, vactive, masked, widths):
    """Iterate `masked` on the carry batch c (leading axis widths[0]) while more lanes are
    active than the next width holds; then on those lanes gathered into the next width."""
    n_next = widths[1] if len(widths) > 1 else 0
    c = _staging.while_loop(lambda c: jnp.sum(vactive(c)) > n_next, masked, c)
    if len(widths) == 1:
        return c
    on = vactive(c)
    idx = jnp.argsort(~on, stable=True)[:n_next]  # the active lanes first
    sub = jax.tree_util.tree_map(lambda a: a[idx], c)
    sub = _narrowing_loop(sub, vactive, masked, widths[1:])
    return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), c, sub)


def _first_lanes(on, width: int):
    """`width` distinct lane indices of the mask on (n,): the set lanes first, in order,
    then the others (ranks from cumulative sums: O(n), no sort)."""
    n = on.shape[0]
    k = on.astype(jnp.int32)
    r_on = jnp.cumsum(k) - 1
    rank = jnp.where(on, r_on, r_on[-1] + jnp.cumsum(1 - k))
    perm = jnp.zeros((n,), jnp.int32).at[rank].set(jnp.arange(n, dtype=jnp.int32), unique_indices=True)
    return perm[:width]


def _tiled_loop(c, vactive, vbody, width: int, refill: float | None = None, steps: int = 1, vsurface=None):
    """Iterate the batched walk on the carry batch c (leading axis n) in tiles of `width`
    lanes (the body compiled once, at that width), with the running walks packed at the
    front: each sweep (`sweep`) reads each tile of the packed prefix (held: into memory
    before the tile is written back, so that the batch is updated in place), steps it
    `steps` times (its finished lanes masked) and writes it back; after every two
    sweeps (one loop over the same sweep), when no more than `refill` (`TILE_REFILL` by
    default) of the prefix's lanes still run, the carry is packed again (running lanes
    first, a stable partition: O(n), a few times per chunk) and the prefix shrinks to
    the tiles they fill. Lanes past the prefix have finished, and a finished walk never
    runs again, so each walk gets exactly its own iterations. The lanes are put back in
    their order at the end. With `vsurface`, a visit runs `vsurface` once after the
    `steps` iterations of `vbody` (the walk's surface events apart from its scattering
    events: `SPLIT_EVENTS`), and each iteration of the plain loop is one of the two."""
    refill = TILE_REFILL if refill is None else refill
    n = jax.tree_util.tree_leaves(c)[0].shape[0]

    if width >= n:
        def one(c):
            c = _select(vactive(c), vbody(c), c)
            return c if vsurface is None else vsurface(c)  # it changes only the walks left pending

        return _staging.while_loop(lambda c: jnp.any(vactive(c)), one, c)
    n_pad = -(-n // width) * width
    if n_pad > n:  # padding lanes (copies of lane 0) never run: `order` marks them
        c = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.broadcast_to(a[:1], (n_pad - n, *a.shape[1:]))]), c)

    def running(c, order):
        return vactive(c) & (order < n)

    def pack(c, order):
        on = running(c, order)
        perm = _first_lanes(on, n_pad)
        m = jnp.sum(on, dtype=jnp.int32)
        return jax.tree_util.tree_map(lambda a: a[perm], c), order[perm], -(-m // width) * width

    def sweep(a, order, p):
        """One visit of every tile of the prefix [0, p) of a, in place. Returns (a,
        running lanes)."""

        def tile(j, s):
            a, m = s
            lo = j * width
            sub = _staging.hold(jax.tree_util.tree_map(lambda x: jax.lax.dynamic_slice_in_dim(x, lo, width), a))
            o_sub = jax.lax.dynamic_slice_in_dim(order, lo, width)

            def step(_, x):
                return _select(running(x, o_sub), vbody(x), x)

            new = step(0, sub) if steps == 1 else _staging.fori_loop(0, steps, step, sub)
            if vsurface is not None:  # it changes only the walks `vbody` left pending, all running
                new = vsurface(new)
            m = m + jnp.sum(running(new, o_sub), dtype=jnp.int32)
            return jax.tree_util.tree_map(lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y, lo, 0), a, new), m

        return _staging.fori_loop(0, p // width, tile, (a, jnp.asarray(0, jnp.int32)))

    def sweeps(s):
        a, order, p, _ = s
        a, m = _staging.fori_loop(0, 2, lambda _, am: sweep(am[0], order, p), (a, jnp.asarray(0, jnp.int32)))
        a, order, p = jax.lax.cond((m <= refill * p) & (p > width), pack, lambda a, o: (a, o, p), a, order)
        return a, order, p, m

    c, order, p = pack(c, jnp.arange(n_pad, dtype=jnp.int32))
    c, order, _, _ = _staging.while_loop(lambda s: s[3] > 0, sweeps, (c, order, p, p))
    where = jnp.zeros((n_pad,), jnp.int32).at[order].set(jnp.arange(n_pad, dtype=jnp.int32), unique_indices=True)
    return jax.tree_util.tree_map(lambda a: a[where[:n]], c)


def tile_schedule(lengths, width: int, steps: int = 1, refill: float | None = None) -> dict:
    """`_tiled_loop`'s schedule replayed in NumPy for one batch of walks that run
    `lengths` iterations each (no walk is stepped): the lane-iterations the tiles run
    ("run": `width` lanes x `steps` per tile visit, or the longest walk's iterations x the
    batch for a batch no wider than a tile), the ones the walks use ("used"), the tile
    visits, the packs, and the lane-iterations run once the packed prefix is one tile
    ("tail"). benchmarks/walk_tiles.py replays the render's own walk lengths with it;
    `tests/test_random_walk_compaction.py` checks it against the loop's body calls."""
    lengths = np.asarray(lengths, np.int64)
    refill = TILE_REFILL if refill is None else refill
    n = len(lengths)
    if width >= n:
        return dict(run=int(lengths.max(initial=0)) * n, used=int(lengths.sum()), visits=0, packs=0, tail=0)
    rem = np.concatenate([lengths, np.zeros(-(-n // width) * width - n, np.int64)])

    def pack(rem):
        rem = rem[np.argsort(rem == 0, kind="stable")]
        return rem, -(-int((rem > 0).sum()) // width) * width

    rem, p = pack(rem)
    out = dict(run=0, used=0, visits=0, packs=1, tail=0)
    m = p
    while m > 0:
        for _ in range(2):
            for lo in range(0, p, width):
                t = rem[lo:lo + width]
                u = np.minimum(t, steps)
                out["run"] += width * steps
                out["used"] += int(u.sum())
                out["visits"] += 1
                out["tail"] += width * steps if p == width else 0
                rem[lo:lo + width] = t - u
        m = int((rem[:p] > 0).sum())
        if m <= refill * p and p > width:
            rem, p = pack(rem)
            out["packs"] += 1
    return out


def _pool_loop(c, vactive, masked, width: int):
    """One while_loop of `masked` at `width` lanes over the carry batch c (leading axis
    n >= width): every iteration gathers up to `width` running lanes, steps them and
    scatters them back, until none runs. One copy of the body in the program."""
    n = jax.tree_util.tree_leaves(c)[0].shape[0]
    if width >= n:
        return _staging.while_loop(lambda c: jnp.any(vactive(c)), masked, c)

    def body(c):
        idx = _first_lanes(vactive(c), width)
        sub = masked(jax.tree_util.tree_map(lambda a: a[idx], c))
        return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b, unique_indices=True), c, sub)

    return _staging.while_loop(lambda c: jnp.any(vactive(c)), body, c)


def step_batch(scene: Scene, table, st: Path, ev: Event, ws: WalkStats, seed, pids, b, random_step,
               compaction: str | None = None):
    """One bounce step of a batch of camera paths (leading axis R) in a scene with
    random-walk media: the walks through the media the paths are in (`walk_batch`,
    compacted, `COMPACTION` by default), then per path `random_step` (whose emission a
    path that left a scattering vertex with next-event estimation does not add:
    `exclusion`)."""
    compaction = COMPACTION if compaction is None else compaction
    st, ev, ws = walk_batch(scene, table, media(scene), st, ev, ws, seed, pids, compaction)

    def rest(st, ev, ws, pid):
        nxt, ev = random_step(scene, table, st, ev, seed, pid, b)
        if area_nee(scene):
            nxt, ws = exclusion(scene, table, st, nxt, ws)
        return nxt, ev, ws

    return jax.vmap(rest)(st, ev, ws, pids)
