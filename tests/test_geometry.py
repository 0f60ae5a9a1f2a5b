"""Property tests for the analytic ray/shape intersection in render/_geometry.py.

Every case is seeded (numpy RandomState(i), as pbrt's shapes_test.cpp uses RNG rng(i)).
References are computed here in float64 numpy from the *stored* (dtype-rounded) shape
parameters and ray values, with formulas independent of the library's: signed distance
functions for "on the surface", and the slab method for capped cylinders.

Tolerances: a hit point p (computed in the scene dtype, as the renderer does) must lie
within RTOL * max(|p|, size) of the surface, RTOL = 1e-5 in float32 and 1e-12 in float64
(about 100 and 10^4 ulps of the coordinates).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _geometry as geo
from render._scene import Cylinders, Planes, Spheres

DTYPES = [jnp.float32, jnp.float64]
RTOL = {jnp.float32: 1e-5, jnp.float64: 1e-12}
EPS = {jnp.float32: float(np.finfo(np.float32).eps), jnp.float64: float(np.finfo(np.float64).eps)}
N_RAYS = 48


def need(dtype):
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs jax x64 (enabled by tests/conftest.py)")


def f64(x):
    return np.asarray(x, np.float64)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rand_dirs(rng, n):
    return unit(rng.normal(size=(n, 3)))


def in_ball(rng, n):
    v = rand_dirs(rng, n)
    return v * rng.uniform(0, 1, size=(n, 1)) ** (1 / 3)


def perp_basis(a):
    """Two unit vectors orthogonal to unit a (and each other)."""
    helper = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = unit(np.cross(a, helper))
    return e1, np.cross(a, e1)


# -- float64 references ----------------------------------------------------------------
def sdf_sphere(p, c, r):
    return np.linalg.norm(p - c, axis=-1) - r


def sdf_plane(p, pt, n):
    return (p - pt) @ n


def cyl_coords(p, base, axis):
    rel = p - base
    z = rel @ axis
    rho = np.linalg.norm(rel - z[..., None] * axis, axis=-1)
    return z, rho


def sdf_cylinder(p, base, axis, r, h):
    z, rho = cyl_coords(p, base, axis)
    dr = rho - r
    dz = np.maximum(-z, z - h)
    outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
    inside = np.minimum(np.maximum(dr, dz), 0)
    return outside + inside


def ref_sphere(o, d, c, r):
    """(t0, t1) of the line o + t d, d unit, or (inf, inf)."""
    f = o - c
    b = f @ d
    perp = f - b * d
    disc = r * r - perp @ perp
    if disc < 0:
        return np.inf, np.inf
    sq = np.sqrt(disc)
    return -b - sq, -b + sq


def ref_plane(o, d, pt, n):
    den = n @ d
    if den == 0:
        return np.inf, np.inf
    return ((pt - o) @ n) / den, np.inf


def ref_cylinder(o, d, base, axis, r, h):
    """Slab method: the line's interval inside the infinite cylinder meets the interval
    between the cap planes."""
    rel = o - base
    oz, dz = rel @ axis, d @ axis
    op, dp = rel - oz * axis, d - dz * axis
    if dz != 0:
        lo, hi = sorted(((0 - oz) / dz, (h - oz) / dz))
    elif 0 <= oz <= h:
        lo, hi = -np.inf, np.inf
    else:
        return np.inf, np.inf
    A, B, C = dp @ dp, op @ dp, op @ op - r * r
    if A == 0:
        if C > 0:
            return np.inf, np.inf
        s0, s1 = -np.inf, np.inf
    else:
        disc = B * B - A * C
        if disc < 0:
            return np.inf, np.inf
        s0, s1 = (-B - np.sqrt(disc)) / A, (-B + np.sqrt(disc)) / A
    t0, t1 = max(lo, s0), min(hi, s1)
    return (t0, t1) if t0 <= t1 else (np.inf, np.inf)


# -- jitted batch entry points (one compile per structure and dtype) ---------------------
_sphere_hits = jax.jit(jax.vmap(geo.sphere_hits, in_axes=(0, 0, None)))
_plane_hits = jax.jit(jax.vmap(geo.plane_hits, in_axes=(0, 0, None)))
_cylinder_hits = jax.jit(jax.vmap(geo.cylinder_hits, in_axes=(0, 0, None)))


def _inside_slots(scene, p):
    """(S,) bool: which solids (every slot, opaque ones too) contain p, in slot order."""
    lay = geo.layout(scene.structure)
    parts = []
    for k, fn, batch in ((0, geo.sphere_inside, scene.spheres), (1, geo.plane_inside, scene.planes),
                         (2, geo.cylinder_inside, scene.cylinders)):
        if lay.counts[k]:
            parts.append(fn(p, batch))
    return jnp.concatenate(parts)


@eqx.filter_jit
def _probe(scene, o, d, last, inward):
    """nearest_hit, the hit point (in the scene dtype) and slot_normal for a batch of rays."""

    def one(o, d, last, inward):
        hit = geo.nearest_hit(scene, o, d, last, inward)
        t = jnp.where(jnp.isfinite(hit.t), hit.t, jnp.zeros((), hit.t.dtype))
        p = o + t * d
        n = geo.slot_normal(scene, p, hit.slot, hit.part)
        return hit.t, hit.slot, hit.part, p, n

    return jax.vmap(one)(o, d, last, inward)


@eqx.filter_jit
def _inside_batch(scene, p):
    return jax.vmap(lambda q: (_inside_slots(scene, q), geo.inside_media(scene, q)))(p)


def probe(scene, o, d, last=-1, inward=False):
    dt = scene.dtype
    n = len(o)
    last = np.broadcast_to(np.asarray(last), (n,))
    inward = np.broadcast_to(np.asarray(inward), (n,))
    out = _probe(scene, jnp.asarray(o, dt), jnp.asarray(d, dt), jnp.asarray(last, jnp.int32), jnp.asarray(inward))
    return tuple(np.asarray(x) for x in out)


def inside(scene, p):
    ins, med = _inside_batch(scene, jnp.asarray(p, scene.dtype))
    return np.asarray(ins), np.asarray(med)


def rounded(x, dtype):
    """x as the scene dtype would store it, back in float64."""
    return np.asarray(x, np.dtype(dtype)).astype(np.float64)


def point_at(o, t, d, dtype):
    """o + t d evaluated in `dtype` (as the renderer does), returned in float64."""
    nd = np.dtype(dtype)
    return (np.asarray(o, nd) + np.asarray(t, nd)[:, None] * np.asarray(d, nd)).astype(np.float64)


# -- scenes with one shape of a kind ----------------------------------------------------
SCALES = ("unit", "far", "tiny")


def one_shape_scene(kind, rng, dtype, scale):
    """A scene with a single glass solid of `kind`, its float64 stored parameters, its
    size and a function (n, rng) -> target points inside it."""
    size = {"unit": 1.0, "far": 1.0, "tiny": 1e-3}[scale]
    offset = rand_dirs(rng, 1)[0] * 1e4 if scale == "far" else np.zeros(3)
    if kind == "sphere":
        shape = dict(type="sphere", center=(offset + rng.uniform(-2, 2, 3) * size).tolist(),
                     radius=float(rng.uniform(0.5, 1.5) * size))
    elif kind == "cylinder":
        axis = rand_dirs(rng, 1)[0] if rng.uniform() < 0.7 else np.array([0.0, 1.0, 0.0])
        shape = dict(type="cylinder", base=(offset + rng.uniform(-2, 2, 3) * size).tolist(), axis=axis.tolist(),
                     radius=float(rng.uniform(0.5, 1.5) * size), height=float(rng.uniform(0.5, 3.0) * size))
    else:
        point = offset + rng.uniform(-2, 2, 3) * size
        normal = rand_dirs(rng, 1)[0]
        if scale == "far" and normal @ point > 0:
            normal = -normal  # keep the world origin in front of it (rays come from there)
        shape = dict(type="plane", point=point.tolist(), normal=normal.tolist())
    shape["material"] = "glass"
    scene = render.scene_from_dict(
        {"camera": {"eye": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
         "materials": {"glass": {"type": "dielectric", "ior": 1.5}}, "shapes": [shape]},
        dtype=dtype)
    if kind == "sphere":
        c, r = f64(scene.spheres.center[0]), float(scene.spheres.radius[0])
        params = dict(c=c, r=r)
        sdf = lambda p: sdf_sphere(p, c, r)  # noqa: E731
        ref = lambda o, d: ref_sphere(o, d, c, r)  # noqa: E731
        targets = lambda n, rng: c + 0.9 * r * in_ball(rng, n)  # noqa: E731
        extent = r
    elif kind == "cylinder":
        cy = scene.cylinders
        b, a, r, h = f64(cy.base[0]), f64(cy.axis[0]), float(cy.radius[0]), float(cy.height[0])
        params = dict(base=b, axis=a, r=r, h=h)
        sdf = lambda p: sdf_cylinder(p, b, a, r, h)  # noqa: E731
        ref = lambda o, d: ref_cylinder(o, d, b, a, r, h)  # noqa: E731
        e1, e2 = perp_basis(a)

        def targets(n, rng):
            z = rng.uniform(0.05, 0.95, n) * h
            disk = in_ball(rng, n)[:, :2] * 0.9 * r
            return b + z[:, None] * a + disk[:, :1] * e1 + disk[:, 1:] * e2

        extent = np.hypot(r, h / 2)
    else:
        pt, nrm = f64(scene.planes.point[0]), f64(scene.planes.normal[0])
        params = dict(point=pt, normal=nrm)
        sdf = lambda p: sdf_plane(p, pt, nrm)  # noqa: E731
        ref = lambda o, d: ref_plane(o, d, pt, nrm)  # noqa: E731
        e1, e2 = perp_basis(nrm)

        def targets(n, rng):
            uv = rng.uniform(-2, 2, size=(n, 2)) * size
            return pt + uv[:, :1] * e1 + uv[:, 1:] * e2

        extent = size
    return scene, params, sdf, ref, targets, size, extent


def rays_at(kind, params, targets, rng, n, extent, scale):
    """Rays from outside the solid aimed at random points of it (or on a plane)."""
    tgt = targets(n, rng)
    d = rand_dirs(rng, n)
    if kind == "plane":
        # come from the front: d . normal < 0, well away from parallel
        dn = (d @ params["normal"])[:, None]
        d = np.where(dn < -0.1, d, unit(d - (dn + 0.5) * params["normal"]))
    dist = rng.uniform(2.5, 6.0, n) * extent
    o = tgt - dist[:, None] * d
    if scale == "far":
        # every other ray comes from the world origin, 1e4 units away
        o[::2] = 0.0
        d[::2] = unit(tgt[::2])
    return o, d


def tol_of(p, size, dtype):
    return RTOL[dtype] * np.maximum(np.linalg.norm(p, axis=-1), size)


def delta_of(p, size, dtype):
    """A step off the surface that is small for the shape but well above rounding."""
    return np.maximum(1e-3 * size, 64 * EPS[dtype] * np.linalg.norm(p, axis=-1))


def rim_distance(p, params):
    z, rho = cyl_coords(p, params["base"], params["axis"])
    dz = np.minimum(np.abs(z), np.abs(z - params["h"]))
    return np.hypot(rho - params["r"], dz)


CASES = [(kind, scale, dtype, seed) for kind in ("sphere", "cylinder", "plane") for scale in SCALES
         for dtype in DTYPES for seed in range(2)
         if not (scale != "unit" and dtype == jnp.float64 and seed > 0)]


def _case_id(c):
    kind, scale, dtype, seed = c
    return f"{kind}-{scale}-{jnp.dtype(dtype).name}-{seed}"


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_hits_on_surface_outward_normals_and_no_self_hit(case):
    kind, scale, dtype, seed = case
    need(dtype)
    rng = np.random.RandomState(seed)
    scene, params, sdf, ref, targets, size, extent = one_shape_scene(kind, rng, dtype, scale)
    o, d = rays_at(kind, params, targets, rng, N_RAYS, extent, scale)
    o, d = rounded(o, dtype), rounded(d, dtype)

    # 1. from outside: the first hit is the entry, on the surface, with an outward unit normal
    t, slot, part, p, n = probe(scene, o, d)
    assert not np.any(np.isnan(t)) and not np.any(np.isnan(n))
    assert np.all(slot == 0), f"rays aimed at the {kind} missed it"
    assert np.all(t > 0)
    p, n = f64(p), f64(n)
    tol = tol_of(p, size, dtype)
    np.testing.assert_array_less(np.abs(sdf(p)), tol)
    t_ref = np.array([ref(oi, di)[0] for oi, di in zip(o, d)])
    np.testing.assert_array_less(np.abs(t - t_ref), tol)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=8 * EPS[dtype])
    assert np.all(np.sum(n * d, axis=-1) < 0), "the entry normal must face the incoming ray"
    delta = delta_of(p, size, dtype)
    check = np.ones(len(p), bool) if kind != "cylinder" else rim_distance(p, params) > 4 * delta
    ins_out, med_out = inside(scene, p + delta[:, None] * n)
    ins_in, med_in = inside(scene, p - delta[:, None] * n)
    assert not np.any(ins_out[check, 0]), "p + delta n must be outside the solid"
    assert np.all(ins_in[check, 0]), "p - delta n must be inside the solid"
    np.testing.assert_array_equal(med_out, ins_out)  # the single shape is a medium
    np.testing.assert_array_equal(med_in, ins_in)

    # 2. transmitted straight on from p (last_slot = 0, inward): the far side, not the start
    p_dt = rounded(p, dtype)
    t2, slot2, _, q, n2 = probe(scene, p_dt, d, 0, True)
    if kind == "plane":
        assert np.all(slot2 == -1) and np.all(np.isinf(t2)), "a half-space has no far side"
    else:
        assert np.all(slot2 == 0)
        t2_ref = np.array([ref(pi, di)[1] for pi, di in zip(p_dt, d)])
        np.testing.assert_array_less(np.abs(t2 - t2_ref), tol)
        assert np.all(t2 > 0.1 * size)
        np.testing.assert_array_less(np.abs(sdf(f64(q))), tol_of(f64(q), size, dtype))
        assert np.all(np.sum(f64(n2) * d, axis=-1) > 0), "the exit normal must point along the ray"

    # 3. reflected off p (leaving the convex solid): never meets it again
    refl = rounded(unit(d - 2 * np.sum(d * n, axis=-1, keepdims=True) * n), dtype)
    t3, slot3, *_ = probe(scene, p_dt, refl, 0, False)
    assert np.all(slot3 == -1) and np.all(np.isinf(t3))

    # 4. any direction leaving through the surface: no hit; entering (well inside the
    #    tangent plane): the far side
    w = rand_dirs(rng, len(p))
    cos = np.sum(w * n, axis=-1)
    w = unit(w - (cos - np.sign(cos) * np.maximum(np.abs(cos), 0.2))[:, None] * n)
    out_dirs = rounded(np.where((np.sum(w * n, -1) > 0)[:, None], w, w - 2 * np.sum(w * n, -1, keepdims=True) * n), dtype)
    in_dirs = rounded(-out_dirs, dtype)
    t4, slot4, *_ = probe(scene, p_dt, out_dirs, 0, False)
    assert np.all(slot4 == -1) and np.all(np.isinf(t4))
    t5, slot5, _, q5, _ = probe(scene, p_dt, in_dirs, 0, True)
    if kind == "plane":
        assert np.all(slot5 == -1)
    else:
        assert np.all(slot5 == 0)
        t5_ref = np.array([ref(pi, di)[1] for pi, di in zip(p_dt, in_dirs)])
        np.testing.assert_array_less(np.abs(t5 - t5_ref), tol)
        np.testing.assert_array_less(np.abs(sdf(f64(q5))), tol_of(f64(q5), size, dtype))

    # 5. rays starting inside the solid hit only its exit
    if kind != "plane":
        starts = rounded(targets(len(p), rng), dtype)
        dirs = rounded(rand_dirs(rng, len(p)), dtype)
        t6, slot6, _, q6, n6 = probe(scene, starts, dirs)
        assert np.all(slot6 == 0)
        t6_ref = np.array([ref(si, di)[1] for si, di in zip(starts, dirs)])
        assert np.all(t6 > 0)
        np.testing.assert_array_less(np.abs(t6 - t6_ref), tol_of(f64(q6), size, dtype))
        assert np.all(np.sum(f64(n6) * dirs, axis=-1) > 0)
    else:
        # behind the plane (inside the half-space) looking out: the crossing is the exit
        back = rounded(params["point"] - rng.uniform(0.5, 2, (len(p), 1)) * size * params["normal"], dtype)
        t6, slot6, *_ = probe(scene, back, rounded(-d, dtype))
        assert np.all(slot6 == 0) and np.all(t6 > 0)


# -- batches of shapes: sphere_hits, plane_hits, cylinder_hits --------------------------
def _batch_rays(rng, n, aim_points, spread):
    tgt = aim_points[rng.randint(len(aim_points), size=n)] + rng.normal(size=(n, 3)) * spread
    d = rand_dirs(rng, n)
    o = tgt - rng.uniform(3, 8, (n, 1)) * d * 3
    return o, d


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
@pytest.mark.parametrize("seed", range(3))
def test_sphere_hits_batch(dtype, seed):
    need(dtype)
    rng = np.random.RandomState(seed)
    s = Spheres(center=jnp.asarray(rng.uniform(-3, 3, (5, 3)), dtype), radius=jnp.asarray(rng.uniform(0.2, 1.5, 5), dtype))
    c, r = f64(s.center), f64(s.radius)
    o, d = _batch_rays(rng, 64, c, 1.0)
    o, d = rounded(o, dtype), rounded(d, dtype)
    t0, t1, p0, p1 = (np.asarray(x) for x in _sphere_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), s))
    assert t0.shape == (64, 5) and not np.any(np.isnan(t0) | np.isnan(t1))
    assert np.all(p0 == 0) and np.all(p1 == 0)
    hit = np.isfinite(t0)
    assert np.array_equal(hit, np.isfinite(t1))
    assert np.all(t0[hit] <= t1[hit])
    for k in range(5):
        perp = np.linalg.norm(np.cross(o - c[k], d), axis=-1) / np.linalg.norm(d, axis=-1)
        clear_hit, clear_miss = perp < r[k] * 0.999, perp > r[k] * 1.001
        assert np.all(hit[clear_hit, k]) and not np.any(hit[clear_miss, k])
        for t in (t0[:, k], t1[:, k]):
            pts = point_at(o[hit[:, k]], t[hit[:, k]], d[hit[:, k]], dtype)
            np.testing.assert_array_less(np.abs(sdf_sphere(pts, c[k], r[k])), tol_of(pts, r[k], dtype))


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
@pytest.mark.parametrize("seed", range(3))
def test_plane_hits_batch(dtype, seed):
    need(dtype)
    rng = np.random.RandomState(seed)
    nrm = rand_dirs(rng, 4)
    s = Planes(point=jnp.asarray(rng.uniform(-3, 3, (4, 3)), dtype), normal=jnp.asarray(nrm, dtype),
               u_axis=jnp.asarray(np.stack([perp_basis(v)[0] for v in nrm]), dtype))
    pt, nrm = f64(s.point), f64(s.normal)
    o, d = _batch_rays(rng, 64, pt, 1.0)
    o, d = rounded(o, dtype), rounded(d, dtype)
    t0, t1, _, _ = (np.asarray(x) for x in _plane_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), s))
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    assert np.all(np.isinf(t1)) and np.all(t0 <= t1)
    for k in range(4):
        ok = np.abs(d @ nrm[k]) > 1e-3
        assert np.all(np.isfinite(t0[ok, k]))
        pts = point_at(o[ok], t0[ok, k], d[ok], dtype)
        np.testing.assert_array_less(np.abs(sdf_plane(pts, pt[k], nrm[k])), tol_of(pts, 1.0, dtype))


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
@pytest.mark.parametrize("seed", range(3))
def test_cylinder_hits_batch(dtype, seed):
    need(dtype)
    rng = np.random.RandomState(seed)
    axes = rand_dirs(rng, 4)
    axes[0] = [0, 1, 0]
    s = Cylinders(base=jnp.asarray(rng.uniform(-3, 3, (4, 3)), dtype), axis=jnp.asarray(axes, dtype),
                  radius=jnp.asarray(rng.uniform(0.3, 1.5, 4), dtype), height=jnp.asarray(rng.uniform(0.3, 3, 4), dtype))
    b, a, r, h = f64(s.base), f64(s.axis), f64(s.radius), f64(s.height)
    o, d = _batch_rays(rng, 64, b + 0.5 * h[:, None] * a, 1.0)
    # a few rays along the axes, through both caps
    o[:4] = b - 2 * a + 0.3 * r[:, None] * np.stack([perp_basis(v)[0] for v in a])
    d[:4] = a
    o, d = rounded(o, dtype), rounded(d, dtype)
    out = _cylinder_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), s)
    t0, t1, part0, part1 = (np.asarray(x) for x in out)
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    hit = np.isfinite(t0)
    assert np.array_equal(hit, np.isfinite(t1))
    assert np.all(t0[hit] <= t1[hit])
    for k in range(4):
        t_ref = np.array([ref_cylinder(oi, di, b[k], a[k], r[k], h[k]) for oi, di in zip(o, d)])
        fin = np.isfinite(t_ref[:, 0])
        length = np.where(fin, t_ref[:, 1] - np.where(fin, t_ref[:, 0], 0), 0)
        # a miss is clear when a cylinder 1e-4 larger all round is missed too
        big = np.array([ref_cylinder(oi, di, b[k] - 1e-4 * a[k], a[k], r[k] + 1e-4, h[k] + 2e-4)[0] for oi, di in zip(o, d)])
        clear = np.isinf(big) | (length > 1e-3)
        # clear misses miss, clear hits hit (grazing chords shorter than 1e-3 may go either way)
        assert np.array_equal(hit[clear, k], np.isfinite(t_ref[clear, 0]))
        for t, part, tr in ((t0[:, k], part0[:, k], t_ref[:, 0]), (t1[:, k], part1[:, k], t_ref[:, 1])):
            m = hit[:, k]
            pts = point_at(o[m], t[m], d[m], dtype)
            tol = tol_of(pts, max(r[k], h[k]), dtype)
            np.testing.assert_array_less(np.abs(sdf_cylinder(pts, b[k], a[k], r[k], h[k])), tol)
            np.testing.assert_array_less(np.abs(t[m & clear] - tr[m & clear]), tol_of(pts[clear[m]], max(r[k], h[k]), dtype))
            # the part says which piece of the surface the point is on
            z, rho = cyl_coords(pts, b[k], a[k])
            pm = part[m]
            assert np.all(np.abs(rho[pm == 0] - r[k]) < tol[pm == 0])
            assert np.all((z[pm == 0] > -tol[pm == 0]) & (z[pm == 0] < h[k] + tol[pm == 0]))
            assert np.all(np.abs(z[pm == 1]) < tol[pm == 1]) and np.all(rho[pm == 1] < r[k] + tol[pm == 1])
            assert np.all(np.abs(z[pm == 2] - h[k]) < tol[pm == 2]) and np.all(rho[pm == 2] < r[k] + tol[pm == 2])
        # the axial rays of cylinder k == ray k enter through the bottom and leave through the top
    for k in range(4):
        assert (part0[k, k], part1[k, k]) == (1, 2)
        np.testing.assert_allclose([t0[k, k], t1[k, k]], [2.0, 2.0 + h[k]], rtol=10 * RTOL[dtype])


# -- degenerate rays --------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
def test_tangent_rays(dtype):
    need(dtype)
    rng = np.random.RandomState(0)
    s = Spheres(center=jnp.asarray([[0.0, 0.0, 0.0], [3.0, 1.0, -2.0]], dtype), radius=jnp.asarray([1.0, 0.5], dtype))
    # exactly tangent: the ray passes at distance r from the centre (disc is exactly 0)
    o = np.array([[-5.0, 1.0, 0.0], [0.0, -1.0, 0.0], [3.0, 1.5, 4.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    t0, t1, _, _ = (np.asarray(x) for x in _sphere_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), s))
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    np.testing.assert_array_equal(t0[:, 0][:2], [5.0, -0.0])
    np.testing.assert_array_equal(t0[:2, 0], t1[:2, 0])
    np.testing.assert_array_equal([t0[2, 1], t1[2, 1]], [6.0, 6.0])
    # random near-tangent rays: finite (t0 <= t1) or inf, never NaN
    dirs = rand_dirs(rng, 64)
    perp = unit(np.cross(dirs, rand_dirs(rng, 64)))
    o = perp * 1.0 - 4 * dirs
    t0, t1, _, _ = (np.asarray(x) for x in _sphere_hits(jnp.asarray(o, dtype), jnp.asarray(dirs, dtype), s))
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    fin = np.isfinite(t0[:, 0])
    assert np.array_equal(fin, np.isfinite(t1[:, 0])) and np.all(t0[fin, 0] <= t1[fin, 0])
    np.testing.assert_allclose(t0[fin, 0], 4.0, rtol=1e-3)

    # cylinder: tangent to the side, grazing a cap's rim, in the plane of a cap
    cy = Cylinders(base=jnp.zeros((1, 3), dtype), axis=jnp.asarray([[0.0, 1.0, 0.0]], dtype),
                   radius=jnp.asarray([1.0], dtype), height=jnp.asarray([2.0], dtype))
    o = np.array([[-5.0, 1.0, 1.0],   # tangent to the side at (0, 1, 1)
                  [-5.0, 2.0, 1.0],   # tangent to the top rim at (0, 2, 1)
                  [-5.0, 2.0, 0.0],   # in the plane of the top cap, through it
                  [-5.0, 0.0, 0.5],   # in the plane of the bottom cap
                  [1.0, -3.0, 0.0],   # parallel to the axis, on the side surface
                  [1.5, -3.0, 0.0]])  # parallel to the axis, outside
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0]])
    t0, t1, p0, p1 = (np.asarray(x) for x in _cylinder_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), cy))
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    fin = np.isfinite(t0[:, 0])
    assert np.array_equal(fin, np.isfinite(t1[:, 0])) and np.all(t0[fin, 0] <= t1[fin, 0])
    np.testing.assert_array_equal(t0[:2, 0], [5.0, 5.0])
    np.testing.assert_array_equal(t1[:2, 0], [5.0, 5.0])
    np.testing.assert_allclose([t0[2, 0], t1[2, 0]], [4.0, 6.0])
    np.testing.assert_allclose([t0[3, 0], t1[3, 0]], [5.0 - np.sqrt(0.75), 5.0 + np.sqrt(0.75)])
    assert (t0[4, 0], t1[4, 0]) == (3.0, 5.0)  # exactly on the side: the cap rims
    assert np.isinf(t0[5, 0]) and np.isinf(t1[5, 0])


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
def test_rays_parallel_to_a_plane(dtype):
    need(dtype)
    s = Planes(point=jnp.asarray([[0.0, 1.0, 0.0]], dtype), normal=jnp.asarray([[0.0, 1.0, 0.0]], dtype),
               u_axis=jnp.asarray([[1.0, 0.0, 0.0]], dtype))
    o = np.array([[0.0, 2.0, 0.0], [0.0, 1.0, 0.0], [3.0, 0.0, -1.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    t0, t1, _, _ = (np.asarray(x) for x in _plane_hits(jnp.asarray(o, dtype), jnp.asarray(d, dtype), s))
    assert not np.any(np.isnan(t0) | np.isnan(t1))
    assert np.isinf(t0[0, 0]) and np.isinf(t0[1, 0])  # parallel, above it and in it
    assert t0[2, 0] == 1.0


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
def test_cylinder_rims_and_axis_rays(dtype):
    """Rays through the rim (where the side meets a cap) and along the axis, via nearest_hit."""
    need(dtype)
    scene = render.scene_from_dict(
        {"camera": {"eye": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
         "materials": {"glass": {"type": "dielectric", "ior": 1.5}},
         "shapes": [{"type": "cylinder", "base": [0.0, 0.0, 0.0], "axis": [0.0, 1.0, 0.0], "radius": 1.0,
                     "height": 2.0, "material": "glass"}]}, dtype=dtype)
    rng = np.random.RandomState(0)
    n = 32
    phi = rng.uniform(0, 2 * np.pi, n)
    ring = np.stack([np.cos(phi), np.zeros(n), np.sin(phi)], -1)
    rims = ring + np.where(np.arange(n) % 2 == 0, 0.0, 2.0)[:, None] * np.array([0, 1.0, 0])
    # come from outside the rim: in the quadrant between the side's and the cap's outward normals
    up = np.where(np.arange(n) % 2 == 0, -1.0, 1.0)[:, None] * np.array([0, 1.0, 0])
    w = unit(ring * rng.uniform(0.3, 1, (n, 1)) + up * rng.uniform(0.3, 1, (n, 1)))
    o = rounded(rims + 3 * w, dtype)
    d = rounded(-w, dtype)
    t, slot, part, p, nrm = probe(scene, o, d)
    assert not np.any(np.isnan(t)) and not np.any(np.isnan(nrm))
    assert np.all(slot == 0)
    np.testing.assert_allclose(t, 3.0, rtol=100 * EPS[dtype])
    np.testing.assert_allclose(f64(p), rims, atol=100 * EPS[dtype])
    np.testing.assert_allclose(np.linalg.norm(f64(nrm), axis=-1), 1.0, atol=8 * EPS[dtype])
    assert np.all(np.sum(f64(nrm) * w, -1) > 0), "the rim normal (side's or cap's) faces outward"
    # go in through the rim: the far side is found, not the rim again
    t2, slot2, _, q, _ = probe(scene, rounded(p, dtype), d, 0, True)
    assert np.all(slot2 == 0)
    t2_ref = np.array([ref_cylinder(pi, di, np.zeros(3), np.array([0, 1.0, 0]), 1.0, 2.0)[1]
                       for pi, di in zip(rounded(p, dtype), d)])
    np.testing.assert_allclose(t2, t2_ref, rtol=1e3 * EPS[dtype], atol=1e3 * EPS[dtype])
    assert np.all(t2 > 0.1)
    # leave through the rim from inside, then no hit again
    starts = rounded(rims - 0.5 * w, dtype)
    t3, slot3, _, q3, _ = probe(scene, starts, rounded(w, dtype))
    assert np.all(slot3 == 0)
    np.testing.assert_allclose(t3, 0.5, rtol=1e3 * EPS[dtype])
    t4, slot4, *_ = probe(scene, rounded(q3, dtype), rounded(w, dtype), 0, False)
    assert np.all(slot4 == -1)
    # along the axis through both caps (inside the radius), and from inside up through the top
    o = np.array([[0.0, -1.0, 0.0], [0.5, -1.0, 0.5], [0.2, 0.5, -0.3], [0.0, 3.0, 0.99]])
    d = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    t, slot, part, p, nrm = probe(scene, o, d)
    np.testing.assert_allclose(t, [1.0, 1.0, 1.5, 1.0])
    np.testing.assert_array_equal(part, [1, 1, 2, 2])
    np.testing.assert_allclose(f64(nrm), [[0, -1.0, 0], [0, -1.0, 0], [0, 1.0, 0], [0, 1.0, 0]])
    t, slot, part, p, nrm = probe(scene, rounded(p, dtype), d, 0, np.array([True, True, False, True]))
    np.testing.assert_allclose(t[[0, 1, 3]], [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(part[[0, 1, 3]], [2, 2, 1])
    assert slot[2] == -1 and np.isinf(t[2])


# -- a mixed scene against the brute-force reference ------------------------------------
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.filterwarnings("ignore::render.SceneWarning")  # random solids may sink into the floor: intersections only
def test_nearest_hit_matches_reference(dtype, seed):
    need(dtype)
    rng = np.random.RandomState(seed)
    shapes = [dict(type="plane", point=[0.0, -2.0, 0.0], normal=unit(rng.normal(size=3) * 0.1 + [0, 1, 0]).tolist(),
                   material="floor")]
    for _ in range(3):
        shapes.append(dict(type="sphere", center=rng.uniform(-3, 3, 3).tolist(), radius=float(rng.uniform(0.3, 1)),
                           material="glass", priority=len(shapes)))
        shapes.append(dict(type="cylinder", base=rng.uniform(-3, 3, 3).tolist(), axis=rand_dirs(rng, 1)[0].tolist(),
                           radius=float(rng.uniform(0.3, 1)), height=float(rng.uniform(0.3, 2)),
                           material="glass", priority=len(shapes)))
    scene = render.scene_from_dict(
        {"camera": {"eye": [0.0, 0.0, 10.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
         "materials": {"glass": {"type": "dielectric", "ior": 1.5}, "floor": {"type": "diffuse", "albedo": 0.5}},
         "shapes": shapes}, dtype=dtype)
    lay = geo.layout(scene.structure)
    sp, pl, cy = scene.spheres, scene.planes, scene.cylinders
    refs = []
    for slot in range(lay.n_slots):
        k, i = int(lay.kind[slot]), int(lay.kind_index[slot])
        if k == 0:
            refs.append(lambda o, d, c=f64(sp.center[i]), r=float(sp.radius[i]): ref_sphere(o, d, c, r))
        elif k == 1:
            refs.append(lambda o, d, q=f64(pl.point[i]), n=f64(pl.normal[i]): ref_plane(o, d, q, n))
        else:
            refs.append(lambda o, d, b=f64(cy.base[i]), a=f64(cy.axis[i]), r=float(cy.radius[i]), h=float(cy.height[i]):
                        ref_cylinder(o, d, b, a, r, h))
    o = rounded(rng.uniform(-6, 6, (128, 3)), dtype)
    d = rounded(rand_dirs(rng, 128), dtype)
    t, slot, part, p, nrm = probe(scene, o, d)
    assert not np.any(np.isnan(t))
    n_checked = 0
    for j in range(len(o)):
        cands = []
        for s, ref in enumerate(refs):
            a, b = ref(o[j], d[j])
            if np.isfinite(a):
                cands.append((a if a > 0 else b, s, b - a))
        cands = sorted(c for c in cands if c[0] > 0 and np.isfinite(c[0]))
        if not cands:
            assert slot[j] == -1 and np.isinf(t[j])
            continue
        # skip near-ties and grazing chords, where either answer is right
        if (len(cands) > 1 and cands[1][0] - cands[0][0] < 1e-4) or (0 <= cands[0][2] < 1e-4):
            continue
        n_checked += 1
        assert slot[j] == cands[0][1], (j, slot[j], cands[:2])
        assert abs(t[j] - cands[0][0]) < RTOL[dtype] * max(10.0, abs(cands[0][0]))
    assert n_checked > 40
    # inside_media agrees with the per-kind inside tests at the media slots
    ins, med = inside(scene, rounded(rng.uniform(-3, 3, (64, 3)), dtype))
    np.testing.assert_array_equal(med, ins[:, lay.media])


def test_cylinder_entry_gradients():
    """d t / d radius and d t / d height of the entry point, derived by hand: a ray
    perpendicular to the axis at offset b from it meets the side at t = x0 - sqrt(r^2 - b^2);
    one along the axis meets the top cap (coming down) at t = y0 - h."""
    need(jnp.float64)

    def t_entry(r, h, o, d):
        cy = Cylinders(base=jnp.zeros((1, 3)), axis=jnp.asarray([[0.0, 1.0, 0.0]]), radius=r[None], height=h[None])
        return geo.cylinder_hits(o, d, cy)[0][0]

    grad = jax.jit(jax.grad(t_entry, argnums=(0, 1)))
    r, h, b = 1.2, 2.0, 0.5
    o, d = jnp.asarray([-5.0, 1.0, b]), jnp.asarray([1.0, 0.0, 0.0])
    gr, gh = grad(jnp.asarray(r), jnp.asarray(h), o, d)
    np.testing.assert_allclose([gr, gh], [-r / np.sqrt(r * r - b * b), 0.0], rtol=1e-12)
    o, d = jnp.asarray([0.3, 5.0, 0.2]), jnp.asarray([0.0, -1.0, 0.0])
    gr, gh = grad(jnp.asarray(r), jnp.asarray(h), o, d)
    np.testing.assert_allclose([gr, gh], [0.0, -1.0], rtol=1e-12)
    # tangent to the side: finite (zero) gradients, no NaN
    o = jnp.asarray([-5.0, 1.0, r])
    assert np.all(np.isfinite(np.asarray(grad(jnp.asarray(r), jnp.asarray(h), o, jnp.asarray([1.0, 0.0, 0.0])))))
