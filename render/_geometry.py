"""Analytic ray intersection for one ray against batches of spheres, planes and capped
cylinders, plus normals, point-in-solid tests and the static layout of shape slots.

Every solid is convex, so a line meets it at most twice: each kind returns the entry and
exit parameters ``(t0, t1)`` of the whole line (``t0 <= t1``; ``inf`` where absent) and
which part of the surface each is on. Self-intersection is avoided without an epsilon:
a ray that leaves the surface of shape k on its outside cannot meet k again, and one that
leaves it inwards can only meet k at its exit root (see `nearest_hit`).

Quadratics use the forms of Haines et al., "Precision Improvements for Ray/Sphere
Intersection" (Ray Tracing Gems, 2019, ch. 7): the discriminant is computed from the
perpendicular distance, which stays accurate for objects far from the ray origin.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._scene import MATERIAL_TYPES, SHAPE_KINDS, Cylinders, Planes, Scene, Spheres, Structure

INF = jnp.inf


def dot(a, b):
    return jnp.sum(a * b, axis=-1)


def _dot3(a, b):
    """`dot` of 3-vectors (last axis 3), written out as two adds. The ray-shape queries
    below use it: XLA's CPU backend ends a fusion at every reduction, and with `jnp.sum`
    each dot product of an intersection split its elementwise code into separate passes
    over the rays. Written out, the translucent scenes render 1.05-1.9x faster, glass_sphere
    1.0-1.3x (docs/benchmarks.md "Dot products of 3-vectors, written out").
    `normalize` and the shading code keep `dot`: written out there too, the program
    compiled 1.2-1.3x slower for no further gain."""
    p = a * b
    part = jax.lax.index_in_dim
    return part(p, 0, -1, False) + part(p, 1, -1, False) + part(p, 2, -1, False)


def safe_sqrt(x):
    """sqrt with value 0 and gradient 0 for x <= 0 (double-where)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1)), 0)


def safe_div(a, b, fallback=0.0):
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1), fallback)


def normalize(v):
    n2 = dot(v, v)[..., None]
    ok = n2 > 0
    return jnp.where(ok, v / jnp.sqrt(jnp.where(ok, n2, 1)), v)


def _roots(b, c, disc):
    """Both roots of t^2 + 2 b t + c = 0 given disc = b^2 - c computed accurately."""
    hit = disc >= 0
    sq = safe_sqrt(disc)
    q = -(b + jnp.where(b >= 0, sq, -sq))
    ta = q
    tb = safe_div(c, q, fallback=0.0)
    t0 = jnp.minimum(ta, tb)
    t1 = jnp.maximum(ta, tb)
    return jnp.where(hit, t0, INF), jnp.where(hit, t1, INF)


# -- spheres ---------------------------------------------------------------------------
def sphere_hits(o, d, s: Spheres):
    """Entry/exit t of the line o + t d (d unit) with each sphere; parts are 0."""
    f = o[None, :] - s.center  # (N, 3)
    b = _dot3(f, d[None, :])
    perp = f - b[:, None] * d[None, :]
    r2 = s.radius * s.radius
    disc = r2 - _dot3(perp, perp)
    c = _dot3(f, f) - r2
    t0, t1 = _roots(b, c, disc)
    zero = jnp.zeros(t0.shape, jnp.int32)
    return t0, t1, zero, zero


def sphere_normal(p, s: Spheres, idx):
    return normalize(p - row(s.center, idx))


def sphere_inside(p, s: Spheres):
    f = p[None, :] - s.center
    return _dot3(f, f) < s.radius * s.radius


# -- planes ----------------------------------------------------------------------------
def plane_hits(o, d, s: Planes):
    denom = _dot3(s.normal, d[None, :])
    num = _dot3(s.point - o[None, :], s.normal)
    ok = jnp.abs(denom) > 0
    t = jnp.where(ok, num / jnp.where(ok, denom, 1), INF)
    zero = jnp.zeros(t.shape, jnp.int32)
    return t, jnp.full(t.shape, INF, t.dtype), zero, zero


def plane_normal(p, s: Planes, idx):
    return row(s.normal, idx) + 0 * p


