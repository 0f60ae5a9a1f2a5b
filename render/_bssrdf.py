"""The translucent material: J01's dipole BSSRDF plus single scattering, on any shape.

At the point x_o where a camera path meets a translucent object (from outside),

    L_d(x_o, w_o) = F_t(x_o, w_o) / pi * integral_A R_d(|x_i - x_o|) E_t(x_i) dA(x_i),
    E_t(x_i)      = integral L_i(w) F_t(x_i, w) cos(theta) dw,

i.e. S_d = (1/pi) F_t R_d F_t (Jensen et al. 2001, eq. 4-5, the normalisation the tests
use). The points x_i are found with pbrt-v3's probe rays (``SeparableBSSRDF::Sample_Sp``):
an axis is chosen (normal 1/2, tangents 1/4 each), a radius is sampled from the dipole
profile of a channel chosen uniformly, and a segment of half-length sqrt(r_max^2 - r^2)
along the axis is intersected with the same shape; one of its hits is picked uniformly.
The pdf of x_i is the balance heuristic over the three axes and the three channels
(``Pdf_Sp``), so the estimate stays bounded for every channel, and it works on spheres,
planes and capped cylinders, across edges and caps.

Single scattering (J01 sec. 2.3, estimator 2 of the formula sheet): a distance s is
sampled along the refracted view ray (channel MIS over sigma_t e^(-sigma_t s)), each light
is connected through the point where the straight line towards it leaves the object,
and the light leg is attenuated over the refraction-corrected length s_i'.

Irradiance at x_i is shadowed; when the object sits inside glass, shadow rays pass the
dielectric interfaces weighted by their Fresnel transmittance. They are not refracted:
the straight direction is taken as the light's direction in the light's own medium, and
every interface on the way, the object's own boundary included, is evaluated at the
angle the refracted ray would have there (Snell's invariant n sin(theta) carried from
the light's medium, `_lights.snell_cos`): exact for a flat wall, an approximation
through curved glass (see `_lights.transmittance_to_light`).

Sampling uses stop-gradient coefficients for both the sample positions and their pdf
(rule (a), formula sheet sec. 3.4), so derivatives flow through R_d, S^(1) and F_t only.
Those coefficients are the material's current ones, or a frozen copy
(`Scene.with_frozen_sampling`), which makes a fixed-key render smooth in them.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

import dipole

from . import _media, _staging
from ._geometry import all_hits, dot, inside_media, layout, lookup, normalize, pick, row, slot_normal
from ._lights import beam_mask, n_random_lights, sample_lights, snell_cos, transmittance_to_light
from ._sampling import onb, uniform, unit_circle
from ._scene import Scene

DIM_BSSRDF = 2048
DIM_SINGLE = 2048 + 4096
DIM_BEAM = 1 << 19  # probe points on the beams' footprints: DIM_BEAM + 2 (N k + j)

_AXIS_P = (0.5, 0.25, 0.25)


def _slots(scene: Scene):
    """The translucent slots: the static values that a shading point's slot can take
    here (`pick`, `lookup` and `slot_normal` read only those)."""
    return tuple(int(s) for s in layout(scene.structure).translucent_slots)


def _material(scene: Scene, slot):
    lay = layout(scene.structure)
    tr = scene.translucent
    mi = jnp.clip(lookup(lay.mindex, slot, 0, _slots(scene)), 0, tr.ior.shape[0] - 1)
    return mi, row(tr.sigma_a, mi), row(tr.sigma_s, mi), row(tr.g, mi), row(tr.ior, mi), row(tr.mm_per_unit, mi)


def _sampling_coeffs(scene: Scene, mi, n_out):
    """(sigma_a, sigma_s, g, eta) that BSSRDF sampling draws from: the material's own, or
    the frozen copy (`Scene.with_frozen_sampling`); never differentiated."""
    tab = scene.frozen_sampling if scene.frozen_sampling is not None else scene.translucent
    sg = jax.lax.stop_gradient
    return sg(row(tab.sigma_a, mi)), sg(row(tab.sigma_s, mi)), sg(row(tab.g, mi)), sg(row(tab.ior, mi) / n_out)


def _outside_media(scene: Scene, p, slot):
    """Media around a point on the surface of `slot`, without the slot's own solid."""
    lay = layout(scene.structure)
    ins = inside_media(scene, p)
    if lay.n_media == 0:
        return ins
    med = lookup(lay.medium, slot, -1, _slots(scene))
    return ins & (jnp.arange(lay.n_media) != med)


