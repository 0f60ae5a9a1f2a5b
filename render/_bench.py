"""Benchmark helpers (used by `glassmilk bench` and the scripts under benchmarks/).

* `compile_render` compiles a render ahead of time (``lower().compile()``), so compile
  time is measured by itself and later calls run the compiled program only;
* `bench` times K renders of that program and reports the median, camera samples per
  second, ray queries per second, peak RSS and XLA's own buffer sizes;
* `render_passes` renders independent passes (distinct keys) for progressive averaging;
* `noise_from_halves` and `corrected_rmse` measure error against a noisy reference
  without letting the reference's own noise inflate the result.

Everything here goes through the public `render.render`; nothing depends on how the
integrator is organised inside, except `ray_queries_per_sample`, which counts the
intersection queries of the fixed-shape program in render/_integrator.py (see there).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import statistics
import sys
import time
import tomllib
from typing import Any

import numpy as np


# -- memory --------------------------------------------------------------------------------
def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MB (includes the memory XLA used
    while compiling). On Linux the high-water mark of this process's own address space
    (VmHWM): getrusage's ru_maxrss survives fork and exec, so a subprocess would report
    its parent's peak when that was higher."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 if sys.platform != "darwin" else peak / 2**20  # KB on Linux, bytes on macOS


def current_rss_mb() -> float:
    """Resident set size now, in MB (Linux /proc; falls back to the peak elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


def device_memory_mb() -> dict[str, float] | None:
    """JAX's allocator statistics of the first device in MB (peak and in use), or None
    where the backend keeps none (the CPU backend)."""
    import jax

    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # pragma: no cover - backend specific
        return None
    if not stats:
        return None
    out = {}
    for key in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit"):
        if key in stats:
            out[key.replace("bytes", "mb")] = stats[key] / 2**20
    return out or None


# -- counts --------------------------------------------------------------------------------
def camera_samples(scene) -> int:
    return scene.camera.width * scene.camera.height * scene.settings.spp


def n_light_samples(scene) -> int:
    """Light samples (one shadow ray each) at one shading point."""
    from ._lights import n_random_lights

    return scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0] + n_random_lights(scene)


def ray_queries_per_sample(scene) -> int:
    """Ray-scene intersection queries the render program executes per camera sample.

    The integrator is fixed-shape: every lane runs every step, and a shading routine runs
    for every terminal event and is masked afterwards. So this counts executed work
    (masked lanes included), not only the rays a path tracer that skips dead paths would
    trace. Each query intersects the ray with every shape (and sphere light). Mirrors
    render/_integrator.py and render/_bssrdf.py:

    * the camera path: one `nearest_hit` per step (``n_steps``), or the whole ray tree
      (``2**n_steps - 1`` nodes) with ``branching="tree"``; one terminal event per path,
      one per tree node;
    * a diffuse event (scene with diffuse shapes): one shadow ray per light sample;
    * random-walk iterations are counted apart, measured (`walk_ray_queries_per_sample`;
      `bench` adds them);
    * a translucent event: ``sss_samples`` probe rays plus a shadow ray per light sample at
      each probe point; with single scattering one exit ray along the refracted view ray
      and, per single-scattering sample (``single_samples``, default ``sss_samples``) and
      light sample, an exit ray plus a shadow ray.
    """
    from ._integrator import n_steps, ray_queries_per_event, ray_queries_per_ray

    if scene.settings.transport == "path":  # a shadow ray per light sample at every step
        return ray_queries_per_ray(scene)
    steps = n_steps(scene)
    if scene.settings.branching == "tree":
        nodes = 2**steps - 1
        events = nodes
    else:
        nodes, events = steps, 1
    per_event = ray_queries_per_event(scene)
    return nodes + events * per_event


def walk_queries_per_iteration(scene) -> int:
    """Ray queries of one random-walk iteration (`_random_walk.walk_batch`): its `nearest_hit`,
    plus, where the walk's next-event estimation can connect (a random-walk sphere or
    plane), one shadow ray per point and directional light (`_random_walk._nee`)."""
    from ._geometry import layout
    from ._random_walk import random_walk_slots

    lay = layout(scene.structure)
    kinds = {int(lay.kind[s]) for s in np.flatnonzero(random_walk_slots(scene.structure))}
    delta = scene.point_lights.position.shape[0] + scene.directional_lights.direction.shape[0]
    return 1 + (delta if kinds & {0, 1} else 0)


def walk_iterations_per_sample(scene, key=None) -> float:
    """Random-walk iterations per camera sample of `scene` rendered with `key` (its
    `walk_iterations` AOV, averaged; 0 without random-walk media). Their number depends on
    the paths, so it is measured: one render with AOVs (compiled apart)."""
    if not scene.structure.has_model("random_walk"):
        return 0.0
    from ._integrator import render

    out = render(scene, _key(scene, key), aovs=True)
    return float(np.mean(np.asarray(out["walk_iterations"], np.float64)))


