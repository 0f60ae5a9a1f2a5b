"""Recover the scattering coefficients of marble from an image: render the middle sphere
of examples/scenes/marble_scales.toml (10 mm per scene unit) with the measured marble
coefficients (Jensen et al. 2001), then fit sigma_a and sigma_s per RGB channel starting
from every coefficient off by a factor 2, with Levenberg-Marquardt (glassmilk's `fit`).

Writes fit_marble.png (target | fit | difference), fit_marble_loss.png (loss per step),
fit_marble.exr (the fitted render, linear) and fit_marble.toml (the fitted material), and
prints the recovered and true coefficients and the time.

    python examples/fit_marble.py                  # 72x32 px, 16 spp, 32 BSSRDF samples
    python examples/fit_marble.py --quick          # 36x16 px, 2 spp, 4 samples, 3 steps
    python examples/fit_marble.py --noisy          # target: another seed, 4x spp (independent noise)
    python examples/fit_marble.py --target ref.exr # fit an image of the whole scene instead
"""

from __future__ import annotations

import os
import time

import numpy as np

from _example_common import SCENES, fit_settings, parser, report_fit, script_main

MATERIAL = "marble_mid"


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--noisy", action="store_true", help="render the target with seed + 1 and 4x spp (independent noise)")
    p.add_argument("--target", help="fit this image of the scene (at the fit's resolution) instead of rendering one")
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm")
    p.add_argument("--max-steps", type=int, help="solver steps (default 60, 3 with --quick)")
    args = p.parse_args(argv)

    import jax.numpy as jnp

    import fit
    import render

    t0 = time.perf_counter()
    settings = fit_settings(args)
    scene = render.load_scene(os.path.join(SCENES, "marble_scales.toml"), dtype=jnp.float32, **settings)
    k = 8 if args.quick else 4
    scene = scene.with_camera(width=scene.camera.width // k, height=scene.camera.height // k)
    true = scene.material_params(MATERIAL)
    sa_true, ss_true = np.asarray(true["sigma_a"], np.float64), np.asarray(true["sigma_s"], np.float64)
    init = {MATERIAL: {"sigma_a": 2 * sa_true, "sigma_s": 2 * ss_true}}
    if args.target:
        target = args.target
    elif args.noisy:
        # a measurement-like target: another seed and 4x the fit's samples per pixel
        better = scene.with_settings(spp=4 * scene.settings.spp, seed=scene.settings.seed + 1)
        target = np.asarray(render.render(better))
    else:
        # noise-free: the fit's own function at the truth (its key, and its sampling
        # frozen where the fit freezes it, at the start)
        import equinox as eqx

        start = scene.with_material(MATERIAL, **init[MATERIAL]).with_frozen_sampling()
        target = np.asarray(render.render(eqx.tree_at(lambda s: s.translucent, start, scene.translucent)))
    steps = args.max_steps or (3 if args.quick else 60)
    cam, st = scene.camera, scene.settings
    print(f"fit_marble: {cam.width}x{cam.height} px, spp {st.spp}, sss_samples {st.sss_samples}, solver {args.solver}, "
          f"start: every coefficient x2", flush=True)
    res = fit.fit_materials(scene, target, MATERIAL, init=init, solver=args.solver, max_steps=steps,
                            resample=2 if (args.noisy or args.target) else 0)
    return report_fit("fit_marble", res, MATERIAL, sa_true, ss_true, args, "examples/scenes/marble_scales.toml", t0)

if __name__ == "__main__":
    script_main(main)