def _light_transmittance(scene, table, p, wi, dist, slot, inside, light):
    """(transmittance (3,) from the light to p, index of the light's medium)."""
    if scene.structure.has("dielectric"):
        return transmittance_to_light(scene, table, p, wi, dist, slot, jnp.asarray(False), inside, light)
    from ._lights import visible

    n_light, _ = _media.current(table, inside)  # nothing on the way changes the medium
    vis = visible(scene, p, wi, dist, slot, jnp.asarray(False), light)
    return jnp.where(vis, 1.0, 0.0) * jnp.ones(3, p.dtype), n_light


def _entry_fresnel(cos_light, n_light, n_out, ior):
    """F_t of the object's boundary for light arriving along the straight shadow ray:
    evaluated at the angle the ray has in the medium outside (index n_out) when its
    direction in the light's medium (n_light) is the straight one (`snell_cos`)."""
    cos_out, exists = snell_cos(cos_light, n_light, n_out)
    return jnp.where(exists, dipole.fresnel_transmittance(cos_out, ior / n_out), 0.0)


def irradiance_in(scene: Scene, table, x, n, slot, ior, u, *, without_beams: bool = False):
    """E_t(x) (3,): irradiance at x on `slot` transmitted through its boundary. With
    `without_beams` the directional lights that are beams (finite `beam_radius`) are left
    out: `diffusion` estimates their part by sampling their footprint (`beam_irradiance_in`)."""
    ins = _outside_media(scene, x, slot)
    n_out, _ = _media.current(table, ins)
    ls = sample_lights(scene, x, n, u)
    if ls.wi.shape[0] == 0:
        return jnp.zeros(3, x.dtype)
    dl = scene.directional_lights
    if without_beams and dl.beam_radius is not None:
        n_p = scene.point_lights.position.shape[0]
        keep = jnp.ones(ls.wi.shape[0], x.dtype).at[n_p:n_p + dl.direction.shape[0]].set(
            jnp.where(jnp.isfinite(dl.beam_radius), 0.0, 1.0))
        ls = ls._replace(li=ls.li * keep[:, None])
    cos = dot(ls.wi, n[None, :])
    T, n_light = jax.vmap(lambda w, d, li: _light_transmittance(scene, table, x, w, d, slot, ins, li))(
        ls.wi, ls.dist, ls.light)
    ft = _entry_fresnel(jnp.maximum(cos, 0), n_light, n_out, ior)
    lit = (cos > 0)[:, None]
    return jnp.sum(jnp.where(lit, ls.li * (cos * ft)[:, None] * T, 0.0), axis=0)


def beam_irradiance_in(scene: Scene, table, x, n, slot, ior, k):
    """E_t(x) (3,) from directional light k alone (its beam mask included)."""
    dl = scene.directional_lights
    ins = _outside_media(scene, x, slot)
    n_out, _ = _media.current(table, ins)
    wi = -dl.direction[k]
    cos = dot(wi, n)
    T, n_light = _light_transmittance(scene, table, x, wi, jnp.asarray(jnp.inf, x.dtype), slot, ins, -1)
    ft = _entry_fresnel(jnp.maximum(cos, 0), n_light, n_out, ior)
    mask = beam_mask(dl, x)[k]
    return jnp.where(cos > 0, dl.irradiance[k] * mask * cos * ft * T, 0.0)


