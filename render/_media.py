"""Nested media with priorities (docs/scenes.md, "Nested media and priorities").

A path carries a boolean mask over the media solids (dielectric and translucent shapes)
that it is inside. The medium at a point is that of the enclosing solid with the
highest priority, or the outside (index 1) when none encloses it. A surface that lies
inside a solid of higher priority than its own shape is not an interface and is passed
through (Schmidt & Budge, "Simple Nested Dielectrics in Ray Traced Images", JGT 2002).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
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


def _static_order(table: MediaTable):
    """The media solids from the lowest priority to the highest (equal priorities: the
    higher index first), when the priorities are static, as `media_table` makes them;
    None when they are traced."""
    try:
        prio = np.asarray(table.priority)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None
    return sorted(range(prio.shape[0]), key=lambda m: (int(prio[m]), -m))


def highest(table: MediaTable, inside):
    """Row of the highest-priority solid in `inside` (the lowest row among equal
    priorities; 0 where `inside` is empty): `argmax` of the priorities in `inside`. With
    static priorities it is a chain of selects, the last solid that wins, and a single
    medium is row 0 without any computation."""
    order = _static_order(table)
    if order is None:
        return jnp.argmax(jnp.where(inside, table.priority, _NO_PRIORITY))
    i = jnp.zeros((), jnp.int32)
    for m in order:
        i = jnp.where(inside[m], jnp.int32(m), i)
    return i


def current(table: MediaTable, inside):
    """(index of the medium, extinction (3,)) of the highest-priority solid in `inside`.
    With static priorities (always, from `media_table`) a chain of selects over the
    solids in priority order: no argmax, and no gather of the medium's row."""
    dt = table.ior.dtype
    if table.ior.shape[0] == 0:
        return jnp.ones((), dt), jnp.zeros((3,), dt)
    order = _static_order(table)
    if order is None:
        pr = jnp.where(inside, table.priority, _NO_PRIORITY)
        i = jnp.argmax(pr)
        anyin = jnp.any(inside)
        return jnp.where(anyin, table.ior[i], 1.0), jnp.where(anyin, table.extinction[i], 0.0)
    n, e = jnp.ones((), dt), jnp.zeros((3,), dt)
    for m in order:
        n = jnp.where(inside[m], table.ior[m], n)
        e = jnp.where(inside[m], table.extinction[m], e)
    return n, e


def is_interface(table: MediaTable, inside, medium):
    """Whether the surface of medium solid `medium` is a true interface given `inside`."""
    if table.ior.shape[0] == 0:
        return jnp.ones((), bool)
    prio = table.priority
    if isinstance(prio, np.ndarray) and np.all(prio == prio[0]):
        return jnp.ones((), bool)  # equal priorities: every surface is an interface
    medium = jnp.asarray(medium, jnp.int32)
    m = jnp.arange(table.ior.shape[0], dtype=jnp.int32)
    others = inside & (m != medium)
    p_other = jnp.max(jnp.where(others, table.priority, _NO_PRIORITY))
    own = jnp.asarray(table.priority)[jnp.clip(medium, 0, None)]
    return (medium < 0) | (p_other <= own)


def toggled(inside, medium):
    """The inside mask after crossing the surface of `medium` (no-op for -1)."""
    if inside.shape[0] == 0:
        return inside
    m = jnp.arange(inside.shape[0], dtype=jnp.int32)
    return jnp.where(m == jnp.asarray(medium, jnp.int32), ~inside, inside)
