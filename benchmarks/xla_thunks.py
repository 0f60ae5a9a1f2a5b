"""What a separate operation costs in a loop on XLA's CPU runtime, by buffer size.

    python benchmarks/xla_thunks.py [--widths 8,32,42,43,64,256] [--ops 1,4,16] [--iters 256]

A random walk's tile (render/_random_walk.py, `TILE_LANES` = 32) runs a few dozen
separate operations (fusions, copies) per iteration over a few lanes each, so what one
operation costs beyond its arithmetic decides how fast the walk runs. XLA's CPU runtime
runs a loop body's operations one after another in the calling thread when every buffer
they touch holds at most 512 bytes, and otherwise through its concurrent scheduler, which
costs more per operation. This script measures it: a `fori_loop` of `--iters` iterations
whose body updates K arrays of shape (W, 3) float32 (12 W bytes each), each from itself
and its neighbour, so that the body compiles into K fusions (and their copies), for each
width W and count K; the programs alternate over 9 timed runs and the table gives
medians, per iteration and per operation of the body (fusions and copies in its
optimised HLO). W = 42 is the widest tile of 3-vectors at or below 512 bytes (504), 43
the narrowest above (516).
"""

from __future__ import annotations

import os
import re
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import loop_bodies, machine_line, parser  # noqa: E402


def body_ops(hlo: str) -> int:
    """Fusions and copies in the largest while-loop body of an optimised HLO module."""
    counts = [sum(1 for line in lines if re.search(r"\s(fusion|copy)\(", line)) for lines in loop_bodies(hlo).values()]
    return max(counts, default=0)


def main():
    p = parser(__doc__)
    p.add_argument("--widths", default="8,32,42,43,64,256")
    p.add_argument("--ops", default="1,4,16")
    p.add_argument("--iters", type=int, default=256)
    args = p.parse_args()
    if args.quick:
        args.widths, args.ops, args.iters = "32,43", "4", 32
    import jax
    import jax.numpy as jnp

    from render._integrator import compiler_options

    print(machine_line())
    widths = [int(w) for w in args.widths.split(",")]
    counts = [int(k) for k in args.ops.split(",")]
    iters = args.iters

    def make(k, w):
        def f(xs):
            def body(_, xs):  # each array from itself and the next: k outputs, k fusions
                return tuple(xs[j] * 1.0001 + xs[(j + 1) % k][:, :1] * 1e-7 for j in range(k))

            return jax.lax.fori_loop(0, iters, body, xs)

        xs = tuple(jnp.full((w, 3), 1.0 + j, jnp.float32) for j in range(k))
        g = jax.jit(f, compiler_options=compiler_options() or None).lower(xs).compile()
        jax.block_until_ready(g(xs))
        return g, xs, body_ops(g.as_text())

    progs = {(k, w): make(k, w) for k in counts for w in widths}
    times = {key: [] for key in progs}
    for _ in range(9):
        for key, (g, xs, _) in progs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(g(xs))
            times[key].append((time.perf_counter() - t0) / iters)
    print()
    print("| arrays updated | width (lanes) | bytes per array | operations per iteration | us per iteration | ns per operation |")
    print("|---|---|---|---|---|---|")
    for k in counts:
        for w in widths:
            t = float(np.median(times[(k, w)]))
            ops = progs[(k, w)][2]
            print(f"| {k} | {w} | {12 * w} | {ops} | {t * 1e6:.2f} | {t * 1e9 / max(ops, 1):.0f} |")


if __name__ == "__main__":
    main()
