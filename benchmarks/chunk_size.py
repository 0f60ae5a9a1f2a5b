"""Chunk size: render time and XLA's temporary memory against chunk_size (camera rays
per chunk) for a few scenes, all in one process.

    python benchmarks/chunk_size.py                     # the four default scenes
    python benchmarks/chunk_size.py --scenes milk_sphere --chunks 256 1024 auto --repeat 5
    python benchmarks/chunk_size.py --scenes milk_sphere --sss-samples 4 --light-samples 1
    python benchmarks/chunk_size.py --quick             # smoke run: tiny images, 2 chunk sizes

Each scene is rendered at a reduced size (see SIZES; --width/--height/--spp override
it) so that one render takes a few seconds here. Every chunk size is compiled once
ahead of time (render._bench.compile_render) and run once to warm up; then the repeats
are interleaved (chunk A, B, C, ..., A, B, C, ...), so that load from other processes
on the machine falls on every chunk size alike. Chunk sizes that give the same chunk
layout (a chunk cannot hold more than the whole image) are one program, timed once and
listed with the first of them. "auto" is the scene's default
(render._integrator.auto_chunk_size).

Columns: median render time of the repeats, its ratio to the best chunk size of the
scene, XLA's temporary buffers of the compiled program (memory_analysis().temp_size_in_bytes,
MB = 2^20 bytes) and the same per camera ray of one chunk. The table goes to stdout and
benchmarks/out/chunk_size.md, the raw numbers to benchmarks/out/chunk_size.json.
"""

from __future__ import annotations

import statistics
import sys
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from render import _bench  # noqa: E402
from render._integrator import auto_chunk_size, chunk_layout  # noqa: E402

DEFAULT_SCENES = ["glass_sphere", "milk_sphere", "skim_vs_whole", "glass_of_milk"]
DEFAULT_CHUNKS = ["16", "32", "64", "128", "256", "1024", "4096", "16384", "65536", "auto"]
# (width, height, spp) per scene: a render of a few seconds on 2 cores at the best chunk
SIZES = {
    "glass_sphere": (256, 192, 4),
    "milk_sphere": (64, 64, 4),
    "skim_vs_whole": (80, 50, 4),
    "glass_of_milk": (48, 64, 4),
    "glass": (120, 160, 4),
    "glass_of_water": (120, 160, 4),
}
FALLBACK_SIZE = (64, 64, 4)


def _chunk_arg(v: str) -> str:
    if v != "auto":
        try:
            if int(v) < 1:
                raise ValueError
        except ValueError:
            raise SystemExit(f"--chunks: {v!r} is neither a positive integer nor 'auto'") from None
    return v


