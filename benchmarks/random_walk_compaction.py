"""Compaction of finished walks (render/_random_walk.py `walk_batch`): the same random-walk
render with each method ("off", "narrow", "pool", "tiles"), for a few chunk sizes.

    python benchmarks/random_walk_compaction.py [SPP] [--chunks 64,256,1024] [--repeats 3]
        [--methods off,narrow,pool] [--nee] [--pool-lanes 16,32,64]
        [--scene milk_sphere] [--size 24x24] [--transport whitted] [--max-depth D]

By default milk_sphere with --sss-model random_walk at 24x24 (1/8 resolution), SPP camera
samples per pixel (default 16), float32, one key; `--scene` takes another scene of
examples/scenes (its translucent materials as random walks), `--size` its resolution,
`--transport path` path-traced diffuse surfaces (`--max-depth` their bounces), e.g. the
glass of milk of tests/test_path_random_walk.py: `--scene glass_of_milk --size 30x40
--transport path --max-depth 40`. `--nee` turns on next-event estimation in the walk
(`walk_nee`, the scene's sphere light); `--pool-lanes` gives "pool" rows at each of these
widths instead of the default one, and a method "tiles:N" (or "pool:N") that method at N
lanes. Per chunk size and method: compile time, the
median of `--repeats` renders (the methods interleaved, so that the machine's load hits
them alike), scattering events per second, and the largest difference from the first
method's image (compaction changes no path's numbers: rounding expected).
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
    p.add_argument("--methods", default="off,narrow,pool")
    p.add_argument("--nee", action="store_true")
    p.add_argument("--pool-lanes", default=None, help="comma-separated pool widths (lanes)")
    p.add_argument("--scene", default="milk_sphere")
    p.add_argument("--size", default="24x24", help="WIDTHxHEIGHT")
    p.add_argument("--transport", default="whitted", choices=("whitted", "path"))
    p.add_argument("--max-depth", type=int, default=None)
    args = p.parse_args()
    if args.quick:
        args.chunks, args.repeats = "64", 1
    import jax
    import jax.numpy as jnp

    import render
    import render._random_walk as rw

    methods = args.methods.split(",")
    if args.pool_lanes:  # "pool" at each width: methods "pool:16", "pool:32", ...
        lanes = [int(n) for n in args.pool_lanes.split(",")]
        methods = [x for m in methods for x in ([f"pool:{n}" for n in lanes] if m == "pool" else [m])]

    default_lanes = (rw.POOL_LANES, rw.POOL_LANES_NEE)
    default_tiles = (rw.TILE_LANES, rw.TILE_LANES_NEE)

    def use(m):  # the method (and the pool's width) for the next trace
        name, _, n = m.partition(":")
        rw.COMPACTION = name
        rw.POOL_LANES, rw.POOL_LANES_NEE = (int(n), int(n)) if n and name == "pool" else default_lanes
        rw.TILE_LANES, rw.TILE_LANES_NEE = (int(n), int(n)) if n and name == "tiles" else default_tiles
    print(machine_line())
    W, H = (int(v) for v in args.size.split("x"))
    print(f"{args.scene}, random walk{' with NEE' if args.nee else ''}, {args.transport} transport, {W}x{H}, "
          f"{args.spp} spp; widths: "
          f"narrow: chunk then chunk / {rw.COMPACT_FACTOR} (at least {rw.COMPACT_MIN} lanes); pool: "
          f"{rw.POOL_LANES} lanes, {rw.POOL_LANES_NEE} where the walk does next-event estimation")
    print("| chunk | compaction | widths | compile (s) | render (s) | events/path | events/s | max abs diff |")
    print("|---|---|---|---|---|---|---|---|")
    extra = {"walk_nee": True} if args.nee else {}
    if args.max_depth is not None:
        extra["max_depth"] = args.max_depth
    for chunk in [int(c) for c in args.chunks.split(",")]:
        scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", f"{args.scene}.toml"), dtype=jnp.float32,
                                  sss_model="random_walk", transport=args.transport, spp=args.spp,
                                  chunk_size=chunk, **extra).with_camera(width=W, height=H)
        fns, comp, imgs, ev = {}, {}, {}, {}
        for m in methods:
            use(m)  # compile each ahead of time, caches cleared
            jax.clear_caches()
            t0 = time.perf_counter()
            fns[m] = jax.jit(lambda s, k: render.render(s, k, aovs=True)).lower(scene, jax.random.key(0)).compile()
            out = jax.block_until_ready(fns[m](scene, jax.random.key(0)))
            comp[m] = time.perf_counter() - t0
            ev[m] = float(np.mean(out["walk_events"]))
        use("auto")
        jax.clear_caches()
        times = {m: [] for m in methods}
        for _ in range(args.repeats):
            for m in methods:
                t0 = time.perf_counter()
                out = jax.block_until_ready(fns[m](scene, jax.random.key(1)))
                times[m].append(time.perf_counter() - t0)
                imgs[m] = sum(np.asarray(out[c], np.float64) for c in ("specular", "diffuse", "diffusion", "single"))
        for m in methods:
            t = float(np.median(times[m]))
            diff = float(np.max(np.abs(imgs[m] - imgs[methods[0]])))
            use(m)
            widths = {"off": (chunk,), "narrow": rw.compaction_widths(chunk),
                      "pool": (rw.pool_width(scene, chunk),),
                      "tiles": (rw.tile_width(scene, chunk),)}[m.partition(":")[0]]
            print(f"| {chunk} | {m} | {', '.join(map(str, widths))} | {comp[m]:.0f} | {t:.2f} | "
                  f"{ev[m]:.1f} | {ev[m] * W * H * args.spp / t:.3g} | {diff:.1e} |", flush=True)
        use("auto")


if __name__ == "__main__":
    main()
