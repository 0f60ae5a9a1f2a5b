"""Throughput and growth: camera samples/s and ray queries/s per scene, compile time
apart from run time, peak memory against chunk_size, and how the time grows with
resolution, spp and the number of shapes (brute force over shapes).

Regenerate the tables (stdout, benchmarks/out/throughput.md) and the plots
(docs/throughput_*.png):

    python benchmarks/throughput.py            # full run
    python benchmarks/throughput.py --quick    # smoke run

Every number is measured in this one run on this machine; the render time is the
median of --repeat renders of an ahead-of-time compiled program (render._bench).
"Ray queries" are the intersection queries the fixed-shape program executes per camera
sample (render._bench.ray_queries_per_sample: every path step and every shadow/probe
ray, masked lanes included), so rays/s measures work done, not useful rays.
Peak memory against chunk_size is measured in a fresh subprocess per case (peak RSS
is per process), next to XLA's own buffer sizes for the compiled program.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import _common as C  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from render import _bench  # noqa: E402
from render._loader import scene_from_dict  # noqa: E402


def run_case(scene, repeat):
    r = _bench.bench(scene, repeat=repeat)
    return r


# -- subprocess cases (peak RSS per case) --------------------------------------------------
def child(spec: dict) -> dict:
    base = _bench.current_rss_mb()
    import jax

    jax.numpy.zeros(()).block_until_ready()
    base = max(base, _bench.current_rss_mb())
    scene = _bench.load_variant(spec["path"], scale=spec.get("scale"), width=spec.get("width"),
                                height=spec.get("height"), dtype=jnp.float32, **spec.get("overrides", {}))
    r = _bench.bench(scene, repeat=spec.get("repeat", 2)).to_dict()
    r["baseline_rss_mb"] = base
    from render._integrator import chunk_layout

    r["chunks"] = chunk_layout(scene)[1]
    return r


def in_subprocess(spec: dict) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"child failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- scenes of N spheres -----------------------------------------------------------------
def spheres_scene(n: int, width: int, height: int, spp: int) -> dict:
    """n diffuse spheres on a square grid on a diffuse plane, one point light, the camera
    looking down at the grid (the same framing for every n)."""
    k = math.ceil(math.sqrt(n))
    pitch = 4.0 / k
    r = 0.4 * pitch
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}]
    for i in range(n):
        x = -2 + pitch * (i % k + 0.5)
        z = -2 + pitch * (i // k + 0.5)
        shapes.append({"type": "sphere", "center": [x, r + 0.01, z], "radius": r, "material": "ball"})
    return {
        "camera": {"eye": [0, 5.5, 4.5], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 45, "width": width, "height": height},
        "render": {"spp": spp},
        "lights": [{"type": "point", "position": [2, 6, 3], "intensity": 40}],
        "materials": {"floor": {"type": "diffuse", "albedo": 0.6}, "ball": {"type": "diffuse", "albedo": [0.8, 0.4, 0.2]}},
        "shapes": shapes,
    }


def main(argv=None):
    p = C.parser(__doc__)
    p.add_argument("--child", help=argparse_hidden())
    p.add_argument("--repeat", type=int, default=3, help="timed renders per case (default 3)")
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0
    quick = args.quick
    clock = C.Clock()
    rep = 2 if quick else args.repeat
    md = [f"# throughput ({'quick' if quick else 'full'} run) on {C.machine_line()}\n"]
    print(md[0], flush=True)
    results = {}

    def emit(title, headers, rows, note=""):
        text = f"## {title}\n\n" + (note + "\n\n" if note else "") + C.table(headers, rows) + "\n"
        print(text, flush=True)
        md.append(text)

    # 1. per scene ---------------------------------------------------------------------
    names = ["glass_sphere", "milk_sphere"] if quick else None
    rows, per_scene = [], []
    cases = []
    if not quick:
        cases.append(("glass_sphere (full res, 16 spp)", C.scene_paths(["glass_sphere"])[0], dict(scale=1.0, spp=16)))
    scale = 1 / 16 if quick else 1 / 8
    for path in C.scene_paths(names):
        cases.append((C.stem(path), path, dict(scale=scale, spp=4)))
    for label, path, o in cases:
        scene = _bench.load_variant(path, scale=o["scale"], spp=o["spp"], dtype=jnp.float32)
        r = run_case(scene, rep)
        per_scene.append(dict(label=label, **r.to_dict()))
        s = scene.settings
        rows.append([label, f"{r.width}x{r.height}", r.spp, f"{s.light_samples}/{s.sss_samples}", f"{r.compile_s:.1f}",
                     f"{r.render_s:.3f}", f"{r.compile_s / r.render_s:.0f}x", f"{r.samples_per_s:.3g}",
                     r.ray_queries_per_sample, f"{r.rays_per_s:.3g}", f"{r.xla_temp_mb:.1f}"])
    results["scenes"] = per_scene
    emit("per scene: throughput, compile time apart from run time",
         ["scene", "res", "spp", "light/sss samples", "compile s", "render s", "compile/render", "camera samples/s",
          "ray queries/sample", "ray queries/s", "XLA buffers MB"], rows,
         f"Scene files' own settings, {'1/16' if quick else '1/8'} resolution, 4 spp (and glass_sphere at full size); "
         "render s = median of the timed renders after compilation; compile = trace + lower + XLA compile.")

    # 2. memory vs chunk_size (subprocess per case) ----------------------------------------
    chunk_cases = []
    gs = C.scene_paths(["glass_sphere"])[0]
    ms = C.scene_paths(["milk_sphere"])[0]
    if quick:
        chunk_cases += [("glass_sphere", gs, dict(scale=0.25, overrides=dict(spp=4, chunk_size=c))) for c in (1024, 65536)]
    else:
        chunk_cases += [("glass_sphere", gs, dict(scale=1.0, overrides=dict(spp=16, chunk_size=c)))
                        for c in (4096, 16384, 65536, 262144, 1048576)]
        chunk_cases += [("milk_sphere", ms, dict(scale=0.25, overrides=dict(spp=4, chunk_size=c)))
                        for c in (256, 1024, 4096, 16384)]
    rows, chunk_res = [], []
    for label, path, spec in chunk_cases:
        spec = dict(spec, path=path, repeat=2)
        r = in_subprocess(spec)
        chunk_res.append(dict(label=label, **r))
        rows.append([label, f"{r['width']}x{r['height']}x{r['spp']}", r["settings"]["chunk_size"], r["chunks"],
                     f"{r['xla_temp_mb']:.1f}", f"{r['peak_rss_mb']:.0f}", f"{r['baseline_rss_mb']:.0f}",
                     f"{r['compile_s']:.1f}", f"{r['render_s']:.3f}", f"{r['samples_per_s']:.3g}"])
    results["chunk"] = chunk_res
    emit("peak memory against chunk_size", ["scene", "res x spp", "chunk_size", "chunks", "XLA buffers MB", "peak RSS MB",
                                             "RSS after import MB", "compile s", "render s", "samples/s"], rows,
         "One fresh process per row. chunk_size = camera rays per chunk (lax.map over chunks). Peak RSS includes "
         "what XLA needs while compiling; XLA buffers = temporary + output buffers of the compiled program.")

    # 3. time vs resolution and spp ------------------------------------------------------------
    res_list = [(16, 12), (32, 24), (64, 48)] if quick else [(32, 24), (64, 48), (128, 96), (256, 192), (512, 384)]
    rows, res_res = [], []
    for w, h in res_list:
        scene = _bench.load_variant(gs, width=w, height=h, spp=4, dtype=jnp.float32)
        r = run_case(scene, rep)
        res_res.append(r.to_dict())
        rows.append([f"{w}x{h}", w * h * 4, f"{r.compile_s:.1f}", f"{r.render_s:.4f}", f"{r.samples_per_s:.3g}"])
    results["resolution"] = res_res
    emit("glass_sphere: time against resolution (4 spp)", ["res", "camera samples", "compile s", "render s", "samples/s"], rows)
    spp_list = (1, 4) if quick else (1, 4, 16, 64)
    rows, spp_res = [], []
    w, h = (32, 24) if quick else (128, 96)
    for spp in spp_list:
        scene = _bench.load_variant(gs, width=w, height=h, spp=spp, dtype=jnp.float32)
        r = run_case(scene, rep)
        spp_res.append(r.to_dict())
        rows.append([spp, w * h * spp, f"{r.compile_s:.1f}", f"{r.render_s:.4f}", f"{r.samples_per_s:.3g}"])
    results["spp"] = spp_res
    emit(f"glass_sphere: time against spp ({w}x{h})", ["spp", "camera samples", "compile s", "render s", "samples/s"], rows)

    # 4. number of shapes ---------------------------------------------------------------------
    ns = (1, 10, 100) if quick else (1, 10, 100, 1000)
    w, h, spp = (32, 32, 2) if quick else (64, 64, 4)
    rows, shape_res = [], []
    for n in ns:
        scene = scene_from_dict(spheres_scene(n, w, h, spp), source=f"<{n} spheres>", dtype=jnp.float32)
        r = run_case(scene, rep)
        shape_res.append(dict(n=n, **r.to_dict()))
    t1 = shape_res[0]["render_s"]
    # fit t = a + b n through all points (least squares, relative)
    n_arr = np.array([d["n"] for d in shape_res], float)
    t_arr = np.array([d["render_s"] for d in shape_res])
    A = np.stack([np.ones_like(n_arr), n_arr], 1) / t_arr[:, None]
    (a, b), *_ = np.linalg.lstsq(A, np.ones_like(t_arr), rcond=None)
    n_double = a / b if b > 0 else float("inf")
    for d in shape_res:
        rows.append([d["n"] + 1, f"{d['compile_s']:.1f}", f"{d['render_s']:.4f}", f"{d['render_s'] / t1:.1f}x",
                     f"{d['samples_per_s']:.3g}", f"{d['xla_temp_mb']:.1f}", f"{100 * b * d['n'] / (a + b * d['n']):.0f} %"])
    results["shapes"] = dict(cases=shape_res, a=float(a), b=float(b), n_double=float(n_double))
    emit(f"time against the number of shapes ({w}x{h}, {spp} spp; N diffuse spheres + 1 plane, point light)",
         ["shapes", "compile s", "render s", "vs 1 sphere", "samples/s", "XLA buffers MB", "share in the N-sphere tests (fit)"],
         rows,
         f"Fit t = a + b N: a = {a * 1e3:.1f} ms, b = {b * 1e6:.2f} us per sphere; brute force doubles the time at "
         f"N = {n_double:.0f} spheres.")
    results["_meta"] = dict(machine=C.machine_line(), quick=quick, seconds=clock())
    C.write_json("quick_throughput.json" if quick else "throughput.json", results)
    C.write_text("quick_throughput.md" if quick else "throughput.md", "\n".join(md))
    if not args.no_plots:
        for f in plots(results, quick):
            print("wrote", f)
    print(f"\ntotal {clock():.0f} s")
    return 0


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def plots(results, quick):
    plt = C.plt()
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.6))
    r = results["resolution"]
    px = [d["width"] * d["height"] for d in r]
    ax[0].loglog(px, [d["render_s"] for d in r], "o-", label="render")
    ax[0].loglog(px, [d["compile_s"] for d in r], "s--", label="compile")
    ax[0].set_xlabel("pixels (glass_sphere, 4 spp)")
    ax[0].set_ylabel("seconds")
    ax[0].legend(fontsize=7)
    r = results["spp"]
    ax[1].loglog([d["spp"] for d in r], [d["render_s"] for d in r], "o-", label="render")
    ax[1].loglog([d["spp"] for d in r], [d["compile_s"] for d in r], "s--", label="compile")
    ax[1].set_xlabel(f"spp (glass_sphere {r[0]['width']}x{r[0]['height']})")
    ax[1].legend(fontsize=7)
    r = results["chunk"]
    for lab in dict.fromkeys(d["label"] for d in r):
        rr = [d for d in r if d["label"] == lab]
        cs = [d["settings"]["chunk_size"] for d in rr]
        ax[2].loglog(cs, [d["peak_rss_mb"] for d in rr], "o-", label=f"{lab}: peak RSS")
        ax[2].loglog(cs, [max(d["xla_temp_mb"], 1e-2) for d in rr], "s--", label=f"{lab}: XLA buffers")
    ax[2].set_xlabel("chunk_size (camera rays per chunk)")
    ax[2].set_ylabel("MB")
    ax[2].legend(fontsize=6)
    sh = results["shapes"]
    n = [d["n"] for d in sh["cases"]]
    ax[3].loglog(n, [d["render_s"] for d in sh["cases"]], "o-", label="measured")
    nn = np.geomspace(1, max(n), 50)
    ax[3].loglog(nn, sh["a"] + sh["b"] * nn, ":", label="a + b N")
    ax[3].set_xlabel("spheres (brute force)")
    ax[3].legend(fontsize=7)
    for a in ax:
        a.grid(True, which="both", lw=0.3)
    fig.suptitle("throughput and growth (2-core CPU)", fontsize=10)
    out = [C.save_fig(fig, "throughput", quick)]
    plt.close(fig)
    return out


if __name__ == "__main__":
    sys.exit(main())
