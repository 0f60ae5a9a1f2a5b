"""Photon beam diffusion as a translucent material's model (``model = "pbd"``).

The profile is `dipole.pbd_profile` (tabulated multiple + single scattering of a
semi-infinite medium, Habel et al. 2013), used with the same probe-ray machinery as the
dipole (`render._bssrdf`): radii are sampled from the table (`dipole.pbd_sample_radius`)
and the single-scattering part is the table's, evaluated at the same probe points, in
place of J01's single scattering.

Tables depend on the relative index eta = ior / n_outside and on g, both traced. They are
built once per render, inside the compiled program but before the chunk loop
(`attach_tables`), for every translucent material and every index a PBD surface can sit
in (air, and the ior of each medium whose shapes have a lower priority than the highest
PBD shape: a static list, `_outside_rows`), one table per channel only where g differs
between the channels; a shading
point picks the table of the index nearest to the medium actually around it. Two sets are
built: the profile's, from the current (differentiable) coefficients, and the sampling
one, from the frozen coefficients where sampling is frozen (`Scene.with_frozen_sampling`),
else the same tables under `stop_gradient`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

import dipole

from ._scene import Scene


class Tables(NamedTuple):
    n_out: jnp.ndarray  # (K,) candidate outside indices
    value: dipole.PBDTable  # leaves (n_translucent, K, 3, N_RHO, N_RADIUS)
    sampling: dipole.PBDTable  # the same, never differentiated


def uses_pbd(scene: Scene) -> bool:
    return any(m.mtype == "translucent" and m.model == "pbd" for m in scene.structure.materials)


def pbd_flags(scene: Scene) -> jnp.ndarray:
    """(n_translucent,) bool: which translucent materials use PBD."""
    return jnp.asarray([m.model == "pbd" for m in scene.structure.materials if m.mtype == "translucent"])


def _outside_rows(structure) -> tuple[tuple[str, int], ...]:
    """(material type, row) of every medium that can lie around the surface of a PBD
    shape, from the priorities alone (static): a surface inside a solid of higher
    priority is no interface, and overlapping solids have different priorities, so the
    medium around a PBD surface is a solid of lower priority than its shape, or air."""
    models = {m.name: m.model for m in structure.materials if m.mtype == "translucent"}
    top = max(s.priority for s in structure.shapes if s.mtype == "translucent" and models[s.material] == "pbd")
    rows = []
    for s in structure.shapes:
        if s.mtype in ("dielectric", "translucent") and s.priority < top and (s.mtype, s.mindex) not in rows:
            rows.append((s.mtype, s.mindex))
    return tuple(rows)


def _candidates(scene: Scene):
    """Outside indices a PBD surface can meet: air, and the media of lower priority."""
    ior = {"dielectric": scene.dielectric.ior, "translucent": scene.translucent.ior}
    ns = [jnp.ones((1,), scene.dtype)]
    ns += [ior[t][i][None] for t, i in _outside_rows(scene.structure)]
    return jnp.concatenate(ns)


def _build(ior, g, n_out):
    """Tables (n_translucent, K, 3, ...) of eta = ior / n_out for every material and
    candidate index. Where every material's g is the same in its three channels (the
    presets), one table per (material, index) is built and shared by the channels: the
    same numbers as three, a third of the work (`lax.cond` runs one branch).

    Every (material, index[, channel]) combination is one element of a single flat `vmap`
    of `dipole.pbd_table`. (Nesting a vmap over the indices around `dipole.pbd_tables`'
    vmap over channels gave, under JAX 0.10 on the CPU, the multiple-scattering table of
    the first index for every index: milk inside glass got the table of milk in air;
    tests/test_render_pbd.py checks the tables against direct evaluation.)"""
    nm, nk = ior.shape[0], n_out.shape[0]
    eta = (ior[:, None] / n_out[None, :]).reshape(-1)  # (nm * nk,)
    g = jnp.broadcast_to(g, (nm, 3))

    def one(g):
        gg = jnp.broadcast_to(g[:, None, 0], (nm, nk)).reshape(-1)
        t = jax.vmap(dipole.pbd_table)(eta, gg)
        return jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x.reshape((nm, nk, 1) + x.shape[1:]), (nm, nk, 3) + x.shape[1:]), t)

    def three(g):
        e3 = jnp.repeat(eta, 3)
        g3 = jnp.broadcast_to(g[:, None, :], (nm, nk, 3)).reshape(-1)
        t = jax.vmap(dipole.pbd_table)(e3, g3)
        return jax.tree_util.tree_map(lambda x: x.reshape((nm, nk, 3) + x.shape[1:]), t)

    return jax.lax.cond(jnp.all(g == g[:, :1]), one, three, g)


def attach_tables(scene: Scene) -> Scene:
    """The scene with its PBD tables filled in (unchanged if no material uses PBD)."""
    if not uses_pbd(scene):
        return scene
    from ._scene import _replace_static

    sg = jax.lax.stop_gradient
    n_out = sg(_candidates(scene))
    tr = scene.translucent
    value = _build(tr.ior, tr.g, n_out)
    if scene.frozen_sampling is not None:
        fz = scene.frozen_sampling
        sampling = jax.tree_util.tree_map(sg, _build(sg(fz.ior), sg(fz.g), n_out))
    else:
        sampling = jax.tree_util.tree_map(sg, value)
    return _replace_static(scene, sss_tables=Tables(n_out, value, sampling))


def tables_for(scene: Scene, mi, n_out) -> tuple[dipole.PBDTable, dipole.PBDTable]:
    """(value, sampling) per-channel tables of translucent material `mi` for the
    outside index nearest to `n_out`."""
    tb = scene.sss_tables
    k = jnp.argmin(jnp.abs(tb.n_out - jax.lax.stop_gradient(n_out)))
    pick = lambda t: jax.tree_util.tree_map(lambda x: x[mi, k], t)
    return pick(tb.value), pick(tb.sampling)
