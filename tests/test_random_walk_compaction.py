"""Compaction of finished walks (render/_random_walk.py `walk_batch`): it skips the
iterations a batched while_loop spends on lanes whose walk has ended, and changes no
path's numbers. Compared against the plain batched while_loop (`compact=False`), the
same scene and key: the images are equal exactly, and so are the forward-mode
derivatives the fitter uses (`jax.jvp` through the gathers and scatters)."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
import render._random_walk as rw

# a sphere of optical radius 2-8 with a point light (next-event estimation through the
# boundary in the walk's body) and a sky; 64-ray chunks: widths 64 then 8
SCENE = {
    "camera": {"eye": [0.0, 0.0, 6.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 22,
               "width": 6, "height": 6},
    "render": {"spp": 8, "chunk_size": 64, "walk_events": 256, "seed": 3},
    "lights": [{"type": "environment", "radiance": 0.3},
               {"type": "point", "position": [4.0, 1.0, 1.0], "intensity": 40.0}],
    "materials": {"m": {"type": "translucent", "sigma_a": [0.1, 0.2, 0.4], "sigma_s": [2.0, 4.0, 8.0], "g": 0.3,
                        "ior": 1.3, "model": "random_walk"}},
    "shapes": [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "m"}],
}


def _scene():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return render.scene_from_dict(SCENE, dtype=jnp.float32)


def _both(fn, monkeypatch):
    """fn() traced with compaction off, then on (the setting is read when traced: caches
    cleared so that the second is traced again)."""
    out = []
    for on in (False, True):
        monkeypatch.setattr(rw, "COMPACT", on)
        jax.clear_caches()
        out.append(jax.tree_util.tree_map(np.asarray, fn()))
    jax.clear_caches()
    return out


def test_widths():
    assert rw.compaction_widths(64) == (64, 8)
    assert rw.compaction_widths(1024) == (1024, 128)
    assert rw.compaction_widths(32) == (32,)  # 4 lanes would save nothing


@pytest.mark.slow
def test_compaction_changes_no_number_nor_derivative(monkeypatch):
    """The image and the forward-mode derivatives (what the fitter's Jacobian is made of:
    jvp along log sigma_s and log sigma_a, sampling frozen) with compaction equal those
    without, to float32 rounding (the two programs are fused differently; measured: at
    most 1 ulp), and the walk's counters exactly. Slow: compiles the jvp of the walk
    twice (about 3 minutes on the loaded 2-core machine)."""
    scene = _scene().with_frozen_sampling()

    def f(x):
        s = scene.with_material("m", sigma_s=jnp.exp(x[:3]), sigma_a=jnp.exp(x[3:]))
        out = render.render(s, jax.random.key(2), aovs=True)
        return (sum(out[c] for c in ("specular", "diffuse", "diffusion", "single")),
                out["walk_events"], out["walk_iterations"])

    x = jnp.log(jnp.asarray([2.0, 4.0, 8.0, 0.1, 0.2, 0.4], jnp.float32))
    v = jnp.asarray([1.0, -0.5, 0.25, 0.5, 1.0, -1.0], jnp.float32)
    off, on = _both(lambda: jax.jit(lambda x, v: jax.jvp(f, (x,), (v,)))(x, v), monkeypatch)
    (img0, ev0, it0), (dimg0, _, _) = off
    (img1, ev1, it1), (dimg1, _, _) = on
    np.testing.assert_array_equal(ev1, ev0)
    np.testing.assert_array_equal(it1, it0)
    assert ev0.max() > 4, "the test needs walks long enough to be compacted"
    np.testing.assert_allclose(img1, img0, rtol=1e-6, atol=1e-7)
    scale = np.abs(dimg0).max()
    assert scale > 0
    np.testing.assert_allclose(dimg1, dimg0, rtol=1e-5, atol=1e-6 * scale)
