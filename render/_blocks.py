"""A render compiled once and run block by block: what the command line uses.

`render.render` traces the whole image in one compiled call. `BlockRender` compiles one
program for a block of pixels (a contiguous run of chunks on each device) and calls it
once per block, so that

* compilation is timed by itself (`compile_seconds`), before any pixel is traced;
* progress and the remaining time come from the blocks done, measured from the first
  block's start: render time only, monotone on any number of devices;
* the program has no host callbacks, so JAX's persistent compilation cache can keep it
  (a program with callbacks is never cached);
* Ctrl-C takes effect between blocks;
* the device holds one block's pixels, the host the image.

The image is the same as `render.render`'s with the same key and devices: random
numbers depend on the pixel and sample index only.
"""

from __future__ import annotations

import math
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _program_cache
from ._integrator import _render_pixels, chunk_layout, chunk_size, n_steps
from ._sampling import key_from_seed, seed_from_key
from ._scene import MAX_PATH_IDS, Scene, check_path_ids  # noqa: F401 (re-exported)

def resolve_devices(devices: int | None) -> int:
    """The one rule for devices, shared by `render.render` and the command line: None
    means every device JAX has (`jax.devices()`), an integer that many of them."""
    available = len(jax.devices())
    n = available if devices is None else int(devices)
    if not 1 <= n <= available:
        raise ValueError(f"devices must be between 1 and {available}, got {devices}")
    return n


def _prepare(scene: Scene) -> Scene:
    """The per-render preparation of `_integrator._render` (the tabulated profiles of
    render._pbd, built once per render; nothing without a PBD material)."""
    from ._pbd import attach_tables

    return attach_tables(scene)


def _block(scene: Scene, key, start, aovs: bool, n_devices: int, ppc: int, nb: int):
    """Pixels start .. start + n_devices * nb * ppc - 1 (flat indices), nb chunks of ppc
    pixels per device; each output flattened to (pixels, channels). Prepares the scene as
    `_integrator._render` does before its chunk loop (`_prepare`)."""
    scene = _prepare(scene)
    seed = seed_from_key(key)

    def run(scene, seed, pixels):
        return jax.lax.map(lambda pix: _render_pixels(scene, seed, pix, aovs), pixels)  # the chunk loop: above _staging.inlined

    pixels = (start + jnp.arange(n_devices * nb * ppc, dtype=jnp.uint32)).reshape(n_devices * nb, ppc)
    if n_devices > 1:
        from jax.sharding import NamedSharding, PartitionSpec as P

        mesh = jax.make_mesh((n_devices,), ("pixels",), devices=jax.devices()[:n_devices],
                             axis_types=(jax.sharding.AxisType.Auto,))
        pixels = jax.lax.with_sharding_constraint(pixels, NamedSharding(mesh, P("pixels")))
        out = jax.shard_map(run, mesh=mesh, in_specs=(P(), P(), P("pixels")), out_specs=P("pixels"),
                            check_vma=False)(scene, seed, pixels)
    else:
        out = run(scene, seed, pixels)
    return jax.tree_util.tree_map(lambda x: x.reshape(-1, x.shape[-1]), out)