def beam_point(scene: Scene, slot, k, u):
    """A point on `slot`'s surface inside directional light k's beam, uniform in the beam's
    cross-section (radius rho = R sqrt(u0)): the first crossing of the line along the beam
    through that point of the cross-section. Returns (x_i, n_i, pdf per scene-unit area
    on the surface = |cos theta_i| / (pi R^2), valid)."""
    dl = scene.directional_lights
    d = dl.direction[k]
    R = jnp.where(jnp.isfinite(dl.beam_radius[k]), dl.beam_radius[k], 0.0)
    e1, e2 = onb(d)
    rho = R * jnp.sqrt(u[0])
    cp, sp = unit_circle(u[1])
    q = dl.beam_origin[k] + rho * (cp * e1 + sp * e2)
    t0, t1, p0, p1 = all_hits(scene, q, d)
    t0, t1, p0, p1 = (pick(a, slot, _slots(scene)) for a in (t0, t1, p0, p1))
    ok0 = jnp.isfinite(t0)
    t = jnp.where(ok0, t0, jnp.where(jnp.isfinite(t1), t1, 0.0))  # the entry (a plane has one root)
    part = jnp.where(ok0, p0, p1)
    x_i = q + t * d
    n_i = slot_normal(scene, x_i, slot, part, _slots(scene))
    cos_i = jnp.abs(dot(n_i, d))
    valid = (ok0 | jnp.isfinite(t1)) & (R > 0) & (cos_i > 0)
    area = jnp.pi * R * R
    pdf = jnp.where(valid, cos_i / jnp.where(area > 0, area, 1.0), 1.0)
    return x_i, n_i, pdf, valid


class RadiusSampler(NamedTuple):
    """How a model draws probe radii for one shading point (per channel, mm): `sample`
    (u0, u1) -> r (3,), `r_max` (3,), `pdf` r -> in-plane area density (3,) [1/mm^2]."""

    sample: Callable
    r_max: jnp.ndarray
    pdf: Callable


def dipole_sampler(coeffs_sg) -> RadiusSampler:
    smp = dipole.dipole_sampler(*coeffs_sg)  # once per shading point
    return RadiusSampler(lambda u0, u1: dipole.dipole_sample_radius_rows(u0, u1, smp), smp.r_max,
                         lambda r: dipole.dipole_radius_pdf_rows(r, smp))


def pbd_sampler(coeffs_sg, table) -> RadiusSampler:
    sa, ss, _, _ = coeffs_sg
    smp = dipole.pbd_sampler(sa, ss, table)  # once per shading point
    return RadiusSampler(lambda u0, u1: dipole.pbd_sample_radius_rows(u0, smp), smp.r_max / smp.sigma_t,
                         lambda r: dipole.pbd_radius_pdf_rows(r, smp))


def _pick_sampler(c, a: RadiusSampler, b: RadiusSampler) -> RadiusSampler:
    """`a` where c else `b` (both evaluated: a scene that mixes models)."""
    return RadiusSampler(lambda u0, u1: jnp.where(c, a.sample(u0, u1), b.sample(u0, u1)),
                         jnp.where(c, a.r_max, b.r_max), lambda r: jnp.where(c, a.pdf(r), b.pdf(r)))


