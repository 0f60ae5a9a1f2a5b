"""The `glassmilk` command line: the forward-rendering subcommands (render, bench, trace).
The console script itself is `fit._cli.entry` (`fit._cli.main` adds `fit` on top).

Exit status: 0 on success, 2 on bad input (with a one-line message), 1 on an internal
error, 130 when interrupted (Ctrl-C), 141 when stdout was closed (``| head``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


class UsageError(ValueError):
    """Bad command-line input that is not a scene or image problem."""


def add_overrides(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("render settings (override the scene's [render] table)")
    g.add_argument("--spp", type=int, help="camera samples per pixel")
    g.add_argument("--seed", type=int, help="random seed (same seed, same image)")
    g.add_argument("--max-depth", type=int, help="longest chain of specular bounces")
    g.add_argument("--light-samples", type=int, help="shadow rays per area/environment light")
    g.add_argument("--sss-samples", type=int, help="BSSRDF probe points per translucent hit")
    g.add_argument("--single-samples", type=int,
                   help="single-scattering samples per translucent hit (default: --sss-samples)")
    g.add_argument("--sampler", choices=("independent", "stratified", "cmj"), help="pixel sample pattern (default cmj)")
    g.add_argument("--branching", choices=("random", "tree"), help="random Fresnel choice (default) or full ray tree")
    g.add_argument("--chunk-size", type=int, help="camera rays per chunk (bounds memory; default: picked from the scene, see docs/scenes.md)")
    g.add_argument("--float64", action="store_true", help="render in double precision")
    g.add_argument("--devices", type=int, default=None,
                   help="split the pixels over this many devices (CPU: one host device per core; "
                        "render and bench default to every core or GPU)")


def _overrides(args) -> dict:
    return dict(
        spp=args.spp, seed=args.seed, max_depth=args.max_depth, light_samples=args.light_samples,
        sss_samples=args.sss_samples, single_samples=args.single_samples, sampler=args.sampler, branching=args.branching, chunk_size=args.chunk_size,
    )


ALL_DEVICES_COMMANDS = ("render", "bench")  # where --devices defaults to every core / accelerator


def _setup_jax(args) -> None:
    """Set JAX up for a command: float64, and the devices. `render` and `bench` use every
    device by default: on a CPU one host device per core (``os.cpu_count()``; XLA reads
    the flag when its backend starts, so in a process that already started JAX it is
    the devices there are), on a GPU machine every GPU. Sets ``args.devices``."""
    devices = getattr(args, "devices", None)
    if devices is not None and devices < 1:
        raise UsageError(f"--devices must be >= 1, got {devices}")
    auto = devices is None and getattr(args, "command", None) in ALL_DEVICES_COMMANDS
    want = (os.cpu_count() or 1) if auto else devices
    if want and want > 1:
        # on the CPU, one host device per core: read when jax's backend starts (first use)
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={want}".strip()
    import jax

    if getattr(args, "float64", False):
        jax.config.update("jax_enable_x64", True)
    if devices is not None and devices > len(jax.devices()):
        raise UsageError(f"--devices {devices}: only {len(jax.devices())} device(s) available")
    if auto:
        args.devices = len(jax.devices())


def _load(args):
    import jax.numpy as jnp

    from ._loader import load_scene

    dtype = jnp.float64 if getattr(args, "float64", False) else jnp.float32
    return load_scene(args.scene, dtype=dtype, **_overrides(args))


def _view_png(name: str, img):
    """Linear values to show for a debugging view in a PNG (before sRGB encoding)."""
    import numpy as np

    from ._image_io import srgb_decode

    if name == "normal":
        return srgb_decode(np.clip((img + 1) / 2, 0, 1))
    if name == "depth":
        top = float(img.max()) or 1.0
        return np.repeat(srgb_decode(np.clip(img / top, 0, 1)), 3, axis=-1)
    if name == "shape":
        ids = img[..., 0].round().astype(int)
        rng = np.random.default_rng(12345)
        palette = rng.uniform(0.15, 1.0, size=(max(int(ids.max()) + 2, 2), 3))
        out = palette[ids + 1]
        out[ids < 0] = 0
        return srgb_decode(out)
    if name == "fresnel":
        return np.repeat(srgb_decode(np.clip(img, 0, 1)), 3, axis=-1)
    return img


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo (Linux), else the physical memory size."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def _compile_checked(scene, **kwargs):
    """Compile the render ahead of time and refuse it, before it runs, if XLA's memory
    estimate for the compiled program exceeds the memory this machine has free."""
    import equinox as eqx
    import jax

    from ._integrator import render

    key = jax.random.key(scene.settings.seed)
    fn = eqx.filter_jit(lambda sc, k: render(sc, k, **kwargs))
    compiled = fn.lower(scene, key).compile()
    try:
        ma = compiled.compiled.memory_analysis()
        need = int(ma.temp_size_in_bytes + ma.output_size_in_bytes + ma.argument_size_in_bytes)
    except Exception:  # pragma: no cover - a backend without the analysis
        need = 0
    have = available_memory_bytes()
    if need > 0.8 * have:
        from ._integrator import chunk_size

        chunk = chunk_size(scene)  # the scene's, or the automatic one
        now = f"now {chunk}" if scene.settings.chunk_size is not None else f"now auto: {chunk}"
        suggest = max(1, int(chunk * 0.4 * have / need))
        raise UsageError(
            f"this render needs an estimated {need / 2**30:.1f} GiB but {have / 2**30:.1f} GiB is available; "
            f"use a smaller chunk, e.g. --chunk-size {suggest} ({now})")
    return lambda sc: compiled(sc, key)


def cmd_render(args) -> int:
    import numpy as np

    from . import _progress
    from ._image_io import check_writable, write_exr_layers, write_image
    from ._integrator import AOVS, COMPONENTS, render

    _setup_jax(args)
    scene = _load(args)
    check_writable(args.output)
    views = []
    if args.aov:
        views = [v.strip() for v in args.aov.split(",") if v.strip()]
        if views == ["all"]:
            views = list(AOVS)
        unknown = [v for v in views if v not in AOVS]
        if unknown:
            raise UsageError(f"--aov: unknown view(s) {', '.join(unknown)}; choose from {', '.join(AOVS)} or 'all'")
    s = scene.settings
    cam = scene.camera
    if not args.quiet:
        print(f"{args.scene}: {cam.width}x{cam.height}, spp {s.spp}, max_depth {s.max_depth}, "
              f"light_samples {s.light_samples}, sss_samples {s.sss_samples}, sampler {s.sampler}, branching {s.branching}",
              file=sys.stderr)
    _progress.begin(enabled=not args.quiet)
    t0 = time.perf_counter()
    compiled = _compile_checked(scene, progress=not args.quiet, aovs=bool(views), devices=args.devices or 1)
    out = compiled(scene)
    out = {k: np.asarray(v) for k, v in out.items()} if views else {"beauty": np.asarray(out)}
    if views:
        out["beauty"] = sum(out[k] for k in COMPONENTS)
    elapsed = time.perf_counter() - t0
    img = out["beauty"]
    if not np.all(np.isfinite(img)):
        bad = int(np.sum(~np.isfinite(img)))
        raise RuntimeError(f"the render produced {bad} non-finite values")
    write_image(args.output, img, exposure=args.exposure)
    print(f"wrote {args.output} ({cam.width}x{cam.height}) in {elapsed:.2f} s (compile included)")
    if views:
        stem = os.path.splitext(args.output)[0]
        layers = {"beauty": img} | {v: out[v] for v in views}
        write_exr_layers(f"{stem}_aov.exr", layers)
        for v in views:
            write_image(f"{stem}_{v}.png", _view_png(v, out[v]) if v in ("normal", "depth", "shape", "fresnel") else out[v],
                        exposure=0.0 if v in ("normal", "depth", "shape", "fresnel") else args.exposure)
        print(f"wrote {stem}_aov.exr and {len(views)} PNG views ({', '.join(views)})")
    return 0


def build_parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    """The parser with the forward-rendering subcommands; `fit` adds its own (fit/_cli.py)."""
    parser = argparse.ArgumentParser(prog="glassmilk", description="Differentiable renderer and fitter for glass, water, milk and marble.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render", help="render a scene to EXR (linear) or PNG (sRGB)",
                       description="Render a TOML scene. The output format follows the extension: .exr writes "
                                   "linear float32, .png/.jpg write sRGB.")
    p.add_argument("scene", help="scene file (TOML, see docs/scenes.md)")
    p.add_argument("-o", "--output", required=True, help="output image (.exr, .png, .jpg)")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure in stops (image x 2^exposure)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument("--aov", metavar="VIEWS",
                   help="also write debugging views: a comma list of normal, depth, shape, fresnel, irradiance, "
                        "diffusion, single, specular, diffuse (or 'all'), into OUT_aov.exr and OUT_<view>.png")
    add_overrides(p)
    p.set_defaults(func=cmd_render)
    # further subcommands register here: module.register(sub, add_overrides)
    from . import _cli_trace; _cli_trace.register(sub, add_overrides)
    from . import _cli_bench; _cli_bench.register(sub, add_overrides)
    return parser, sub


def _stdout_gone(known: bool = False) -> bool:
    """Flush stdout; if its reader has gone away (a closed pipe: ``glassmilk ... | head``;
    ``known``: a write already failed), point stdout at /dev/null so that no later write
    and not the interpreter's own flush at exit fail again (the recipe of the Python
    docs' note on SIGPIPE), and return True."""
    if not known:
        try:
            sys.stdout.flush()
            return False
        except BrokenPipeError:
            pass
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout without a file descriptor (replaced in-process)
        pass
    return True


