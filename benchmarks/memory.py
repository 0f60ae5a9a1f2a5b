"""Memory at large resolutions: the peak resident memory of one render against the
resolution and chunk_size, next to the size of the image itself. The renderer traces
camera rays in chunks of chunk_size (render.chunk_layout), so beyond the image buffer the
memory should depend on the chunk, not on the resolution.

    python benchmarks/memory.py          # glass_sphere, 4096x4096, 1 spp, chunk 65536
    python benchmarks/memory.py --width 4096 1024 --height 4096 1024 --chunk-size 16384 65536
    python benchmarks/memory.py --quick  # smoke run: 256x256 and 128x128, chunks 4096 and 16384

--width/--height pair up (one value applies to every width); every resolution runs with
every chunk size. Each configuration runs in a fresh subprocess so that its peak RSS
(getrusage's ru_maxrss; this driver never imports JAX) is its own. The render is
compiled ahead of time (render._bench.compile_render), then run once and copied to a
NumPy array, as `glassmilk render` does before writing; "peak before render" is the
peak RSS once the program is compiled (JAX, XLA's compiler and the scene), "XLA temp"
the compiled program's temporary buffers by XLA's own memory analysis. MB = 2^20 bytes.
The table goes to stdout and benchmarks/out/memory.md, the raw numbers to
benchmarks/out/memory.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)


def _ru_maxrss_mb() -> float:
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 if sys.platform != "darwin" else peak / 2**20  # KB on Linux, bytes on macOS


# -- one configuration, in a fresh process ---------------------------------------------------
def child(spec: dict) -> dict:
    import jax
    import numpy as np

    from render import _bench
    from render._integrator import chunk_layout

    jax.numpy.zeros(()).block_until_ready()  # backend start-up
    start_mb = _bench.current_rss_mb()
    scene = _bench.load_variant(spec["scene"], width=spec["width"], height=spec["height"],
                                spp=spec["spp"], chunk_size=spec["chunk_size"])
    key = jax.random.key(scene.settings.seed)
    c = _bench.compile_render(scene, key)
    ma = c.compiled.compiled.memory_analysis()
    before_mb = _ru_maxrss_mb()
    t0 = time.perf_counter()
    img = np.asarray(c(scene, key))
    render_s = time.perf_counter() - t0
    peak_mb = _ru_maxrss_mb()
    cam = scene.camera
    return {
        "scene": C.stem(spec["scene"]), "width": cam.width, "height": cam.height, "spp": scene.settings.spp,
        "chunk_size": scene.settings.chunk_size, "chunks": chunk_layout(scene)[1],
        "camera_rays": cam.width * cam.height * scene.settings.spp,
        "compile_s": c.total_compile_s, "render_s": render_s,
        "image_mb": img.nbytes / 2**20, "image_mean": float(img.mean()),
        "xla_temp_mb": ma.temp_size_in_bytes / 2**20, "xla_output_mb": ma.output_size_in_bytes / 2**20,
        "xla_argument_mb": ma.argument_size_in_bytes / 2**20,
        "rss_at_start_mb": start_mb, "peak_rss_before_render_mb": before_mb, "peak_rss_mb": peak_mb,
        "vmhwm_mb": _bench.peak_rss_mb(), "machine": C.machine_line(),
    }


def in_subprocess(spec: dict) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"configuration {spec} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _num(v: float) -> str:
    return f"{v:.2f}" if v < 10 else f"{v:.1f}" if v < 100 else f"{v:.0f}"


def main() -> None:
    p = C.parser(__doc__)
    p.add_argument("--scene", default=os.path.join(C.SCENES_DIR, "glass_sphere.toml"), help="scene (stem or path)")
    p.add_argument("--width", type=int, nargs="+", default=[4096], help="image widths (default 4096)")
    p.add_argument("--height", type=int, nargs="+", default=None, help="image heights (default: the widths)")
    p.add_argument("--spp", type=int, default=1, help="camera samples per pixel (default 1)")
    p.add_argument("--chunk-size", type=int, nargs="+", default=[65536], help="camera rays per chunk (default 65536)")
    p.add_argument("--child", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return
    if args.quick:  # a smoke run
        args.width, args.height, args.chunk_size = [256, 128], None, [4096, 16384]
    heights = args.height or args.width
    if len(heights) == 1:
        heights = heights * len(args.width)
    if len(heights) != len(args.width):
        p.error(f"--height: {len(heights)} values for {len(args.width)} widths")
    (scene,) = C.scene_paths([args.scene])
    rows, results = [], []
    for w, h in zip(args.width, heights):
        for chunk in args.chunk_size:
            spec = {"scene": scene, "width": w, "height": h, "spp": args.spp, "chunk_size": chunk}
            print(f"{C.stem(scene)} {w}x{h} spp {args.spp} chunk {chunk} ...", file=sys.stderr, flush=True)
            r = in_subprocess(spec)
            results.append(r)
            rows.append([f"{r['width']}x{r['height']}", r["spp"], r["chunk_size"], r["chunks"],
                         f"{r['camera_rays']:,}", _num(r["render_s"]), _num(r["xla_temp_mb"]),
                         _num(r["image_mb"]), f"{r['peak_rss_before_render_mb']:.0f}",
                         f"{r['peak_rss_mb']:.0f}", f"{r['peak_rss_mb'] - r['image_mb']:.0f}"])
    headers = ["resolution", "spp", "chunk_size", "chunks", "camera rays", "render s", "XLA temp MB",
               "image MB", "peak RSS before render MB", "peak RSS MB", "peak RSS - image MB"]
    text = (f"{C.stem(scene)}, {results[0]['machine']}\n\n" + C.table(headers, rows) + "\n")
    print(text)
    C.write_text("memory.md", text)
    C.write_json("memory.json", results)


if __name__ == "__main__":
    main()