def _probe(scene: Scene, x_o, n_o, slot, u, sampler: RadiusSampler, mm):
    """One probe-ray sample: (x_i, n_i, pdf of x_i per mm^2, valid)."""
    s_ax, t_ax = onb(n_o)
    a = u[0]
    vz = jnp.where(a < 0.5, n_o, jnp.where(a < 0.75, s_ax, t_ax))
    vx = jnp.where(a < 0.5, s_ax, jnp.where(a < 0.75, t_ax, n_o))
    vy = jnp.where(a < 0.5, t_ax, jnp.where(a < 0.75, n_o, s_ax))
    ch = jnp.clip(jnp.floor(u[1] * 3).astype(jnp.int32), 0, 2)
    r = sampler.sample(u[2], u[3])[ch]  # mm
    r_max = sampler.r_max[ch]
    h = jnp.sqrt(jnp.maximum(r_max * r_max - r * r, 0)) / mm  # scene units
    cp, sp = unit_circle(u[4])
    start = x_o + (r / mm) * (cp * vx + sp * vy) - h * vz
    # each read by many fusions below: computed once (`_staging.hold`)
    start, vz, vx, vy, h, r, r_max = _staging.hold((start, vz, vx, vy, h, r, r_max))
    t0, t1, p0, p1 = all_hits(scene, start, vz)
    t0, t1, p0, p1 = (pick(a, slot, _slots(scene)) for a in (t0, t1, p0, p1))
    ok0 = (t0 >= 0) & (t0 <= 2 * h)
    ok1 = (t1 >= 0) & (t1 <= 2 * h) & jnp.isfinite(t1)
    n_found = ok0.astype(x_o.dtype) + ok1.astype(x_o.dtype)
    take1 = jnp.where(ok0 & ok1, u[5] >= 0.5, ok1)
    t = jnp.where(take1, t1, t0)
    part = jnp.where(take1, p1, p0)
    t = jnp.where(jnp.isfinite(t), t, 0.0)
    x_i = start + t * vz
    n_i = slot_normal(scene, x_i, slot, part, _slots(scene))
    x_i, n_i, n_found = _staging.hold((x_i, n_i, n_found))
    d = (x_i - x_o) * mm
    axes = (n_o, s_ax, t_ax)

    def axis_pdf(axis):  # one traced body for the three axes
        along = dot(d, axis)
        r_a = jnp.sqrt(jnp.maximum(dot(d, d) - along * along, 0))
        return sampler.pdf(r_a)

    pcs = jax.vmap(axis_pdf)(jnp.stack(axes))
    pdf = 0.0
    for axis, pa, pc in zip(axes, _AXIS_P, pcs):
        pdf = pdf + pa * jnp.mean(pc) * jnp.abs(dot(n_i, axis))
    valid = (n_found > 0) & (r < r_max) & (pdf > 0)
    pdf = jnp.where(valid, pdf / jnp.where(n_found > 0, n_found, 1.0), 1.0)
    return x_i, n_i, pdf, valid


def _probe_density(x_o, n_o, x_i, n_i, sampler: RadiusSampler, mm):
    """The probe rays' density at x_i (per mm^2) before the division by the number of
    crossings of the probe segment, zero outside the r_max ball of every channel: the
    function the multiple-importance weights between probe points and beam points use
    (the same one in both strategies, so the weights sum to one; zero wherever probe
    rays cannot reach, so the beam points alone cover those)."""
    s_ax, t_ax = onb(n_o)
    d = (x_i - x_o) * mm
    dd = dot(d, d)
    near = dd < sampler.r_max * sampler.r_max  # (3,) per channel
    pdf = 0.0
    for axis, pa in zip((n_o, s_ax, t_ax), _AXIS_P):
        along = dot(d, axis)
        r_a = jnp.sqrt(jnp.maximum(dd - along * along, 0))
        pc = jnp.where(near, sampler.pdf(r_a), 0.0)
        pdf = pdf + pa * jnp.abs(dot(axis, n_i)) * jnp.mean(pc)
    return pdf


