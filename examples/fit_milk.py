"""Fit skim milk to an image: render examples/scenes/milk_sphere.toml with the skim milk
preset as the target (another seed and 4x the fit's samples per pixel, so its noise is
independent of the fit's, like a measurement), then fit sigma_a and sigma_s per RGB
channel starting from whole milk (sigma_s 3.6x too large), with Levenberg-Marquardt.

Writes fit_milk.png (target | fit | difference), fit_milk_loss.png (loss per step),
fit_milk.exr (the fitted render, linear) and fit_milk.toml (the fitted material), and
prints the recovered and true coefficients with standard errors, and the time.

    python examples/fit_milk.py              # 32x32 px, 16 spp, 32 BSSRDF samples (target: 64 spp)
    python examples/fit_milk.py --quick      # 8x8 px, 2 spp, 4 samples, 3 steps
"""

from __future__ import annotations

import os
import time

import numpy as np

from _example_common import SCENES, fit_settings, parser, report_fit, script_main

MATERIAL = "milk"


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm")
    p.add_argument("--max-steps", type=int, help="solver steps per solve (default 60, 3 with --quick)")
    args = p.parse_args(argv)

    import jax.numpy as jnp

    import dipole
    import fit
    import render

    t0 = time.perf_counter()
    settings = fit_settings(args)
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=jnp.float32, **settings)
    size = 8 if args.quick else 32
    scene = scene.with_camera(width=size, height=size)
    skim = dipole.presets["skimmilk"]
    sa_true, ss_true = np.asarray(skim.sigma_a, np.float64), np.asarray(skim.sigma_s, np.float64)
    truth = scene.with_material(MATERIAL, sigma_a=sa_true, sigma_s=ss_true)
    target = np.asarray(render.render(truth.with_settings(spp=4 * scene.settings.spp, seed=scene.settings.seed + 1)))
    steps = args.max_steps or (3 if args.quick else 60)
    cam, st = scene.camera, scene.settings
    print(f"fit_milk: {cam.width}x{cam.height} px, spp {st.spp}, sss_samples {st.sss_samples}, solver {args.solver}, "
          f"target: skim milk at {4 * st.spp} spp, start: whole milk", flush=True)
    res = fit.fit_materials(scene, target, MATERIAL, solver=args.solver, max_steps=steps,
                            resample=0 if args.quick else 2)
    return report_fit("fit_milk", res, MATERIAL, sa_true, ss_true, args, "examples/scenes/milk_sphere.toml", t0)

if __name__ == "__main__":
    script_main(main)