def plane_inside(p, s: Planes):
    return _dot3(p[None, :] - s.point, s.normal) < 0


def plane_uv(p, s: Planes, idx):
    rel = p - row(s.point, idx)
    u_axis = row(s.u_axis, idx)
    v_axis = jnp.cross(row(s.normal, idx), u_axis)
    return _dot3(rel, u_axis), _dot3(rel, v_axis)


# -- capped cylinders ------------------------------------------------------------------
def cylinder_hits(o, d, s: Cylinders):
    """Entry/exit of the line with each capped cylinder. Parts: 0 side, 1 bottom, 2 top.

    Slab method: the line's interval inside the infinite cylinder, [s0, s1], is
    intersected with its interval between the two cap planes, [z0, z1]; the entry is
    max(s0, z0) and the exit min(s1, z1). Unlike testing each root against the other
    surface (z of a side root in [0, h], radius of a cap root <= r), this cannot drop a
    root where the side meets a cap: a ray through the rim always has both.
    """
    a = s.axis
    rel = o[None, :] - s.base
    oz = _dot3(rel, a)
    dz = _dot3(a, d[None, :])
    op = rel - oz[:, None] * a
    dp = d[None, :] - dz[:, None] * a
    A = _dot3(dp, dp)
    B = _dot3(op, dp)
    r2 = s.radius * s.radius
    cr = jnp.cross(op, dp)
    disc = A * r2 - _dot3(cr, cr)  # = B^2 - A C, without the cancellation
    C = _dot3(op, op) - r2
    # the infinite cylinder: roots of A t^2 + 2 B t + C = 0
    sq = safe_sqrt(disc)
    q = -(B + jnp.where(B >= 0, sq, -sq))
    ra = safe_div(q, A, 0.0)
    rb = jnp.where(q != 0, safe_div(C, q, 0.0), ra)  # q = 0: a double root at ra
    along = ~(A > 0)  # parallel to the axis: inside the side for all t, or never
    s_ok = jnp.where(along, C <= 0, disc >= 0)
    s0 = jnp.where(along, -INF, jnp.minimum(ra, rb))
    s1 = jnp.where(along, INF, jnp.maximum(ra, rb))
    # the slab between the cap planes z = 0 and z = height
    flat = dz == 0  # parallel to the caps
    tb = safe_div(-oz, dz, 0.0)
    tt = safe_div(s.height - oz, dz, 0.0)
    z_ok = jnp.where(flat, (oz >= 0) & (oz <= s.height), True)
    z0 = jnp.where(flat, -INF, jnp.minimum(tb, tt))
    z1 = jnp.where(flat, INF, jnp.maximum(tb, tt))
    t0 = jnp.maximum(s0, z0)
    t1 = jnp.minimum(s1, z1)
    hit = s_ok & z_ok & (t0 <= t1) & jnp.isfinite(t0) & jnp.isfinite(t1)
    up = dz > 0  # entering through the bottom cap, leaving through the top
    part0 = jnp.where(s0 >= z0, 0, jnp.where(up, 1, 2)).astype(jnp.int32)
    part1 = jnp.where(s1 <= z1, 0, jnp.where(up, 2, 1)).astype(jnp.int32)
    return jnp.where(hit, t0, INF), jnp.where(hit, t1, INF), part0, part1


def cylinder_normal(p, s: Cylinders, idx, part):
    a = row(s.axis, idx)
    rel = p - row(s.base, idx)
    radial = rel - _dot3(rel, a)[..., None] * a
    n_side = normalize(radial)
    return jnp.where((part == 0)[..., None], n_side, jnp.where((part == 1)[..., None], -a, a))


def cylinder_inside(p, s: Cylinders):
    rel = p[None, :] - s.base
    z = _dot3(rel, s.axis)
    radial = rel - z[:, None] * s.axis
    return (z > 0) & (z < s.height) & (_dot3(radial, radial) < s.radius * s.radius)


