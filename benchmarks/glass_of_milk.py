"""The glass of milk with path transport and the random walk, against Mitsuba 3.

    python benchmarks/glass_of_milk.py [--spp 64] [--chunk-size 64] [--models random_walk]
                                       [--transports path] [--walk-events 4096]
                                       [--max-depth D] [--keys 1,2]

`examples/scenes/glass_of_milk.toml` rendered at 1/8 resolution (30x40: each pixel the
box-filtered average of an 8x8 block of the 240x320 image, as the reference
`tests/data/glass_of_milk_volpath_half_x4.exr` is) twice, with independent keys, for
each transport and translucent model asked for. Printed per row: the relative mean
error of the average of the two renders over the whole image, over the pixels whose
first hit is the table (shape 0) and over the rest; the standard error of that mean
(from the spread of the difference of the two renders); the relative RMSE per pixel of
this image against the reference, our noise per pixel (from the two renders' difference),
the reference's noise per pixel (3.84 %, its notes' 4x4 line at half resolution) and
their combination; the scattering events and walk iterations per camera path, the
throughput per camera path that the walk_events cap dropped (`walk_capped`); and the
time of both renders, compilation included. Float32, one device.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import render
from render._image_io import read_image
from render._integrator import COMPONENTS

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
REFERENCE = os.path.join(ROOT, "tests", "data", "glass_of_milk_volpath_half_x4.exr")
REF_NOISE = 0.03843  # relative noise per pixel of the reference (tests/data/README.md)


def load(transport: str, model: str, spp: int, chunk_size, walk_events: int, max_depth=None, sss: int = 8):
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", "glass_of_milk.toml"), spp=spp,
                              transport=transport, sss_model=model, sss_samples=sss, chunk_size=chunk_size,
                              walk_events=walk_events, max_depth=max_depth, dtype=jnp.float32)
    return scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)


def compare(a, b, ref, shape) -> dict:
    """Error statistics of the average of two independent renders a, b against ref."""
    img = 0.5 * (a + b)
    m_ref = ref.mean()
    table = shape == 0
    d = (a - b).mean(axis=-1)  # per pixel
    noise_ours = np.sqrt(np.mean((a - b) ** 2) / 4) / m_ref
    rmse = np.sqrt(np.mean((img - ref) ** 2)) / m_ref
    return dict(mean=img.mean() / m_ref - 1, table=img[table].mean() / ref[table].mean() - 1,
                rest=img[~table].mean() / ref[~table].mean() - 1,
                se=np.std(d, ddof=1) / np.sqrt(d.size) / 2 / m_ref, rmse=rmse, noise=noise_ours,
                combined=np.hypot(noise_ours, REF_NOISE))


def run(transport: str, model: str, spp: int, chunk_size, walk_events: int, max_depth=None, keys=(1, 2)):
    scene = load(transport, model, spp, chunk_size, walk_events, max_depth)
    t0 = time.perf_counter()
    outs = [{k: np.asarray(v, np.float64) for k, v in render.render(scene, jax.random.key(k), aovs=True).items()}
            for k in keys]
    dt = time.perf_counter() - t0
    imgs = [sum(o[c] for c in COMPONENTS) for o in outs]
    ev = np.mean([o["walk_events"].mean() for o in outs]) if "walk_events" in outs[0] else 0.0
    it = np.mean([o["walk_iterations"].mean() for o in outs]) if "walk_iterations" in outs[0] else 0.0
    capped = np.mean([o["walk_capped"].mean() for o in outs]) if "walk_capped" in outs[0] else 0.0
    return imgs, outs[0]["shape"][..., 0], ev, it, capped, dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--chunk-size", type=int, default=64)
    ap.add_argument("--walk-events", type=int, default=4096)
    ap.add_argument("--max-depth", type=int, default=None, help="default: the scene's (10)")
    ap.add_argument("--keys", default="1,2", help="the two renders' keys")
    ap.add_argument("--models", default="random_walk", help="comma-separated: dipole, pbd, random_walk")
    ap.add_argument("--transports", default="path", help="comma-separated: whitted, path")
    args = ap.parse_args(argv)
    ref = np.asarray(read_image(REFERENCE), np.float64)
    print(f"glass_of_milk at 30x40 (1/8 resolution), 2 renders of {args.spp} spp ({args.spp * 64} samples per "
          f"8x8 block each), chunk {args.chunk_size}, walk_events {args.walk_events}, "
          f"max_depth {args.max_depth or 'of the scene'}, keys {args.keys}, float32, {jax.default_backend()}")
    print("| transport | model | mean error: image | table | rest | s.e. of mean | rel. RMSE | noise: ours | "
          "reference | combined | events / path | iterations / path | capped throughput / path | time (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for transport in args.transports.split(","):
        for model in args.models.split(","):
            imgs, shape, ev, it, capped, dt = run(transport, model, args.spp, args.chunk_size, args.walk_events,
                                                  args.max_depth, tuple(int(k) for k in args.keys.split(",")))
            r = compare(*imgs, ref, shape)
            print(f"| {transport} | {model} | {r['mean']:+.2%} | {r['table']:+.2%} | {r['rest']:+.2%} | {r['se']:.2%} | "
                  f"{r['rmse']:.1%} | {r['noise']:.1%} | {REF_NOISE:.1%} | {r['combined']:.1%} | {ev:.1f} | {it:.1f} | "
                  f"{capped:.2g} | {dt:.0f} |", flush=True)


if __name__ == "__main__":
    main()
