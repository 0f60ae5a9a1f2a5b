"""The model ladder, measured: each translucent model's error against Mitsuba 3's volumetric
references, and its time, per scene; and the error of each model against its render time.

    python benchmarks/ladder.py [--spp 64] [--sss-samples 16] [--walk-spp 256] [--passes 4]
                                [--models dipole,dipole+ss,pbd,random_walk]
                                [--scenes milk_sphere,marble_scales,...] [--plots] [--replot] [--quick]

Each scene renders at 1/8 resolution (its pixels are 8x8 block averages of a full
render, box filter) and is compared with the 8x8-pooled reference in tests/data/
(glass_of_milk: the half-resolution reference pooled 4x4). Models: "dipole" (J01
diffusion alone), "dipole+ss" (with J01 single scattering, the scene files' default),
"pbd" (photon beam diffusion: tabulated multiple + single scattering), "random_walk"
(volumetric path tracing inside the boundary: exact transport, noisier per sample).

Each model's render is `--passes` independent passes of spp / passes samples per pixel
(one compiled program, keys 1, 2, ...), averaged progressively: after 1, 2, 4, ... passes
the running mean is compared with the reference, at a time of (passes so far) x (the
median pass time, compilation apart). The table prints the last point (all passes: --spp
samples per pixel, --walk-spp for the random walk): relative RMSE and mean error over the
blocks, the reference's own noise per block, and the time. With --plots, the points of
milk_sphere and marble_scales are drawn as docs/ladder_error_vs_time_<scene>.png (log-log,
relative RMSE and |mean error| against time, the reference's noise as a line); the raw
points go to benchmarks/out/ladder.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from accuracy import SCENES, reference  # noqa: E402

import _common as C  # noqa: E402
import render  # noqa: E402
from render._metrics import relative_mean_error, relative_rmse  # noqa: E402
from render._scene import Structure, _replace_static  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
MODELS = ("dipole", "dipole+ss", "pbd", "random_walk")
PLOT_SCENES = ("milk_sphere", "marble_scales")
STYLE = {"dipole": ("tab:blue", "o"), "dipole+ss": ("tab:orange", "s"), "pbd": ("tab:green", "^"),
         "random_walk": ("tab:red", "D")}


def scene_for(name: str, model: str, spp: int, sss: int):
    sss_model = "dipole" if model.startswith("dipole") else model
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", name + ".toml"), spp=spp, sss_samples=sss,
                              dtype=jnp.float32, sss_model=sss_model)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    single = model != "dipole"
    mats = tuple(dataclasses.replace(m, single_scattering=single) if m.mtype == "translucent" else m
                 for m in scene.structure.materials)
    return _replace_static(scene, structure=Structure(scene.structure.shapes, mats))


def measure(scene, passes: int, ref):
    """Points (passes, spp, seconds, rmse, mean error) of the running mean of `passes`
    independent renders, and the last mean image."""
    render.render(scene, jax.random.key(0)).block_until_ready()  # compiles
    images, times = [], []
    for k in range(passes):
        t0 = time.perf_counter()
        img = render.render(scene, jax.random.key(k + 1))
        img.block_until_ready()
        times.append(time.perf_counter() - t0)
        images.append(np.asarray(img, np.float64))
    per_pass = statistics.median(times)
    pts, acc, m = [], np.zeros_like(images[0]), 1
    for i, im in enumerate(images, start=1):
        acc += im
        if i == m or i == passes:
            mean = acc / i
            pts.append(dict(passes=i, spp=i * scene.settings.spp, seconds=i * per_pass,
                            rmse=relative_rmse(mean, ref), mean=relative_mean_error(mean, ref)))
            while m <= i:
                m *= 2
    return pts, acc / passes


def table_build_seconds(scene, repeat: int = 3) -> float:
    """Median time of building the scene's PBD tables alone (compiled apart): a part of
    every PBD render, paid once per render call and so once per pass here."""
    from render._pbd import attach_tables

    build = jax.jit(lambda s: attach_tables(s).sss_tables)
    jax.block_until_ready(build(scene))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(build(scene))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def plot(name, res, noise, quick):
    plt = C.plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.9))
    for model, pts in res.items():
        col, mk = STYLE[model]
        t = [p["seconds"] for p in pts]
        axes[0].loglog(t, [100 * p["rmse"] for p in pts], mk + "-", color=col, ms=4,
                       label=f"{model} ({pts[0]['spp']}-{pts[-1]['spp']} spp)")
        axes[1].loglog(t, [100 * max(abs(p["mean"]), 1e-3) for p in pts], mk + "-", color=col, ms=4,
                       label=f"{model} (last {100 * pts[-1]['mean']:+.1f} %)")
    axes[0].axhline(100 * noise, color="k", lw=0.8, ls="--", label=f"reference noise per block ({100 * noise:.1f} %)")
    for ax in axes:
        ax.set_xlabel("render time, s (one device of a shared 2-core CPU)", fontsize=8)
        ax.grid(True, which="both", lw=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("relative RMSE of 8x8 blocks, %", fontsize=8)
    axes[1].set_ylabel("|mean error|, %", fontsize=8)
    axes[0].set_title(f"{name}: RMSE against Mitsuba 3 (our noise + model error)", fontsize=9)
    axes[1].set_title(f"{name}: mean error (the model's bias once converged)", fontsize=9)
    fig.suptitle(f"the model ladder on {name}: error against render time (1/8 resolution)", fontsize=10)
    return C.save_fig(fig, f"ladder_error_vs_time_{name}", quick)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--sss-samples", type=int, default=16)
    ap.add_argument("--walk-spp", type=int, default=None, help="spp for random_walk (default: --spp)")
    ap.add_argument("--passes", type=int, default=4, help="independent passes per model (spp / passes each)")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--plots", action="store_true", help="draw docs/ladder_error_vs_time_<scene>.png")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 2 spp, 2 sss samples, milk_sphere only")
    ap.add_argument("--replot", action="store_true", help="redraw the plots from the last run's benchmarks/out/ladder.json")
    args = ap.parse_args(argv)
    if args.replot:
        with open(C.out_path("quick_ladder.json" if args.quick else "ladder.json")) as f:
            out = json.load(f)
        for name in PLOT_SCENES:
            if name in out:
                print("wrote", plot(name, out[name]["models"], out[name]["noise"], args.quick))
        return
    models = args.models.split(",")
    names = args.scenes.split(",")
    if args.quick:
        args.spp, args.sss_samples, args.passes, names = 4, 2, 2, ["milk_sphere"]
        args.walk_spp = 4
    for m in models:
        if m not in MODELS:
            ap.error(f"--models: unknown model {m!r} (expected some of {', '.join(MODELS)})")
    walk_spp = args.walk_spp or args.spp
    for v, flag in ((args.spp, "--spp"), (walk_spp, "--walk-spp")):
        if v % args.passes:
            ap.error(f"{flag} {v} is not a multiple of --passes {args.passes}")
    print(f"spp {args.spp} (random_walk {walk_spp}) in {args.passes} passes at 1/8 resolution, sss_samples "
          f"{args.sss_samples}; jax {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores; "
          f"load average at start {os.getloadavg()[0]:.1f}")
    print("| scene | model | rel. RMSE (8x8) | mean error | reference noise | time (s) |")
    print("|---|---|---|---|---|---|")
    out, tables = {}, {}
    for name in names:
        ref, noise = reference(name)
        res = {}
        for model in models:
            spp = walk_spp if model == "random_walk" else args.spp
            scene = scene_for(name, model, spp // args.passes, args.sss_samples)
            pts, img = measure(scene, args.passes, ref)
            res[model] = pts
            last = pts[-1]
            if model == "pbd":
                last["table_s"] = table_build_seconds(scene)
                tables[name] = last["table_s"]
            print(f"| {name} | {model} | {last['rmse']:.1%} | {last['mean']:+.1%} | {noise:.1%} "
                  f"| {last['seconds']:.2f} |", flush=True)
        out[name] = dict(noise=noise, models=res)
        if args.plots and name in PLOT_SCENES:
            print("wrote", plot(name, res, noise, args.quick), flush=True)
    for name, t in tables.items():
        print(f"{name}: building the PBD tables takes {t:.2f} s of each PBD pass (once per render call)")
    out["_meta"] = dict(argv=sys.argv[1:], load_end=os.getloadavg()[0], jax=jax.__version__)
    print("wrote", C.write_json("quick_ladder.json" if args.quick else "ladder.json", out))


if __name__ == "__main__":
    main()
