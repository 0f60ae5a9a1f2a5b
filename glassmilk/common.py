"""What every `glassmilk` subcommand shares: the render-setting flags, their checks, the
scene check before JAX starts, JAX's set-up (devices, float64, the compilation cache),
the output-path check, and `run`, the exit-status contract.

Exit status: 0 on success, 2 on bad input (with a one-line message), 1 on an internal
error, 130 when interrupted (Ctrl-C), 141 when stdout was closed (``| head``).

Nothing here imports JAX at module level: a subcommand checks its flags and its scene
file first (plain Python), then calls `setup_jax`.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import warnings

# colour-science warns at import when matplotlib is missing ("Matplotlib related API
# features are not available"); no command needs those features
warnings.filterwarnings("ignore", message=r'"?Matplotlib"? related API features are not available')


class UsageError(ValueError):
    """Bad command-line input that is not a scene or image problem."""


def resolution(text: str) -> tuple[int, int]:
    """argparse type of ``--resolution WxH``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 64x48), got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"width and height must be >= 1, got {text!r}")
    return w, h


def add_overrides(p: argparse.ArgumentParser) -> None:
    """The flags that override the scene's [render] table (and its camera's resolution),
    plus --devices, --float64 and --no-cache."""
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
    g.add_argument("--sss-model", choices=SSS_MODEL_CHOICES,
                   help="model of every translucent material: dipole (J01 BSSRDF), pbd (photon beam diffusion), "
                        "random_walk (volumetric path tracing inside the boundary) or auto (per material, the "
                        "cheapest whose measured error is within --sss-tolerance)")
    g.add_argument("--sss-tolerance", type=float, metavar="PCT",
                   help='the error model = "auto" accepts, in percent (default 3)')
    g.add_argument("--transport", choices=TRANSPORTS,
                   help="whitted (diffuse surfaces end the path with next-event estimation, default) or path "
                        "(diffuse surfaces also sample their BSDF: caustics, interreflection)")
    g.add_argument("--resolution", type=resolution, metavar="WxH", help="override the camera's width and height")
    g.add_argument("--float64", action="store_true", help="render in double precision")
    g.add_argument("--devices", type=int, default=None,
                   help="split the pixels over this many devices (default: every device; on a CPU render and "
                        "bench make one host device per core)")
    g.add_argument("--no-cache", action="store_true",
                   help="do not use JAX's persistent compilation cache (default: on, in "
                        "$XDG_CACHE_HOME/glassmilk/jax; GLASSMILK_CACHE_DIR moves it, GLASSMILK_NO_CACHE=1 turns it off)")


# the choices of --sss-model and --transport, spelled out here so that the flags are checked
# before JAX is imported (tests/test_cli_home.py checks them against render._scene)
SSS_MODELS = ("dipole", "pbd", "random_walk")
SSS_MODEL_CHOICES = SSS_MODELS + ("auto",)  # auto: render._auto picks one of SSS_MODELS per material
TRANSPORTS = ("whitted", "path")

# flag -> (render setting, smallest valid value)
_FLAG_MINIMUM = {
    "--spp": ("spp", 1), "--seed": ("seed", 0), "--max-depth": ("max_depth", 0),
    "--light-samples": ("light_samples", 1), "--sss-samples": ("sss_samples", 1),
    "--single-samples": ("single_samples", 1), "--chunk-size": ("chunk_size", 1), "--devices": ("devices", 1),
}


def check_flags(args) -> None:
    """Refuse a flag's bad value by the flag's name (not as if the scene file said it)."""
    for flag, (key, minimum) in _FLAG_MINIMUM.items():
        value = getattr(args, key, None)
        if value is not None and value < minimum:
            raise UsageError(f"{flag} must be >= {minimum}, got {value}")
    tol = getattr(args, "sss_tolerance", None)
    if tol is not None and not (math.isfinite(tol) and tol > 0):
        raise UsageError(f"--sss-tolerance must be a positive number (percent, e.g. 3), got {tol:g}")


def overrides(args) -> dict:
    """The keyword overrides of `render.load_scene` given by the flags (None: not given)."""
    res = getattr(args, "resolution", None)
    return dict(
        spp=args.spp, seed=args.seed, max_depth=args.max_depth, light_samples=args.light_samples,
        sss_samples=args.sss_samples, single_samples=args.single_samples, sampler=args.sampler,
        branching=args.branching, chunk_size=args.chunk_size, transport=getattr(args, "transport", None),
        width=res[0] if res else None, height=res[1] if res else None,
        sss_model=getattr(args, "sss_model", None), sss_tolerance=getattr(args, "sss_tolerance", None),
    )


