"""Speed of the random-walk model (render/_random_walk.py), printed as tables:

1. milk_sphere with --sss-model random_walk at 1/8 resolution (24x24, one pixel per 8x8
   block of the full image): scattering events per second, events per camera path, the
   throughput the event cap dropped, and the time to 2 % relative noise per 8x8 block
   (from two independent renders; noise falls as 1/sqrt(time)), for a few chunk sizes;
2. the growth of cost with the medium's optical size sigma_t * radius: an index-matched
   grey sphere (albedo 0.99) under a uniform sky, events per path and time per path;
3. the energy the event cap drops on milk_sphere: the mean image with walk_events = CAP
   against a cap 16 times larger (same keys).

    python benchmarks/random_walk.py [SPP] [--quick]

One process, one device (the loop is a per-path lax.while_loop: a chunk runs as long as
its longest walk). Timings are after compilation, median of the renders made.
"""

from __future__ import annotations

import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import render

quick = "--quick" in sys.argv
args = [a for a in sys.argv[1:] if not a.startswith("--")]
SPP = int(args[0]) if args else (8 if quick else 64)


def timed(f, *a):
    jax.block_until_ready(f(*a))  # compile
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*a[:-1], jax.random.key(1)))
    t1 = time.perf_counter()
    out2 = jax.block_until_ready(f(*a[:-1], jax.random.key(2)))
    return out, out2, t1 - t0


aov = jax.jit(lambda s, k: render.render(s, k, aovs=True))


def image(out):
    return sum(np.asarray(out[c], np.float64) for c in ("specular", "diffuse", "diffusion", "single"))


print(f"## milk_sphere, random walk, 24x24 (8x8 blocks of 192x192), {SPP} spp")
print("| chunk (rays) | time (s) | events/path | events/s | capped/mean | block noise | time to 2 % per block (s) |")
print("|---|---|---|---|---|---|---|")
for chunk in ((64,) if quick else (16, 64, 256)):
    scene = render.load_scene("examples/scenes/milk_sphere.toml", dtype=jnp.float32, sss_model="random_walk",
                              spp=SPP, chunk_size=chunk).with_camera(width=24, height=24)
    a, b, t = timed(aov, scene, jax.random.key(0))
    ia, ib = image(a), image(b)
    ev = float(np.mean(a["walk_events"]))
    capped = float(np.mean(a["walk_capped"])) / float(np.mean(ia))
    noise = np.sqrt(np.mean((ia - ib) ** 2) / 2) / np.mean(0.5 * (ia + ib))
    t2 = t * (noise / 0.02) ** 2
    print(f"| {chunk} | {t:.2f} | {ev:.1f} | {ev * 24 * 24 * SPP / t:.3g} | {capped:.1e} | {100 * noise:.1f} % | {t2:.0f} |",
          flush=True)

print("\n## cost against optical size: grey sphere, albedo 0.99, index-matched, uniform sky, 8x8, "
      f"{SPP} spp, chunk 64")
print("| sigma_t * radius | events/path | time per camera path (us) | events/s |")
print("|---|---|---|---|")
for tau in ((1, 10) if quick else (1, 3, 10, 30, 100)):
    d = {"camera": {"eye": [0, 0, 10.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 22, "width": 8, "height": 8},
         "render": {"spp": SPP, "chunk_size": 64},
         "lights": [{"type": "environment", "radiance": 1.0}],
         "materials": {"m": {"type": "translucent", "sigma_a": 0.01 * tau / 2, "sigma_s": 0.99 * tau / 2,
                             "ior": 1.0, "model": "random_walk"}},
         "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 2.0, "material": "m"}]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = render.scene_from_dict(d, dtype=jnp.float32)
    a, _, t = timed(aov, scene, jax.random.key(0))
    ev = float(np.mean(a["walk_events"]))
    n = 64 * SPP
    print(f"| {tau} | {ev:.1f} | {1e6 * t / n:.0f} | {ev * n / t:.3g} |", flush=True)

print("\n## energy dropped by the event cap on milk_sphere (24x24, same keys)")
print("| walk_events | mean image | relative to 16x the cap | capped throughput / mean |")
print("|---|---|---|---|")
caps = (64, 1024) if quick else (256, 1024, 4096)
for cap in caps:
    base = render.load_scene("examples/scenes/milk_sphere.toml", dtype=jnp.float32, sss_model="random_walk",
                             spp=SPP, chunk_size=64).with_camera(width=24, height=24)
    lo = aov(base.with_settings(walk_events=cap), jax.random.key(3))
    hi = aov(base.with_settings(walk_events=16 * cap), jax.random.key(3))
    m_lo, m_hi = float(np.mean(image(lo))), float(np.mean(image(hi)))
    print(f"| {cap} | {m_lo:.5f} | {m_lo / m_hi - 1:+.2e} | {float(np.mean(lo['walk_capped'])) / m_lo:.1e} |", flush=True)
