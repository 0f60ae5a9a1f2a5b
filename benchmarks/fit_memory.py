"""Peak memory of a fit: milk_sphere (16 spp, 32 sss samples, the scene's settings),
skim milk target from the whole-milk start, a few Levenberg-Marquardt steps (the peak is
reached by the first Jacobian), at several resolutions, with two ways of getting the
Jacobian:

- ``jacfwd``: `fit.fit_materials` as it is (forward-mode tangents pushed through the
  render's chunk loop, `jax.jacfwd`; the solver sees a materialised (N, P) matrix);
- ``linearize``: `optimistix.least_squares` with `optimistix.LevenbergMarquardt` on the
  same residual function, which linearises the whole render (`jax.linearize`) and holds
  every intermediate of every chunk until the operator is applied (how fits ran before).

    python benchmarks/fit_memory.py                      # jacfwd at 96 and 256, linearize at 32 and 48
    python benchmarks/fit_memory.py --sizes 96 --before-sizes 96   # the 15 GB case: needs the memory
    python benchmarks/fit_memory.py --quick              # smoke run: 16x16, 1 step

Each case runs in a fresh subprocess; its peak is the process's own high-water mark
(VmHWM, `render._bench.peak_rss_mb`), compilation included. MB = 2^20 bytes. The table
goes to stdout and benchmarks/out/fit_memory.md, the raw numbers to
benchmarks/out/fit_memory.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)


def child(spec: dict) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import optimistix as optx

    import dipole
    import fit
    import render
    from fit._params import initial_params
    from fit._solve import _freeze_sampling, _make_args
    from render import _bench

    w = spec["size"]
    scene = render.load_scene(os.path.join(C.SCENES_DIR, "milk_sphere.toml"), dtype=jnp.float32, spp=spec["spp"],
                              sss_samples=spec["sss"]).with_camera(width=w, height=w)
    sk = dipole.presets["skimmilk"]
    target = np.asarray(render.render(scene.with_material("milk", sigma_a=sk.sigma_a, sigma_s=sk.sigma_s)))
    after_target_mb = _bench.peak_rss_mb()
    t0 = time.perf_counter()
    if spec["method"] == "jacfwd":
        res = fit.fit_materials(scene, target, "milk", max_steps=spec["steps"], resample=0, jacobian_keys=0)
        steps = res.num_steps
    else:
        y0 = initial_params(scene, ["milk"], 1, False)
        fscene = _freeze_sampling([scene], y0, ["milk"])
        args = _make_args(fscene, [jax.random.key(scene.settings.seed)], [target], [np.ones((w, w), bool)],
                          ["milk"], False)
        sol = optx.least_squares(fit.residuals, optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6), y0, args,
                                 max_steps=spec["steps"], throw=False)
        jax.block_until_ready(sol.value)
        steps = int(sol.stats["num_steps"])
    return {**spec, "steps_run": steps, "time_s": time.perf_counter() - t0, "peak_before_fit_mb": after_target_mb,
            "peak_rss_mb": _bench.peak_rss_mb(), "residuals": 3 * w * w, "machine": C.machine_line()}


def in_subprocess(spec: dict) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        return {**spec, "failed": out.stderr[-2000:] or f"exit status {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = C.parser(__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[96, 256], help="image sizes of the jacfwd fits (square)")
    p.add_argument("--before-sizes", type=int, nargs="+", default=[32, 48],
                   help="image sizes of the linearize fits (memory grows with the image: ~15 GB at 96)")
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--sss", type=int, default=32)
    p.add_argument("--steps", type=int, default=2, help="solver steps per fit (default 2)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    if args.quick:
        args.sizes, args.before_sizes, args.steps = [16], [16], 1
    specs = [dict(method="linearize", size=s) for s in args.before_sizes] + [dict(method="jacfwd", size=s) for s in args.sizes]
    rows, results = [], []
    for sp in specs:
        sp.update(spp=args.spp, sss=args.sss, steps=args.steps)
        print(f"{sp['method']} {sp['size']}x{sp['size']} ...", file=sys.stderr, flush=True)
        r = in_subprocess(sp)
        results.append(r)
        if "failed" in r:
            rows.append([r["method"], f"{r['size']}x{r['size']}", "-", "-", "-", "failed: " + r["failed"].splitlines()[-1][:60]])
            continue
        rows.append([r["method"], f"{r['size']}x{r['size']}", f"{r['residuals']:,}", r["steps_run"],
                     f"{r['time_s']:.0f}", f"{r['peak_rss_mb']:.0f}"])
    headers = ["Jacobian", "image", "residuals", "steps", "fit s (incl. compile)", "peak RSS MB"]
    machine = next((r["machine"] for r in results if "machine" in r), C.machine_line())
    text = (f"milk_sphere fit, {args.spp} spp, {args.sss} sss samples, float32, {machine}\n\n"
            + C.table(headers, rows) + "\n")
    print(text)
    C.write_text("fit_memory.md", text)
    C.write_json("fit_memory.json", results)


if __name__ == "__main__":
    main()