def check_scene(args):
    """Validate the scene file with the flags' overrides, in plain Python (JAX is not
    imported): a bad scene fails at once. Returns `render.check_scene`'s result."""
    from render import check_scene

    checked = check_scene(args.scene, dtype="float64" if getattr(args, "float64", False) else "float32",
                          **overrides(args))
    if getattr(args, "command", None) != "trace" and not getattr(args, "quiet", False):
        print_model_choices(checked.models, sys.stderr)
    return checked


def print_model_choices(choices, file) -> None:
    """One line per material whose model was chosen by model = "auto": the model and the
    measured rule behind it (``milk: dipole (reduced albedo 0.9963, 25.5 mfp deep, ...)``)."""
    for c in choices:
        print(f"  model {c.line()}", file=file)


def check_output(path: str, exts=(".exr", ".png", ".jpg", ".jpeg"), what: str = "image") -> None:
    """Refuse an output path that could not be written later: a directory, a missing or
    read-only directory, an unknown extension (in that order). Plain Python."""
    if os.path.isdir(path):
        raise UsageError(f"-o {path}: is a directory; give a file name, e.g. {os.path.join(path, 'out' + exts[0])}")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise UsageError(f"{path}: cannot write {what}, directory {directory} does not exist")
    ext = os.path.splitext(path)[1].lower()
    if ext not in exts:
        shown = f"extension {ext!r}" if ext else "no extension"
        raise UsageError(f"{path}: cannot write {what}s with {shown}; use one of {', '.join(exts)}")
    if not os.access(directory, os.W_OK):
        raise UsageError(f"{path}: cannot write {what}, directory {directory} is not writable")


def have_matplotlib() -> bool:
    """Whether matplotlib (with its Agg backend) can be imported."""
    try:
        import matplotlib.backends.backend_agg  # noqa: F401
    except ImportError:
        return False
    return True


NO_MATPLOTLIB = "matplotlib is not installed (pip install matplotlib)"


def cache_dir(args) -> str | None:
    """Where JAX's persistent compilation cache lives for this command, or None when it is
    off (--no-cache, or GLASSMILK_NO_CACHE set to anything but "" or "0"):
    $GLASSMILK_CACHE_DIR, else $XDG_CACHE_HOME/glassmilk/jax, else ~/.cache/glassmilk/jax."""
    if getattr(args, "no_cache", False) or os.environ.get("GLASSMILK_NO_CACHE", "") not in ("", "0"):
        return None
    d = os.environ.get("GLASSMILK_CACHE_DIR")
    if not d:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        d = os.path.join(base, "glassmilk", "jax")
    return d


def program_dir(args) -> str | None:
    """Where `glassmilk render` keeps its compiled programs (`render._program_cache`):
    `programs/` inside the compilation cache's directory, or None when the cache is off
    or the render runs over several processes (which use JAX's compilation cache).

    Where the program cache is used, JAX's compilation cache is not: a program that JAX
    read from its cache does not serialize whole (jaxlib 0.10: the copy loads, then fails
    with "Function ... not found" when it runs), so the program stored here is always one
    compiled in this process."""
    d = cache_dir(args)
    if d is None or distributed_request(args) is not None:
        return None
    return os.path.join(d, "programs")


def _enable_cache(path: str) -> None:
    """JAX's persistent compilation cache in `path`, for every program (no minimum compile
    time). Safe for concurrent processes: JAX names each entry by its program's hash and
    never rewrites one; a write here goes to a temporary name first (see `_atomic_puts`).
    A cache directory that cannot be created turns the cache off (with a warning line)."""
    import jax

    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        print(f"glassmilk: warning: compilation cache off, cannot create {path} ({e.strerror})", file=sys.stderr)
        return
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _atomic_puts()


def _atomic_puts() -> None:
    """Make the file cache's writes atomic (temporary file + os.replace), so that a second
    process reading an entry while the first writes it reads nothing (a miss) or the whole
    entry, never half of one. JAX's own `put` writes the final name directly."""
    try:
        from jax._src import lru_cache
    except ImportError:  # pragma: no cover - another JAX layout: keep its own writes
        return
    cls = lru_cache.LRUCache
    if getattr(cls, "_glassmilk_atomic", False) or not hasattr(cls, "put"):
        return
    original = cls.put

    def put(self, key, value):
        if getattr(self, "eviction_enabled", False):
            return original(self, key, value)  # JAX holds a file lock then
        final = self.path / f"{key}{lru_cache._CACHE_SUFFIX}"
        if final.exists():
            return
        tmp = self.path / f".{key}.{os.getpid()}.tmp"
        try:
            tmp.write_bytes(value)
            os.replace(tmp, final)
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass

    cls.put = put
    cls._glassmilk_atomic = True


