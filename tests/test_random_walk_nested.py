"""The random walk's next-event estimate to a point light when the medium sits inside
glass (render/_random_walk.py `_nee`): the light is in air, so the radiance scale is
(n_air / n_medium)^2, not (n_glass / n_medium)^2, and the connection bends as through a
thin wall.

Compared against: the same medium without the glass. A thin glass shell (2 % of the
radius) between milk and air changes what leaves and enters by the Fresnel
transmittance of one more interface (T_total = T1 T2 / (1 - R1 R2): 0.955 against
0.983 at normal incidence for n = 1.3 | 1.5 | 1), so the shell's image is 0.90-1.0 of the
bare one; the old scale (n_glass^2 too much) gave about 2x."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import render

MEDIUM = {"type": "translucent", "sigma_a": [0.2, 0.2, 0.2], "sigma_s": [6.0, 6.0, 6.0], "g": 0.0, "ior": 1.3,
          "model": "random_walk"}


def _scene(shell: bool):
    shapes = [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "milk", "priority": 2}]
    materials = {"milk": MEDIUM}
    if shell:
        shapes.append({"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.02, "material": "glass",
                       "priority": 1})
        materials["glass"] = {"type": "dielectric", "ior": 1.5}
    return render.scene_from_dict({
        "camera": {"eye": [0.0, 0.0, 6.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 22,
                   "width": 8, "height": 8},
        "render": {"spp": 16, "max_depth": 8, "walk_events": 512, "chunk_size": 1024},
        "lights": [{"type": "point", "position": [3.0, 2.0, 4.0], "intensity": 30.0}],
        "materials": materials, "shapes": shapes}, dtype=jnp.float32)


def test_point_light_through_a_thin_glass_shell():
    means = {}
    for shell in (False, True):
        scene = _scene(shell)
        imgs = np.stack([np.asarray(render.render(scene, jax.random.key(k)), np.float64) for k in range(2)])
        d = (imgs[0] - imgs[1]).mean(axis=-1).ravel()  # pixels are independent, channels not
        means[shell] = (imgs.mean(), np.std(d) / 2 / np.sqrt(d.size))  # the mean of two keys and its error
    (bare, se_b), (glass, se_g) = means[False], means[True]
    assert bare > 1e-3, "a black image proves nothing"
    ratio = glass / bare
    se = ratio * np.hypot(se_b / bare, se_g / glass)
    print(f"shell / bare = {ratio:.4f} +- {se:.4f}")
    assert 0.88 - 3 * se < ratio < 1.0 + 3 * se, (ratio, se)
