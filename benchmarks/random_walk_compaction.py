"""Compaction of finished walks (render/_random_walk.py `walk_batch`): the same random-walk
render of milk_sphere with and without it, for a few chunk sizes.

    python benchmarks/random_walk_compaction.py [SPP] [--chunks 64,256,1024] [--repeats 3]

milk_sphere with --sss-model random_walk at 24x24 (1/8 resolution), SPP camera samples per
pixel (default 16), float32, one key. Per chunk size and setting: compile time, the
median of `--repeats` renders (compaction off and on interleaved, so that the machine's
load hits both alike), scattering events per second, and the largest difference between
the two images (compaction changes no path's numbers: 0 expected).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import ROOT, machine_line, parser  # noqa: E402


def main():
    p = parser(__doc__)
    p.add_argument("spp", nargs="?", type=int, default=16)
    p.add_argument("--chunks", default="64,256,1024")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    if args.quick:
        args.chunks, args.repeats = "64", 1
    import jax
    import jax.numpy as jnp

    import render
    import render._random_walk as rw

    print(machine_line())
    print(f"milk_sphere, random walk, 24x24, {args.spp} spp; compaction widths: chunk, chunk / "
          f"{rw.COMPACT_FACTOR}, ... (at least {rw.COMPACT_MIN})")
    print("| chunk | compaction | widths | compile (s) | render (s) | events/path | events/s | max abs diff |")
    print("|---|---|---|---|---|---|---|---|")
    for chunk in [int(c) for c in args.chunks.split(",")]:
        scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml"), dtype=jnp.float32,
                                  sss_model="random_walk", spp=args.spp, chunk_size=chunk).with_camera(width=24, height=24)
        fns, comp, imgs, ev = {}, {}, {}, {}
        for on in (False, True):
            rw.COMPACT = on  # read when the render is traced: compile each ahead of time, caches cleared
            jax.clear_caches()
            t0 = time.perf_counter()
            fns[on] = jax.jit(lambda s, k: render.render(s, k, aovs=True)).lower(scene, jax.random.key(0)).compile()
            out = jax.block_until_ready(fns[on](scene, jax.random.key(0)))
            comp[on] = time.perf_counter() - t0
            ev[on] = float(np.mean(out["walk_events"]))
        rw.COMPACT = True
        times = {False: [], True: []}
        for _ in range(args.repeats):
            for on in (False, True):
                t0 = time.perf_counter()
                out = jax.block_until_ready(fns[on](scene, jax.random.key(1)))
                times[on].append(time.perf_counter() - t0)
                imgs[on] = sum(np.asarray(out[c], np.float64) for c in ("specular", "diffuse", "diffusion", "single"))
        diff = float(np.max(np.abs(imgs[True] - imgs[False])))
        for on in (False, True):
            t = float(np.median(times[on]))
            widths = rw.compaction_widths(chunk) if on else (chunk,)
            print(f"| {chunk} | {'on' if on else 'off'} | {', '.join(map(str, widths))} | {comp[on]:.0f} | {t:.2f} | "
                  f"{ev[on]:.1f} | {ev[on] * 24 * 24 * args.spp / t:.3g} | {diff:.1e} |", flush=True)


if __name__ == "__main__":
    main()
