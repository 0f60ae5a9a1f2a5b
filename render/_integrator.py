"""The light transport: specular chains from the camera, next-event estimation at diffuse
surfaces, the dipole BSSRDF at translucent ones. `render` is the single jit boundary.

Transport (one camera path per sample, ``branching="random"``):

* Escaped rays add the environment radiance; rays that meet a sphere light add its
  radiance.
* At a true dielectric interface the path reflects with probability F_r and refracts
  otherwise (weight 1 either way: F_r / F_r); a total internal reflection always reflects.
  Surfaces inside a higher-priority solid are passed through (see `_media`). Media
  attenuate by Beer-Lambert along each segment.
* A mirror reflects with weight `reflectance`.
* A diffuse surface ends the path with next-event estimation to every light.
* A translucent surface, seen from outside, reflects specularly with probability F_r;
  otherwise the path ends in the BSSRDF estimate (which carries F_t(x_o) itself, so the
  weight is 1 / F_t). Seen from inside (a camera inside milk) it acts as a dielectric.
* At most `max_depth` specular scattering events (reflections and refractions) happen
  on a path; passing through a non-interface surface does not count.

With ``transport="path"`` diffuse surfaces sample their BSDF and the path goes on
(`_path`); ``"whitted"`` (the default) is what is described here.

With ``branching="tree"`` every dielectric interface follows both branches weighted by
F_r and F_t (the classic ray tree, 2^depth rays): specular light without noise.

Gradients: the discrete choices are detached (their weights are F / stop_gradient(F)),
so derivatives with respect to ior, sigma_a, sigma_s, ... are those of a fixed set of
paths (common random numbers; sheet §3.4 rule (a)).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import dipole

from . import _media, _staging
from ._camera import camera_ray
from ._geometry import dot, inside_media, layout, lookup, nearest_hit, normalize, plane_uv, row, slot_normal
from ._lights import n_random_lights, sample_lights, visible
from ._sampling import cmj, hash3, seed_from_key, stratified, uniform
from ._scene import Scene

# random-number dimensions (per path)
DIM_PIXEL = 0
DIM_STEP = 8
DIM_EVENT = 1024


class Path(NamedTuple):
    o: jnp.ndarray
    d: jnp.ndarray
    thr: jnp.ndarray  # (3,) throughput
    inside: jnp.ndarray  # (M,) bool
    last: jnp.ndarray  # slot the ray starts on, -1 for none
    inward: jnp.ndarray  # whether it goes into that solid
    depth: jnp.ndarray  # specular events so far
    alive: jnp.ndarray
    L: jnp.ndarray  # (3,) radiance gathered from emitters and the environment


class Event(NamedTuple):
    """Where a path ends on a diffuse (kind 1) or translucent (kind 2) surface."""

    kind: jnp.ndarray
    p: jnp.ndarray
    n: jnp.ndarray  # outward normal of the shape
    wo: jnp.ndarray  # unit direction back towards the camera
    slot: jnp.ndarray
    w: jnp.ndarray  # (3,) path weight
    inside: jnp.ndarray  # (M,) media around the point (the path's mask there)


def n_steps(scene: Scene) -> int:
    # pass-through surfaces (inside a higher-priority solid) take a step but no depth:
    # allow two per medium solid on top of the max_depth scattering events
    return scene.settings.max_depth + 1 + 2 * layout(scene.structure).n_media


def _reflect(d, n):
    return d - 2 * dot(d, n) * n


def _refract(d, n_facing, eta_rel, cos_i, cos_t):
    """Refracted direction; n_facing points to the incident side, eta_rel = n1 / n2."""
    return normalize(eta_rel * d + (eta_rel * cos_i - cos_t) * n_facing)


def _pick(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


class Interaction(NamedTuple):
    """What happens where a path meets the scene: emitted light, the children of the
    path with their tree weights (reflection-like child `r`, refraction child `t`), and
    the terminal event."""

    L: jnp.ndarray  # (3,) radiance gathered so far (emitters, environment)
    r: Path  # reflection, mirror bounce or pass-through; thr carries F_r (tree weight)
    t: Path  # refraction at a dielectric interface; thr carries F_t
    R: jnp.ndarray  # probability of `r` when one branch is drawn (1 where no choice); the
    #                 Fresnel reflectance, or at translucent surfaces with frozen sampling
    #                 the frozen one (the branch weights carry the actual F_r, F_t)
    branch: jnp.ndarray  # a Fresnel choice happens here (dielectric or translucent)
    ev: Event  # the terminal event, weight = throughput on arrival
    ev_diffuse: jnp.ndarray  # the path ends here on a diffuse surface
    ev_translucent: jnp.ndarray  # the F_t part enters the BSSRDF here


def _empty_event(scene: Scene) -> Event:
    dt = scene.dtype
    M = layout(scene.structure).n_media
    return Event(jnp.asarray(0, jnp.int32), jnp.zeros(3, dt), jnp.zeros(3, dt), jnp.zeros(3, dt),
                 jnp.asarray(-1, jnp.int32), jnp.zeros(3, dt), jnp.zeros((M,), bool))


def interact(scene: Scene, table: _media.MediaTable, st: Path, hit=None) -> Interaction:
    """Intersect the path's ray (or take its `hit`) and apply the surface it meets (no
    randomness here)."""
    lay = layout(scene.structure)
    S = lay.n_slots
    max_depth = scene.settings.max_depth
    hit = _staging.hold(nearest_hit(scene, st.o, st.d, st.last, st.inward) if hit is None else hit)
    miss = hit.slot < 0
    is_light = hit.slot >= S
    L = st.L
    _, ext = _media.current(table, st.inside)
    if scene.has_environment:
        # escaping from inside an absorbing medium (a half-space) loses everything
        L = L + jnp.where(st.alive & miss, st.thr * jnp.where(ext > 0, 0.0, 1.0) * scene.environment.radiance, 0.0)
    if scene.sphere_lights.radius.shape[0]:
        li = jnp.clip(hit.slot - S, 0, scene.sphere_lights.radius.shape[0] - 1)
        t_l = jnp.where(is_light, hit.t, 0.0)  # a light inside a medium: Beer-Lambert up to it
        L = L + jnp.where(st.alive & is_light, st.thr * jnp.exp(-ext * t_l) * scene.sphere_lights.radiance[li], 0.0)
    surf = st.alive & ~miss & ~is_light
    s = jnp.clip(hit.slot, 0, max(S - 1, 0))
    t = jnp.where(surf, hit.t, 0.0)
    p = st.o + t * st.d
    n = slot_normal(scene, p, hit.slot, hit.part)
    thr = st.thr * jnp.exp(-ext * t)
    mtype = lookup(lay.mtype, s, -1)
    med = lookup(lay.medium, s, -1)
    cos_dn = dot(st.d, n)
    entering = cos_dn < 0
    n_face = jnp.where(entering, n, -n)  # towards the incident side
    iface = _media.is_interface(table, st.inside, med)
    n1, _ = _media.current(table, st.inside)
    ins2 = _media.toggled(st.inside, med)
    n2, _ = _media.current(table, ins2)
    R, cos_t, _ = dipole.fresnel_dielectric(jnp.abs(cos_dn), n2 / n1)
    # read by most fields of both children: computed once (`_staging.hold`)
    p, n, thr, cos_dn, R, cos_t, iface, ins2 = _staging.hold((p, n, thr, cos_dn, R, cos_t, iface, ins2))
    refl = _reflect(st.d, n)
    refr = _refract(st.d, n_face, n1 / n2, jnp.abs(cos_dn), cos_t)
    can_scatter = st.depth < max_depth
    passthrough = surf & (med >= 0) & ~iface
    is_diel = surf & ~passthrough & ((mtype == 2) | ((mtype == 3) & ~entering))
    is_tr = surf & ~passthrough & (mtype == 3) & entering
    if scene.structure.has_model("random_walk"):
        from ._random_walk import random_walk_slots

        # a random-walk medium's boundary is a smooth dielectric from both sides
        rw = lookup(random_walk_slots(scene.structure), s, False)
        is_diel = is_diel | (is_tr & rw)
        is_tr = is_tr & ~rw
    is_mirror = surf & (mtype == 1)
    is_diff = surf & (mtype == 0)
    passthrough, is_diel, is_tr, is_mirror, is_diff, surf = _staging.hold(
        (passthrough, is_diel, is_tr, is_mirror, is_diff, surf))

    # child r: pass-through, dielectric/translucent reflection, mirror bounce
    r_d = jnp.where(passthrough, st.d, refl)
    r_w = jnp.where(is_diel | is_tr, R, 1.0)
    if scene.structure.has("mirror"):
        nm = max(scene.mirror.reflectance.shape[0], 1)
        rho = row(scene.mirror.reflectance, jnp.clip(lookup(lay.mindex, s, 0), 0, nm - 1))
        r_w = jnp.where(is_mirror, rho, r_w * jnp.ones(3, thr.dtype))
    scatters = is_diel | is_tr | is_mirror
    r_alive = passthrough | (scatters & can_scatter)
    r = Path(o=p, d=r_d, thr=thr * r_w, inside=jnp.where(passthrough, ins2, st.inside), last=hit.slot,
             inward=dot(r_d, n) < 0, depth=st.depth + scatters, alive=r_alive, L=L)
    # child t: refraction through a dielectric interface
    t_alive = is_diel & can_scatter & (R < 1)
    tt = Path(o=p, d=refr, thr=thr * (1 - R), inside=ins2, last=hit.slot, inward=dot(refr, n) < 0,
              depth=st.depth + 1, alive=t_alive, L=jnp.zeros_like(L))
    kind = jnp.where(mtype == 0, 1, 2).astype(jnp.int32)
    ev = Event(kind, p, n, -st.d, hit.slot, thr, st.inside)
    R_choice = R
    if scene.frozen_sampling is not None and scene.structure.has("translucent"):
        # the reflect-or-enter choice at a translucent surface is sampling too: with frozen
        # sampling it follows the frozen ior, so the fixed-key image is smooth in the ior
        fz = scene.frozen_sampling
        mi = jnp.clip(lookup(lay.mindex, s, 0), 0, fz.ior.shape[0] - 1)
        sg = jax.lax.stop_gradient
        R_f, _, _ = dipole.fresnel_dielectric(jnp.abs(cos_dn), sg(row(fz.ior, mi) / n1))
        R_choice = jnp.where(is_tr, R_f, R)
    return Interaction(L, r, tt, jnp.where(is_diel | is_tr, R_choice, 1.0), is_diel | is_tr, ev, is_diff, is_tr)


def _random_step(scene: Scene, table: _media.MediaTable, st: Path, ev: Event, seed, pid, b):
    """One interaction of one path with a single branch drawn at the Fresnel choice."""
    sg = jax.lax.stop_gradient
    it = interact(scene, table, st)
    u = uniform(seed, pid, DIM_STEP + b, scene.dtype)
    take_r = ~it.branch | (u < it.R)
    w_r = jnp.where(it.branch, 1 / sg(jnp.where(it.R > 0, it.R, 1.0)), 1.0)
    w_t = 1 / sg(jnp.where(it.R < 1, 1 - it.R, 1.0))
    r = it.r._replace(thr=it.r.thr * w_r, L=it.L)
    t = it.t._replace(thr=it.t.thr * w_t, L=it.L)
    nxt = _pick(take_r, r, t)
    new_ev = it.ev_diffuse | (it.ev_translucent & ~take_r)
    ev_w = jnp.where(it.ev_translucent, it.ev.w * w_t, it.ev.w)
    return nxt, _pick(new_ev, it.ev._replace(w=ev_w), ev)


def trace_random(scene: Scene, table: _media.MediaTable, paths: Path, seed, pids):
    """A batch of paths (leading axis R), a single branch drawn at every Fresnel choice.
    Returns (L (R, 3), events (R,)).

    The bounce loop runs over the whole batch (a wavefront): once every path of the batch
    has ended, the remaining steps are skipped (`lax.cond` on a batch-wide flag, which
    keeps the loop a fixed-length `scan` and so differentiable in both modes).
    """
    R = pids.shape[0]
    evs = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (R, *x.shape)), _empty_event(scene))
    one = jax.vmap(lambda st, ev, pid, b: _random_step(scene, table, st, ev, seed, pid, b), in_axes=(0, 0, 0, None))
    carry = (paths, evs)
    if scene.structure.has_model("random_walk"):  # the walk through media, then the step
        from . import _random_walk

        carry = (paths, evs, _random_walk.empty_stats(scene, R))
        def one(st, ev, ws, pids, b):  # batched: the walks are compacted (`_random_walk.walk_batch`)
            return _random_walk.step_batch(scene, table, st, ev, ws, seed, pids, b, _random_step)

    def step(carry, b):
        return jax.lax.cond(jnp.any(carry[0].alive), lambda c: one(*c, pids, b), lambda c: c, carry), None

    carry, _ = _staging.scan(step, carry, jnp.arange(n_steps(scene)))
    return carry[0].L, carry[1], (carry[2] if len(carry) > 2 else None)


def trace_tree(scene: Scene, table: _media.MediaTable, path: Path):
    """The classic ray tree: both branches at every Fresnel choice, weighted by F_r and
    F_t (2^depth rays, no noise from the choice). Returns (L, events), the events batched
    over every node of the tree."""
    nodes = jax.tree_util.tree_map(lambda x: x[None], path._replace(L=jnp.zeros_like(path.L)))
    L = jnp.zeros(3, scene.dtype)
    events = []
    for _ in range(n_steps(scene)):
        it = jax.vmap(lambda st: interact(scene, table, st))(nodes)
        L = L + jnp.sum(it.L, axis=0)  # nodes enter with L = 0: this is what they gathered
        on = it.ev_diffuse | it.ev_translucent
        events.append(it.ev._replace(kind=jnp.where(on, it.ev.kind, 0)))
        zero = jnp.zeros_like(it.L)
        nodes = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), it.r._replace(L=zero), it.t._replace(L=zero))
    ev = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *events)
    return L, ev


def diffuse_albedo(scene: Scene, p, slot):
    lay = layout(scene.structure)
    S = lay.n_slots
    s = jnp.clip(slot, 0, max(S - 1, 0))
    nd = scene.diffuse.albedo.shape[0]
    mi = jnp.clip(lookup(lay.mindex, s, 0), 0, nd - 1)
    albedo = row(scene.diffuse.albedo, mi)
    if any(m.has_checker for m in scene.structure.materials if m.mtype == "diffuse"):
        size = row(scene.diffuse.checker_size, mi)
        kind = lookup(lay.kind, s, -1)
        kidx = lookup(lay.kind_index, s, 0)
        if lay.counts[1]:
            u, v = plane_uv(p, scene.planes, jnp.clip(kidx, 0, lay.counts[1] - 1))
            parity_plane = (jnp.floor(u / size) + jnp.floor(v / size)) % 2
        else:
            parity_plane = 0.0
        parity_solid = jnp.sum(jnp.floor(p / size)) % 2
        parity = jnp.where(kind == 1, parity_plane, parity_solid)
        flags = jnp.asarray([m.has_checker for m in scene.structure.materials if m.mtype == "diffuse"])
        use = row(flags, mi) & (parity != 0)
        albedo = jnp.where(use, row(scene.diffuse.checker_albedo, mi), albedo)
    return albedo


def shade_diffuse(scene: Scene, ev: Event, seed, pid):
    """Next-event estimation at a Lambertian surface; shadow rays blocked by any shape."""
    dt = scene.dtype
    K = n_random_lights(scene)
    u = uniform(seed, pid, DIM_EVENT + jnp.arange(2 * K), dt).reshape(K, 2)
    n_f = jnp.where(dot(ev.n, ev.wo) >= 0, ev.n, -ev.n)
    ls = sample_lights(scene, ev.p, n_f, u)
    if ls.wi.shape[0] == 0:
        return jnp.zeros(3, dt)
    cos = dot(ls.wi, n_f[None, :])
    inward = dot(ls.wi, ev.n[None, :]) < 0
    vis = jax.vmap(lambda w, dd, inw, li: visible(scene, ev.p, w, dd, ev.slot, inw, li))(ls.wi, ls.dist, inward, ls.light)
    E = jnp.sum(ls.li * (jnp.maximum(cos, 0) * vis)[:, None], axis=0)
    return diffuse_albedo(scene, ev.p, ev.slot) / jnp.pi * E


COMPONENTS = ("specular", "diffuse", "diffusion", "single")
"""The parts of the image that add up to it: light reaching the camera along specular
chains from emitters and the environment; next-event estimation at diffuse surfaces;
the dipole diffusion term; the single-scattering term."""
AOVS = ("normal", "depth", "shape", "fresnel", "irradiance") + COMPONENTS


def shade(scene: Scene, table, ev: Event, seed, pid) -> dict:
    """Radiance of a batch of terminal events (leading axis R) towards the camera, times
    their weights, by component; plus the irradiance arriving at the BSSRDF samples
    (unweighted). A term that no event of the batch needs is skipped."""
    R = pid.shape[0]
    z = jnp.zeros((R, 3), scene.dtype)
    out = {"diffuse": z, "diffusion": z, "single": z, "irradiance": z}
    if scene.structure.has("diffuse"):
        on = ev.kind == 1
        f = jax.vmap(lambda e, q: shade_diffuse(scene, e, seed, q))
        Ld = jax.lax.cond(jnp.any(on), lambda: f(ev, pid), lambda: z)
        out["diffuse"] = jnp.where(on[:, None], ev.w * Ld, 0.0)
    out.update(shade_bssrdf_events(scene, table, ev, seed, pid))
    return out


def shade_bssrdf_events(scene: Scene, table, ev: Event, seed, pid) -> dict:
    """The BSSRDF terms (diffusion, single, irradiance; each (R, 3)) of a batch of terminal
    events at translucent surfaces (kind 2), times their weights; nothing where the scene
    has no dipole or PBD material, and skipped when no event of the batch needs them."""
    z = jnp.zeros((pid.shape[0], 3), scene.dtype)
    if not scene.structure.has_bssrdf():
        return {}
    from ._bssrdf import shade_translucent

    on = ev.kind == 2
    f = jax.vmap(lambda e, q: shade_translucent(scene, table, e, seed, q))
    dd, ss, E = jax.lax.cond(jnp.any(on), lambda: f(ev, pid), lambda: (z, z, z))
    return dict(diffusion=jnp.where(on[:, None], ev.w * dd, 0.0), single=jnp.where(on[:, None], ev.w * ss, 0.0),
                irradiance=jnp.where(on[:, None], E, 0.0))


def radiance_components(scene: Scene, table, o, d, inside0, seed, pid) -> dict:
    """Every component of the radiance along a batch of camera rays d (R, 3) from o,
    each (R, 3)."""
    dt = scene.dtype
    R = d.shape[0]
    path = Path(jnp.broadcast_to(o, (R, 3)), d, jnp.ones((R, 3), dt), jnp.broadcast_to(inside0, (R, *inside0.shape)),
                jnp.full((R,), -1, jnp.int32), jnp.zeros((R,), bool), jnp.zeros((R,), jnp.int32),
                jnp.ones((R,), bool), jnp.zeros((R, 3), dt))
    if scene.settings.transport == "path":
        from ._path import path_components

        return path_components(scene, table, path, seed, pid)
    if scene.settings.branching == "tree":
        if scene.structure.has_model("random_walk"):
            raise ValueError('branching="tree" is not available with random-walk materials; use branching="random"')
        L, evs = jax.vmap(lambda p: trace_tree(scene, table, p))(path)
        n = evs.kind.shape[1]
        # each node draws its own light samples: node j uses path id pid * n + j
        pids = pid.astype(jnp.uint32)[:, None] * jnp.uint32(n) + jnp.arange(n, dtype=jnp.uint32)[None, :]
        flat = jax.tree_util.tree_map(lambda x: x.reshape(R * n, *x.shape[2:]), evs)
        parts = shade(scene, table, flat, seed, pids.reshape(-1))
        parts = {k: jnp.sum(v.reshape(R, n, 3), axis=1) for k, v in parts.items()}
    else:
        L, ev, walk = trace_random(scene, table, path, seed, pid)
        parts = shade(scene, table, ev, seed, pid)
        if walk is not None:  # random-walk counters: scattering events, walk iterations (one ray
            #                   query each), throughput the cap dropped
            parts.update(walk_events=walk.events.astype(dt)[:, None], walk_iterations=walk.iters.astype(dt)[:, None],
                         walk_capped=walk.capped)
    parts["specular"] = L
    return parts


def radiance(scene: Scene, table, o, d, inside0, seed, pid):
    """Radiance along a batch of camera rays (R, 3)."""
    parts = radiance_components(scene, table, o, d, inside0, seed, pid)
    return sum(parts[k] for k in COMPONENTS)


def first_hit_aovs(scene: Scene, table, o, d, inside0) -> dict:
    """Geometry of the first surface the camera ray meets: outward normal, distance,
    shape index in the scene file (-1: none) and Fresnel transmittance F_t there."""
    lay = layout(scene.structure)
    hit = nearest_hit(scene, o, d, jnp.asarray(-1, jnp.int32), jnp.asarray(False))
    S = lay.n_slots
    surf = (hit.slot >= 0) & (hit.slot < S)
    t = jnp.where(surf, hit.t, 0.0)
    p = o + t * d
    n = slot_normal(scene, p, hit.slot, hit.part)
    med = lookup(lay.medium, hit.slot, -1)
    n1, _ = _media.current(table, inside0)
    n2, _ = _media.current(table, _media.toggled(inside0, med))
    ft = 1 - dipole.fresnel_reflectance(jnp.abs(dot(d, n)), n2 / n1)
    shape = jnp.where(surf, lookup(lay.file_index, hit.slot, -1), -1)
    return {"normal": jnp.where(surf, n, 0.0), "depth": jnp.where(surf, t, 0.0)[None],
            "shape": shape.astype(scene.dtype)[None], "fresnel": jnp.where(surf & (med >= 0), ft, 0.0)[None]}


def pixel_jitter(scene: Scene, seed, pix, s):
    dt = scene.dtype
    spp = scene.settings.spp
    pid = pix * spp + s
    sampler = scene.settings.sampler
    if sampler == "cmj":
        return _staging.hold(cmj(s, spp, _staging.hold(hash3(seed, pix, 0x5EED)), dt))
    u0 = uniform(seed, pid, DIM_PIXEL, dt)
    u1 = uniform(seed, pid, DIM_PIXEL + 1, dt)
    if sampler == "stratified":
        return stratified(s, spp, u0, u1, dt)
    return u0, u1


@_staging.inlined
def _render_pixels(scene: Scene, seed, pixels, aovs: bool):
    """Mean radiance (or every AOV) of each pixel index in `pixels` (P,), over spp samples.
    The P * spp camera rays are traced as one batch, without nested jits (`_staging`),
    with the values that many fusions read held in memory (`_staging.hold`, on the seed)."""
    with _staging.holding(seed):
        return _pixels(scene, seed, pixels, aovs)


def _pixels(scene: Scene, seed, pixels, aovs: bool):
    cam = scene.camera
    spp = scene.settings.spp
    P = pixels.shape[0]
    table = _media.media_table(scene)
    inside0 = inside_media(scene, cam.eye)
    pix = jnp.repeat(pixels, spp)
    s = jnp.tile(jnp.arange(spp, dtype=jnp.uint32), P)
    jx, jy = jax.vmap(lambda q, k: pixel_jitter(scene, seed, q, k))(pix, s)
    row = (pix // cam.width).astype(scene.dtype)
    col = (pix % cam.width).astype(scene.dtype)
    d = jax.vmap(lambda r, c, x, y: camera_ray(cam, r, c, x, y))(row, col, jx, jy)
    pid = (pix * spp + s).astype(jnp.uint32)
    if aovs:
        out = radiance_components(scene, table, cam.eye, d, inside0, seed, pid)
        out.update(jax.vmap(lambda dd: first_hit_aovs(scene, table, cam.eye, dd, inside0))(d))
    else:
        out = radiance(scene, table, cam.eye, d, inside0, seed, pid)
    return jax.tree_util.tree_map(lambda x: jnp.mean(x.reshape(P, spp, *x.shape[1:]), axis=1), out)


# The automatic chunk size (RenderSettings.chunk_size None, "auto" in a scene file) bounds
# the ray queries of one chunk rather than its camera rays. Measured on the CPU (2 cores;
# docs/benchmarks.md "Chunk size", benchmarks/chunk_size.py), small chunks win for every
# scene, and the more work a ray carries the smaller the best chunk: glass_sphere (12
# queries per camera ray) is fastest at 128 rays and 3-4x slower at 4096-65536; the milk
# scenes (~820 queries per ray) are fastest at 16-64 rays, 1.4-1.7x faster there than at
# 256 and 2.3-3.9x faster than at 16384 (one chunk of those images). A chunk's bounce steps
# and shading terms are skipped once no path of the chunk needs them (`trace_random`,
# `shade`), which a small chunk of neighbouring pixels reaches early, and its buffers
# (XLA's temporaries: 0.2-2 kB per camera ray for glass, 50-150 kB for milk) stay in the
# caches. Other backends are not measured here: there the rule keeps the earlier default
# of 65536 rays, bounded so that a translucent chunk does not need gigabytes (milk_sphere:
# 1.6 GB at 65536 rays).
AUTO_CHUNK_QUERIES = {"cpu": 2**11}  # ray queries per chunk the automatic chunk aims at
AUTO_CHUNK_QUERIES_SPECULAR = {"cpu": 2**13}
"""... and in scenes without translucent materials (specular chains and diffuse surfaces):
since correlated multi-jittered sampling at a power of two spp stopped cycle-walking
(render/_sampling.py `_permute`), glass_sphere renders fastest at 256-1024 rays and 1.44x
slower at 128 (benchmarks/chunk_size.py, one device; on two, 1.30x Mitsuba's time at 512
against 1.62x at 128), and glass_of_water and glass are within 1.15x of their best from
32 to 1024 rays (docs/benchmarks.md "Chunk size")."""
AUTO_CHUNK_QUERIES_OTHER = 2**23  # on other backends (GPU, TPU): not measured
AUTO_CHUNK_MIN = 16  # camera rays
AUTO_CHUNK_MAX = 65536  # camera rays: the fixed default before the automatic one
AUTO_CHUNK_MIN_WALK = 64
"""Camera rays at least, in scenes with random-walk media under path transport: enough
for the walks' compaction to narrow the batch (`_random_walk.compaction_widths`: 64 then
8 lanes). A walk's iterations are not in `ray_queries_per_ray`, and the rule's 16 rays
leave the batch too narrow to compact; the glass of milk with path transport and the
random walk renders 1.9x faster at 64 rays than at 16, and slower again at 128
(benchmarks/random_walk_compaction.py; docs/benchmarks.md "Compaction of finished
walks")."""
AUTO_CHUNK_MIN_WALK_WHITTED = 4096
"""Camera rays at least, in scenes with random-walk media under Whitted transport and no
dipole or photon-beam material (whose shading wants small chunks). There the walks are
compacted in tiles of a few lanes, or by a pool of them where the walk estimates lights
(`_random_walk.auto_compaction`), and the longest walk of a chunk (hundreds of
iterations on milk_sphere, whose mean is about 20) costs a tile's iterations once per
chunk, so fewer, larger chunks pay it less often: milk_sphere and marble_scales render
2-3x faster at 4096 rays than with the narrowing batch at the rule's 128, and
next-event estimation in the walk 3x (docs/benchmarks.md "Compaction of finished
walks")."""


def ray_queries_per_event(scene: Scene) -> int:
    """Ray-scene intersection queries of one terminal event's shading (masked lanes
    included: the program is fixed-shape): one shadow ray per light sample at a diffuse
    hit; at a translucent hit sss_samples probe rays, each with a shadow ray per light
    sample, plus, with single scattering, one exit ray and an exit and a shadow ray per
    single-scattering sample and light sample."""
    s = scene.settings
    lights = scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
    K = lights + n_random_lights(scene)
    per_event = K if scene.structure.has("diffuse") else 0
    if scene.structure.has_bssrdf():
        N = s.sss_samples
        per_event += N * (1 + K)
        if any(m.single_scattering and m.model == "dipole" for m in scene.structure.materials if m.mtype == "translucent"):
            per_event += 1 + 2 * (s.single_samples or N) * K
    return per_event


def ray_queries_per_ray(scene: Scene) -> int:
    """Ray-scene intersection queries the fixed-shape program runs per camera ray (one
    path of a camera sample; with branching="tree", per leaf of its ray tree): a
    `nearest_hit` per path step and one terminal event (`ray_queries_per_event`)."""
    if scene.settings.transport == "path":
        from ._path import ray_queries_per_ray as path_queries

        return path_queries(scene)
    steps = 1 if scene.settings.branching == "tree" else n_steps(scene)  # a tree: ~one node per leaf
    return steps + ray_queries_per_event(scene)


def chunk_budget(scene: Scene, backend: str) -> int:
    """Ray queries per chunk that the automatic chunk size aims at on `backend`:
    AUTO_CHUNK_QUERIES, or AUTO_CHUNK_QUERIES_SPECULAR where the scene has no translucent
    material, or AUTO_CHUNK_QUERIES_OTHER on a backend neither lists."""
    table = AUTO_CHUNK_QUERIES if scene.structure.has("translucent") else AUTO_CHUNK_QUERIES_SPECULAR
    return table.get(backend, AUTO_CHUNK_QUERIES_OTHER)


def auto_chunk_size(scene: Scene, backend: str | None = None) -> int:
    """The chunk size (camera rays per chunk) used where the scene's chunk_size is "auto":
    the budget of ray queries per chunk (`chunk_budget` for `backend`, default
    `jax.default_backend()`) divided by `ray_queries_per_ray`, rounded down to a power of
    two and clamped to [AUTO_CHUNK_MIN, AUTO_CHUNK_MAX], and in scenes with random-walk
    media at least AUTO_CHUNK_MIN_WALK_WHITTED (Whitted transport, no dipole or
    photon-beam material) or AUTO_CHUNK_MIN_WALK (otherwise). On the CPU: glass_sphere
    512, glass_of_water 256, glass 128, every milk scene 16 (4096 with the random walk, 64
    with it under path transport); elsewhere: glass_sphere 65536, milk 8192."""
    backend = jax.default_backend() if backend is None else backend
    budget = chunk_budget(scene, backend)
    rays = max(1, budget // max(1, ray_queries_per_ray(scene)))
    least = AUTO_CHUNK_MIN
    if scene.structure.has_model("random_walk"):
        whitted = scene.settings.transport != "path" and not scene.structure.has_bssrdf()
        least = AUTO_CHUNK_MIN_WALK_WHITTED if whitted else AUTO_CHUNK_MIN_WALK
    return int(min(AUTO_CHUNK_MAX, max(least, 2 ** (rays.bit_length() - 1))))


def chunk_size(scene: Scene) -> int:
    """The scene's chunk size in camera rays: its chunk_size setting, or the automatic
    one (`auto_chunk_size`) where that is None."""
    c = scene.settings.chunk_size
    return auto_chunk_size(scene) if c is None else int(c)


def chunk_layout(scene: Scene, n_devices: int = 1) -> tuple[int, int]:
    """(pixels per chunk, number of chunks per device) for the scene's chunk size
    (camera rays per chunk, `chunk_size`), with the image's pixels spread evenly over
    the chunks that size needs (the last chunk's padding pixels cost as much as real
    ones: 24x24 pixels at 16 spp in chunks of 4096 rays are 3 chunks of 192 pixels, not
    of 256 with a third of the last one padding). The spread is over the whole image, so
    that one and two devices run chunks of the same width (the same program per chunk:
    the same image bit for bit) wherever the chunk is narrower than a device's share."""
    P_all = scene.camera.width * scene.camera.height
    P = math.ceil(P_all / n_devices)
    rays = scene.settings.spp * (2 ** n_steps(scene) if scene.settings.branching == "tree" else 1)
    ppc = max(1, min(P, chunk_size(scene) // rays))
    ppc = math.ceil(P_all / math.ceil(P_all / ppc))
    return ppc, math.ceil(P / ppc)


def _progress(i, n):
    from ._progress import report

    report(int(i) + 1, int(n))


TRACES = 0  # how many times `_render` was traced (tests assert no recompilation)

COMPILER_OPTIONS = {"cpu": {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 1,
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION",
}}
"""XLA options of the render program, per backend. On the CPU:

* XLA's older elemental fusion emitters instead of its MLIR fusion emitters: the same
  image (within float32 rounding; bit for bit in the benchmark's runs), XLA's compile CPU
  time 0.57x on milk_sphere, the same render time (docs/benchmarks.md "Compile time",
  `python benchmarks/compile_time.py`);
* LLVM's optimisation level 1 for the kernels (XLA's default is 2; the optimised HLO is
  the same, and LLVM's loop vectoriser still runs): XLA's compile CPU time 0.69-0.75x
  on the translucent scenes, the renders as fast (0.95-1.07x across the example scenes,
  milk_in_glass_sphere 0.68-0.70x), images within float32 rounding (docs/benchmarks.md
  "LLVM's optimisation level 1"; in float64 within rtol 1e-12 of level 2,
  `tests/test_shared_bodies.py`);
* XLA's default YNNPACK library calls for dots and convolutions, but not for reductions
  (`-reduce` of the default list): XLA hands the shading's sums over 3-vectors and samples
  to YNNPACK kernels otherwise, a library call and a thread-pool dispatch each; without
  them the translucent scenes render in 0.64-0.73x the time, images within float32
  rounding (docs/benchmarks.md "Reductions without YNNPACK", `python
  benchmarks/xla_options.py`).

A program that calls `render` inside its own `jax.jit` compiles with that jit's options:
pass `compiler_options()` to it."""


def compiler_options(backend: str | None = None) -> dict:
    """The XLA compiler options of the render program on `backend` (default
    `jax.default_backend()`), for ``jax.jit(..., compiler_options=...)``."""
    return dict(COMPILER_OPTIONS.get(jax.default_backend() if backend is None else backend, {}))


_JITS: dict = {}


def _render(scene: Scene, key, progress: bool, aovs: bool, n_devices: int):
    """`_render_program`, jitted: with the backend's `compiler_options` where this is the
    top-level computation (JAX takes compiler options there only), without them inside
    another transformation (`jax.grad`, an outer `jax.jit`: its options apply)."""
    nested = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((scene, key)))
    backend = None if nested else jax.default_backend()
    if backend not in _JITS:
        _JITS[backend] = eqx.filter_jit(_render_program, compiler_options=(compiler_options(backend) or None) if backend else None)
    try:
        return _JITS[backend](scene, key, progress, aovs, n_devices)
    except Exception as e:
        if backend is None:
            raise
        plain = _JITS.setdefault(None, eqx.filter_jit(_render_program))
        if "top-level" in str(e):  # inside a transformation that holds no tracer of ours
            return plain(scene, key, progress, aovs, n_devices)
        if "No such compile option" not in str(e) and "not a valid enum value" not in str(e):
            raise
        COMPILER_OPTIONS.pop(backend, None)  # an XLA without these options: compile without them
        _JITS[backend] = plain
        return plain(scene, key, progress, aovs, n_devices)


def _render_program(scene: Scene, key, progress: bool, aovs: bool, n_devices: int):
    global TRACES
    TRACES += 1
    from ._pbd import attach_tables

    scene = attach_tables(scene)  # tabulated profiles, once per render (none without PBD)
    seed = seed_from_key(key)
    W, H = scene.camera.width, scene.camera.height
    ppc, nchunks = chunk_layout(scene, n_devices)

    def block(scene, seed, pixels):
        """Render the (nchunks, ppc) pixel indices of one device, chunk by chunk."""

        every = max(1, nchunks // 100)  # a host callback costs ~0.4 ms: at most ~100 of them

        def chunk(args):
            i, pix = args
            out = _render_pixels(scene, seed, pix, aovs)
            if progress:
                tick = ((i + 1) % every == 0) | (i == nchunks - 1)
                jax.lax.cond(tick, lambda: jax.debug.callback(_progress, i, nchunks, ordered=False), lambda: None)
            return out

        return jax.lax.map(chunk, (jnp.arange(nchunks), pixels))  # the chunk loop: above _staging.inlined

    pixels = jnp.arange(n_devices * nchunks * ppc, dtype=jnp.uint32).reshape(n_devices * nchunks, ppc)
    if n_devices > 1:
        from jax.sharding import NamedSharding, PartitionSpec as P

        mesh = jax.make_mesh((n_devices,), ("pixels",), devices=jax.devices()[:n_devices],
                             axis_types=(jax.sharding.AxisType.Auto,))
        pixels = jax.lax.with_sharding_constraint(pixels, NamedSharding(mesh, P("pixels")))
        out = jax.shard_map(
            lambda sc, sd, px: block(sc, sd, px), mesh=mesh,
            in_specs=(P(), P(), P("pixels")), out_specs=P("pixels"), check_vma=False,
        )(scene, seed, pixels)
    else:
        out = block(scene, seed, pixels)
    return jax.tree_util.tree_map(lambda x: x.reshape(-1, x.shape[-1])[: W * H].reshape(H, W, x.shape[-1]), out)


def render(scene: Scene, key=None, *, progress: bool = False, aovs: bool = False, devices: int | None = None):
    """Render `scene` to a linear RGB image of shape (height, width, 3).

    `key` is a `jax.random` key (default: ``jax.random.key(scene.settings.seed)``); the
    image is a deterministic function of the scene and the key. Differentiable with
    `jax.grad` and `jax.jvp` with respect to every numeric leaf of `scene`. Compiles once
    per scene structure; changing numbers does not recompile.

    With ``aovs=True`` returns a dict of images instead: the components that add up to
    the image (`COMPONENTS`: specular, diffuse, diffusion, single) and the debugging
    views normal, depth, shape (file index of the first shape hit, -1 for none), fresnel
    (F_t at the first hit) and irradiance (arriving at the BSSRDF samples).

    ``devices``: how many of `jax.devices()` share the pixels; None (the default) uses
    every device JAX has, as the command line does. Each device renders a contiguous
    block of pixels; the image is the same as on one device. On a CPU, JAX has one device
    unless ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` is set before it starts
    (the command line sets it to the number of cores for `render` and `bench`).

    Raises ValueError when width * height * spp reaches 2^32 (path ids are 32-bit).
    Under several processes (`render.distributed.initialize`), None spreads the pixels
    over every process's devices and returns a global array: collect it with
    `render.distributed.gather`.
    """
    from ._blocks import resolve_devices
    from ._scene import check_path_ids

    check_path_ids(scene.camera.width, scene.camera.height, scene.settings.spp)
    if key is None:
        key = jax.random.key(scene.settings.seed)
    n = resolve_devices(devices)
    if jax.process_count() > 1 and n not in (1, len(jax.devices())):
        raise ValueError(f"with {jax.process_count()} processes, devices must be None (every process's devices, "
                         f"{len(jax.devices())}) or 1 (this process alone), got {devices}")
    return _render(scene, key, progress, aovs, n)
