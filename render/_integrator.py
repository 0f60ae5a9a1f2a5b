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

from . import _media
from ._camera import camera_ray
from ._geometry import dot, inside_media, layout, nearest_hit, normalize, plane_uv, slot_normal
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
    return scene.settings.max_depth + 1 + layout(scene.structure).n_media


def _reflect(d, n):
    return d - 2 * dot(d, n) * n


def _refract(d, n_facing, eta_rel, cos_i, cos_t):
    """Refracted direction; n_facing points to the incident side, eta_rel = n1 / n2."""
    return normalize(eta_rel * d + (eta_rel * cos_i - cos_t) * n_facing)


def _pick(c, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def trace_specular(scene: Scene, table: _media.MediaTable, path: Path, seed, pid):
    """Follow the specular chain of one camera path; return (radiance, terminal event)."""
    lay = layout(scene.structure)
    S = lay.n_slots
    mtype_of = jnp.asarray(lay.mtype)
    mindex_of = jnp.asarray(lay.mindex)
    medium_of = jnp.asarray(lay.medium)
    max_depth = scene.settings.max_depth
    M = lay.n_media
    dt = scene.dtype
    ev0 = Event(jnp.asarray(0, jnp.int32), jnp.zeros(3, dt), jnp.zeros(3, dt), jnp.zeros(3, dt),
                jnp.asarray(-1, jnp.int32), jnp.zeros(3, dt), jnp.zeros((M,), bool))
    has_tr = scene.structure.has("translucent")
    has_mirror = scene.structure.has("mirror")
    sg = jax.lax.stop_gradient

    def step(carry, b):
        st, ev = carry
        hit = nearest_hit(scene, st.o, st.d, st.last, st.inward)
        miss = hit.slot < 0
        is_light = hit.slot >= S
        L = st.L
        if scene.has_environment:
            L = L + jnp.where(st.alive & miss, st.thr * scene.environment.radiance, 0.0)
        if scene.sphere_lights.radius.shape[0]:
            li = jnp.clip(hit.slot - S, 0, scene.sphere_lights.radius.shape[0] - 1)
            L = L + jnp.where(st.alive & is_light, st.thr * scene.sphere_lights.radiance[li], 0.0)
        surf = st.alive & ~miss & ~is_light
        s = jnp.clip(hit.slot, 0, max(S - 1, 0))
        t = jnp.where(surf, hit.t, 0.0)
        p = st.o + t * st.d
        n = slot_normal(scene, p, hit.slot, hit.part)
        _, ext = _media.current(table, st.inside)
        thr = st.thr * jnp.exp(-ext * t)
        mtype = mtype_of[s]
        med = medium_of[s]
        cos_dn = dot(st.d, n)
        entering = cos_dn < 0
        n_face = jnp.where(entering, n, -n)  # towards the incident side
        c = jnp.abs(cos_dn)
        iface = _media.is_interface(table, st.inside, med)
        n1, _ = _media.current(table, st.inside)
        ins2 = _media.toggled(st.inside, med)
        n2, _ = _media.current(table, ins2)
        R, cos_t, _ = dipole.fresnel_dielectric(c, n2 / n1)
        refl = _reflect(st.d, n)
        refr = _refract(st.d, n_face, n1 / n2, c, cos_t)
        u = uniform(seed, pid, DIM_STEP + b, dt)
        can_scatter = st.depth < max_depth

        is_diel = (mtype == 2) | ((mtype == 3) & ~entering)  # translucent seen from inside
        is_tr = (mtype == 3) & entering
        passthrough = (med >= 0) & ~iface
        # dielectric interface: Fresnel-chosen branch
        choose_r = u < R
        R_w = R / sg(jnp.where(R > 0, R, 1.0))
        T_w = (1 - R) / sg(jnp.where(R < 1, 1 - R, 1.0))
        d_diel = jnp.where(choose_r, refl, refr)
        w_diel = jnp.where(choose_r, R_w, T_w)
        ins_diel = jnp.where(choose_r, st.inside, ins2)
        # default: pass through
        new_d, new_thr, new_ins = st.d, thr, jnp.where(passthrough, ins2, st.inside)
        alive = surf
        depth = st.depth
        scat_diel = surf & ~passthrough & is_diel
        new_d = jnp.where(scat_diel, d_diel, new_d)
        new_thr = jnp.where(scat_diel, thr * w_diel, new_thr)
        new_ins = jnp.where(scat_diel, ins_diel, new_ins)
        alive = jnp.where(scat_diel, can_scatter, alive)
        depth = depth + scat_diel
        if has_mirror:
            is_mirror = surf & (mtype == 1)
            refl_mirror = scene.mirror.reflectance[jnp.clip(mindex_of[s], 0, scene.mirror.reflectance.shape[0] - 1)]
            new_d = jnp.where(is_mirror, refl, new_d)
            new_thr = jnp.where(is_mirror, thr * refl_mirror, new_thr)
            alive = jnp.where(is_mirror, can_scatter & alive, alive)
            depth = depth + is_mirror
        # diffuse: terminal event
        is_diff = surf & (mtype == 0)
        new_event = is_diff
        ev_w = thr
        alive = jnp.where(is_diff, False, alive)
        if has_tr:
            tr = surf & ~passthrough & is_tr
            # n1 is outside, n2 the translucent index (the mask is toggled into it)
            tr_reflect = tr & choose_r & can_scatter
            tr_event = tr & ~choose_r
            new_d = jnp.where(tr_reflect, refl, new_d)
            new_thr = jnp.where(tr_reflect, thr * R_w, new_thr)
            new_ins = jnp.where(tr, st.inside, new_ins)
            alive = jnp.where(tr, tr_reflect, alive)
            depth = depth + tr_reflect
            new_event = new_event | tr_event
            ev_w = jnp.where(tr_event, thr / sg(jnp.where(R < 1, 1 - R, 1.0)), ev_w)
        kind = jnp.where(mtype == 0, 1, 2).astype(jnp.int32)
        ev_new = Event(kind, p, n, -st.d, hit.slot, ev_w, st.inside)
        ev = _pick(new_event, ev_new, ev)
        new_inward = dot(new_d, n) < 0
        st = Path(
            o=jnp.where(surf, p, st.o), d=new_d, thr=new_thr, inside=new_ins,
            last=jnp.where(surf, hit.slot, st.last), inward=jnp.where(surf, new_inward, st.inward),
            depth=depth, alive=alive & surf, L=L,
        )
        return (st, ev), None

    (st, ev), _ = jax.lax.scan(step, (path, ev0), jnp.arange(n_steps(scene)))
    return st.L, ev


def diffuse_albedo(scene: Scene, p, slot):
    lay = layout(scene.structure)
    S = lay.n_slots
    s = jnp.clip(slot, 0, max(S - 1, 0))
    nd = scene.diffuse.albedo.shape[0]
    mi = jnp.clip(jnp.asarray(lay.mindex)[s], 0, nd - 1)
    albedo = scene.diffuse.albedo[mi]
    if any(m.has_checker for m in scene.structure.materials if m.mtype == "diffuse"):
        size = scene.diffuse.checker_size[mi]
        kind = jnp.asarray(lay.kind)[s]
        kidx = jnp.asarray(lay.kind_index)[s]
        if lay.counts[1]:
            u, v = plane_uv(p, scene.planes, jnp.clip(kidx, 0, lay.counts[1] - 1))
            parity_plane = (jnp.floor(u / size) + jnp.floor(v / size)) % 2
        else:
            parity_plane = 0.0
        parity_solid = jnp.sum(jnp.floor(p / size)) % 2
        parity = jnp.where(kind == 1, parity_plane, parity_solid)
        flags = jnp.asarray([m.has_checker for m in scene.structure.materials if m.mtype == "diffuse"])
        use = flags[mi] & (parity != 0)
        albedo = jnp.where(use, scene.diffuse.checker_albedo[mi], albedo)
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


def radiance(scene: Scene, table, o, d, inside0, seed, pid):
    """Radiance along one camera ray (3,)."""
    dt = scene.dtype
    path = Path(o, d, jnp.ones(3, dt), inside0, jnp.asarray(-1, jnp.int32), jnp.asarray(False),
                jnp.asarray(0, jnp.int32), jnp.asarray(True), jnp.zeros(3, dt))
    L, ev = trace_specular(scene, table, path, seed, pid)
    if scene.structure.has("diffuse"):
        Ld = shade_diffuse(scene, ev, seed, pid)
        L = L + jnp.where(ev.kind == 1, ev.w * Ld, 0.0)
    if scene.structure.has("translucent"):
        from ._bssrdf import shade_translucent

        Lt = shade_translucent(scene, table, ev, seed, pid)
        L = L + jnp.where(ev.kind == 2, ev.w * Lt, 0.0)
    return L


def pixel_jitter(scene: Scene, seed, pix, s):
    dt = scene.dtype
    spp = scene.settings.spp
    pid = pix * spp + s
    sampler = scene.settings.sampler
    if sampler == "cmj":
        return cmj(s, spp, hash3(seed, pix, 0x5EED), dt)
    u0 = uniform(seed, pid, DIM_PIXEL, dt)
    u1 = uniform(seed, pid, DIM_PIXEL + 1, dt)
    if sampler == "stratified":
        return stratified(s, spp, u0, u1, dt)
    return u0, u1


def _render_pixels(scene: Scene, seed, pixels):
    """Mean radiance of each pixel index in `pixels` (P,), over spp samples."""
    cam = scene.camera
    spp = scene.settings.spp
    table = _media.media_table(scene)
    inside0 = inside_media(scene, cam.eye)

    def sample(pix, s):
        jx, jy = pixel_jitter(scene, seed, pix, s)
        row = (pix // cam.width).astype(scene.dtype)
        col = (pix % cam.width).astype(scene.dtype)
        d = camera_ray(cam, row, col, jx, jy)
        return radiance(scene, table, cam.eye, d, inside0, seed, (pix * spp + s).astype(jnp.uint32))

    def pixel(pix):
        return jnp.mean(jax.vmap(lambda s: sample(pix, s))(jnp.arange(spp, dtype=jnp.uint32)), axis=0)

    return jax.vmap(pixel)(pixels)


def chunk_layout(scene: Scene) -> tuple[int, int]:
    """(pixels per chunk, number of chunks) for the scene's chunk_size (camera rays)."""
    P = scene.camera.width * scene.camera.height
    ppc = max(1, min(P, scene.settings.chunk_size // scene.settings.spp))
    return ppc, math.ceil(P / ppc)


def _progress(i, n):
    from ._progress import report

    report(int(i) + 1, int(n))


@eqx.filter_jit
def _render(scene: Scene, key, progress: bool):
    seed = seed_from_key(key)
    W, H = scene.camera.width, scene.camera.height
    ppc, nchunks = chunk_layout(scene)
    pixels = jnp.arange(nchunks * ppc, dtype=jnp.uint32).reshape(nchunks, ppc)

    def chunk(args):
        i, pix = args
        out = _render_pixels(scene, seed, pix)
        if progress:
            jax.debug.callback(_progress, i, nchunks, ordered=False)
        return out

    img = jax.lax.map(chunk, (jnp.arange(nchunks), pixels))
    return img.reshape(-1, 3)[: W * H].reshape(H, W, 3)


def render(scene: Scene, key=None, *, progress: bool = False) -> jax.Array:
    """Render `scene` to a linear RGB image of shape (height, width, 3).

    `key` is a `jax.random` key (default: ``jax.random.key(scene.settings.seed)``); the
    image is a deterministic function of the scene and the key. Differentiable with
    `jax.grad` and `jax.jvp` with respect to every numeric leaf of `scene`. Compiles once
    per scene structure; changing numbers does not recompile.
    """
    if key is None:
        key = jax.random.key(scene.settings.seed)
    return _render(scene, key, progress)
