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
    priority: jnp.ndarray  # (M,) int32 (static values)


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
        return MediaTable(jnp.zeros((0,), dt), jnp.zeros((0, 3), dt), jnp.zeros((0,), jnp.int32))
    prio = jnp.asarray(lay.priority[lay.media], jnp.int32)
    return MediaTable(jnp.stack(iors), jnp.stack(ext), prio)


def current(table: MediaTable, inside):
    """(index of the medium, extinction (3,)) of the highest-priority solid in `inside`."""
    if table.ior.shape[0] == 0:
        return jnp.ones((), table.ior.dtype), jnp.zeros((3,), table.ior.dtype)
    pr = jnp.where(inside, table.priority, _NO_PRIORITY)
    i = jnp.argmax(pr)
    anyin = jnp.any(inside)
    return jnp.where(anyin, table.ior[i], 1.0), jnp.where(anyin, table.extinction[i], 0.0)


def is_interface(table: MediaTable, inside, medium):
    """Whether the surface of medium solid `medium` is a true interface given `inside`."""
    if table.ior.shape[0] == 0:
        return jnp.ones((), bool)
    medium = jnp.asarray(medium, jnp.int32)
    m = jnp.arange(table.ior.shape[0], dtype=jnp.int32)
    others = inside & (m != medium)
    p_other = jnp.max(jnp.where(others, table.priority, _NO_PRIORITY))
    own = table.priority[jnp.clip(medium, 0, None)]
    return (medium < 0) | (p_other <= own)


def toggled(inside, medium):
    """The inside mask after crossing the surface of `medium` (no-op for -1)."""
    if inside.shape[0] == 0:
        return inside
    m = jnp.arange(inside.shape[0], dtype=jnp.int32)
    return jnp.where(m == jnp.asarray(medium, jnp.int32), ~inside, inside)
