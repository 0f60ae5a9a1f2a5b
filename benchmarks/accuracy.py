"""The dipole's accuracy: our renders against Mitsuba 3's volumetric path tracer.

    python benchmarks/accuracy.py [--spp 256] [--sss-samples 32] [--quick]

Each translucent scene is rendered at 1/8 resolution, whose pixels are 8x8 block averages
of a full-resolution render (box filter), and compared with the 8x8-pooled Mitsuba
reference in tests/data/ (glass_of_milk: the half-resolution reference pooled 4x4, i.e.
8x8 of full resolution). Printed per scene: relative RMSE and relative mean error for the
diffusion term alone and with single scattering, and the reference's own noise per block.
"""

from __future__ import annotations

import argparse
import os
import re
import time

import jax.numpy as jnp

import render
from render._image_io import read_image
from render._metrics import relative_mean_error, relative_rmse

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SCENES = {
    "milk_sphere": "milk_sphere_volpath",
    "skim_vs_whole": "skim_vs_whole_volpath",
    "marble_scales": "marble_scales_volpath",
    "milk_in_glass_sphere": "milk_in_glass_sphere_volpath",
    "glass_of_milk": "glass_of_milk_volpath_half",
}


def reference(name: str):
    stem = SCENES[name]
    suffix = "_x4.exr" if name == "glass_of_milk" else "_x8.exr"
    img = read_image(os.path.join(ROOT, "tests", "data", stem + suffix))
    with open(os.path.join(ROOT, "tests", "data", stem + ".noise.txt")) as f:
        text = f.read()
    m = re.search(r"block8x8: rmse \S+ relative_to_mean ([\d.]+)%", text)
    noise = float(m.group(1)) / 100 if m else float("nan")
    if name == "glass_of_milk":  # its file is at half resolution: 4x4 there is 8x8 here
        m = re.search(r"block4x4: rmse \S+ relative_to_mean ([\d.]+)%", text)
        noise = float(m.group(1)) / 100
    return img, noise


def run(name: str, spp: int, sss: int, single: bool):
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", name + ".toml"), spp=spp, sss_samples=sss,
                              dtype=jnp.float32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    if not single:
        for m in scene.structure.materials:
            if m.mtype == "translucent":
                scene = _without_single(scene)
                break
    t0 = time.perf_counter()
    img = render.render(scene)
    img.block_until_ready()
    return img, time.perf_counter() - t0


def _without_single(scene):
    import dataclasses

    from render._scene import Structure, _replace_static

    mats = tuple(dataclasses.replace(m, single_scattering=False) if m.mtype == "translucent" else m
                 for m in scene.structure.materials)
    return _replace_static(scene, structure=Structure(scene.structure.shapes, mats))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--sss-samples", type=int, default=32)
    ap.add_argument("--quick", action="store_true", help="a smoke run: 4 spp, 4 sss samples, two scenes")
    args = ap.parse_args(argv)
    names = list(SCENES)
    if args.quick:
        args.spp, args.sss_samples, names = 4, 4, names[:2]
    print(f"spp {args.spp} (at 1/8 resolution: {args.spp * 64} samples per 8x8 block), sss_samples {args.sss_samples}")
    print(f"| scene | diffusion only: rel. RMSE | mean error | + single scattering: rel. RMSE | mean error | reference noise | time (s) |")
    print("|---|---|---|---|---|---|---|")
    for name in names:
        ref, noise = reference(name)
        row = []
        total = 0.0
        for single in (False, True):
            img, dt = run(name, args.spp, args.sss_samples, single)
            total += dt
            row += [relative_rmse(img, ref), relative_mean_error(img, ref)]
        print(f"| {name} | {row[0]:.1%} | {row[1]:+.1%} | {row[2]:.1%} | {row[3]:+.1%} | {noise:.1%} | {total:.0f} |", flush=True)


if __name__ == "__main__":
    main()
