"""`glassmilk render SCENE -o OUT`: render a scene file to an image (and debugging views)."""

from __future__ import annotations

import math
import os
import sys
import time

from . import common
from .common import UsageError

AOVS = ("normal", "depth", "shape", "fresnel", "irradiance", "specular", "diffuse", "diffusion", "single")
VIEWS_SCALED = ("normal", "depth", "shape", "fresnel")  # PNGs of these are mapped to [0, 1], not exposed
DEPTH_PERCENTILE = 90.0  # the depth PNG's white: this percentile of the finite depths of hit pixels
MEMORY_FRACTION = 0.8  # refuse a render whose estimate passes this fraction of the free memory


def register(sub) -> None:
    p = sub.add_parser("render", help="render a scene to EXR (linear) or PNG (sRGB)",
                       description="Render a TOML scene. The output format follows the extension: .exr writes "
                                   "linear float32, .png/.jpg write sRGB.")
    p.add_argument("scene", help="scene file (TOML, see docs/scenes.md)")
    p.add_argument("-o", "--output", required=True, help="output image (.exr, .png, .jpg)")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure in stops (image x 2^exposure)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("--aov", metavar="VIEWS",
                   help="also write debugging views: a comma list of " + ", ".join(AOVS) + " (or 'all'), into "
                        "OUT_aov.exr and OUT_<view>.png (the depth PNG is scaled by its 90th percentile, "
                        "recorded in the file as glassmilk:depth_scale)")
    common.add_overrides(p)
    g = p.add_argument_group(
        "distributed (one image over several processes or hosts; see docs/distributed.md)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="process 0's address and a free port; give --num-processes and --process-id too. "
                        "Every process runs the same command; process 0 writes the image")
    g.add_argument("--num-processes", type=int, metavar="N", help="how many processes render the image")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 to N-1")
    g.add_argument("--cluster", action="store_true",
                   help="join the processes of the cluster's job as JAX reads its environment (SLURM, Open MPI) "
                        "instead of --coordinator/--num-processes/--process-id")
    p.set_defaults(func=cmd_render)


def _views(text: str | None) -> list[str]:
    if not text:
        return []
    views = [v.strip() for v in text.split(",") if v.strip()]
    if views == ["all"]:
        return list(AOVS)
    unknown = [v for v in views if v not in AOVS]
    if unknown:
        raise UsageError(f"--aov: unknown view(s) {', '.join(unknown)}; choose from {', '.join(AOVS)} or 'all'")
    return views


