"""Path-traced diffuse surfaces: ``[render] transport = "path"``.

The camera path is traced as with Whitted transport (`_integrator.interact`: the same
Fresnel choices at dielectrics, mirrors, pass-through surfaces, Beer-Lambert), except
at a diffuse surface, which no longer ends it:

* next-event estimation to every light, as in Whitted transport, with shadow rays that
  pass through index-matched surfaces (below); and
* a cosine-weighted sample of the Lambertian BSDF continues the path with weight
  albedo (f cos / pdf). Light refracted or reflected by glass and mirrors thus reaches
  diffuse surfaces (caustics), along the paths that BSDF sampling finds.

Sphere lights and the environment are found by both strategies; their contributions are
combined by multiple importance sampling (Veach 1997, multi-sample MIS with the counts:
``light_samples`` light samples against one BSDF sample), with the power heuristic
(``mis = "power"``, default) or the balance heuristic (``"balance"``). A BSDF-sampled
path gets the MIS weight only where light sampling could have made the same path: it
meets the light (or escapes to the environment) straight from the diffuse vertex, at
most through index-matched and pass-through surfaces; after a reflection or refraction
its weight is 1 (a shadow ray cannot refract). ``mis = "nee"`` keeps light sampling
alone (BSDF-sampled paths that meet a light straight from a diffuse vertex add
nothing), ``"bsdf"`` BSDF sampling alone for sphere lights and the environment: both
estimate the same image, which the tests use. Point and directional lights are deltas:
light sampling only.

An index-matched surface (a dielectric interface with the same index and extinction on
both sides, e.g. an ior-1 solid in air) changes nothing about light: the path crosses it
without counting a bounce, shadow rays pass through it, and MIS state is kept.

``max_depth`` bounds every bounce on a path: diffuse bounces, reflections and
refractions. A diffuse vertex after d bounces does next-event estimation and continues
only if d < max_depth; at the last one (d = max_depth) light sampling alone, unweighted,
estimates its direct light, since no BSDF sample follows. So with max_depth = 0 a
diffuse-only scene renders as with Whitted transport, and a vertex's direct light is
complete at every depth. Russian roulette after `RR_DEPTH` bounces (survival probability the
largest channel of the throughput, at most 1; weight 1 / that) keeps the estimate
unbiased.

Random-walk media (``model = "random_walk"``): a path inside one walks through it
(`_random_walk.walk_batch`, as with Whitted transport: the batch's walks together,
finished ones compacted) before its next step, until it leaves
(then it goes on as a path-traced path: glass, lights, the environment, diffuse surfaces
that sample their BSDF), is absorbed, or ends on a surface inside the medium (a diffuse
one is a diffuse vertex like any other: next-event estimation and a BSDF sample from
there). Light reaches the medium along the path itself: from diffuse surfaces that the
paths leaving it meet (the milk lights the table and the table the milk), and from point
and directional lights by the walk's next-event estimation. A walk's scattering vertex is
not a diffuse vertex: the segment after a walk has pdf 0, so a sphere light or the
environment it meets counts with MIS weight 1 (no light sample from inside the walk
covers them); `PathState.drop` marks paths whose next light or environment hit
(straight on from the walk, through index-matched and pass-through surfaces only)
next-event estimation at the walk's vertices has counted already (set in `_walk_end`; today
never). Light the walk gathers (its next-event estimates)
joins the component of the path so far: "specular" before any diffuse surface (as with
Whitted transport, where the walk's light is in "specular"), "diffuse" after one. Walk
events are not bounces: scattering and the reflections inside the medium do not count
towards ``max_depth``; entering and leaving the medium are refractions and count, as
with Whitted transport. The counters of the walk (`walk_events`, `walk_iterations`,
`walk_capped`) are AOVs as with Whitted transport.

Translucent (dipole) surfaces keep their BSSRDF: a path that meets one from outside
reflects with probability F_r or ends there in the BSSRDF estimate, as with Whitted
transport. The irradiance at its probe points remains next-event estimation only (light
that reaches milk via other surfaces, or focused by glass, is missing there).

Components (`_integrator.COMPONENTS`): "specular" is light reaching the camera along a
purely specular chain; "diffuse" is every contribution of paths that met at least one
diffuse surface and end at a light or the environment (next-event estimation and
BSDF-sampled hits, direct and indirect, through random-walk media or not); "diffusion" and "single" are the BSSRDF terms at
the translucent event that ends a path, whatever came before it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _media, _staging
from ._geometry import dot, layout, lookup, safe_div
from ._integrator import (DIM_STEP, Event, Path, _empty_event, _pick, diffuse_albedo, interact, n_steps,
                          shade_bssrdf_events)
from ._lights import _crossings, n_random_lights, sample_lights, visible
from ._sampling import cosine_hemisphere, uniform
from ._scene import Scene

DIM_PATH = 1 << 24  # random-number dimensions of the diffuse vertices: DIM_PATH + step * stride
RR_DEPTH = 3  # bounces before Russian roulette starts


class PathState(NamedTuple):
    path: Path
    pdf: jnp.ndarray  # solid-angle pdf of the BSDF sample that started this segment; 0 after
    #                   the camera, a reflection/refraction or a random walk (no light sample
    #                   can follow it)
    prev: jnp.ndarray  # (3,) the diffuse vertex that sample left from
    diffuse: jnp.ndarray  # the path has met a diffuse surface
    Ls: jnp.ndarray  # (3,) "specular" component gathered so far
    Ld: jnp.ndarray  # (3,) "diffuse" component gathered so far
    drop: jnp.ndarray  # a light or the environment met next adds nothing: next-event
    #                    estimation at the last walk's vertices counted it (kept through
    #                    index-matched and pass-through surfaces only)
    walk: object = None  # `_random_walk.WalkStats` in scenes with random-walk media, else None


def _exponent(scene: Scene) -> float:
    return 2.0 if scene.settings.mis == "power" else 1.0


def _light_solid_angle(scene: Scene, light, p):
    """Solid angle of sphere light `light` seen from p (4 pi from inside it), as
    `sample_lights` samples it."""
    sl = scene.sphere_lights
    v = sl.center[light] - p
    dc2 = dot(v, v)
    r2 = sl.radius[light] ** 2
    sin2 = jnp.clip(safe_div(r2, dc2, 1.0), 0, 1)
    one_minus_cos = sin2 / (1 + jnp.sqrt(1 - sin2))
    return 2 * jnp.pi * jnp.where(dc2 > r2, one_minus_cos, 2.0)


def _mis(a, b, beta):
    """Weight of the strategy with (count x pdf) a against b."""
    a, b = a**beta, b**beta
    return safe_div(a, a + b, 0.0)


def _hit_weight(scene: Scene, ps: PathState, slot):
    """MIS weight of the light or environment the path meets this step (1 where light
    sampling could not have made the path)."""
    S = layout(scene.structure).n_slots
    mode = scene.settings.mis
    ls = scene.settings.light_samples
    sampled = ps.pdf > 0
    is_light = slot >= S
    miss = slot < 0
    if mode == "bsdf":
        return jnp.ones((), scene.dtype)
    if mode == "nee":
        return jnp.where(sampled & (is_light | miss), 0.0, 1.0)
    beta = _exponent(scene)
    w = jnp.ones((), scene.dtype)
    ns = scene.sphere_lights.radius.shape[0]
    if ns:
        li = jnp.clip(slot - S, 0, ns - 1)
        p_light = ls / _light_solid_angle(scene, li, ps.prev)
        w = jnp.where(sampled & is_light, _mis(ps.pdf, p_light, beta), w)
    if scene.has_environment:
        # the environment is light-sampled cosine-weighted about the same normal: the same
        # pdf as the BSDF sample, light_samples times
        w = jnp.where(sampled & miss, _mis(1.0, float(ls), beta), w)
    return w


def matched_surface(scene: Scene, table: _media.MediaTable, inside, slot):
    """Whether the surface of `slot`, met from the media `inside`, is an index-matched
    dielectric interface (same index and extinction on both sides)."""
    lay = layout(scene.structure)
    S = lay.n_slots
    if not scene.structure.has("dielectric"):
        return jnp.zeros((), bool)
    s = jnp.clip(slot, 0, max(S - 1, 0))
    med = lookup(lay.medium, s, -1)
    diel = (slot >= 0) & (slot < S) & (lookup(lay.mtype, s, -1) == 2)
    iface = _media.is_interface(table, inside, med)
    n1, e1 = _media.current(table, inside)
    n2, e2 = _media.current(table, _media.toggled(inside, med))
    return diel & iface & (n1 == n2) & jnp.all(e1 == e2)


def shadow(scene: Scene, table: _media.MediaTable, p, wi, dist, slot, inward, inside, light):
    """Light reaching p from along wi within dist (3,): 0 if any surface on the way is
    anything but an index-matched or a pass-through dielectric surface (or another sphere
    light is in front), else the Beer-Lambert attenuation of the media crossed. The
    crossings and the media on either side of each come from the Whitted shadow ray's
    `_lights._crossings`; the optical depth is summed as `transmittance_to_light` does."""
    dt = p.dtype
    if not scene.structure.has("dielectric"):
        return jnp.where(visible(scene, p, wi, dist, slot, inward, light), 1.0, 0.0) * jnp.ones(3, dt)
    cr = _crossings(scene, table, p, wi, dist, slot, inward, inside, light)
    n_b, e_b = jax.vmap(lambda m: _media.current(table, m))(cr.before)
    n_a, e_a = jax.vmap(lambda m: _media.current(table, m))(cr.after)
    matched = (n_b == n_a) & jnp.all(e_b == e_a, axis=-1)
    stop = jnp.any(cr.on & cr.iface & ~matched)
    _, ext_light = _media.current(table, cr.at_light)
    tail = jnp.where(jnp.isfinite(dist), dist, jnp.max(cr.t))
    depth = jnp.sum(cr.t[:, None] * (e_b - e_a), axis=0) + ext_light * tail
    return jnp.where(cr.blocked | stop, 0.0, jnp.exp(-depth))


def _sample_kinds(scene: Scene):
    """Static kind of each sample `sample_lights` returns: 0 delta, 1 sphere light,
    2 environment."""
    ls = scene.settings.light_samples
    n_delta = scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
    ns = scene.sphere_lights.radius.shape[0]
    return [0] * n_delta + [1] * (ns * ls) + [2] * (ls if scene.has_environment else 0)


def next_event(scene: Scene, table, ev: Event, n_f, u, last):
    """MIS-weighted next-event estimate of the light a diffuse vertex reflects towards
    ev.wo, per unit throughput (3,): albedo / pi times the weighted irradiance. At the
    `last` vertex of a path (max_depth reached: no BSDF sample follows) every light
    sample has weight 1."""
    dt = scene.dtype
    ls = sample_lights(scene, ev.p, n_f, u)
    if ls.wi.shape[0] == 0:
        return jnp.zeros(3, dt)
    cos = dot(ls.wi, n_f[None, :])
    inward = dot(ls.wi, ev.n[None, :]) < 0
    T = jax.vmap(lambda w, d, inw, li: shadow(scene, table, ev.p, w, d, ev.slot, inw, ev.inside, li))(
        ls.wi, ls.dist, inward, ls.light)
    kinds = jnp.asarray(_sample_kinds(scene))
    mode = scene.settings.mis
    k = scene.settings.light_samples
    p_bsdf = jnp.maximum(cos, 0) / jnp.pi
    if mode == "nee":
        w = jnp.ones_like(cos)
    elif mode == "bsdf":
        w = jnp.where(kinds == 0, 1.0, 0.0)
    else:
        beta = _exponent(scene)
        w = jnp.ones_like(cos)
        ns = scene.sphere_lights.radius.shape[0]
        if ns:
            li = jnp.clip(ls.light, 0, ns - 1)
            p_light = k / jax.vmap(lambda j: _light_solid_angle(scene, j, ev.p))(li)
            w = jnp.where(kinds == 1, _mis(p_light, p_bsdf, beta), w)
        w = jnp.where(kinds == 2, _mis(float(k), 1.0, beta), w)
    w = jnp.where(last, 1.0, w)
    E = jnp.sum(ls.li * (jnp.maximum(cos, 0) * w)[:, None] * T, axis=0)
    return diffuse_albedo(scene, ev.p, ev.slot) / jnp.pi * E


def _stride(scene: Scene) -> int:
    return 2 * n_random_lights(scene) + 3  # light samples, the BSDF direction, roulette


def _step(scene: Scene, table, ps: PathState, ev: Event, seed, pid, b, ev_walk=None):
    """One bounce step of a path after its random walk (in scenes with random-walk
    media `trace_path` walks the batch first, `_walk_batch`, and passes the event where
    each walk ended, `ev_walk`): its interaction with the surface it meets."""
    sg = jax.lax.stop_gradient
    dt = scene.dtype
    lay = layout(scene.structure)
    S = lay.n_slots
    walk_diffuse = jnp.zeros((), bool)
    if ps.walk is not None:
        walk_diffuse = ev_walk.kind == 1
    st = ps.path
    it = interact(scene, table, st._replace(L=jnp.zeros_like(st.L)))
    slot = it.ev.slot
    # light and environment met this step
    Le = jnp.where(ps.drop, 0.0, it.L * _hit_weight(scene, ps, slot))
    Ls = ps.Ls + jnp.where(ps.diffuse, 0.0, Le)
    Ld = ps.Ld + jnp.where(ps.diffuse, Le, 0.0)
    # the Fresnel choice, as with Whitted transport
    u = uniform(seed, pid, DIM_STEP + b, dt)
    take_r = ~it.branch | (u < it.R)
    w_r = jnp.where(it.branch, 1 / sg(jnp.where(it.R > 0, it.R, 1.0)), 1.0)
    w_t = 1 / sg(jnp.where(it.R < 1, 1 - it.R, 1.0))
    nxt = _pick(take_r, it.r._replace(thr=it.r.thr * w_r), it.t._replace(thr=it.t.thr * w_t))
    surf = st.alive & (slot >= 0) & (slot < S)
    s = jnp.clip(slot, 0, max(S - 1, 0))
    med = lookup(lay.medium, s, -1)
    passthrough = surf & (med >= 0) & ~_media.is_interface(table, st.inside, med)
    matched = surf & matched_surface(scene, table, st.inside, slot)
    # an index-matched surface: straight on, no bounce counted
    crossed = it.t._replace(d=st.d, thr=it.ev.w, inward=dot(st.d, it.ev.n) < 0, depth=st.depth, alive=st.alive)
    nxt = _pick(matched, crossed, nxt)
    keep = passthrough | matched
    pdf = jnp.where(keep, ps.pdf, 0.0)
    prev = ps.prev
    diffuse = ps.diffuse
    drop = ps.drop & keep  # a walk's straight connections cross only such surfaces
    if scene.structure.has("diffuse"):
        # a diffuse vertex: met this step, or where the walk before it ended (a diffuse
        # surface inside a random-walk medium)
        on = it.ev_diffuse | walk_diffuse
        e = it.ev if ps.walk is None else _pick(walk_diffuse, ev_walk, it.ev)
        stride = _stride(scene)
        uu = uniform(seed, pid, DIM_PATH + b * stride + jnp.arange(stride), dt)
        K = n_random_lights(scene)
        n_f = jnp.where(dot(e.n, e.wo) >= 0, e.n, -e.n)
        last = st.depth >= scene.settings.max_depth
        Ln = next_event(scene, table, e, n_f, uu[: 2 * K].reshape(K, 2), last)
        Ld = Ld + jnp.where(on, e.w * Ln, 0.0)
        wi = cosine_hemisphere(uu[2 * K], uu[2 * K + 1], n_f)
        cos = dot(wi, n_f)
        thr = e.w * diffuse_albedo(scene, e.p, e.slot)
        depth = st.depth + 1
        q = jnp.where(depth > RR_DEPTH, jnp.clip(jnp.max(sg(thr)), 0.0, 1.0), 1.0)
        go = on & ~last & (cos > 0) & (uu[2 * K + 2] < q)
        child = Path(o=e.p, d=wi, thr=thr / jnp.where(q > 0, q, 1.0), inside=st.inside, last=e.slot,
                     inward=dot(wi, e.n) < 0, depth=depth, alive=go, L=jnp.zeros_like(st.L))
        nxt = _pick(on, child, nxt)
        pdf = jnp.where(on, jnp.maximum(cos, 0) / jnp.pi, pdf)
        prev = jnp.where(on, e.p, prev)
        diffuse = diffuse | on
        drop = drop & ~on
    new_ev = it.ev_translucent & ~take_r
    ev = _pick(new_ev, it.ev._replace(w=it.ev.w * w_t), ev)
    return PathState(nxt, pdf, prev, diffuse, Ls, Ld, drop, ps.walk), ev


def _walk_batch(scene: Scene, table, ps: PathState, ev: Event, seed, pids):
    """The random walk of every path of a batch (leading axis R) through the medium it
    is in (if any), before the paths' next step: `_random_walk.walk_batch` as with
    Whitted transport, finished walks compacted (`_random_walk.COMPACTION` by default;
    every path gets the iterations and random numbers of its own walk whatever the
    method). The light a walk gathers (its next-event estimates, lights inside the
    medium) joins the component of the path so far with weight 1; a walked path's next
    segment starts at a scattering vertex, not a diffuse one (pdf 0: a light or the
    environment it meets has MIS weight 1). Returns the states, the translucent event
    lists, and the events where the walks ended on a surface inside the medium (kind 1
    diffuse, 2 translucent, 0 none)."""
    from . import _random_walk

    st, ev0, ws = jax.vmap(lambda p: _walk_start(scene, p))(ps)
    st_w, ev_w, ws = _random_walk.walk_batch(scene, table, _random_walk.media(scene), st, ev0, ws, seed, pids,
                                             _random_walk.COMPACTION)
    return jax.vmap(_walk_end)(ps, ev, st_w, ev_w, ws)


def _walk_start(scene: Scene, ps: PathState):
    """What a path's walk in `_walk_batch` starts from: the path with no light gathered, no
    translucent event, and the exclusion flag of the walk's next-event estimation
    (`_random_walk.exclusion`) cleared (this path's `drop` carries it between steps)."""
    return (ps.path._replace(L=jnp.zeros_like(ps.path.L)), _empty_event(scene),
            ps.walk._replace(nee=jnp.zeros_like(ps.walk.nee)))


def _walk_end(ps: PathState, ev: Event, st_w: Path, ev_w: Event, ws):
    """The path state after its walk (`_walk_batch`)."""
    st = ps.path
    walked = ws.iters > ps.walk.iters
    counted = ws.nee  # the walk's next-event estimation covers the light or sky it may meet next
    Lw = st_w.L
    ps = ps._replace(path=st_w._replace(L=st.L), pdf=jnp.where(walked, 0.0, ps.pdf),
                     Ls=ps.Ls + jnp.where(ps.diffuse, 0.0, Lw), Ld=ps.Ld + jnp.where(ps.diffuse, Lw, 0.0),
                     drop=jnp.where(walked, counted, ps.drop), walk=ws)
    return ps, _pick(ev_w.kind == 2, ev_w, ev), ev_w


def trace_path(scene: Scene, table, paths: Path, seed, pids):
    """A batch of paths (leading axis R) with path-traced diffuse surfaces. Returns the
    final `PathState` batch and the translucent events that ended paths. The loop skips
    its remaining steps once every path of the batch has ended (as `trace_random`)."""
    R = pids.shape[0]
    dt = scene.dtype
    evs = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (R, *x.shape)), _empty_event(scene))
    z3 = jnp.zeros((R, 3), dt)
    no = jnp.zeros((R,), bool)
    ws = None
    if scene.structure.has_model("random_walk"):
        from ._random_walk import empty_stats

        ws = empty_stats(scene, R)
    ps = PathState(paths, jnp.zeros((R,), dt), z3, no, z3, z3, no, ws)
    if ws is None:
        one = jax.vmap(lambda p, e, q, b: _step(scene, table, p, e, seed, q, b), in_axes=(0, 0, 0, None))
    else:  # the walks over the batch (compacted), then the rest of the step per path
        rest = jax.vmap(lambda p, e, q, w, b: _step(scene, table, p, e, seed, q, b, w), in_axes=(0, 0, 0, 0, None))

        def one(p, e, q, b):
            p, e, w = _walk_batch(scene, table, p, e, seed, q)
            return rest(p, e, q, w, b)

    def step(carry, b):
        p, e = carry
        return jax.lax.cond(jnp.any(p.path.alive), lambda c: one(*c, pids, b), lambda c: c, (p, e)), None

    (ps, ev), _ = _staging.scan(step, (ps, evs), jnp.arange(n_steps(scene)))
    return ps, ev