def load(path, args, chunk):
    w, h, spp = SIZES.get(C.stem(path), FALLBACK_SIZE)
    if args.quick:
        w, h, spp = max(1, w // 4), max(1, h // 4), 2
    overrides = dict(spp=args.spp or spp, sss_samples=args.sss_samples, light_samples=args.light_samples,
                     chunk_size=None if chunk == "auto" else int(chunk))
    return _bench.load_variant(path, width=args.width or w, height=args.height or h,
                               dtype=jnp.float32, **overrides)


def temp_mb(c) -> float:
    try:
        return c.compiled.compiled.memory_analysis().temp_size_in_bytes / 2**20
    except Exception:  # pragma: no cover - a backend without the analysis
        return float("nan")


def run_scene(path, args) -> dict:
    # one program per distinct chunk layout
    programs = {}  # pixels per chunk -> dict
    for chunk in args.chunks:
        scene = load(path, args, chunk)
        ppc, nchunks = chunk_layout(scene)
        if ppc in programs:
            programs[ppc]["labels"].append(chunk)
            continue
        print(f"{C.stem(path)}: compiling chunk {chunk} ({nchunks} chunks) ...", file=sys.stderr, flush=True)
        c = _bench.compile_render(scene)
        key = jax.random.key(scene.settings.seed)
        c(scene, key)  # warm-up run
        programs[ppc] = dict(labels=[chunk], scene=scene, compiled=c, key=key, ppc=ppc, chunks=nchunks,
                             rays_per_chunk=ppc * scene.settings.spp, compile_s=c.total_compile_s,
                             temp_mb=temp_mb(c), times=[])
    order = list(programs.values())
    for r in range(args.repeat):
        for p in (order if r % 2 == 0 else order[::-1]):  # A B C, C B A, ...: no fixed position
            t0 = time.perf_counter()
            p["compiled"](p["scene"], p["key"])
            p["times"].append(time.perf_counter() - t0)
    for p in order:
        p["median_s"] = statistics.median(p["times"])
    best = min(p["median_s"] for p in order)
    s0 = order[0]["scene"]
    cam, st = s0.camera, s0.settings
    out = dict(scene=C.stem(path), width=cam.width, height=cam.height, spp=st.spp, sss_samples=st.sss_samples,
               light_samples=st.light_samples, auto_chunk_size=auto_chunk_size(s0), rows=[])
    for p in order:
        out["rows"].append(dict(
            chunk_size=[lab if lab == "auto" else int(lab) for lab in p["labels"]], chunks=p["chunks"],
            rays_per_chunk=p["rays_per_chunk"], median_s=p["median_s"], min_s=min(p["times"]),
            times=p["times"], ratio=p["median_s"] / best, temp_mb=p["temp_mb"],
            temp_bytes_per_ray=p["temp_mb"] * 2**20 / p["rays_per_chunk"], compile_s=p["compile_s"]))
    return out


def _labels(labels, auto) -> str:
    names = [f"auto ({auto})" if lab == "auto" else str(lab) for lab in labels]
    return " = ".join(names)


def format_scene(r) -> str:
    head = (f"{r['scene']} {r['width']}x{r['height']}, spp {r['spp']}, sss_samples {r['sss_samples']}, "
            f"light_samples {r['light_samples']} ({r['width'] * r['height'] * r['spp']:,} camera rays); "
            f"auto chunk {r['auto_chunk_size']}")
    rows = []
    for row in r["rows"]:
        rows.append([_labels(row["chunk_size"], r["auto_chunk_size"]), row["chunks"], row["rays_per_chunk"],
                     f"{row['median_s']:.2f}", f"{row['ratio']:.2f}", f"{row['temp_mb']:.1f}",
                     f"{row['temp_bytes_per_ray'] / 1000:.1f}"])
    headers = ["chunk_size", "chunks", "rays per chunk", "median s", "vs best", "XLA temp MB", "temp kB/ray"]
    return head + "\n\n" + C.table(headers, rows) + "\n"


def main() -> None:
    p = C.parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=DEFAULT_SCENES, help="scenes (stems or paths)")
    p.add_argument("--chunks", nargs="+", type=_chunk_arg, default=DEFAULT_CHUNKS,
                   help="chunk sizes (camera rays per chunk, or 'auto')")
    p.add_argument("--repeat", type=int, default=3, help="timed renders per chunk size (interleaved)")
    p.add_argument("--width", type=int, help="image width for every scene (default: per scene, SIZES)")
    p.add_argument("--height", type=int, help="image height for every scene")
    p.add_argument("--spp", type=int, help="camera samples per pixel for every scene")
    p.add_argument("--sss-samples", type=int, help="override sss_samples")
    p.add_argument("--light-samples", type=int, help="override light_samples")
    p.add_argument("--tag", default="", help="suffix of the output files (chunk_size_TAG.md)")
    args = p.parse_args()
    if args.quick:
        args.chunks, args.repeat = ["16", "auto"], 1
    paths = C.scene_paths(args.scenes)
    print(C.machine_line(), flush=True)
    results, texts = [], [C.machine_line() + "\n"]
    for path in paths:
        r = run_scene(path, args)
        results.append(r)
        texts.append(format_scene(r))
        print("\n" + texts[-1], flush=True)
    name = "chunk_size" + (f"_{args.tag}" if args.tag else "") + ("_quick" if args.quick else "")
    C.write_text(name + ".md", "\n".join(texts))
    C.write_json(name + ".json", dict(argv=sys.argv[1:], machine=C.machine_line(), scenes=results))


if __name__ == "__main__":
    main()