def diffusion(scene: Scene, table, ev, seed, pid):
    """F_t(x_o) / pi * integral R E_t dA, estimated with `sss_samples` probe points, with
    R the material's profile: J01's R_d, or for PBD its multiple-scattering part. Returns
    (that, the same integral of PBD's single-scattering profile (0 for the dipole), the
    mean transmitted irradiance E_t at the probe points), each (3,)."""
    dt = scene.dtype
    N = scene.settings.sss_samples
    K = n_random_lights(scene)
    mi, sa, ss, g, ior, mm = _material(scene, ev.slot)
    n_out, _ = _media.current(table, ev.inside)
    eta = ior / n_out
    cos_o = jnp.clip(dot(ev.wo, ev.n), 0, 1)
    ft_o = dipole.fresnel_transmittance(cos_o, eta)
    coeffs_sg = _sampling_coeffs(scene, mi, n_out)
    models = {m.model for m in scene.structure.materials if m.mtype == "translucent"}
    sampler = dipole_sampler(coeffs_sg) if "dipole" in models else None
    if "pbd" in models:
        from ._pbd import pbd_flags, tables_for

        tab_value, tab_sampling = tables_for(scene, mi, n_out)
        rows = dipole.pbd_rows(sa, ss, tab_value)  # once per shading point
        is_pbd = row(pbd_flags(scene), mi)
        sp = pbd_sampler(coeffs_sg, tab_sampling)
        sampler = sp if sampler is None else _pick_sampler(is_pbd, sp, sampler)
    dims = DIM_BSSRDF + jnp.arange(N * (6 + 2 * K))
    u = uniform(seed, pid, dims, dt).reshape(N, 6 + 2 * K)

    def prof(x_i):
        r = jnp.sqrt(dot(x_i - ev.p, x_i - ev.p)) * mm
        z = jnp.zeros(3, dt)
        rd, rs = (dipole.profile(r, sa, ss, g, eta), z) if "dipole" in models else (z, z)  # 1/mm^2
        if "pbd" in models:
            ms_p, ss_p = dipole.pbd_profile_rows(r, rows)
            rd, rs = jnp.where(is_pbd, ms_p, rd), jnp.where(is_pbd, ss_p, rs)
        return rd, rs

    dl = scene.directional_lights
    beams = dl.beam_radius is not None

    if beams:
        nb = dl.direction.shape[0]
        finite = jnp.isfinite(dl.beam_radius)
        r_b = jnp.where(finite, dl.beam_radius, 0.0)

        def beam_density(x_i, n_i):
            """(nb,) the beam points' density at x_i per mm^2 (`beam_point`)."""
            cos_b = jnp.abs(dot(dl.direction, n_i))
            area = jnp.pi * r_b * r_b * (mm * mm)
            return jnp.where(finite & (area > 0), beam_mask(dl, x_i) * cos_b / jnp.where(area > 0, area, 1.0), 0.0)

        def beams_at(x_i, n_i, p_probe):
            """Irradiance from the beams at a probe point, each weighted by the balance heuristic."""
            pb = beam_density(x_i, n_i)
            Eb = jax.vmap(lambda k: beam_irradiance_in(scene, table, x_i, n_i, ev.slot, ior, k))(jnp.arange(nb))
            wb = jnp.where(p_probe > 0, p_probe / jnp.where(p_probe + pb > 0, p_probe + pb, 1.0), 0.0)
            return jnp.sum(jnp.where(finite, wb, 0.0)[:, None] * Eb, axis=0)

    def one(uj):
        x_i, n_i, pdf, valid = _probe(scene, ev.p, ev.n, ev.slot, uj[:6], sampler, mm)
        rd, rs = prof(x_i)
        E = irradiance_in(scene, table, x_i, n_i, ev.slot, ior, uj[6:].reshape(K, 2), without_beams=beams)
        if beams:
            E = E + beams_at(x_i, n_i, _probe_density(ev.p, ev.n, x_i, n_i, sampler, mm))
        w = jnp.where(valid, E / pdf, 0.0)
        return rd * w, rs * w, jnp.where(valid, E, 0.0), valid

    est, est_s, E, valid = jax.vmap(one)(u)
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    est, est_s = jnp.mean(est, axis=0), jnp.mean(est_s, axis=0)
    if beams:
        # a beam lights only its footprint: its part of the integral is estimated by
        # multiple importance sampling (balance heuristic) of the probe points and of
        # points sampled in the footprint (uniform in the beam's cross-section); the
        # probe points alone would rarely land in a narrow beam far from x_o, the beam
        # points alone resolve the profile's peak at r = 0 poorly inside a wide beam
        ub = uniform(seed, pid, DIM_BEAM + jnp.arange(nb * N * 2), dt).reshape(nb, N, 2)

        def one_beam(k, uk):
            x_i, n_i, _, valid = beam_point(scene, ev.slot, k, uk)
            rd, rs = prof(x_i)
            Eb = beam_irradiance_in(scene, table, x_i, n_i, ev.slot, ior, k)
            pb = beam_density(x_i, n_i)[k]
            pp = _probe_density(ev.p, ev.n, x_i, n_i, sampler, mm)
            w = jnp.where(valid & (pb > 0), Eb / jnp.where(pb > 0, pb + pp, 1.0), 0.0)  # (pb / (pb + pp)) Eb / pb
            return rd * w, rs * w

        eb, eb_s = jax.vmap(lambda k, uu: jax.vmap(lambda x: one_beam(k, x))(uu))(jnp.arange(nb), ub)
        est = est + jnp.sum(jnp.mean(eb, axis=1), axis=0)
        est_s = est_s + jnp.sum(jnp.mean(eb_s, axis=1), axis=0)
    scale = ft_o / jnp.pi
    return scale * est, scale * est_s, jnp.sum(E, axis=0) / n_valid