ALL_DEVICES_COMMANDS = ("render", "bench")  # where a CPU gets one host device per core


def setup_jax(args, *, jax_cache: bool = True) -> None:
    """Set JAX up for a command, after its flags and scene were checked: the compilation
    cache (`cache_dir`), float64, and the devices. The rule for devices is
    `render.render`'s: --devices N uses N of JAX's devices, none given uses all of them.
    On a CPU, `render` and `bench` first ask XLA for one host device per core
    (``os.cpu_count()``; XLA reads the flag when its backend starts, so in a process that
    already started JAX it is the devices there are); on a GPU machine JAX has every GPU.
    Sets ``args.devices`` to the number used. ``jax_cache=False``: JAX's persistent
    compilation cache stays off (`glassmilk render` keeps its program in the program
    cache instead, `program_dir`)."""
    devices = getattr(args, "devices", None)
    if devices is not None and devices < 1:
        raise UsageError(f"--devices must be >= 1, got {devices}")
    command = getattr(args, "command", None)
    want = devices if devices is not None else ((os.cpu_count() or 1) if command in ALL_DEVICES_COMMANDS else None)
    joining = distributed_request(args)
    if joining is not None:
        # --devices then counts this process's devices; the render uses every process's
        _join(joining, want)
        devices = None
    elif want and want > 1:
        # on the CPU, one host device per core: read when jax's backend starts (first use)
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={want}".strip()
    import jax

    cache = cache_dir(args) if getattr(args, "use_cache", True) and jax_cache else None
    if cache:
        _enable_cache(cache)
    if getattr(args, "float64", False):
        jax.config.update("jax_enable_x64", True)
    if devices is not None and devices > len(jax.devices()):
        raise UsageError(f"--devices {devices}: only {len(jax.devices())} device(s) available")
    args.devices = len(jax.devices()) if devices is None else devices


def distributed_request(args):
    """What the distributed flags ask for (`glassmilk render --coordinator ...`), checked
    in plain Python: None (one process), "cluster" (--cluster: the job's environment), or
    (coordinator, num_processes, process_id)."""
    coordinator = getattr(args, "coordinator", None)
    n = getattr(args, "num_processes", None)
    pid = getattr(args, "process_id", None)
    cluster = getattr(args, "cluster", False)
    given = [name for name, v in (("--coordinator", coordinator), ("--num-processes", n), ("--process-id", pid))
             if v is not None]
    if cluster:
        if given:
            raise UsageError(f"--cluster reads the job's environment: give it without {', '.join(given)}")
        return "cluster"
    if not given:
        return None
    if n is not None and n < 1:
        raise UsageError(f"--num-processes must be >= 1, got {n}")
    if pid is not None and pid < 0:
        raise UsageError(f"--process-id must be >= 0 (processes count from 0), got {pid}")
    if n is not None and pid is not None and pid >= n:
        raise UsageError(f"--process-id must be below --num-processes ({n}): processes count from 0 to {n - 1}, "
                         f"got {pid}")
    if n == 1 and coordinator is None:
        return None
    missing = [name for name in ("--coordinator", "--num-processes", "--process-id") if name not in given]
    if missing:
        raise UsageError(f"give --coordinator HOST:PORT, --num-processes N and --process-id I together "
                         f"(or --cluster); missing: {', '.join(missing)}")
    from render import distributed

    try:
        distributed.check_address(coordinator)
    except distributed.DistributedError as e:
        raise UsageError(f"--coordinator: {e}") from None
    return coordinator, n, pid


def _join(request, cpu_devices) -> None:
    from render import distributed

    try:
        if request == "cluster":
            distributed.initialize(cpu_devices=cpu_devices)
        else:
            distributed.initialize(*request, cpu_devices=cpu_devices)
    except distributed.DistributedError as e:
        raise UsageError(str(e)) from None


def is_main() -> bool:
    """Whether this process prints and writes (process 0; always, without the runtime)."""
    import jax

    return jax.process_index() == 0