# -- static layout of slots ------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Layout:
    """Static tables over shape *slots* (shapes in kind order: spheres, planes,
    cylinders), derived from a scene's structure."""

    kind: np.ndarray  # (S,) index into SHAPE_KINDS
    kind_index: np.ndarray  # (S,)
    mtype: np.ndarray  # (S,) index into MATERIAL_TYPES
    mindex: np.ndarray  # (S,)
    priority: np.ndarray  # (S,)
    medium: np.ndarray  # (S,) index into the media list, -1 for opaque shapes
    file_index: np.ndarray  # (S,) position of the shape in the scene file
    media: np.ndarray  # (M,) slot of each medium
    translucent_slots: np.ndarray  # (T,) slots with translucent material
    counts: tuple[int, int, int]

    @property
    def n_slots(self) -> int:
        return len(self.kind)

    @property
    def n_media(self) -> int:
        return len(self.media)


@functools.lru_cache(maxsize=64)
def layout(structure: Structure) -> Layout:
    order = sorted(range(len(structure.shapes)), key=lambda i: (SHAPE_KINDS.index(structure.shapes[i].kind), structure.shapes[i].index))
    shapes = [structure.shapes[i] for i in order]
    kind = np.array([SHAPE_KINDS.index(s.kind) for s in shapes], np.int32)
    mtype = np.array([MATERIAL_TYPES.index(s.mtype) for s in shapes], np.int32)
    medium = -np.ones(len(shapes), np.int32)
    media = []
    for slot, s in enumerate(shapes):
        if s.mtype in ("dielectric", "translucent"):
            medium[slot] = len(media)
            media.append(slot)
    counts = tuple(int(np.sum(kind == k)) for k in range(3))
    return Layout(
        kind=kind,
        kind_index=np.array([s.index for s in shapes], np.int32),
        mtype=mtype,
        mindex=np.array([s.mindex for s in shapes], np.int32),
        priority=np.array([s.priority for s in shapes], np.int32),
        medium=medium,
        file_index=np.array(order, np.int32),
        media=np.array(media, np.int32),
        translucent_slots=np.array([i for i, s in enumerate(shapes) if s.mtype == "translucent"], np.int32),
        counts=counts,
    )


def lookup(table: np.ndarray, idx, fill, among=None):
    """table[idx] for a static per-slot table, `fill` where the table is empty. `among`:
    the slots idx can be (static; default any). Where the table is the same at all of
    them, that entry, with no gather (see `row`)."""
    table = np.asarray(table)
    if len(table) == 0:
        return jnp.full(jnp.shape(idx), fill, table.dtype)
    seen = table if among is None else table[np.asarray(among, np.int64)]
    if len(seen) and np.all(seen == seen[0]):
        return jnp.full(jnp.shape(idx), seen[0], table.dtype)
    return jnp.asarray(table)[jnp.clip(idx, 0, len(table) - 1)]


def pick(x, idx, among=None):
    """x[idx] along the first axis of a per-slot array x (S, ...), for a scalar index
    that is one of the static slots `among` (default: any of the S). One candidate is a
    static slice (so XLA drops the other shapes' computations); up to eight a chain of
    selects, which fuses with its neighbours where a gather with a batched index would
    not."""
    among = list(range(x.shape[0])) if among is None else sorted(int(a) for a in among)
    if len(among) == 1:
        return x[among[0]]
    if not among or len(among) > 8:
        return x[idx]
    out = x[among[0]]
    for k in among[1:]:
        out = jnp.where(idx == k, x[k], out)
    return out


def row(arr, idx):
    """arr[idx] along the first axis, for a per-material or per-shape array and an index
    in range (or clipped to it, as JAX clips a gather's). An array of one row is read
    statically: XLA's CPU backend compiles a gather with a batched index into per-element
    index arithmetic, and most scenes hold one material or shape of a kind."""
    if arr.shape[0] == 1:
        return jnp.broadcast_to(arr[0], jnp.shape(idx) + arr.shape[1:])
    return arr[idx]


def all_hits(scene: Scene, o, d):
    """(t0, t1, part0, part1) of the line with every shape slot, each (S,)."""
    parts = []
    for kind, fn, batch in (("sphere", sphere_hits, scene.spheres), ("plane", plane_hits, scene.planes), ("cylinder", cylinder_hits, scene.cylinders)):
        n = layout(scene.structure).counts[SHAPE_KINDS.index(kind)]
        if n:
            parts.append(fn(o, d, batch))
    if not parts:
        z = jnp.zeros((0,), o.dtype)
        zi = jnp.zeros((0,), jnp.int32)
        return z, z, zi, zi
    return tuple(jnp.concatenate([p[i] for p in parts]) for i in range(4))


