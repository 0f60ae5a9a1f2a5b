"""Next-event estimation to sphere lights and the environment inside the random walk
(`[render] walk_nee`), measured on milk_sphere with --sss-model random_walk at 1/8
resolution (24x24, one pixel per 8x8 block of the 192x192 image), NEE on and off in
one run: render time, scattering events per second, block noise (from two independent
renders) and the time to 2 % relative noise per 8x8 block (noise falls as
1/sqrt(time)).

    python benchmarks/random_walk_nee.py [SPP_ON] [SPP_OFF]

One process, one device; times after compilation (the second and third renders).
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import render

args = [a for a in sys.argv[1:] if not a.startswith("--")]
SPP_ON = int(args[0]) if args else 8
SPP_OFF = int(args[1]) if len(args) > 1 else 32
# chunk sizes (camera rays): a narrow chunk without compaction (the walk's while loop runs
# a chunk as long as its longest walk), and wide ones with it (`_random_walk.walk_batch`:
# the pool where NEE runs, the narrowing batch without it)
CHUNKS_ON = (16, 1024)
CHUNK_OFF = 1024

aov = jax.jit(lambda s, k: render.render(s, k, aovs=True))


def image(out):
    return sum(np.asarray(out[c], np.float64) for c in ("specular", "diffuse", "diffusion", "single"))


print("## milk_sphere, random walk, 24x24 (8x8 blocks of 192x192), float32")
print("| walk_nee | spp | chunk | compile (s) | render (s) | events/path | events/s | block noise | time to 2 % per block (s) |")
print("|---|---|---|---|---|---|---|---|---|")
rows = {}
for nee, spp, chunk in [(True, SPP_ON, c) for c in CHUNKS_ON] + [(False, SPP_OFF, CHUNK_OFF)]:
    scene = render.load_scene("examples/scenes/milk_sphere.toml", dtype=jnp.float32, sss_model="random_walk",
                              spp=spp, chunk_size=chunk, walk_nee=nee).with_camera(width=24, height=24)
    t0 = time.perf_counter()
    jax.block_until_ready(aov(scene, jax.random.key(0)))
    tc = time.perf_counter() - t0
    t0 = time.perf_counter()
    a = jax.block_until_ready(aov(scene, jax.random.key(1)))
    t1 = time.perf_counter()
    b = jax.block_until_ready(aov(scene, jax.random.key(2)))
    t2 = time.perf_counter()
    t = 0.5 * (t2 - t0)
    ia, ib = image(a), image(b)
    ev = float(np.mean(a["walk_events"]))
    noise = np.sqrt(np.mean((ia - ib) ** 2) / 2) / np.mean(0.5 * (ia + ib))
    t2pct = t * (noise / 0.02) ** 2
    best = rows.get(nee)
    if best is None or t2pct < best[0]:
        rows[nee] = (t2pct, float(np.mean(0.5 * (ia + ib))))
    print(f"| {'on' if nee else 'off'} | {spp} | {chunk} | {tc:.0f} | {t:.2f} | {ev:.1f} | {ev * 24 * 24 * spp / t:.3g} | "
          f"{100 * noise:.1f} % | {t2pct:.0f} |", flush=True)
print(f"\ntime to 2 % per block, off / on (best chunk each): {rows[False][0] / rows[True][0]:.2f}x; "
      f"mean image on / off - 1: {rows[True][1] / rows[False][1] - 1:+.3f} (noise of both)")
