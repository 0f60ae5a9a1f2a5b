"""Cost of derivatives: one forward render, one jvp with 6 tangents (what a
Levenberg-Marquardt step needs: the Jacobian of the image with respect to sigma_a and
sigma_s RGB of the milk), and one reverse-mode gradient of a scalar loss, as time and
peak-memory ratios to the forward render, on milk_sphere.

Regenerate the table (stdout, benchmarks/out/gradients.md) and docs/gradients.png:

    python benchmarks/gradients.py             # 128x128, 4 spp, sss_samples 4, light_samples 1
    python benchmarks/gradients.py --quick     # 32x32, 1 spp

Each case runs in a fresh subprocess, so its peak RSS is its own; each is compiled ahead
of time (compile seconds apart) and timed as the median of --repeat runs. The tangent
cases:

* jvp x6 (vmap): ``jax.vmap(lambda v: jax.jvp(f, (theta,), (v,)), out_axes=(None, 0))``
  over the 6 unit tangents: the image once and its 6 directional derivatives;
* jacfwd: ``jax.jacfwd(f)(theta)`` (the same thing spelled by JAX);
* grad: ``jax.grad(lambda th: mean((f(th) - target)^2))``.

The derivatives are checked against each other in the same run: the gradient from
reverse mode equals the one assembled from the jvp Jacobian, 2/n J^T (f - target).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

import _common as C  # noqa: E402

CASES = ("forward", "jvp6", "jacfwd", "grad")


def child(spec: dict) -> dict:
    from render import _bench

    base = _bench.current_rss_mb()
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import render

    jnp.zeros(()).block_until_ready()
    base = max(base, _bench.current_rss_mb())
    path = C.scene_paths(["milk_sphere"])[0]
    scene = _bench.load_variant(path, width=spec["size"], height=spec["size"], dtype=jnp.float32,
                                spp=spec["spp"], sss_samples=spec["sss"], light_samples=spec["ls"])
    i = scene.structure.material("milk").index
    key = jax.random.key(0)
    theta0 = jnp.concatenate([scene.translucent.sigma_a[i], scene.translucent.sigma_s[i]])

    def f(theta):
        tr = scene.translucent
        sa = tr.sigma_a.at[i].set(theta[:3])
        ss = tr.sigma_s.at[i].set(theta[3:])
        sc = eqx.tree_at(lambda s: (s.translucent.sigma_a, s.translucent.sigma_s), scene, (sa, ss))
        return render.render(sc, key)

    target = jnp.full((spec["size"], spec["size"], 3), 0.3, jnp.float32)

    def loss(theta):
        return jnp.mean((f(theta) - target) ** 2)

    case = spec["case"]
    if case == "forward":
        fn = f
    elif case == "jvp6":
        eye = jnp.eye(6, dtype=theta0.dtype)

        def fn(theta):
            return jax.vmap(lambda v: jax.jvp(f, (theta,), (v,)), out_axes=(None, 0))(eye)
    elif case == "jacfwd":
        fn = jax.jacfwd(f)
    elif case == "grad":
        fn = jax.value_and_grad(loss)
    else:
        raise SystemExit(f"unknown case {case}")
    jf = jax.jit(fn)
    t0 = time.perf_counter()
    lowered = jf.lower(theta0)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    try:
        ma = compiled.memory_analysis()
        temp_mb = (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20
    except Exception:
        temp_mb = float("nan")
    times, out = [], None
    for _ in range(spec["repeat"]):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(theta0))
        times.append(time.perf_counter() - t)
    peak = _bench.peak_rss_mb()  # before the cross-check below compiles anything else
    # the gradient of the loss, for the cross-check between modes
    if case == "grad":
        g = np.asarray(out[1], np.float64)
    elif case in ("jvp6", "jacfwd"):
        img, J = (out if case == "jvp6" else (np.asarray(f(theta0)), np.moveaxis(np.asarray(out), -1, 0)))
        r = np.asarray(img, np.float64) - np.asarray(target, np.float64)
        J = np.asarray(J, np.float64)
        g = 2 * np.tensordot(J, r, axes=r.ndim) / r.size
    else:
        g = None
    return dict(case=case, lower_s=t1 - t0, xla_compile_s=t2 - t1, compile_s=t2 - t0, times=times,
                run_s=statistics.median(times), peak_rss_mb=peak, baseline_rss_mb=base,
                xla_temp_mb=temp_mb, grad=None if g is None else g.tolist(), spec=spec)


def in_subprocess(spec):
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{spec['case']} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    import argparse

    p = C.parser(__doc__)
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--size", type=int, help="image width = height (default 128; 32 with --quick)")
    p.add_argument("--spp", type=int, help="default 4 (1 with --quick)")
    p.add_argument("--sss-samples", type=int, default=4)
    p.add_argument("--light-samples", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--cases", nargs="*", default=list(CASES), choices=CASES)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    import numpy as np

    clock = C.Clock()
    size = args.size or (32 if args.quick else 128)
    spp = args.spp or (1 if args.quick else 4)
    spec = dict(size=size, spp=spp, sss=args.sss_samples, ls=args.light_samples, repeat=2 if args.quick else args.repeat)
    head = (f"# gradients ({'quick' if args.quick else 'full'} run) on {C.machine_line()}\n\n"
            f"milk_sphere at {size}x{size}, {spp} spp, sss_samples {spec['sss']}, light_samples {spec['ls']}, float32; "
            f"theta = sigma_a and sigma_s RGB of the milk (6 numbers)\n")
    print(head, flush=True)
    res = {}
    for case in args.cases:
        res[case] = in_subprocess(dict(spec, case=case))
        r = res[case]
        print(f"  {case}: compile {r['compile_s']:.1f} s, run {r['run_s']:.3f} s, peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)
    fw = res.get("forward")
    rows = []
    for case in args.cases:
        r = res[case]
        rows.append([case, f"{r['compile_s']:.1f}", f"{r['run_s']:.3f}",
                     f"{r['run_s'] / fw['run_s']:.2f}x" if fw else "-",
                     f"{r['compile_s'] / fw['compile_s']:.2f}x" if fw else "-",
                     f"{r['peak_rss_mb']:.0f}", f"{r['peak_rss_mb'] / fw['peak_rss_mb']:.2f}x" if fw else "-",
                     f"{r['xla_temp_mb']:.1f}", f"{r['xla_temp_mb'] / fw['xla_temp_mb']:.2f}x" if fw else "-"])
    tab = C.table(["case", "compile s", "run s", "run / forward", "compile / forward", "peak RSS MB", "RSS / forward",
                   "XLA buffers MB", "buffers / forward"], rows)
    print(tab, "\n")
    lines = [head, tab, ""]
    grads = {c: np.array(res[c]["grad"]) for c in res if res[c]["grad"] is not None}
    if "grad" in grads and len(grads) > 1:
        g = grads["grad"]
        for c, v in grads.items():
            if c != "grad":
                rel = float(np.linalg.norm(v - g) / np.linalg.norm(g))
                msg = f"reverse-mode gradient vs 2/n J^T r from {c}: relative difference {rel:.2e}"
                print(msg)
                lines.append(msg + "\n")
    if fw and "jvp6" in res:
        lm = (res["jvp6"]["run_s"] + fw["run_s"]) / fw["run_s"]
        msg = (f"one Levenberg-Marquardt iteration = the jvp x6 (image + Jacobian) + one forward render of the trial "
               f"step = {lm:.2f}x a forward render (target: under 4x)")
        print(msg)
        lines.append(msg + "\n")
    res["_meta"] = dict(machine=C.machine_line(), seconds=clock(), quick=args.quick)
    C.write_json("quick_gradients.json" if args.quick else "gradients.json", res)
    C.write_text("quick_gradients.md" if args.quick else "gradients.md", "\n".join(lines))
    if not args.no_plots and fw:
        plt = C.plt()
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.3))
        cs = list(args.cases)
        ax[0].bar(cs, [res[c]["run_s"] / fw["run_s"] for c in cs])
        ax[0].set_ylabel("run time / forward")
        ax[1].bar(cs, [res[c]["peak_rss_mb"] / fw["peak_rss_mb"] for c in cs], label="peak RSS")
        ax[1].set_ylabel("peak RSS / forward")
        for a in ax:
            a.axhline(1, color="k", lw=0.5)
            a.grid(True, axis="y", lw=0.3)
        fig.suptitle(f"milk_sphere {size}x{size}, {spp} spp: derivative cost relative to one forward render", fontsize=9)
        print("wrote", C.save_fig(fig, "gradients", args.quick))
    print(f"\ntotal {clock():.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