def first_positive(t0, t1, part0, part1, skip_near=None, skip_all=None):
    """The nearest root t > 0 per slot, honouring the surface just left."""
    near_ok = t0 > 0
    if skip_near is not None:
        near_ok = near_ok & ~skip_near
    t = jnp.where(near_ok, t0, jnp.where(t1 > 0, t1, INF))
    part = jnp.where(near_ok, part0, part1)
    if skip_all is not None:
        t = jnp.where(skip_all, INF, t)
    return t, part


class Hit(NamedTuple):
    t: jnp.ndarray  # distance, inf on a miss
    slot: jnp.ndarray  # shape slot, or n_slots + j for sphere light j, or -1 on a miss
    part: jnp.ndarray


def nearest_hit(scene: Scene, o, d, last_slot, last_inward, *, lights=True, exclude_light=-1) -> Hit:
    """Nearest intersection of the ray with every shape (and sphere light).

    `last_slot` is the shape the ray starts on (-1: none); `last_inward` says whether the
    ray goes into that solid (True) or away from it (False).
    """
    lay = layout(scene.structure)
    S = lay.n_slots
    t0, t1, p0, p1 = all_hits(scene, o, d)
    slots = jnp.arange(S, dtype=jnp.int32)
    is_last = slots == jnp.asarray(last_slot, jnp.int32)
    t, part = first_positive(t0, t1, p0, p1, skip_near=is_last, skip_all=is_last & ~last_inward)
    if lights and scene.sphere_lights.radius.shape[0]:
        lt0, lt1, lp0, lp1 = sphere_hits(o, d, scene.sphere_lights)
        lt, lpart = first_positive(lt0, lt1, lp0, lp1)
        lt = jnp.where(jnp.arange(lt.shape[0], dtype=jnp.int32) == jnp.asarray(exclude_light, jnp.int32), INF, lt)
        t = jnp.concatenate([t, lt])
        part = jnp.concatenate([part, lpart])
    if t.shape[0] == 0:
        return Hit(jnp.asarray(INF, o.dtype), jnp.asarray(-1, jnp.int32), jnp.asarray(0, jnp.int32))
    i = jnp.argmin(t)
    tmin = t[i]
    slot = jnp.where(jnp.isfinite(tmin), i, -1).astype(jnp.int32)
    return Hit(tmin, slot, part[i])


def slot_normal(scene: Scene, p, slot, part, among=None):
    """Outward unit normal of shape `slot` at point p on its surface. `among`: the slots
    `slot` can be (static; default any): only their kinds of shape are computed."""
    lay = layout(scene.structure)
    kinds = set(int(k) for k in (lay.kind if among is None else lay.kind[np.asarray(among, np.int64)]))
    kind = lookup(lay.kind, slot, -1, among)
    kidx = lookup(lay.kind_index, slot, 0, among)
    fns = ((0, lambda i: sphere_normal(p, scene.spheres, i)), (1, lambda i: plane_normal(p, scene.planes, i)),
           (2, lambda i: cylinder_normal(p, scene.cylinders, i, part)))
    n = jnp.zeros_like(p)
    for k, fn in fns:
        if lay.counts[k] and k in kinds:
            nk = fn(jnp.clip(kidx, 0, lay.counts[k] - 1))
            n = nk if among is not None and len(kinds) == 1 else jnp.where(kind == k, nk, n)  # a miss: 0
    return n


def inside_media(scene: Scene, p):
    """(M,) bool: which media solids contain point p."""
    lay = layout(scene.structure)
    parts = []
    for k, fn, batch in ((0, sphere_inside, scene.spheres), (1, plane_inside, scene.planes), (2, cylinder_inside, scene.cylinders)):
        if lay.counts[k]:
            parts.append(fn(p, batch))
    if not parts or lay.n_media == 0:
        return jnp.zeros((lay.n_media,), bool)
    inside = jnp.concatenate(parts)
    return jnp.stack([inside[int(m)] for m in lay.media])  # static slices, no gather
