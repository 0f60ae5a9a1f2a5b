"""XLA's CPU options against the render: compile time, render time and the image, per option.

    python benchmarks/xla_options.py                              # the default list, glass_sphere and milk_sphere
    python benchmarks/xla_options.py --scenes glass_sphere --devices 2 --scale 1 --rounds 3
    python benchmarks/xla_options.py --option= --option=--xla_cpu_enable_fast_math=true --option="--xla_a=1 --xla_b=2"

Each measurement is a fresh process of this tree with XLA_FLAGS set to the option under
test (`--option`, repeated; plus `--xla_force_host_platform_device_count` for `--devices`). The
render's own `COMPILER_OPTIONS` (render/_integrator.py) apply on top, as in `glassmilk render`,
except one that the option under test sets itself (`--xla_cpu_use_fusion_emitters=true`). It loads the scene with its own
[render] settings, the camera scaled by `--scale` in each direction, compiles the render
ahead of time (`render._bench.compile_render`: trace+lower, then XLA; never from a cache)
and renders it once apart, then `--repeat` times with the scene's seed (`_common.RENDER_WORKER`). The options alternate, scene by
scene, over `--rounds` rounds (the order reversed every other round), so that all see the
same machine load. The table gives, per scene and option, the medians over the rounds of
XLA's compile time (wall; CPU seconds of the process), the median render time, each as a
ratio to the first option (the baseline, default none), and the largest |difference| of the
image from the baseline's (0: the same image bit for bit).

The table (markdown) goes to stdout and benchmarks/out/xla_options.md, the raw results to
benchmarks/out/xla_options.json.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)

# XLA 0.10's CPU options that change fusion, code generation, scheduling or threading: its
# debug options (XLA's debug_options_flags.cc) and the CPU backend's own options, which go in
# `xla_backend_extra_options` (xla/service/cpu/cpu_options.cc; a key counts by its presence).
EXTRA = "--xla_backend_extra_options="
DEFAULT_OPTIONS = [
    "",
    EXTRA + "xla_cpu_use_multi_output_fusion",
    EXTRA + "xla_cpu_flatten_after_fusion",
    EXTRA + "xla_cpu_disable_loop_unrolling",
    EXTRA + "xla_cpu_optimize_for_size",
    EXTRA + "xla_cpu_disable_slp_vectorizer",
    "--xla_cpu_copy_insertion_use_region_analysis=true",
    "--xla_cpu_enable_fast_min_max=true",
    "--xla_cpu_enable_fast_math=true",
    "--xla_cpu_enable_concurrency_optimized_scheduler=true",
    "--xla_cpu_multi_thread_eigen=false",
    "--xla_cpu_prefer_vector_width=128",
]



def measure(scene: str, option: str, scale: float, repeat: int, devices: int, npy: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    flags = [f"--xla_force_host_platform_device_count={devices}"] if devices > 1 else []
    env["XLA_FLAGS"] = " ".join(flags + ([option] if option else []))
    res, err = C.render_worker(C.ROOT, scene, scale, repeat, devices, npy, env, option)
    if res is None:
        last = (err.strip().splitlines() or ["?"])[-1]
        return {"error": f"{err.split(':', 1)[0]}: {last.split('] ', 1)[-1][:160]}"}
    return res


def main():
    p = C.parser(__doc__)
    p.add_argument("--scenes", nargs="*", default=["glass_sphere", "milk_sphere"], help="scene names or paths")
    p.add_argument("--option", action="append", default=None, dest="options",
                   help="an XLA_FLAGS setting to compare (repeat it; write --option=VALUE), the first the baseline "
                        "(default: none, then the list in this file)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeat", type=int, default=5, help="renders per measurement (median)")
    p.add_argument("--scale", type=float, default=0.25, help="camera resolution scale (default 1/4)")
    p.add_argument("--devices", type=int, default=1, help="CPU devices of each process (default 1)")
    a = p.parse_args()
    import numpy as np

    options = DEFAULT_OPTIONS if a.options is None else a.options
    scenes = C.scene_paths(a.scenes)
    if a.quick:
        scenes, options, a.rounds, a.repeat = scenes[:1], options[:2], 1, 1
    res = {(C.stem(s), o): [] for s in scenes for o in options}
    diff = {(C.stem(s), o): 0.0 for s in scenes for o in options}
    load0, t_start = os.getloadavg()[0], time.time()
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(a.rounds):
            for s in scenes:
                name = C.stem(s)
                order = options if rnd % 2 == 0 else [options[0]] + options[:0:-1]
                for o in order:
                    npy = os.path.join(tmp, f"{options.index(o)}.npy")
                    r = measure(s, o, a.scale, a.repeat, a.devices, npy)
                    res[(name, o)].append(r)
                    if "error" in r:
                        print(f"round {rnd + 1} {name} {o or '(none)'}: {r['error']}", file=sys.stderr, flush=True)
                        continue
                    print(f"round {rnd + 1} {name} {o or '(none)'}: compile {r['compile_s']:.2f} s (XLA {r['xla_s']:.2f} s, "
                          f"cpu {r['compile_cpu_s']:.2f} s), render {r['render_s']:.4f} s", file=sys.stderr, flush=True)
                if "error" in res[(name, options[0])][-1]:
                    continue  # no baseline image this round: nothing to compare with
                base = np.load(os.path.join(tmp, "0.npy"))
                for i, o in enumerate(options[1:], 1):
                    npy = os.path.join(tmp, f"{i}.npy")
                    if "error" not in res[(name, o)][-1]:
                        img = np.load(npy)
                        d = float(np.max(np.abs(img.astype(np.float64) - base))) if img.shape == base.shape else float("nan")
                        diff[(name, o)] = max(diff[(name, o)], d)
                        os.remove(npy)
    med = lambda rs, k: statistics.median(r[k] for r in rs if "error" not in r)  # noqa: E731
    header = (f"{a.rounds} rounds, medians; {a.devices} device(s), scale {a.scale:g}, {a.repeat} renders per measurement; "
              f"load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end "
              f"({(time.time() - t_start) / 60:.1f} min); {C.machine_line()}")
    rows = []
    for s in scenes:
        name = C.stem(s)
        b = res[(name, options[0])]
        if all("error" in r for r in b):
            raise SystemExit(f"{name}: the baseline failed: {b[0]['error']}")
        bx, bc, br = med(b, "xla_s"), med(b, "compile_cpu_s"), med(b, "render_s")
        for o in options:
            rs = res[(name, o)]
            if all("error" in r for r in rs):
                rows.append(["", f"`{o}`", "fails: " + rs[0]["error"], "", "", "", "", "", ""])
                continue
            x, c, r = med(rs, "xla_s"), med(rs, "compile_cpu_s"), med(rs, "render_s")
            rows.append([name if o == options[0] else "", f"`{o}`" if o else "(none)", f"{x:.2f} s", f"{x / bx:.2f}",
                         f"{c:.1f} s", f"{c / bc:.2f}", f"{r:.4f} s", f"{r / br:.2f}",
                         "-" if o == options[0] else f"{diff[(name, o)]:.3g}"])
    table = header + "\n\n" + C.table(["scene", "XLA_FLAGS", "XLA compile", "/base", "compile CPU", "/base", "render",
                                       "/base", "max abs diff"], rows)
    print(table)
    os.makedirs(C.OUT, exist_ok=True)
    with open(os.path.join(C.OUT, "xla_options.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(C.OUT, "xla_options.json"), "w") as f:
        json.dump({"options": options, "results": {f"{k[0]} {k[1]}": v for k, v in res.items()}}, f, indent=1)


if __name__ == "__main__":
    main()
