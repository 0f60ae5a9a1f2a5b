"""Shared command line and output for the example scripts (not an example itself).

Every example loads one TOML scene from ``examples/scenes/`` (the scene file is the source
of truth), applies command-line overrides, renders it, writes ``NAME.png`` (sRGB) and
``NAME.exr`` (linear float32) into ``--out`` and prints the render time.

``--quick`` is the tiny setting the test suite uses: 1/8 of the resolution, 1 sample per
pixel, 1 shadow sample and 2 BSSRDF samples. It only checks that the example runs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
SCENES = os.path.join(HERE, "scenes")
DEFAULT_OUT = os.path.join(HERE, "out")

# the --quick setting: tiny, for the test suite
QUICK_SCALE = 8
QUICK = dict(spp=1, light_samples=1, sss_samples=2)


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help=f"tiny setting for tests: 1/{QUICK_SCALE} resolution, "
                        f"spp {QUICK['spp']}, light_samples {QUICK['light_samples']}, sss_samples {QUICK['sss_samples']}")
    p.add_argument("--out", default=DEFAULT_OUT, help="output folder (default: examples/out/)")
    p.add_argument("--spp", type=int, help="camera samples per pixel (default: the scene's, or 1 with --quick)")
    p.add_argument("--seed", type=int, help="random seed (default: the scene's)")
    return p


def load(scene_file: str, args, **settings):
    """The example's scene with the command line applied. `settings` are the example's
    own [render] overrides (the full setting); --quick and --spp/--seed win over them."""
    import jax.numpy as jnp

    import render

    over = {k: v for k, v in settings.items() if v is not None}
    if args.quick:
        over.update(QUICK)
    if args.spp is not None:
        over["spp"] = args.spp
    if args.seed is not None:
        over["seed"] = args.seed
    scene = render.load_scene(os.path.join(SCENES, scene_file), dtype=jnp.float32, **over)
    if args.quick:
        cam = scene.camera
        scene = scene.with_camera(width=max(1, cam.width // QUICK_SCALE), height=max(1, cam.height // QUICK_SCALE))
    return scene


def render_and_write(name: str, scene, args, *, exposure: float = 0.0) -> dict:
    """Render, check, write NAME.png and NAME.exr into args.out, print the time (wall
    clock, and the CPU time of this process, which other processes on the machine do not
    inflate). Returns {"png", "exr": paths, "seconds", "cpu_seconds": floats, "image"}."""
    import numpy as np

    import render
    from render import write_image

    os.makedirs(args.out, exist_ok=True)
    s, cam = scene.settings, scene.camera
    print(f"{name}: {cam.width}x{cam.height}, spp {s.spp}, max_depth {s.max_depth}, light_samples {s.light_samples}, "
          f"sss_samples {s.sss_samples}, branching {s.branching}", flush=True)
    from render import _progress

    _progress.begin(enabled=not args.quick)  # chunks done and time left, on stderr
    t0, c0 = time.perf_counter(), time.process_time()
    img = np.asarray(render.render(scene, progress=not args.quick))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    if not np.all(np.isfinite(img)):
        raise SystemExit(f"{name}: the render has {int(np.sum(~np.isfinite(img)))} non-finite values")
    png = os.path.join(args.out, f"{name}.png")
    exr = os.path.join(args.out, f"{name}.exr")
    write_image(exr, img)
    write_image(png, img, exposure=exposure)
    print(f"{name}: rendered in {seconds:.1f} s wall, {cpu:.1f} s CPU (compile included); wrote {png} and {exr}",
          flush=True)
    return {"png": png, "exr": exr, "seconds": seconds, "cpu_seconds": cpu, "image": img}


def example(name: str, scene_file: str, description: str, argv=None, *, exposure: float = 0.0, **settings) -> dict:
    """The whole of a plain example: parse argv, load, render, write."""
    args = parser(description).parse_args(argv)
    scene = load(scene_file, args, **settings)
    return render_and_write(name, scene, args, exposure=exposure)


def script_main(main) -> None:
    """`if __name__ == "__main__": script_main(main)`: exit status 0 on success."""
    main(sys.argv[1:])
    sys.exit(0)


# -- the fitting examples (fit_milk, fit_marble) --------------------------------------------
def fit_settings(args) -> dict:
    """Render settings of a fitting example: the fit's samples (tiny with --quick), with
    --spp / --seed applied."""
    settings = dict(spp=2, sss_samples=4, light_samples=1) if args.quick else dict(spp=16, sss_samples=32, light_samples=1)
    if args.spp is not None:
        settings["spp"] = args.spp
    if args.seed is not None:
        settings["seed"] = args.seed
    return settings


def report_fit(name: str, res, material: str, sa_true, ss_true, args, source: str, t0: float) -> dict:
    """Print the recovered against the true coefficients (with standard errors and z),
    write NAME.png (target | fit | difference), NAME_loss.png, NAME.exr (the fitted
    render) and NAME.toml (the fitted material) into --out; return their paths, the result
    and the time since `t0`."""
    import fit
    from render import write_image

    m = res.materials[material]
    print(res.summary())
    print(f"{'':10}{'channel':>8}{'true':>12}{'fitted':>12}{'+-':>10}{'error':>9}{'z':>7}")
    for key, val, err, tru in (("sigma_a", m.sigma_a, m.sigma_a_err, sa_true), ("sigma_s", m.sigma_s, m.sigma_s_err, ss_true)):
        for c, ch in enumerate("RGB"):
            print(f"{key:10}{ch:>8}{tru[c]:12.5g}{val[c]:12.5g}{err[c]:10.2g}{100 * (val[c] / tru[c] - 1):8.2f}%"
                  f"{(val[c] - tru[c]) / err[c]:7.2f}")
    os.makedirs(args.out, exist_ok=True)
    paths = {k: os.path.join(args.out, f"{name}{suffix}") for k, suffix in
             (("png", ".png"), ("loss", "_loss.png"), ("exr", ".exr"), ("toml", ".toml"))}
    fit.side_by_side(paths["png"], res)
    fit.loss_curve(paths["loss"], res)
    write_image(paths["exr"], res.images[0])
    fit.write_fitted_toml(paths["toml"], res, source=source)
    seconds = time.perf_counter() - t0
    print(f"{name}: done in {seconds:.1f} s (compile included); wrote {', '.join(paths.values())}", flush=True)
    return {**paths, "result": res, "seconds": seconds, "true": (sa_true, ss_true)}