def _to_host(x):
    """One block's output as a NumPy array on this process. Over several processes
    (`render.distributed`) each holds its own devices' pixels: they are gathered, a
    collective that every process makes for every block in the same order."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


class BlockRender:
    """Compile the render of `scene` for blocks of pixels; `run` renders the image.

    `blocks`: about how many calls the image takes (fewer for small images: at least one
    chunk per device per block). `devices` follows `resolve_devices`. After compilation
    (by the constructor, or by `compile` where ``compile=False``):
    `compile_seconds`, `memory_bytes` (XLA's estimate for one block's program:
    arguments, outputs and temporaries), `n_blocks`, `pixels_per_block`, `chunk_size`
    (camera rays per chunk, the scene's or the automatic one) and `rays_per_pixel` (the
    fewest camera rays a chunk holds: one pixel's).

    `program_cache`: a directory of compiled programs (`render._program_cache`; the
    command line passes one inside its compilation cache). The program is loaded from it
    when an earlier process stored the same one, without tracing
    (`from_program_cache` is then True and `compile_seconds` the load's time), and stored
    there after compiling otherwise. None (the default): trace and compile.
    `store_error`: why a compiled program could not be stored there (an unwritable
    directory, ...), None when it was stored or nothing was to be stored.

    Under JAX's distributed runtime (`render.distributed.initialize`) every process
    constructs and runs the same BlockRender; `devices` then counts the devices of every
    process, and `run` returns the whole image on each of them."""

    def __init__(self, scene: Scene, key=None, *, aovs: bool = False, devices: int | None = None,
                 blocks: int = 32, compile: bool = True, program_cache=None):
        cam = scene.camera
        check_path_ids(cam.width, cam.height, scene.settings.spp)
        self.scene = scene
        self.key = key_from_seed(scene.settings.seed) if key is None else key
        self.aovs = aovs
        self.n_devices = resolve_devices(devices)
        self.ppc, nchunks = chunk_layout(scene, self.n_devices)
        self.chunk_size = chunk_size(scene)
        self.rays_per_pixel = scene.settings.spp * (2 ** n_steps(scene) if scene.settings.branching == "tree" else 1)
        self.nb = max(1, math.ceil(nchunks / max(1, blocks)))  # chunks per device per block
        self.n_blocks = math.ceil(nchunks / self.nb)
        self.pixels_per_block = self.n_devices * self.nb * self.ppc
        # blocks of whole chunks: chunk c of device d covers the same pixels in every layout
        self.n_pixels = cam.width * cam.height
        t0 = time.perf_counter()
        start = jax.device_put(np.zeros((), np.uint32))  # (jnp.zeros compiles a program)
        n, ppc, nb = self.n_devices, self.ppc, self.nb
        args = (scene, self.key, start)
        self._compiled = None
        self._lowered = None
        self.memory_bytes = 0
        self.from_program_cache = False
        self.store_error = None
        self._program_dir = None if program_cache is None else os.fspath(program_cache)
        self._program_key = None
        plain = _program_cache.eligible(args)
        if self._program_dir is not None and plain:
            self._program_key = _program_cache.program_key(args, ("BlockRender", aovs, n, ppc, nb))
            loaded = _program_cache.load(self._program_dir, self._program_key, args)
            if loaded is not None:
                self._compiled = loaded
                self.from_program_cache = True
                self.lower_seconds = self.compile_seconds = time.perf_counter() - t0
                self._memory()
                return
        from ._integrator import compiler_options

        body = lambda sc, k, st: _block(sc, k, st, aovs, n, ppc, nb)  # noqa: E731
        options = compiler_options() or None
        # every leaf an array (any scene the loader makes): a plain jit, whose compiled
        # program the program cache can store; otherwise equinox's filter
        fn = jax.jit(body, compiler_options=options) if plain else eqx.filter_jit(body, compiler_options=options)
        self._lowered = fn.lower(*args)
        self.lower_seconds = time.perf_counter() - t0
        if compile:
            self.compile()

    def compile(self) -> "BlockRender":
        """Compile the lowered program (done by the constructor unless ``compile=False``):
        sets `compile_seconds` (tracing included) and `memory_bytes`."""
        if self._compiled is None:
            t0 = time.perf_counter()
            if self._program_key is None:
                self._compiled = self._lowered.compile()
            else:
                with _program_cache.fresh_compile() as fresh:
                    self._compiled = self._lowered.compile()
                if fresh():
                    self.store_error = _program_cache.store(self._program_dir, self._program_key, self._compiled)
            self.compile_seconds = self.lower_seconds + time.perf_counter() - t0
            self._memory()
        return self

    def _memory(self) -> None:
        try:
            compiled = getattr(self._compiled, "compiled", self._compiled)  # equinox's wraps JAX's
            ma = compiled.memory_analysis()
            self.memory_bytes = int(ma.temp_size_in_bytes + ma.output_size_in_bytes + ma.argument_size_in_bytes)
        except Exception:  # pragma: no cover - a backend without the analysis
            self.memory_bytes = 0

    def _call(self, i: int):
        start = jnp.asarray(min(i * self.pixels_per_block, MAX_PATH_IDS - 1), jnp.uint32)
        return self._compiled(self.scene, self.key, start)

    def run(self, progress=None):
        """The image (height, width, 3), or with ``aovs=True`` the dict of `render.render`,
        as NumPy arrays. ``progress(done, total)`` is called after each block."""
        cam = self.scene.camera
        out = None
        pending = self._call(0)
        for i in range(self.n_blocks):
            nxt = self._call(i + 1) if i + 1 < self.n_blocks else None  # queued while this one is copied
            host = jax.tree_util.tree_map(_to_host, pending)
            if out is None:
                out = jax.tree_util.tree_map(
                    lambda x: np.empty((self.n_blocks * self.pixels_per_block, x.shape[-1]), x.dtype), host)
            lo = i * self.pixels_per_block
            jax.tree_util.tree_map(lambda o, h: o.__setitem__(slice(lo, lo + h.shape[0]), h), out, host)
            pending = nxt
            if progress is not None:
                progress(i + 1, self.n_blocks)
        return jax.tree_util.tree_map(lambda x: x[: self.n_pixels].reshape(cam.height, cam.width, x.shape[-1]), out)
