"""Photon beam diffusion as a translucent material's model (``model = "pbd"``).

The profile is `dipole.pbd_profile` (tabulated multiple + single scattering of a
semi-infinite medium, Habel et al. 2013), used with the same probe-ray machinery as the
dipole (`render._bssrdf`): radii are sampled from the table (`dipole.pbd_sample_radius`)
and the single-scattering part is the table's, evaluated at the same probe points, in
place of J01's single scattering.

Tables depend on the relative index eta = ior / n_outside and on g, both traced. They are
built once per render, inside the compiled program but before the chunk loop
(`attach_tables`), for every translucent material and every index the material can sit in
(air, each dielectric's and each translucent material's ior: a static list); a shading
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


def _candidates(scene: Scene):
    ns = [jnp.ones((1,), scene.dtype)]
    if scene.dielectric.ior.shape[0]:
        ns.append(scene.dielectric.ior)
    ns.append(scene.translucent.ior)
    return jnp.concatenate(ns)


def _build(ior, g, n_out):
    per = jax.vmap(lambda n, gm, i: dipole.pbd_tables(i / n, gm), in_axes=(0, None, None))  # over K
    return jax.vmap(lambda gm, i: per(n_out, gm, i))(g, ior)  # over materials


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
