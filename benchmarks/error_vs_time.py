"""Error against a converged render versus wall time, as the render settings vary.

Regenerate the tables (stdout, benchmarks/out/error_vs_time.md) and the plots
(docs/error_vs_time_*.png):

    python benchmarks/error_vs_time.py            # every scene in examples/scenes/
    python benchmarks/error_vs_time.py --quick    # smoke run: two scenes, tiny images

Method. Every scene is rendered at a reduced resolution (1/8 of the file's in each
direction, 1/4 for glass_sphere), so one pixel there is one 8x8 (4x4) block of the full
image: the per-pixel error here is the error of 8x8 block averages at full resolution
for the same total number of samples, and so for the same time. The error is the
relative RMSE over all pixels and channels, sqrt(mean((img - ref)^2)) / mean(ref).

The converged render `ref` is the same scene and model (same max_depth, single
scattering on, float32) averaged over many independent passes with the settings that
converge fastest here (sss_samples 4, light_samples 1); it is cached as EXR under
benchmarks/out/ (keyed by the scene file, the resolution and the renderer's source). Its
own noise is measured from two independent halves, and removed in quadrature from every
error (E|img - ref|^2 = E|img - truth|^2 + noise(ref)^2 for independent renders), so the
reference may be only somewhat better than what it measures.

Each setting is one compiled program rendering 4 spp per pass; averaging M independent
passes gives 4M spp for M times the time (a progressive render; the time of M passes is
M x the median pass time, which shrugs off other processes' spikes on a shared machine). Samplers are compared
at true spp instead (one render of N spp), since stratification works within a render.
The time to 1 % is the fit err^2 = A / t (+ B for settings that change the model, e.g.
single scattering off) through the measured points; where it lies beyond them it is an
extrapolation (the tables say so).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import sys

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # float64 variants; float32 scenes stay float32

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from render import _bench  # noqa: E402
from render._image_io import read_image, write_image  # noqa: E402
from render._metrics import relative_rmse  # noqa: E402

FAST = dict(sss_samples=4, light_samples=1)
BASE_SPP = 4
TARGET = 0.01
SCALE = {"glass_sphere": 1 / 4}  # others 1/8


@dataclasses.dataclass(frozen=True)
class Config:
    label: str
    overrides: tuple = ()  # render settings, as (key, value) pairs
    single_scattering: bool | None = None  # None: as in the file
    f64: bool = False
    true_spp: bool = False  # one render of `spp` per point instead of averaged passes
    same_model: bool = True  # an unbiased estimator of the reference's model

    def settings(self) -> dict:
        d = dict(spp=BASE_SPP)
        d.update(dict(self.overrides))
        return d


def cfg(label, *, same_model=True, single_scattering=None, f64=False, true_spp=False, **overrides):
    return Config(label, tuple(sorted(overrides.items())), single_scattering, f64, true_spp, same_model)


def has(scene, mtype):
    return scene.structure.has(mtype)


def area_lights(scene) -> bool:
    return scene.sphere_lights.radius.shape[0] > 0 or scene.has_environment


# -- rendering -------------------------------------------------------------------------
class Programs:
    """Compiled renders per (scene, config), shared by the reference and the study."""

    def __init__(self):
        self.cache = {}
        self.compile_s = {}

    def get(self, path, scale, c: Config):
        scene = _bench.load_variant(path, scale=scale, single_scattering=c.single_scattering,
                                    dtype=jnp.float64 if c.f64 else jnp.float32, **c.settings())
        k = (path, scale, scene.settings, c.single_scattering, c.f64)
        if k not in self.cache:
            prog = _bench.compile_render(scene, _bench.pass_key(scene, 0))
            self.cache[k] = (scene, prog)
            self.compile_s[k] = prog.total_compile_s
        return self.cache[k]


def reference(programs, path, scale, budget_s, max_passes, quick):
    """(image, relative noise, info) of the converged render, cached under benchmarks/out/."""
    c = cfg("reference", **FAST)
    scene0 = _bench.load_variant(path, scale=scale, dtype=jnp.float32)
    W, H = scene0.camera.width, scene0.camera.height
    with open(path, "rb") as f:
        import hashlib

        file_hash = hashlib.sha1(f.read()).hexdigest()[:10]
    tag = f"{C.stem(path)}_{W}x{H}_{file_hash}_{C.renderer_hash()}"
    exr, meta = C.out_path(f"ref_{tag}.exr"), C.out_path(f"ref_{tag}.json")
    if os.path.exists(exr) and os.path.exists(meta):
        with open(meta) as f:
            info = json.load(f)
        if info.get("budget_s", 0) >= budget_s or quick:
            info["cached"] = True
            return read_image(exr).astype(np.float64), info["noise"], info
    scene, prog = programs.get(path, scale, c)
    # reference passes use keys 100000, 100001, ...: independent of the study's 0, 1, ...
    images, times = _bench.render_passes(scene, max_passes, compiled=prog, first=100_000, budget_s=budget_s)
    if len(images) % 2:
        images, times = images[:-1] or images, times[:-1] or times
    n = len(images)
    if n >= 2:
        a = np.mean(images[0::2], axis=0)
        b = np.mean(images[1::2], axis=0)
        noise = _bench.noise_from_halves(a, b)
    else:
        noise = float("nan")
    ref = np.mean(images, axis=0)
    info = dict(scene=C.stem(path), width=W, height=H, passes=n, spp=n * BASE_SPP, settings=dict(FAST),
                seconds=float(sum(times)), noise=noise, budget_s=budget_s, cached=False)
    write_image(exr, ref.astype(np.float32))
    with open(meta, "w") as f:
        json.dump(info, f, indent=1)
    return ref, noise, info


def study(programs, path, scale, c: Config, ref, ref_noise, budget_s, max_passes):
    """Points (spp, seconds, error) for one configuration."""
    if c.true_spp:
        scene, prog = programs.get(path, scale, c)
        images, times = _bench.render_passes(scene, 3, compiled=prog, budget_s=budget_s)
        errs = [_bench.corrected_rmse(im, ref, ref_noise) for im in images]
        e = math.sqrt(statistics.fmean(x * x for x in errs))
        return [dict(spp=scene.settings.spp, seconds=statistics.median(times), error=e, raw=relative_rmse(images[0], ref))]
    scene, prog = programs.get(path, scale, c)
    images, times = _bench.render_passes(scene, max_passes, compiled=prog, budget_s=budget_s)
    pts = []
    acc = np.zeros_like(images[0])
    m = 1
    per_pass = statistics.median(times)  # robust to other processes' spikes on a shared machine
    for i, im in enumerate(images, start=1):
        acc += im
        if i == m or i == len(images):
            mean = acc / i
            pts.append(dict(spp=i * scene.settings.spp, seconds=i * per_pass,
                            error=_bench.corrected_rmse(mean, ref, ref_noise), raw=relative_rmse(mean, ref)))
            while m <= i:
                m *= 2
    return pts


def fit(points, same_model: bool):
    """(A, B) of err^2 = A / t + B (B = 0 for unbiased estimators of the same model)."""
    pts = [p for p in points if p["error"] > 0]
    if not pts:
        return float("nan"), 0.0
    t = np.array([p["seconds"] for p in pts])
    e2 = np.array([p["error"] ** 2 for p in pts])
    if same_model or len(pts) < 3:
        x = 1 / (t * e2)  # relative least squares of A x - 1, B = 0
        return float(np.sum(x) / np.sum(x * x)), 0.0
    M = np.stack([1 / t, np.ones_like(t)], axis=1) / e2[:, None]
    (A, B), *_ = np.linalg.lstsq(M, np.ones_like(t), rcond=None)
    if B < 0 or A < 0:
        return fit(points, True)
    return float(A), float(B)


def time_to(points, same_model, target=TARGET):
    """Seconds to reach `target` (inf if the fitted bias is above it) and whether that is
    an extrapolation beyond the measured points."""
    A, B = fit(points, same_model)
    if not A == A:
        return float("nan"), True
    if B >= target * target:
        return float("inf"), False
    t = A / (target * target - B)
    return t, t > max(p["seconds"] for p in points) * 1.05


def series_fits(res):
    """For samplers measured at true spp: a power law err = c spp^-b through the points of
    each sampler, extrapolated to 1 % (time scaled from the largest spp measured)."""
    out = []
    groups = {}
    for r in res:
        if r["config"]["true_spp"]:
            groups.setdefault(r["config"]["label"].split()[0], []).append(r["points"][0])
    for sampler, pts in groups.items():
        pts = sorted((p for p in pts if p["error"] > 0), key=lambda p: p["spp"])
        if len(pts) < 2:
            continue
        x = np.log([p["spp"] for p in pts])
        y = np.log([p["error"] for p in pts])
        b, a = np.polyfit(x, y, 1)
        if b >= 0:
            continue
        spp1 = float(np.exp((math.log(TARGET) - a) / b))
        last = pts[-1]
        t1 = last["seconds"] * spp1 / last["spp"]
        out.append(dict(config=dataclasses.asdict(cfg(f"{sampler}, one render of N spp (fit err ~ spp^{b:.2f})",
                                                      true_spp=True, sampler=sampler)),
                        points=pts, t_1pct=t1, extrapolated=t1 > last["seconds"], spp_1pct=spp1, series=True))
    return out


def spp_at(points, seconds):
    p = points[-1]
    return p["spp"] * seconds / p["seconds"]


# -- configurations per scene ------------------------------------------------------------
def configs_for(name, scene, quick):
    """Which settings to vary on a scene (the full matrix on glass_sphere and milk_sphere)."""
    tr, al = has(scene, "translucent"), area_lights(scene)
    default = cfg("file settings")  # the scene's own light/sss samples, 4 spp per pass
    fast = cfg("sss 4, light 1", **FAST)
    if name == "glass_sphere":
        sp = (4, 16) if quick else (4, 16, 64)
        out = [default]
        out += [cfg("independent 16 spp", true_spp=True, sampler="independent", spp=16)]  # = passes, checked
        out += [cfg(f"stratified {s} spp", true_spp=True, sampler="stratified", spp=s) for s in sp]
        out += [cfg(f"cmj {s} spp", true_spp=True, sampler="cmj", spp=s) for s in sp]
        out += [cfg("independent", sampler="independent"), cfg("ray tree", branching="tree", spp=1)]
        if not quick:
            out += [cfg("float64", f64=True)]
        return out
    if name == "milk_sphere":
        out = [default, fast]
        grid = [(1, 1), (16, 1), (4, 4)] if not quick else [(1, 1)]
        out += [cfg(f"sss {s}, light {ls}", sss_samples=s, light_samples=ls) for s, ls in grid]
        out += [cfg("sss 4, light 1, no single scattering", same_model=False, single_scattering=False, **FAST)]
        out += [cfg("sss 4, light 1, independent", sampler="independent", **FAST)]
        if not quick:
            out += [cfg("sss 4, light 1, stratified", sampler="stratified", **FAST),
                    cfg("sss 4, light 1, float64", f64=True, **FAST)]
        return out
    if not tr and not al:
        return [default]
    s = scene.settings
    if (not tr or s.sss_samples == FAST["sss_samples"]) and (not al or s.light_samples == FAST["light_samples"]):
        return [default]
    return [default, fast]


# -- main --------------------------------------------------------------------------------
def main(argv=None):
    p = C.parser(__doc__)
    p.add_argument("--scenes", nargs="*", help="scene names (default: every scene in examples/scenes/)")
    p.add_argument("--budget", type=float, default=1.0, help="scale every time budget (default 1)")
    p.add_argument("--replot", action="store_true", help="redraw the plots from the last run's JSON")
    args = p.parse_args(argv)
    if args.replot:
        with open(C.out_path("quick_error_vs_time.json" if args.quick else "error_vs_time.json")) as f:
            for name in plots(json.load(f), args.quick):
                print("wrote", name)
        return 0
    clock = C.Clock()
    quick = args.quick
    names = args.scenes or (["glass_sphere", "milk_sphere"] if quick else None)
    paths = C.scene_paths(names)
    bud = args.budget * (0.15 if quick else 1.0)
    ref_budget, cfg_budget = 16.0 * bud, 4.0 * bud
    max_ref, max_passes = (16, 8) if quick else (512, 64)
    print(f"# error vs time ({'quick' if quick else 'full'} run) on {C.machine_line()}\n", flush=True)
    programs = Programs()
    results, summary = {}, []
    for path in paths:
        name = C.stem(path)
        scale = SCALE.get(name, 1 / 8) / (2 if quick else 1)
        ref, noise, info = reference(programs, path, scale, ref_budget * (2 if name in ("glass_sphere", "milk_sphere") else 1),
                                     max_ref, quick)
        scene0 = _bench.load_variant(path, scale=scale, dtype=jnp.float32)
        full = _bench.load_variant(path, dtype=jnp.float32)
        pix_ratio = (full.camera.width * full.camera.height) / (scene0.camera.width * scene0.camera.height)
        rows, res = [], []
        for c in configs_for(name, scene0, quick):
            pts = study(programs, path, scale, c, ref, noise, cfg_budget, max_passes)
            t1, extrap = time_to(pts, c.same_model) if not c.true_spp else (float("nan"), True)
            res.append(dict(config=dataclasses.asdict(c), points=pts, t_1pct=t1, extrapolated=extrap,
                            spp_1pct=spp_at(pts, t1) if math.isfinite(t1) else float("inf")))
            first = pts[0]
            rows.append([c.label, first["spp"], C.fmt_time(first["seconds"]), f"{100 * first['error']:.2f} %",
                         pts[-1]["spp"], f"{100 * pts[-1]['error']:.2f} %",
                         C.fmt_time(t1) + (" (extrapolated)" if extrap and math.isfinite(t1) else ""),
                         f"{res[-1]['spp_1pct']:.0f}" if math.isfinite(t1) else "-"])
        series = series_fits(res)
        for r in series:
            rows.append([r["config"]["label"], "", "", "", "", "", C.fmt_time(r["t_1pct"]) + " (extrapolated)",
                         f"{r['spp_1pct']:.0f}"])
        results[name] = dict(reference=info, width=scene0.camera.width, height=scene0.camera.height, scale=scale,
                             pixel_ratio=pix_ratio, configs=res, series=series)
        W, H = scene0.camera.width, scene0.camera.height
        print(f"## {name}: {W}x{H} (1/{round(1 / scale)} of {full.camera.width}x{full.camera.height}); reference "
              f"{info['spp']} spp ({info['passes']} passes of sss 4, light 1{', cached' if info.get('cached') else ''}), "
              f"its noise {100 * noise:.2f} %\n")
        print(C.table(["settings", "spp", "time", "error", "spp", "error", "time to 1 %", "spp for 1 %"], rows), "\n", flush=True)
        # the fastest of the settings that change sample counts (samplers and precision are
        # compared in their own rows: their cost is the same, so timing noise would pick)
        cands = [r for r in res if r["config"]["same_model"] and not r["config"]["f64"] and not r["config"]["true_spp"]
                 and dict(r["config"]["overrides"]).get("sampler", "cmj") == "cmj"
                 and dict(r["config"]["overrides"]).get("branching", "random") == "random"]
        cands += [r for r in series if r["config"]["label"].startswith("cmj")]
        best = min(cands, key=lambda r: r["t_1pct"])
        summary.append([name, f"{W}x{H}", best["config"]["label"], f"{best['spp_1pct']:.0f}",
                        C.fmt_time(best["t_1pct"]) + (" (extrap.)" if best["extrapolated"] else ""),
                        C.fmt_time(best["t_1pct"] * pix_ratio), f"{100 * noise:.2f} %"])
    print("## what settings give 1 % error, and how long that takes\n")
    print("time = at the benchmark resolution, i.e. 1 % on 8x8 blocks (4x4 for glass_sphere) of the full image; "
          "full-res per pixel = that time x the pixel ratio (same spp, every pixel at 1 %)\n")
    summary_table = C.table(["scene", "bench res", "fastest settings", "spp", "time", "full-res per pixel", "ref. noise"], summary)
    print(summary_table, "\n")
    extra = ""
    if "glass_sphere" in results:
        extra = cmj_saving(results["glass_sphere"])
        print(extra)
    results["_meta"] = dict(machine=C.machine_line(), quick=quick, seconds=clock(), renderer=C.renderer_hash(),
                            load_end=os.getloadavg()[0] if hasattr(os, "getloadavg") else None)
    C.write_json("quick_error_vs_time.json" if quick else "error_vs_time.json", results)
    if not args.no_plots:
        for f in plots(results, quick):
            print("wrote", f)
    print(f"\ntotal {clock():.0f} s")


def cmj_saving(res) -> str:
    """How many fewer samples CMJ (and stratified) need than independent sampling for the
    same error on glass_sphere: independent error is fitted as a / sqrt(spp)."""
    by = {r["config"]["label"]: r for r in res["configs"]}
    ind = [p for p in by["independent"]["points"]]
    # a: relative least squares of err = a / sqrt(spp) over the independent passes
    x = [1 / (p["spp"] * p["error"] ** 2) for p in ind if p["error"] > 0]
    a = math.sqrt(sum(x) / sum(v * v for v in x))
    rows = []
    for lab in sorted({r["config"]["label"].split()[1] for r in res["configs"] if r["config"]["true_spp"]}, key=int):
        n = int(lab)
        row = [n, f"{100 * a / math.sqrt(n):.2f} %"]
        for s in ("independent", "stratified", "cmj"):
            r = by.get(f"{s} {n} spp")
            if r is None:
                row += ["-", "-"]
                continue
            e = r["points"][0]["error"]
            row += [f"{100 * e:.2f} %", f"{(a / e) ** 2 / n:.2f}x"]
        rows.append(row)
    return ("## glass_sphere: samples saved by stratification (same error as independent sampling with "
            "'equiv' times the samples; fit of the independent passes: err = "
            f"{100 * a:.1f} % / sqrt(spp))\n\n"
            + C.table(["spp", "independent (fit)", "independent", "equiv", "stratified", "equiv", "cmj", "equiv"], rows) + "\n")


def plots(results, quick):
    plt = C.plt()
    names = [n for n in results if not n.startswith("_")]
    files = []
    # one panel per scene: every passes-configuration's error against time
    cols = min(len(names), 4)
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.6 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        r = results[name]
        for c in r["configs"]:
            if c["config"]["true_spp"]:
                continue
            pts = c["points"]
            ax.loglog([p["seconds"] for p in pts], [100 * max(p["error"], 1e-4) for p in pts], "o-", ms=3,
                      label=c["config"]["label"])
        ax.axhline(100 * TARGET, color="k", lw=0.6, ls=":")
        ax.set_title(f"{name} ({r['width']}x{r['height']})", fontsize=9)
        ax.set_xlabel("seconds (2-core CPU)", fontsize=8)
        ax.set_ylabel("relative RMSE, %", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(True, which="both", lw=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle("error against the converged render vs wall time (progressive passes of 4 spp)", fontsize=10)
    files.append(C.save_fig(fig, "error_vs_time_scenes", quick))
    plt.close(fig)
    if "glass_sphere" in results:
        r = results["glass_sphere"]
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        for s, mk in (("independent", "o"), ("stratified", "s"), ("cmj", "^")):
            pts = [c["points"][0] for c in r["configs"] if c["config"]["true_spp"] and c["config"]["label"].startswith(s)]
            ax[0].loglog([p["spp"] for p in pts], [100 * p["error"] for p in pts], mk + "-", label=f"{s} (one render)")
        ind = next(c for c in r["configs"] if c["config"]["label"] == "independent")["points"]
        ax[0].loglog([p["spp"] for p in ind], [100 * p["error"] for p in ind], "o:", color="grey", ms=3,
                     label="independent (passes of 4 spp)")
        ax[0].set_xlabel("spp")
        ax[0].set_ylabel("relative RMSE, %")
        ax[0].set_title("glass_sphere: samplers", fontsize=10)
        ax[0].legend(fontsize=7)
        ax[0].grid(True, which="both", lw=0.3)
        for c in r["configs"]:
            if c["config"]["true_spp"]:
                continue
            pts = c["points"]
            ax[1].loglog([p["seconds"] for p in pts], [100 * p["error"] for p in pts], "o-", ms=3, label=c["config"]["label"])
        ax[1].axhline(100 * TARGET, color="k", lw=0.6, ls=":")
        ax[1].set_xlabel("seconds")
        ax[1].set_title("glass_sphere: branching, precision (passes)", fontsize=10)
        ax[1].legend(fontsize=7)
        ax[1].grid(True, which="both", lw=0.3)
        files.append(C.save_fig(fig, "error_vs_time_glass_sphere", quick))
        plt.close(fig)
    if "milk_sphere" in results:
        r = results["milk_sphere"]
        fig, ax = plt.subplots(figsize=(6, 4))
        for c in r["configs"]:
            pts = c["points"]
            ax.loglog([p["seconds"] for p in pts], [100 * max(p["error"], 1e-4) for p in pts], "o-", ms=3,
                      label=c["config"]["label"])
        ax.axhline(100 * TARGET, color="k", lw=0.6, ls=":")
        ax.set_xlabel("seconds (2-core CPU)")
        ax.set_ylabel("relative RMSE, %")
        ax.set_title(f"milk_sphere ({r['width']}x{r['height']}): sss/light samples, single scattering, sampler, precision",
                     fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(True, which="both", lw=0.3)
        files.append(C.save_fig(fig, "error_vs_time_milk_sphere", quick))
        plt.close(fig)
    return files


if __name__ == "__main__":
    sys.exit(main())