def single(scene: Scene, table, ev, seed, pid):
    """J01 single scattering S^(1) along the refracted view ray, `single_samples` samples
    (default `sss_samples`).

    Each leg has its own boundary: the view leg leaves through x_o into the medium the
    camera path arrived in (eta_o = ior / n_out, at the path's true angle, F_t(cos_o,
    eta_o)); the light leg enters at x_i from the medium around x_i (index n_i), its
    angles following from the straight shadow ray (`_lights.snell_cos`).

    The radiance factor. Radiance is not rescaled by n^2 at interfaces: what a path
    carries is the basic radiance B = L / n^2, which is conserved along a ray up to
    Fresnel and absorption, in the units of the medium the lights are in (their own
    radiance; for lights in air B = L there, and the camera reads B). Single scattering
    inside the object (index n_m = ior), written in B (divide the radiative transfer
    equation by n_m^2, which is constant inside), is

        B_m(x_o, -w_t) = int ds sigma_s e^(-sigma_t s) int p(w' . -w_t) B_in(w') dw',

    w' the refracted light direction inside, B_in = F_t,i T B_light (the light's B,
    times the interfaces on the way). The light is sampled per solid angle dw of its
    direction in its own medium (index n_l): the straight shadow direction. Across
    parallel interfaces n^2 cos(theta) dw is the same in every layer (etendue), so
    dw' = (n_l / n_m)^2 cos_i / cos_t dw, with cos_i the light's cosine in its medium and
    cos_t the refracted one inside. The estimator therefore carries

        (n_l / n_m)^2 cos_i / cos_t  [= cos_i / (cos_t ior^2) for lights in air],

    and leaving through x_o multiplies by F_t,o only: B passes the boundary, and the
    camera path carries it on. The n^2 of the media around the object (glass at x_i
    and x_o) cancel. (Writing the factor as (n_out / ior)^2 at x_o instead gives the
    physical radiance L in the glass around x_o, n_glass^2 B, which the path then hands
    unchanged to a camera in air: 2.25x too bright for milk inside glass.) For an object
    in air both forms agree.
    """
    dt = scene.dtype
    lay = layout(scene.structure)
    N = scene.settings.single_samples or scene.settings.sss_samples
    K = n_random_lights(scene)
    mi, sa, ss, g, ior, mm = _material(scene, ev.slot)
    n_out, _ = _media.current(table, ev.inside)
    eta = ior / n_out  # the view leg's boundary (the camera path arrives refracted)
    cos_o = jnp.clip(dot(ev.wo, ev.n), 0, 1)
    _, cos_t, _ = dipole.fresnel_dielectric(cos_o, eta)
    ft_o = dipole.fresnel_transmittance(cos_o, eta)
    w_t = normalize(-ev.wo / eta + (cos_o / eta - cos_t) * ev.n)  # refracted view ray, inwards
    w_t, ft_o = _staging.hold((w_t, ft_o))
    sigma_t = sa + ss
    sa_sg, ss_sg, _, _ = _sampling_coeffs(scene, mi, n_out)
    st_sg = sa_sg + ss_sg
    # how far the refracted view ray runs inside before leaving the object
    t0v, t1v, _, _ = all_hits(scene, ev.p, w_t)
    t1v = pick(t1v, ev.slot, _slots(scene))
    t_view = jnp.where(t1v > 0, t1v, 0.0)
    dims = DIM_SINGLE + jnp.arange(N * (2 + 2 * K))
    u = uniform(seed, pid, dims, dt).reshape(N, 2 + 2 * K)
    flags = jnp.asarray([m.single_scattering for m in scene.structure.materials if m.mtype == "translucent"])

    def one(uj):
        ch = jnp.clip(jnp.floor(uj[0] * 3).astype(jnp.int32), 0, 2)
        s_o = dipole.sample_scatter_distance(uj[1], st_sg[ch])  # mm
        pdf_s = jnp.mean(dipole.scatter_distance_pdf(s_o, st_sg))
        inside = s_o / mm < t_view
        x = ev.p + (jnp.where(inside, s_o, 0.0) / mm) * w_t
        x, s_o, pdf_s = _staging.hold((x, s_o, pdf_s))
        ls = sample_lights(scene, x, w_t, uj[2:].reshape(K, 2), env="sphere")
        if ls.wi.shape[0] == 0:
            return jnp.zeros(3, dt)

        def light(wl, dist, li, lid):
            t0, t1, p0, p1 = all_hits(scene, x, wl)
            # x is inside: the line leaves the solid at its first positive root (the far
            # root of a sphere or cylinder, the only root of a half-space); a direction
            # that never leaves a half-space gets no light
            t0k, t1k = pick(t0, ev.slot, _slots(scene)), pick(t1, ev.slot, _slots(scene))
            use0 = t0k > 0
            t_raw = jnp.where(use0, t0k, t1k)
            leaves = jnp.isfinite(t_raw) & (t_raw > 0)
            t_ex = jnp.where(leaves, t_raw, 0.0)
            x_i = x + t_ex * wl
            part = jnp.where(use0, pick(p0, ev.slot, _slots(scene)), pick(p1, ev.slot, _slots(scene)))
            n_i = slot_normal(scene, x_i, ev.slot, part, _slots(scene))
            cos_i = jnp.clip(dot(wl, n_i), 0, 1)  # the straight ray: the light's own direction
            x_i, n_i, cos_i, t_ex, leaves = _staging.hold((x_i, n_i, cos_i, t_ex, leaves))
            ins_i = _outside_media(scene, x_i, ev.slot)
            n_out_i, _ = _media.current(table, ins_i)
            T, n_l = _light_transmittance(scene, table, x_i, wl, dist - t_ex, ev.slot, ins_i, lid)
            eta_l = ior / n_l
            cos_ti, enters = snell_cos(cos_i, n_l, ior)  # the refracted light inside
            w_in = normalize(-wl / eta_l + (cos_i / eta_l - cos_ti) * n_i)  # refracted light, inwards
            cos_phase = dot(w_in, -w_t)
            ft_i = _entry_fresnel(cos_i, n_l, n_out_i, ior)
            s_i = dipole.refracted_exit_distance(t_ex * mm, cos_i, eta_l)  # s_i' = depth / cos_ti
            f = ss * jnp.exp(-sigma_t * (s_o + s_i)) * ft_o * ft_i * dipole.henyey_greenstein(cos_phase, g)
            # radiance transport: dw' = (n_l / ior)^2 cos_i / cos_ti dw (see the docstring)
            ok = enters & (cos_ti > 0)
            f = f * jnp.where(ok, cos_i / jnp.where(ok, cos_ti, 1.0), 0.0) / (eta_l * eta_l)
            return jnp.where(leaves & (cos_i > 0), f * li * T, 0.0)

        L = jnp.sum(jax.vmap(light)(ls.wi, ls.dist, ls.li, ls.light), axis=0)
        return jnp.where(inside, L / pdf_s, 0.0)

    est = jnp.mean(jax.vmap(one)(u), axis=0)
    return jnp.where(row(flags, mi), est, 0.0)


def shade_translucent(scene: Scene, table, ev, seed, pid):
    """(diffusion, single scattering, mean irradiance at the probe points), each (3,):
    the radiance leaving a translucent surface towards the camera without the specular
    reflection (which the path follows itself)."""
    dd, ss, E = diffusion(scene, table, ev, seed, pid)  # ss: PBD's tabulated single scattering
    mats = [m for m in scene.structure.materials if m.mtype == "translucent"]
    mi = _material(scene, ev.slot)[0]
    if any(m.model == "pbd" for m in mats):
        ss = jnp.where(row(jnp.asarray([m.single_scattering for m in mats]), mi), ss, 0.0)
    if any(m.single_scattering and m.model == "dipole" for m in mats):
        j01 = single(scene, table, ev, seed, pid)
        ss = jnp.where(row(jnp.asarray([m.model == "dipole" for m in mats]), mi), j01, ss)
    return dd, ss, E
