"""Nested media with priorities (docs/scenes.md, "Nested media and priorities").

A path carries a boolean mask over the media solids (dielectric and translucent shapes)
that it is inside. The medium at a point is that of the enclosing solid with the
highest priority, or the outside (index 1) when none encloses it. A surface that lies
inside a solid of higher priority than its own shape is not an interface and is passed
through (Schmidt & Budge, "Simple Nested Dielectrics in Ray Traced Images", JGT 2002).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ._geometry import layout
from ._scene import Scene

_NO_PRIORITY = np.iinfo(np.int32).min


class MediaTable(NamedTuple):
    ior: jnp.ndarray  # (M,) refractive index of each medium solid
    extinction: jnp.ndarray  # (M, 3) Beer-Lambert coefficient per scene unit
    priority: np.ndarray  # (M,) int32, static: a numpy array (`current` orders the solids by it)


def media_table(scene: Scene) -> MediaTable:
    """Gather the index and extinction of every medium solid from the material tables."""
    lay = layout(scene.structure)
    dt = scene.dtype
    iors, ext = [], []
    for slot in lay.media:
        mtype, idx = int(lay.mtype[slot]), int(lay.mindex[slot])
        if mtype == 2:  # dielectric
            iors.append(scene.dielectric.ior[idx])
            ext.append(scene.dielectric.absorption[idx])
        else:  # translucent: unscattered light inside (the camera inside milk)
            t = scene.translucent
            iors.append(t.ior[idx])
            ext.append((t.sigma_a[idx] + t.sigma_s[idx]) * t.mm_per_unit[idx])
    if not iors:
        return MediaTable(jnp.zeros((0,), dt), jnp.zeros((0, 3), dt), np.zeros((0,), np.int32))
    prio = np.asarray(lay.priority[lay.media], np.int32)
    return MediaTable(jnp.stack(iors), jnp.stack(ext), prio)


def _by_priority(table: MediaTable, inside, values, default):
    """Each of `values` (per-solid arrays) at the highest-priority solid in `inside` (the
    lowest row among equal priorities), `default` where `inside` is empty: the argmax of
    the priorities in `inside`, as a chain of selects over the solids in priority order
    (the priorities are static: `media_table` makes them a numpy array), so that it needs
    neither an argmax nor a gather, and one medium costs nothing."""
    prio = np.asarray(table.priority)
    out = list(default)
    for m in sorted(range(prio.shape[0]), key=lambda m: (int(prio[m]), -m)):  # the winner last
        out = [jnp.where(inside[m], v[m], o) for v, o in zip(values, out)]
    return out


def highest(table: MediaTable, inside):
    """Row of the highest-priority solid in `inside` (0 where it is empty)."""
    rows = jnp.arange(table.ior.shape[0], dtype=jnp.int32)
    return _by_priority(table, inside, (rows,), (jnp.zeros((), jnp.int32),))[0]


def current(table: MediaTable, inside):
    """(index of the medium, extinction (3,)) of the highest-priority solid in `inside`;
    the outside's (1, 0) where it is empty."""
    dt = table.ior.dtype
    n, e = _by_priority(table, inside, (table.ior, table.extinction), (jnp.ones((), dt), jnp.zeros((3,), dt)))
    return n, e


def is_interface(table: MediaTable, inside, medium):
    """Whether the surface of medium solid `medium` is a true interface given `inside`."""
    if table.ior.shape[0] == 0:
        return jnp.ones((), bool)
    prio = np.asarray(table.priority)
    if np.all(prio == prio[0]):
        return jnp.ones((), bool)  # equal priorities: every surface is an interface
    medium = jnp.asarray(medium, jnp.int32)
    m = jnp.arange(table.ior.shape[0], dtype=jnp.int32)
    others = inside & (m != medium)
    p_other = jnp.max(jnp.where(others, prio, _NO_PRIORITY))
    own = jnp.asarray(prio)[jnp.clip(medium, 0, None)]
    return (medium < 0) | (p_other <= own)


def toggled(inside, medium):
    """The inside mask after crossing the surface of `medium` (no-op for -1)."""
    if inside.shape[0] == 0:
        return inside
    m = jnp.arange(inside.shape[0], dtype=jnp.int32)
    return jnp.where(m == jnp.asarray(medium, jnp.int32), ~inside, inside)
