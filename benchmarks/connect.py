"""Cost of a refracted next-event connection (render/_connect.py) per solver: compile
seconds, connections per second in float32 over a batch of random configurations, the
fraction that is valid, and the time relative to one ray-sphere intersection per
configuration (render._geometry.sphere_hits) in the same run.

    python benchmarks/connect.py            # 65536 configurations, median of 5 runs
    python benchmarks/connect.py --quick    # 4096, median of 2

Prints a table (and writes benchmarks/out/connect.md).
"""

from __future__ import annotations

import statistics
import time

import _common  # noqa: F401  (puts the repository on sys.path)
import jax
import jax.numpy as jnp
import numpy as np

from render import _connect as C
from render._geometry import sphere_hits
from render._scene import Spheres


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def configs(n, seed=0):
    rng = np.random.default_rng(seed)
    x = _unit(rng.normal(size=(n, 3))) * rng.uniform(0, 0.98, (n, 1)) ** (1 / 3)
    y = _unit(rng.normal(size=(n, 3))) * rng.uniform(1.05, 6.0, (n, 1))
    w = -_unit(y + rng.normal(size=(n, 3)) * 0.3)
    eta = np.full(n, 1.33)
    f = lambda a: jnp.asarray(a, jnp.float32)
    return f(x), f(y), f(w), f(eta)


def timed(fn, args, repeat):
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return t_compile, statistics.median(times), out


def main():
    ap = _common.parser(__doc__)
    ap.add_argument("--n", type=int, default=None, help="configurations per batch")
    args = ap.parse_args()
    n = args.n or (4096 if args.quick else 65536)
    repeat = 2 if args.quick else 5
    x, y, w, eta = configs(n)
    zeros = jnp.zeros((n, 3), jnp.float32)
    one = jnp.ones((n,), jnp.float32)
    up = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], jnp.float32), (n, 3))
    top = up * 1.0  # plane through z = 1, the medium below
    ysh = y + 2.0 * up  # light above the plane
    height = 2.0 * one
    base = -up
    cases = {
        "ray-sphere intersection (baseline)": (jax.vmap(lambda o, d: sphere_hits(o, d, Spheres(jnp.zeros((1, 3), jnp.float32), jnp.ones((1,), jnp.float32)))[0]), (x, w)),
        "sphere_point": (jax.vmap(C.sphere_point), (x, y, zeros, one, eta)),
        "sphere_direction": (jax.vmap(C.sphere_direction), (x, w, zeros, one, eta)),
        "sphere_point_all (2 branches)": (jax.vmap(C.sphere_point_all), (x, y, zeros, one, eta)),
        "plane_point": (jax.vmap(C.plane_point), (x, ysh, top, up, eta)),
        "plane_direction": (jax.vmap(C.plane_direction), (x, w, top, up, eta)),
        "cylinder_point (3 parts)": (jax.vmap(C.cylinder_point), (x, y, base, up, one, height, eta)),
        "cylinder_direction (3 parts)": (jax.vmap(C.cylinder_direction), (x, w, base, up, one, height, eta)),
    }
    rows = []
    base_t = None
    for name, (fn, a) in cases.items():
        tc, tr, out = timed(fn, a, repeat)
        if base_t is None:
            base_t = tr
            valid = "-"
        else:
            v = np.asarray(out.valid)
            valid = f"{np.mean(v.reshape(n, -1).any(1)):.2f}"
        rows.append([name, f"{tc:.1f} s", f"{n / tr / 1e6:.2f}", valid, f"{tr / base_t:.0f}x"])
    text = (f"{n} configurations, float32, {_common.machine_line()}\n\n"
            + _common.table(["solver", "compile", "M connections/s", "valid", "time vs intersection"], rows))
    print(text)
    _common.write_text("connect.md", text + "\n")


if __name__ == "__main__":
    main()
