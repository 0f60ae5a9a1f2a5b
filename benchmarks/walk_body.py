"""What a random walk's iterations cost (render/_random_walk.py): how long milk_sphere's
walks are, and the walk's body alone at several batch widths, every lane running.

    python benchmarks/walk_body.py [--widths 32,128,1024,8192] [--iters 64]

1. Walk lengths: milk_sphere with `--sss-model random_walk` at 96x96, 1 spp (one camera
   path per pixel, so the `walk_iterations` AOV is one path's count): median, 90th,
   99th percentile and the longest among the paths that walk.
2. The body: `--iters` iterations of the vmapped walk body (`_walk_fns`, no masking, no
   compaction) over W paths started inside the sphere, compiled once per width and
   program, with the render's compiler options; the programs alternate over 9 timed runs
   and the table gives medians. Three programs per width: "body" (every iteration a
   scattering or a surface event, what the render ran before `SPLIT_EVENTS`), "scatter"
   (`scatter_body` alone: the walks that reach the surface wait there, so after the
   first few iterations most lanes wait: the cost of a scattering iteration, not of a
   walk) and "8 scatter + surface" (what a tile visit runs now: `TILE_STEPS`
   iterations of `scatter_body`, then `surface_body`; its time per scattering step
   includes an eighth of the surface step). Then time = a + b W for "body" through the
   two narrowest widths (a: the cost per iteration whatever the width, b: per lane),
   which is what a narrow tail of walks pays.
"""

from __future__ import annotations

import os
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import SCENES_DIR, loop_bodies, machine_line, parser  # noqa: E402


def loop_body_ops(hlo: str) -> str:
    """The separate operations of the largest while loop body in an optimised HLO module
    (each is a pass over memory, a thunk of XLA's CPU runtime), by opcode; parameters,
    tuples, constants and bitcasts, which do no work, left out."""
    bodies = loop_bodies(hlo)
    free = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
    counts = []
    for lines in bodies.values():
        ops = {}
        for line in lines:
            m = re.search(r"=\s*[^=]*?\s([a-z][\w\-]*)\(", line)
            if m and m.group(1) not in free:
                ops[m.group(1)] = ops.get(m.group(1), 0) + 1
        counts.append(ops)
    if not counts:
        return "no loop body found"
    ops = max(counts, key=lambda o: sum(o.values()))
    parts = ", ".join(f"{n} {k}" for k, n in sorted(ops.items(), key=lambda kv: -kv[1]))
    return f"{sum(ops.values())} operations ({parts})"


def main():
    p = parser(__doc__)
    p.add_argument("--widths", default="32,128,1024,8192")
    p.add_argument("--iters", type=int, default=64)
    args = p.parse_args()
    if args.quick:
        args.widths, args.iters = "32,128", 16
    import jax
    import jax.numpy as jnp

    import render
    import render._random_walk as rw
    from render import _media
    from render._geometry import layout
    from render._integrator import Path, _empty_event

    print(machine_line())
    path = os.path.join(SCENES_DIR, "milk_sphere.toml")
    scene = render.load_scene(path, dtype=jnp.float32, sss_model="random_walk", spp=1).with_camera(width=96, height=96)
    it = np.asarray(render.render(scene, jax.random.key(5), aovs=True)["walk_iterations"]).ravel()
    w = it[it > 0]
    q = np.percentile(w, [50, 90, 99])
    print(f"walk lengths (milk_sphere 96x96, 1 spp): {len(w)} of {len(it)} paths walk; iterations median "
          f"{q[0]:.0f}, 90th percentile {q[1]:.0f}, 99th {q[2]:.0f}, longest {w.max():.0f}, mean {w.mean():.1f}")

    table, med = _media.media_table(scene), rw.media(scene)
    M = layout(scene.structure).n_media
    widths = [int(x) for x in args.widths.split(",")]
    programs = ("body", "scatter", "8 scatter + surface")
    steps = rw.TILE_STEPS
    iters = -(-args.iters // steps) * steps
    from render._integrator import compiler_options

    def compiled(W, program):
        d = jax.random.normal(jax.random.key(3), (W, 3))
        d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
        st = Path(o=jnp.zeros((W, 3)), d=d, thr=jnp.ones((W, 3)), inside=jnp.ones((W, M), bool),
                  last=-jnp.ones((W,), jnp.int32), inward=jnp.zeros((W,), bool), depth=jnp.zeros((W,), jnp.int32),
                  alive=jnp.ones((W,), bool), L=jnp.zeros((W, 3)))
        ev = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (W, *x.shape)), _empty_event(scene))
        ws, pids = rw.empty_stats(scene, W), jnp.arange(W, dtype=jnp.uint32)

        def f(st, ev, ws, pids):
            start, _, body, _, scatter_body, surface_body = rw._walk_fns(scene, table, med, jnp.uint32(7))
            vbody, vscatter, vsurface = jax.vmap(body), jax.vmap(scatter_body), jax.vmap(surface_body)
            c = jax.vmap(start)(st, ev, ws, pids)
            if program == "body":
                c = jax.lax.fori_loop(0, iters, lambda i, c: vbody(c), c)
            elif program == "scatter":
                c = jax.lax.fori_loop(0, iters, lambda i, c: vscatter(c), c)
            else:
                visit = lambda i, c: vsurface(jax.lax.fori_loop(0, steps, lambda j, c: vscatter(c), c))  # noqa: E731
                c = jax.lax.fori_loop(0, iters // steps, visit, c)
            return c[0].L.sum() + c[0].thr.sum()

        g = jax.jit(f, compiler_options=compiler_options() or None).lower(st, ev, ws, pids).compile()
        if W == min(widths) and program == "body":
            print(f"(the loop body's optimised HLO at {W} lanes: {loop_body_ops(g.as_text())})")
        a = (st, ev, ws, pids)
        jax.block_until_ready(g(*a))
        return g, a

    runs = {(W, q): compiled(W, q) for W in widths for q in programs}
    times = {k: [] for k in runs}
    for _ in range(9):
        for k, (g, a) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(g(*a))
            times[k].append((time.perf_counter() - t0) / iters)
    print(f"| width (lanes) | {' | '.join(f'{q}: us per iteration' for q in programs)} | {' | '.join(f'{q}: ns per lane' for q in programs)} | lane-iterations/s (body) |")
    print("|---|" + "---|" * (2 * len(programs) + 1))
    per = []
    for W in widths:
        t = [float(np.median(times[(W, q)])) for q in programs]
        per.append(t[0])
        print(f"| {W} | {' | '.join(f'{x * 1e6:.2f}' for x in t)} | {' | '.join(f'{x / W * 1e9:.0f}' for x in t)} | {W / t[0]:.3g} |", flush=True)
    (w0, t0), (w1, t1) = sorted(zip(widths, per))[:2]
    b = (t1 - t0) / (w1 - w0)
    print(f"body, through widths {w0} and {w1}: {(t0 - b * w0) * 1e6:.2f} us per iteration + {b * 1e6:.3f} us per lane "
          "and iteration")


if __name__ == "__main__":
    main()
