"""Whitted against path transport on a scene with a Mitsuba volumetric reference.

    python benchmarks/transport.py [--scene glass_of_milk] [--spp 16] [--sss-samples 8]

The scene is rendered at 1/8 resolution (each pixel the box-filtered average of an 8x8
block of the full resolution; the glass of milk's reference, half resolution pooled 4x4,
is the same), once with transport "whitted" and once with "path", and compared with the
reference in tests/data/. Printed per transport: the relative mean error over the whole
image, over the pixels whose every sample first meets the table (shape 0: light that
reaches the table through the glass, the caustics, is only in path transport) and over
the rest, the relative RMSE of the whole image, and the time (compilation included).
Translucent materials stay dipoles either way.
"""

from __future__ import annotations

import argparse
import os
import time

import jax.numpy as jnp
import numpy as np

import render
from render._image_io import read_image
from render._integrator import COMPONENTS
from render._metrics import relative_rmse

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
REFERENCES = {"glass_of_milk": "glass_of_milk_volpath_half_x4.exr", "milk_sphere": "milk_sphere_volpath_x8.exr",
              "milk_in_glass_sphere": "milk_in_glass_sphere_volpath_x8.exr"}


def render_eighth(name: str, transport: str, spp: int, sss: int):
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", name + ".toml"), spp=spp, sss_samples=sss,
                              transport=transport, dtype=jnp.float32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    t0 = time.perf_counter()
    views = {k: np.asarray(v, np.float64) for k, v in render.render(scene, aovs=True).items()}
    return sum(views[k] for k in COMPONENTS), views["shape"][..., 0], time.perf_counter() - t0


def _rel(a, b, mask):
    return float(a[mask].mean() / b[mask].mean() - 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="glass_of_milk", choices=sorted(REFERENCES))
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--sss-samples", type=int, default=8)
    args = ap.parse_args(argv)
    ref = np.asarray(read_image(os.path.join(ROOT, "tests", "data", REFERENCES[args.scene])), np.float64)
    print(f"{args.scene} at 1/8 resolution, spp {args.spp} ({args.spp * 64} samples per 8x8 block), "
          f"sss_samples {args.sss_samples}")
    print("| transport | mean error: image | table | rest | rel. RMSE | time (s) |")
    print("|---|---|---|---|---|---|")
    for transport in ("whitted", "path"):
        img, shape, dt = render_eighth(args.scene, transport, args.spp, args.sss_samples)
        table = shape == 0
        everything = np.ones_like(table)
        print(f"| {transport} | {_rel(img, ref, everything):+.1%} | {_rel(img, ref, table):+.1%} | "
              f"{_rel(img, ref, ~table):+.1%} | {relative_rmse(img, ref):.1%} | {dt:.0f} |", flush=True)


if __name__ == "__main__":
    main()
