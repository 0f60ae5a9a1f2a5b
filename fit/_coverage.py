"""A mask from the scene itself: the pixels that the fitted materials' shapes cover.

`object_coverage` casts an n x n grid of camera rays through every pixel (the pixel's
box filter, as the render samples it) and counts the fraction whose first hit is a shape
made of one of the given materials (a sphere light in front counts as not covered). A
pixel half on the object and half on the background mixes both in the photograph; the
default mask of a fit (`fit_materials(..., mask_object=True)`) takes only pixels the
object covers wholly.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from render._camera import camera_ray
from render._geometry import layout, nearest_hit


@eqx.filter_jit
def _coverage(scene, wanted: jax.Array, n: int):
    cam = scene.camera
    dt = scene.dtype
    S = layout(scene.structure).n_slots
    file_index = jnp.asarray(layout(scene.structure).file_index) if S else jnp.zeros((1,), jnp.int32)
    offs = (jnp.arange(n, dtype=dt) + 0.5) / n
    jx, jy = [a.ravel() for a in jnp.meshgrid(offs, offs)]

    def pixel(row, col):
        def sample(x, y):
            d = camera_ray(cam, row.astype(dt), col.astype(dt), x, y)
            hit = nearest_hit(scene, cam.eye, d, jnp.asarray(-1, jnp.int32), jnp.asarray(False))
            on_shape = (hit.slot >= 0) & (hit.slot < S)
            shape = file_index[jnp.clip(hit.slot, 0, max(S - 1, 0))]
            return on_shape & wanted[shape]

        return jnp.mean(jax.vmap(sample)(jx, jy).astype(dt))

    rows, cols = jnp.meshgrid(jnp.arange(cam.height), jnp.arange(cam.width), indexing="ij")
    return jax.lax.map(lambda rc: jax.vmap(pixel)(rc[0], rc[1]), (rows, cols))


def object_coverage(scene, materials: Sequence[str] | str, samples: int = 4) -> np.ndarray:
    """(H, W) fraction of each pixel's camera rays (a `samples` x `samples` grid) whose
    first hit is a shape made of one of `materials`."""
    if isinstance(materials, str):
        materials = (materials,)
    shapes = scene.structure.shapes
    wanted = np.array([s.material in materials for s in shapes] or [False], bool)
    return np.asarray(_coverage(scene, jnp.asarray(wanted), int(samples)), np.float64)