def run(parser: argparse.ArgumentParser, argv=None) -> int:
    """Parse argv and run the chosen subcommand with the exit-status contract: 0 on
    success, 2 on bad input (one line on stderr), 1 on an internal error (traceback), 130
    after Ctrl-C (SIGINT; one line, nothing written after it), and 141 (128 + SIGPIPE, the
    status a shell reports for a command killed by SIGPIPE) when stdout is a pipe whose
    reader has gone away: quietly, with no message. Outputs written before that (the
    image, whose "wrote ..." line is printed after it) stay.

    Ctrl-C during compilation or the compiled render is handled when XLA's call returns:
    Python raises KeyboardInterrupt in the main thread between bytecodes only."""
    try:
        args = parser.parse_args(argv)
    except SystemExit:  # --help / --version printed, or a usage error
        if _stdout_gone():
            return 141
        raise
    from ._image_io import ImageError
    from ._loader import SceneError

    try:
        status = int(args.func(args) or 0)
        if _stdout_gone():  # a closed pipe shows here when stdout is buffered, not at exit
            return 141
        return status
    except BrokenPipeError:  # a print to a closed stdout (unbuffered, or a full buffer)
        _stdout_gone(known=True)
        return 141
    except (SceneError, ImageError, UsageError) as e:
        print(f"glassmilk {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # other validation errors raised by the library
        print(f"glassmilk {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        from . import _progress

        _progress.stop()  # the computation may still be running and reporting
        print(f"glassmilk {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # pragma: no cover - internal errors
        import traceback

        traceback.print_exc()
        print(f"glassmilk {args.command}: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def main(argv=None) -> int:
    """Forward rendering commands only (the `glassmilk` console script is fit._cli.entry)."""
    parser, _ = build_parser()
    return run(parser, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