def walk_ray_queries_per_sample(scene, key=None) -> float:
    """Ray queries of the random walks per camera sample (iterations measured by
    `walk_iterations_per_sample`, times `walk_queries_per_iteration`): the work of the
    walks that actually ran, not of the masked lanes a chunk carries while its longest
    walk goes on."""
    it = walk_iterations_per_sample(scene, key)
    return it * walk_queries_per_iteration(scene) if it else 0.0


# -- compiling and timing ------------------------------------------------------------------
def _key(scene, key):
    import jax

    return jax.random.key(scene.settings.seed) if key is None else key


@dataclasses.dataclass
class CompiledRender:
    """An ahead-of-time compiled render of one scene structure. Call it with a scene of
    that structure (numbers may differ) and a key; it returns the image, finished."""

    compiled: Any
    lower_s: float  # tracing and lowering to StableHLO
    compile_s: float  # XLA compilation
    temp_mb: float | None  # XLA's temporary buffers (its own memory analysis), MB

    @property
    def total_compile_s(self) -> float:
        return self.lower_s + self.compile_s

    def __call__(self, scene, key):
        out = self.compiled(scene, key)
        out.block_until_ready()
        return out


def compile_render(scene, key=None, **render_kwargs) -> CompiledRender:
    """Trace, lower and compile `render.render(scene, key, **render_kwargs)` (e.g.
    ``devices=2``), timing each stage."""
    import equinox as eqx
    import jax.numpy as jnp

    from ._integrator import compiler_options, render

    jnp.zeros(()).block_until_ready()  # backend start-up is not compile time
    # the outer jit's options are the program's: the render's own (_integrator.COMPILER_OPTIONS)
    fn = eqx.filter_jit(lambda sc, k: render(sc, k, **render_kwargs), compiler_options=compiler_options() or None)
    key = _key(scene, key)
    t0 = time.perf_counter()
    lowered = fn.lower(scene, key)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    temp = None
    try:
        ma = compiled.compiled.memory_analysis()
        temp = (ma.temp_size_in_bytes + ma.output_size_in_bytes) / 2**20
    except Exception:  # pragma: no cover - not every backend reports it
        pass
    return CompiledRender(compiled, t1 - t0, t2 - t1, temp)


def pass_key(scene, i: int):
    """The key of independent pass i (pass 0 is the scene's own seed)."""
    import jax

    base = jax.random.key(scene.settings.seed)
    return base if i == 0 else jax.random.fold_in(base, i)


def time_calls(fn, scene, repeat: int, *, keys=None) -> tuple[list[float], Any]:
    """Wall times of `repeat` calls fn(scene, key) and the last output."""
    times, out = [], None
    for i in range(repeat):
        key = pass_key(scene, 0) if keys is None else keys[i]
        t0 = time.perf_counter()
        out = fn(scene, key)
        times.append(time.perf_counter() - t0)
    return times, out


