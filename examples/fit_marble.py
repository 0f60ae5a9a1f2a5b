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

from _example_common import SCENES, parser, script_main

MATERIAL = "marble_mid"


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--noisy", action="store_true", help="render the target with seed + 1 and 4x spp (independent noise)")
    p.add_argument("--target", help="fit this image of the scene (at the fit's resolution) instead of rendering one")
    p.add_argument("--solver", choices=("lm", "gn", "bfgs"), default="lm")
    p.add_argument("--max-steps", type=int, help="solver steps (default 60, 3 with --quick)")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import fit
    import render
    from render._image_io import write_image

    t0 = time.perf_counter()
    settings = dict(spp=2, sss_samples=4, light_samples=1) if args.quick else dict(spp=16, sss_samples=32, light_samples=1)
    if args.spp is not None:
        settings["spp"] = args.spp
    if args.seed is not None:
        settings["seed"] = args.seed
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
    m = res.materials[MATERIAL]
    print(res.summary())
    print(f"{'':10}{'channel':>8}{'true':>12}{'fitted':>12}{'+-':>10}{'error':>9}")
    for key, val, err, tru in (("sigma_a", m.sigma_a, m.sigma_a_err, sa_true), ("sigma_s", m.sigma_s, m.sigma_s_err, ss_true)):
        for c, name in enumerate("RGB"):
            print(f"{key:10}{name:>8}{tru[c]:12.5g}{val[c]:12.5g}{err[c]:10.2g}{100 * (val[c] / tru[c] - 1):8.2f}%")
    os.makedirs(args.out, exist_ok=True)
    paths = {
        "png": os.path.join(args.out, "fit_marble.png"),
        "loss": os.path.join(args.out, "fit_marble_loss.png"),
        "exr": os.path.join(args.out, "fit_marble.exr"),
        "toml": os.path.join(args.out, "fit_marble.toml"),
    }
    fit.side_by_side(paths["png"], res)
    fit.loss_curve(paths["loss"], res)
    write_image(paths["exr"], res.images[0])
    fit.write_fitted_toml(paths["toml"], res, source="examples/scenes/marble_scales.toml")
    seconds = time.perf_counter() - t0
    print(f"fit_marble: done in {seconds:.1f} s (compile included); wrote {', '.join(paths.values())}", flush=True)
    return {**paths, "result": res, "seconds": seconds, "true": (sa_true, ss_true)}


if __name__ == "__main__":
    script_main(main)