def depth_scale(depth) -> float:
    """The depth that maps to white in the depth PNG: the DEPTH_PERCENTILE-th percentile of
    the finite, positive depths (pixels that hit something), so that one far surface (the
    horizon of a ground plane) does not turn the rest black; 1 when nothing was hit."""
    import numpy as np

    d = np.asarray(depth, np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size == 0:
        return 1.0
    return float(np.percentile(d, DEPTH_PERCENTILE)) or 1.0


def view_png(name: str, img):
    """The display values (sRGB-encoded, in [0, 1]) of a debugging view for its PNG, and
    the metadata to record with it: the PNG stores them as they are (`write_image`'s
    ``encoded=True``)."""
    import numpy as np

    if name == "normal":
        return np.clip((img + 1) / 2, 0, 1), {}
    if name == "depth":
        top = depth_scale(img)
        return (np.repeat(np.clip(np.nan_to_num(img / top, posinf=1.0), 0, 1), 3, axis=-1),
                {"glassmilk:depth_scale": f"{top:.9g}",
                 "ImageDescription": f"depth / {top:.6g} scene units (white: the {DEPTH_PERCENTILE:g}th percentile "
                                     f"of the depths of hit pixels; brighter is farther)"})
    if name == "shape":
        ids = img[..., 0].round().astype(int)
        rng = np.random.default_rng(12345)
        palette = rng.uniform(0.15, 1.0, size=(max(int(ids.max()) + 2, 2), 3))
        out = palette[ids + 1]
        out[ids < 0] = 0
        return out, {}
    if name == "fresnel":
        return np.repeat(np.clip(img, 0, 1), 3, axis=-1), {}
    raise ValueError(f"view_png: {name!r} is not a scaled view ({', '.join(VIEWS_SCALED)})")


def _host_bytes_per_pixel(itemsize: int, views: list[str], ext: str) -> int:
    """Host memory per pixel besides the compiled program: the image (and every view) as
    NumPy arrays, and the writer's buffer (float32 RGB for EXR, 8-bit RGB otherwise)."""
    layers = 1 + len(views)
    write = 12 if ext == ".exr" else 3
    return layers * 3 * itemsize + write + (12 * layers if views else 0)


def check_pixels_fit(width: int, height: int, itemsize: int, views: list[str], ext: str) -> None:
    """Refuse, before anything is compiled, an image whose per-pixel memory alone (the
    host copies and the writer's buffer) passes the free memory: no chunk size helps."""
    need = width * height * _host_bytes_per_pixel(itemsize, views, ext)
    have = common.available_memory_bytes()
    if need > MEMORY_FRACTION * have:
        scale = math.sqrt(MEMORY_FRACTION * have / need)
        w, h = max(1, int(width * scale)), max(1, int(height * scale))
        raise UsageError(
            f"a {width}x{height} image needs {need / 2**30:.1f} GiB for its pixels alone "
            f"(the image{' and its views' if views else ''} and the file writer's buffer) but "
            f"{have / 2**30:.1f} GiB is available; no chunk size can help: lower the resolution, "
            f"e.g. --resolution {w}x{h}")


def memory_advice(need: int, pixel_bytes: int, have: int, chunk: int, auto: bool, rays_per_pixel: int,
                  width: int, height: int) -> str:
    """The refusal of a render whose estimate `need` (bytes; `pixel_bytes` of it per
    pixel, independent of the chunk) passes the free memory `have`, with advice that
    works: a chunk size that brings the estimate under the limit where one exists (the
    chunk-dependent part scales with the chunk; a chunk holds at least one pixel, i.e.
    `rays_per_pixel` camera rays), else a lower resolution."""
    budget = MEMORY_FRACTION * have
    now = f"now auto: {chunk}" if auto else f"now {chunk}"
    head = f"this render needs an estimated {need / 2**30:.1f} GiB but {have / 2**30:.1f} GiB is available"
    chunk_part = need - pixel_bytes
    if pixel_bytes < budget and chunk_part > 0:
        suggest = int(chunk * (budget - pixel_bytes) / chunk_part * 0.9)
        if suggest >= rays_per_pixel and suggest < chunk:
            return f"{head}; use a smaller chunk, e.g. --chunk-size {suggest} ({now})"
    scale = math.sqrt(max(budget - max(chunk_part, 0), budget * 0.1) / max(need, 1))
    w, h = max(1, int(width * scale)), max(1, int(height * scale))
    return (f"{head}; a smaller chunk cannot bring it under that ({now}; the pixels alone need "
            f"{pixel_bytes / 2**30:.1f} GiB): lower the resolution, e.g. --resolution {w}x{h}, or --spp")


class Progress:
    """Progress lines on stderr: compilation reported apart, then blocks done, render time
    elapsed and the remaining time from render time only (monotone: one block at a time,
    the same count on any number of devices). On a terminal one line redrawn, in logs one
    line every 5 s at most."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.start = None
        self.last = -1e9

    def compiled(self, seconds: float, cached: bool | str) -> None:
        """`cached`: "program" (loaded from the program cache, not traced), True (traced,
        then read from JAX's compilation cache) or False (compiled)."""
        if self.enabled:
            if cached == "program":
                print(f"  loaded the compiled program in {seconds:.1f} s (from the program cache)", file=sys.stderr)
            else:
                how = " (from the compilation cache)" if cached else ""
                print(f"  compiled in {seconds:.1f} s{how}", file=sys.stderr)
        self.start = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        if not self.tty and done < total and elapsed - self.last < 5.0:
            return
        self.last = elapsed
        remaining = elapsed / done * (total - done)
        end = "\n" if (done >= total or not self.tty) else ""
        lead = "\r" if self.tty else ""
        sys.stderr.write(f"{lead}  rendering: block {done}/{total}  elapsed {elapsed:6.1f} s  "
                         f"remaining {remaining:6.1f} s{end}")
        sys.stderr.flush()


def cmd_render(args) -> int:
    common.check_flags(args)
    common.distributed_request(args)  # the distributed flags, checked before JAX starts
    views = _views(args.aov)
    common.check_output(args.output)
    if not math.isfinite(args.exposure):
        raise UsageError(f"--exposure must be a finite number, got {args.exposure}")
    checked = common.check_scene(args)  # plain Python: before JAX is imported
    from render import check_path_ids

    check_path_ids(checked.width, checked.height, checked.settings.spp)
    ext = os.path.splitext(args.output)[1].lower()
    itemsize = 8 if args.float64 else 4
    check_pixels_fit(checked.width, checked.height, itemsize, views, ext)

    programs = common.program_dir(args)
    common.setup_jax(args, jax_cache=programs is None)
    import numpy as np

    from render import BlockRender, write_exr_layers, write_image

    _count_cache_hits()
    scene = common.load(args)
    s, cam = scene.settings, scene.camera
    main = common.is_main()  # over several processes, process 0 prints and writes
    if not main:
        args.quiet = True
    if not args.quiet:
        print(f"{args.scene}: {cam.width}x{cam.height}, spp {s.spp}, max_depth {s.max_depth}, "
              f"light_samples {s.light_samples}, sss_samples {s.sss_samples}, sampler {s.sampler}, "
              f"branching {s.branching}, {args.devices} device(s){_processes()}; compiling ...", file=sys.stderr)
    progress = Progress(enabled=not args.quiet)
    from render import key_from_seed

    key = key_from_seed(s.seed)  # jax.random.key(s.seed), without compiling
    t0 = time.perf_counter()
    job = BlockRender(scene, key, aovs=bool(views), devices=args.devices, compile=False,
                      program_cache=programs)
    _CACHE_HITS[0] = 0  # from here on: the render's own program
    job.compile()
    _check_memory(job, scene, itemsize, views, ext)
    progress.compiled(job.compile_seconds, cached="program" if job.from_program_cache else _CACHE_HITS[0] > 0)
    if job.store_error and not args.quiet:
        print(f"  note: the compiled program was not kept for the next run: {job.store_error} "
              f"(GLASSMILK_CACHE_DIR=DIR moves the cache, --no-cache turns it off)", file=sys.stderr)
    out = job.run(progress)
    out = dict(out) if views else {"beauty": out}
    if views:
        from render import COMPONENTS

        out["beauty"] = sum(out[k] for k in COMPONENTS)
    elapsed = time.perf_counter() - t0
    if not main:
        return 0
    img = out["beauty"]
    if not np.all(np.isfinite(img)):
        bad = int(np.sum(~np.isfinite(img)))
        raise RuntimeError(f"the render produced {bad} non-finite values")
    common.check_interrupted()
    write_image(args.output, img, exposure=args.exposure)
    print(f"wrote {args.output} ({cam.width}x{cam.height}) in {elapsed:.2f} s "
          f"({job.compile_seconds:.2f} s of it compiling)")
    if views:
        stem = os.path.splitext(args.output)[0]
        layers = {"beauty": img} | {v: out[v] for v in views}
        write_exr_layers(f"{stem}_aov.exr", layers)
        for v in views:
            if v in VIEWS_SCALED:
                shown, meta = view_png(v, out[v])
                write_image(f"{stem}_{v}.png", shown, attributes=meta, encoded=True)
            else:
                write_image(f"{stem}_{v}.png", out[v], exposure=args.exposure)
        print(f"wrote {stem}_aov.exr and {len(views)} PNG views ({', '.join(views)})")
    return 0


_CACHE_HITS = [0]


def _processes() -> str:
    import jax

    n = jax.process_count()
    return f" over {n} processes" if n > 1 else ""


def _count_cache_hits() -> None:
    """Count JAX's persistent-cache hits (its monitoring events), to say in the progress
    line whether the program came from the cache."""
    try:
        import jax.monitoring

        def listener(event, **kwargs):
            if event == "/jax/compilation_cache/cache_hits":
                _CACHE_HITS[0] += 1

        jax.monitoring.register_event_listener(listener)
    except Exception:  # pragma: no cover - a JAX without monitoring events
        pass


def _check_memory(job, scene, itemsize: int, views: list[str], ext: str) -> None:
    """Refuse the compiled render before it runs if XLA's estimate for one block's program
    plus the host's per-pixel memory passes the free memory."""
    cam = scene.camera
    n_pixels = cam.width * cam.height
    host = n_pixels * _host_bytes_per_pixel(itemsize, views, ext)
    outputs = 3 * itemsize * (1 + len(views))  # per pixel of one block's program output
    pixel_bytes = host + job.pixels_per_block * (4 + 2 * outputs)
    need = job.memory_bytes + host
    have = common.available_memory_bytes()
    if need > MEMORY_FRACTION * have:
        raise UsageError(memory_advice(need, min(pixel_bytes, need), have, job.chunk_size,
                                       scene.settings.chunk_size is None, job.rays_per_pixel, cam.width, cam.height))
