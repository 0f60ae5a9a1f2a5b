"""How busy the lanes of the random walk's tiles are ("tiles" compaction,
render/_random_walk.py `_tiled_loop`), and what each tile setting renders in, same
process, alternating.

    python benchmarks/walk_tiles.py [--settings 32,8,0.5 32,8,0.75 ...] [--rounds 4]
    python benchmarks/walk_tiles.py --quick     # 96x96, 2 rounds
    python benchmarks/walk_tiles.py --batches 4096 8192 16384   # and the replay at other batch sizes

A setting is LANES,STEPS,REFILL: `TILE_LANES` (the lanes of a tile), `TILE_STEPS` (the
iterations a tile runs per visit) and `TILE_REFILL` (the running walks are packed again
once no more than this fraction of the packed prefix's lanes runs). The first setting is
the baseline of the last column.

1. **Occupancy** (no timing: the same on every machine). milk_sphere with
   `sss_model = "random_walk"` at 192x192, 1 spp, renders the `walk_iterations` AOV (one
   camera path per pixel: one walk's iterations). A replay of `_tiled_loop`'s schedule
   (`render/_random_walk.py` `tile_schedule`, which the tests check against the loop's
   calls of its body) over those lengths, in batches of as many paths as a chunk of the timed render holds
   (neighbouring pixels standing for a pixel's samples), counts the lane-iterations the
   tiles run and the ones a walk uses: occupancy = used / run. It also counts tile
   visits, repacks, and the share of lane-iterations spent once the prefix is one tile
   (the chunk's longest walks running on their own). With `--batches`, the same replay
   of the first setting in batches of those sizes (what a larger chunk would give; no
   timing).
2. **Render time.** milk_sphere at 192x192 (`--quick`: 96x96), 4 spp, random walk, one
   device, float32: each setting's render compiled once (its module constants set
   before tracing), then `--rounds` rounds of one render per setting, alternating; the
   median, and its ratio to the first setting's. The images agree bit for bit (each
   walk gets its own iterations whatever the tiles; the table prints the largest
   difference from the first setting's image).
"""

from __future__ import annotations

import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import SCENES_DIR, machine_line, parser, table, write_text  # noqa: E402


def main():
    p = parser(__doc__)
    p.add_argument("--settings", nargs="*", default=["32,8,0.5", "32,8,0.75", "32,8,0.9", "64,8,0.75"])
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--batches", nargs="*", type=int, default=[], help="replay the first setting in batches of these sizes")
    args = p.parse_args()
    settings = []
    for s in args.settings:
        try:
            lanes, steps, refill = s.split(",")
            settings.append((int(lanes), int(steps), float(refill)))
        except ValueError:
            raise SystemExit(f"--settings {s!r}: expected LANES,STEPS,REFILL (e.g. 32,8,0.75)")
    rounds = 2 if args.quick else args.rounds
    size = 96 if args.quick else 192
    import jax
    import jax.numpy as jnp

    import render
    import render._random_walk as rw
    from render import _bench
    from render._integrator import chunk_layout

    print(machine_line())
    path = os.path.join(SCENES_DIR, "milk_sphere.toml")
    timed = render.load_scene(path, dtype=jnp.float32, sss_model="random_walk", spp=4).with_camera(width=size, height=size)
    ppc, _ = chunk_layout(timed, 1)
    batch = ppc * timed.settings.spp
    one = timed.with_settings(spp=1).with_camera(width=192, height=192)
    lengths = np.asarray(render.render(one, jax.random.key(5), aovs=True)["walk_iterations"]).ravel().astype(np.int64)
    print(f"walk lengths: milk_sphere 192x192, 1 spp: mean {lengths.mean():.2f} iterations per path, longest "
          f"{lengths.max()}; replayed in batches of {batch} paths (a chunk of the timed render: {ppc} pixels x "
          f"{timed.settings.spp} spp)")

    def replayed(lanes, steps, refill, batch):
        tot = dict(run=0, used=0, visits=0, packs=0, tail=0)
        for lo in range(0, len(lengths), batch):
            for k, v in rw.tile_schedule(lengths[lo:lo + batch], lanes, steps, refill).items():
                tot[k] += v
        return tot

    occ = [replayed(*st, batch) for st in settings]
    if args.batches:
        rows = []
        for b in args.batches:
            o = replayed(*settings[0], b)
            rows.append([b, f"{o['used'] / o['run']:.3f}", f"{o['run']:.3g}", o["packs"], f"{o['tail'] / o['run']:.2f}"])
        print(f"replay of {settings[0]} by batch size (paths per chunk)\n")
        print(table(["batch", "occupancy", "lane-iterations run", "repacks", "share in the last tile"], rows))

    saved = rw.TILE_LANES, rw.TILE_STEPS, rw.TILE_REFILL
    compiled = []
    try:
        for lanes, steps, refill in settings:
            rw.TILE_LANES, rw.TILE_STEPS, rw.TILE_REFILL = lanes, steps, refill
            jax.clear_caches()
            compiled.append(_bench.compile_render(timed))
    finally:
        rw.TILE_LANES, rw.TILE_STEPS, rw.TILE_REFILL = saved
    key = jax.random.key(timed.settings.seed)
    images = [np.asarray(c(timed, key)) for c in compiled]  # warm-up
    times = [[] for _ in settings]
    for _ in range(rounds):
        for i, c in enumerate(compiled):
            t0 = time.perf_counter()
            np.asarray(c(timed, key))
            times[i].append(time.perf_counter() - t0)
    med = [statistics.median(t) for t in times]
    rows = []
    for (lanes, steps, refill), o, m, t, img in zip(settings, occ, med, times, images):
        rows.append([f"{lanes}, {steps}, {refill:g}", f"{o['used'] / o['run']:.3f}", f"{o['run']:.3g}", o["visits"],
                     o["packs"], f"{o['tail'] / o['run']:.2f}", f"{m:.3f} ({min(t):.3f}-{max(t):.3f})",
                     f"{m / med[0]:.2f}", f"{np.abs(img - images[0]).max():.2g}"])
    text = (f"{machine_line()}\nmilk_sphere random walk; occupancy from 192x192 at 1 spp, render {size}x{size} at "
            f"4 spp on one device, {rounds} rounds\n\n"
            + table(["lanes, steps, refill", "occupancy", "lane-iterations run", "tile visits", "repacks",
                     "share in the last tile", "render s (median, range)", "time / first", "max abs diff"], rows))
    print(text)
    write_text("walk_tiles.md", text)


if __name__ == "__main__":
    main()