def load(args):
    """The scene of ``args.scene`` with the flags' overrides, in the precision asked for."""
    import jax.numpy as jnp

    from render import load_scene

    dtype = jnp.float64 if getattr(args, "float64", False) else jnp.float32
    return load_scene(args.scene, dtype=dtype, **overrides(args))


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


def stdout_gone(known: bool = False) -> bool:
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


def _from_interrupt(e: BaseException) -> bool:
    """Whether e comes from Ctrl-C: a KeyboardInterrupt raised while C code called back
    into Python (NumPy asking a JAX type for its dtype, say) surfaces as the error that
    code reports, with the KeyboardInterrupt as its cause or context."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


_SIGINT = [False]  # Ctrl-C came during this command


def _on_sigint(signum, frame):
    """SIGINT: remember it, then interrupt as Python's own handler does."""
    _SIGINT[0] = True
    raise KeyboardInterrupt


def _unraisable(hook):
    """`sys.unraisablehook` that drops a KeyboardInterrupt after Ctrl-C: Python ignores an
    exception raised inside a callback such as JAX's garbage-collection hook, and prints it
    with a traceback; the interrupt is handled at the next `check_interrupted`."""
    def unraisable(u):
        if not (_SIGINT[0] and isinstance(u.exc_value, KeyboardInterrupt)):
            hook(u)
    return unraisable


def check_interrupted() -> None:
    """Raise KeyboardInterrupt if Ctrl-C came earlier in the command but was swallowed on
    its way: raised inside a callback whose exceptions Python ignores (JAX's garbage-collection
    callback, during tracing). A command calls this before it writes an output, so that
    after Ctrl-C it writes nothing."""
    if _SIGINT[0]:
        raise KeyboardInterrupt


def _interrupted(args) -> int:
    if "render._progress" in sys.modules:
        sys.modules["render._progress"].stop()  # a computation may still be running and reporting
    print(f"glassmilk {args.command}: interrupted", file=sys.stderr)
    return 130


def run(parser: argparse.ArgumentParser, argv=None) -> int:
    """Parse argv and run the chosen subcommand with the exit-status contract: 0 on
    success, 2 on bad input (one line on stderr), 1 on an internal error (one line, and
    the traceback only with GLASSMILK_DEBUG=1), 130 after Ctrl-C (SIGINT; one line,
    nothing written after it), and 141 (128 + SIGPIPE, the status a shell reports for a
    command killed by SIGPIPE) when stdout is a pipe whose reader has gone away: quietly,
    with no message. Outputs written before that (the image, whose "wrote ..." line is
    printed after it) stay.

    Ctrl-C during compilation or one block of the compiled render is handled when XLA's
    call returns: Python raises KeyboardInterrupt in the main thread between bytecodes only.
    Where it lands in Python code that C code called, the error C reports for it (a
    SystemError) counts as the interrupt (`_from_interrupt`); where Python swallows it (in
    a garbage-collection callback), the command stops at its next `check_interrupted`,
    before it writes anything."""
    try:
        args = parser.parse_args(argv)
    except SystemExit:  # --help / --version printed, or a usage error
        if stdout_gone():
            return 141
        raise
    _SIGINT[0] = False
    restore = None
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler and \
            threading.current_thread() is threading.main_thread():  # not ignored (a background job)
        restore = sys.unraisablehook
        signal.signal(signal.SIGINT, _on_sigint)
        sys.unraisablehook = _unraisable(restore)
    try:
        return _run(args)
    finally:
        if restore is not None:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.unraisablehook = restore


def _run(args) -> int:
    try:
        status = int(args.func(args) or 0)
        check_interrupted()
        if stdout_gone():  # a closed pipe shows here when stdout is buffered, not at exit
            return 141
        return status
    except BrokenPipeError:  # a print to a closed stdout (unbuffered, or a full buffer)
        stdout_gone(known=True)
        return 141
    except ValueError as e:  # UsageError, SceneError, ImageError, FitError and the library's checks
        if _from_interrupt(e):
            return _interrupted(args)
        print(f"glassmilk {args.command}: error: {e}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"glassmilk {args.command}: error: out of memory; lower the resolution, spp or --chunk-size",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted(args)
    except Exception as e:  # internal errors
        if _from_interrupt(e):
            return _interrupted(args)
        if os.environ.get("GLASSMILK_DEBUG", "") not in ("", "0"):
            import traceback

            traceback.print_exc()
        print(f"glassmilk {args.command}: internal error: {type(e).__name__}: {e} "
              f"(GLASSMILK_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