@dataclasses.dataclass
class BenchResult:
    scene: str
    width: int
    height: int
    spp: int
    settings: dict
    dtype: str
    backend: str
    devices: int
    cpu_count: int
    lower_s: float
    xla_compile_s: float
    compile_s: float  # lower_s + xla_compile_s: everything before the first run
    render_s: float  # median of `times`
    render_min_s: float
    times: list[float]
    samples_per_s: float  # camera samples per second (width * height * spp / render_s)
    ray_queries_per_sample: float  # the fixed-shape program's (an int), plus the random walks' (measured)
    rays_per_s: float  # ray queries per second (see ray_queries_per_sample)
    peak_rss_mb: float
    xla_temp_mb: float | None
    device_memory: dict | None
    image_mean: float
    walk_iterations_per_sample: float = 0.0  # random-walk iterations (one ray query each, and
    #                                          a shadow ray per delta light where NEE connects)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def machine() -> dict:
    import jax

    return {"cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "backend": jax.default_backend(), "devices": jax.device_count(), "jax": jax.__version__}


def bench(scene, *, repeat: int = 5, key=None, compiled: CompiledRender | None = None, **render_kwargs) -> BenchResult:
    """Compile once (unless `compiled` is given), render `repeat` times, and measure.
    `render_kwargs` go to `render.render` (e.g. ``devices=2``)."""
    import jax

    from ._blocks import resolve_devices

    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    key = _key(scene, key)
    c = compile_render(scene, key, **render_kwargs) if compiled is None else compiled
    times, img = time_calls(c, scene, repeat, keys=[key] * repeat)
    med = statistics.median(times)
    n = camera_samples(scene)
    walk_it = walk_iterations_per_sample(scene, key)
    q = ray_queries_per_sample(scene)
    if walk_it:
        q = q + walk_it * walk_queries_per_iteration(scene)
    s = scene.settings
    return BenchResult(
        scene=scene.source, width=scene.camera.width, height=scene.camera.height, spp=s.spp,
        settings=dataclasses.asdict(s), dtype=str(np.dtype(scene.dtype)), backend=jax.default_backend(),
        devices=resolve_devices(render_kwargs.get("devices")), cpu_count=os.cpu_count() or 0,
        lower_s=c.lower_s, xla_compile_s=c.compile_s, compile_s=c.total_compile_s,
        render_s=med, render_min_s=min(times), times=times,
        samples_per_s=n / med, ray_queries_per_sample=q, rays_per_s=n * q / med,
        peak_rss_mb=peak_rss_mb(), xla_temp_mb=c.temp_mb, device_memory=device_memory_mb(),
        image_mean=float(np.mean(np.asarray(img))), walk_iterations_per_sample=walk_it,
    )


def render_passes(scene, n: int, *, compiled: CompiledRender | None = None, first: int = 0,
                  budget_s: float | None = None) -> tuple[list[np.ndarray], list[float]]:
    """Independent passes first, first+1, ... (distinct keys) of `scene`: their images
    (float64) and wall times. With `budget_s`, stops early once the passes so far took
    that long (at least one pass)."""
    c = compile_render(scene, pass_key(scene, first)) if compiled is None else compiled
    images, times = [], []
    for i in range(first, first + n):
        t0 = time.perf_counter()
        img = c(scene, pass_key(scene, i))
        times.append(time.perf_counter() - t0)
        images.append(np.asarray(img, np.float64))
        if budget_s is not None and sum(times) >= budget_s:
            break
    return images, times


# -- error against a noisy reference -------------------------------------------------------
def noise_from_halves(a, b) -> float:
    """Relative RMSE noise of mean(a, b), from two independent renders a and b of equal
    sample counts: var(mean) = mean((a - b)^2) / 4, relative to the mean of (a + b) / 2."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    m = float(np.mean(a + b) / 2)
    return float(np.sqrt(np.mean((a - b) ** 2) / 4) / m)


def corrected_rmse(img, ref, ref_noise: float = 0.0) -> float:
    """Relative RMSE of `img` against `ref`, minus the reference's own noise in
    quadrature: for img independent of ref, E|img - ref|^2 = E|img - truth|^2 + noise^2.
    `ref_noise` is the reference's relative RMSE noise (`noise_from_halves`). Clipped at 0."""
    from ._metrics import relative_rmse

    e = relative_rmse(img, ref)
    return float(np.sqrt(max(e * e - ref_noise * ref_noise, 0.0)))


# -- scene variants ------------------------------------------------------------------------
def load_variant(path, *, scale: float | None = None, width: int | None = None, height: int | None = None,
                 single_scattering: bool | None = None, dtype=None, **overrides):
    """`load_scene` with the structure changes benchmarks need: the camera resolution
    (``scale`` of the file's, or explicit width/height) and every translucent material's
    single_scattering flag. Other keywords override [render] keys."""
    from ._loader import scene_from_dict

    with open(path, "rb") as f:
        data = tomllib.load(f)
    cam = data.setdefault("camera", {})
    if scale is not None:
        w0, h0 = cam.get("width", 256), cam.get("height", 256)
        cam["width"] = max(1, int(round(w0 * scale)))
        cam["height"] = max(1, int(round(h0 * scale)))
    if width is not None:
        cam["width"] = width
    if height is not None:
        cam["height"] = height
    if single_scattering is not None:
        for m in data.get("materials", {}).values():
            if isinstance(m, dict) and m.get("type") == "translucent":
                m["single_scattering"] = single_scattering
    return scene_from_dict(data, source=str(path), dtype=dtype, **overrides)


def format_result(r: BenchResult) -> str:
    """The human-readable report of `glassmilk bench`."""
    s = r.settings
    mem = f"peak RSS {r.peak_rss_mb:.0f} MB"
    if r.xla_temp_mb is not None:
        mem += f", XLA buffers {r.xla_temp_mb:.1f} MB"
    if r.device_memory and "peak_mb_in_use" in r.device_memory:
        mem += f", device peak {r.device_memory['peak_mb_in_use']:.0f} MB"
    lines = [
        f"{r.scene}: {r.width}x{r.height}, spp {r.spp}, max_depth {s['max_depth']}, light_samples {s['light_samples']}, "
        f"sss_samples {s['sss_samples']}, single_samples {s.get('single_samples') or s['sss_samples']}, "
        f"sampler {s['sampler']}, branching {s['branching']}, "
        f"chunk_size {'auto' if s['chunk_size'] is None else s['chunk_size']}, "
        f"{r.dtype}, {r.backend} x{r.devices} ({r.cpu_count} CPU cores)",
        f"compile      {r.compile_s:8.2f} s  (trace+lower {r.lower_s:.2f} s, XLA {r.xla_compile_s:.2f} s)",
        f"render       {r.render_s:8.4f} s  median of {len(r.times)} (min {r.render_min_s:.4f}, max {max(r.times):.4f})",
        f"throughput   {r.samples_per_s:8.3g} camera samples/s, {r.rays_per_s:.3g} ray queries/s "
        f"({r.ray_queries_per_sample:.6g} per sample"
        + (f", {r.walk_iterations_per_sample:.4g} random-walk iterations" if r.walk_iterations_per_sample else "") + ")",
        f"memory       {mem}",
    ]
    return "\n".join(lines)
