"""The model ladder, measured: each translucent model's error against Mitsuba 3's volumetric
references, and its time, per scene.

    python benchmarks/ladder.py [--spp 64] [--sss-samples 16] [--models dipole,dipole+ss,pbd,random_walk]
                                [--scenes milk_sphere,marble_scales,...] [--quick]

Each scene renders at 1/8 resolution (its pixels are 8x8 block averages of a full
render, box filter) and is compared with the 8x8-pooled reference in tests/data/
(glass_of_milk: the half-resolution reference pooled 4x4). Models: "dipole" (J01
diffusion alone), "dipole+ss" (with J01 single scattering, the scene files' default),
"pbd" (photon beam diffusion: tabulated multiple + single scattering), "random_walk"
(volumetric path tracing inside the boundary: exact transport, noisier per sample).
Printed: relative RMSE and mean error over the blocks, the reference's own noise per
block, and the render time after compilation (median of --repeat runs, same process).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from accuracy import SCENES, reference  # noqa: E402

import render  # noqa: E402
from render._metrics import relative_mean_error, relative_rmse  # noqa: E402
from render._scene import Structure, _replace_static  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
MODELS = ("dipole", "dipole+ss", "pbd", "random_walk")


def scene_for(name: str, model: str, spp: int, sss: int):
    sss_model = "dipole" if model.startswith("dipole") else model
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", name + ".toml"), spp=spp, sss_samples=sss,
                              dtype=jnp.float32, sss_model=sss_model)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    single = model != "dipole"
    mats = tuple(dataclasses.replace(m, single_scattering=single) if m.mtype == "translucent" else m
                 for m in scene.structure.materials)
    return _replace_static(scene, structure=Structure(scene.structure.shapes, mats))


def measure(scene, repeat: int):
    img = render.render(scene, jax.random.key(0))
    img.block_until_ready()  # compiles
    times = []
    for k in range(repeat):
        t0 = time.perf_counter()
        img = render.render(scene, jax.random.key(k + 1))
        img.block_until_ready()
        times.append(time.perf_counter() - t0)
    return img, statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--sss-samples", type=int, default=16)
    ap.add_argument("--walk-spp", type=int, default=None, help="spp for random_walk (default: --spp)")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="a smoke run: 2 spp, 2 sss samples, milk_sphere only")
    args = ap.parse_args(argv)
    models = args.models.split(",")
    names = args.scenes.split(",")
    if args.quick:
        args.spp, args.sss_samples, names = 2, 2, ["milk_sphere"]
    for m in models:
        if m not in MODELS:
            ap.error(f"--models: unknown model {m!r} (expected some of {', '.join(MODELS)})")
    print(f"spp {args.spp} (random_walk {args.walk_spp or args.spp}) at 1/8 resolution, sss_samples {args.sss_samples}; "
          f"jax {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    print("| scene | model | rel. RMSE (8x8) | mean error | reference noise | time (s) |")
    print("|---|---|---|---|---|---|")
    for name in names:
        ref, noise = reference(name)
        for model in models:
            spp = (args.walk_spp or args.spp) if model == "random_walk" else args.spp
            img, dt = measure(scene_for(name, model, spp, args.sss_samples), args.repeat)
            print(f"| {name} | {model} | {relative_rmse(img, ref):.1%} | {relative_mean_error(img, ref):+.1%} | {noise:.1%} "
                  f"| {dt:.2f} |", flush=True)


if __name__ == "__main__":
    main()