def path_components(scene: Scene, table, paths: Path, seed, pid) -> dict:
    """Every component of the radiance of a batch of camera paths, each (R, 3)."""
    ps, ev = trace_path(scene, table, paths, seed, pid)
    z = jnp.zeros_like(ps.Ls)
    out = {"specular": ps.Ls, "diffuse": ps.Ld, "diffusion": z, "single": z, "irradiance": z}
    out.update(shade_bssrdf_events(scene, table, ev, seed, pid))
    if ps.walk is not None:  # random-walk counters, as with Whitted transport
        dt = scene.dtype
        out.update(walk_events=ps.walk.events.astype(dt)[:, None], walk_iterations=ps.walk.iters.astype(dt)[:, None],
                   walk_capped=ps.walk.capped)
    return out


def ray_queries_per_ray(scene: Scene) -> int:
    """Ray queries of one camera path (masked lanes included): per step a `nearest_hit`
    and, with diffuse shapes, a shadow ray per light sample; plus one translucent event
    (`_integrator.ray_queries_per_event` less its diffuse part). Random-walk iterations
    are not in it (their number depends on the paths: `_bench.walk_ray_queries_per_sample`
    measures them)."""
    from ._integrator import ray_queries_per_event

    lights = scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
    K = lights + n_random_lights(scene)
    diffuse = K if scene.structure.has("diffuse") else 0
    return n_steps(scene) * (1 + diffuse) + ray_queries_per_event(scene) - diffuse
