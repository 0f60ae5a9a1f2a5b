"""Compiled programs kept on disk between processes: what makes a warm start warm.

JAX's persistent compilation cache keys a program by its lowered StableHLO, so a process
that finds its program there has still traced and lowered it first (about a second for
glass_sphere, most of a warm `glassmilk render`). This cache keys the compiled executable
by what the trace is a function of, and loads it without tracing:

* the program's code: a digest of every source and data file of `dipole` and `render`
  (`source_digest`), and the versions of JAX and jaxlib;
* the arguments' structure: the pytree definition of (scene, key, start), which holds
  every static field of the scene (its shapes, materials, models, render settings), and
  each array leaf's shape, dtype, weak type and sharding. The numbers in the arrays (the
  scene's coefficients, positions, the seed) are the program's inputs, not part of it;
* the caller's static arguments (`BlockRender`: aovs, devices, the block layout);
* the machine: the backend, its devices, the process count, XLA_FLAGS, float64, and the
  JAX settings that change a trace (`jax._src.config.trace_context`, its plain values).

What it does not see: code changed at run time (a module constant set from Python). The
command line, its one user, changes none; `--no-cache` turns this cache off with JAX's.

An entry is one file, `<key>.program`, written to a temporary name and renamed (two
processes may share the directory). A file that does not load (truncated, another
format) counts as a miss and is replaced. The newest `MAX_ENTRIES` entries are kept.
Loading an entry unpickles it, which can run code: the directory is the user's own cache,
never a file from elsewhere.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import sys

FORMAT = 1  # of the entry files; part of the key
MAX_ENTRIES = 64
SUFFIX = ".program"
_PACKAGES = ("dipole", "render")
_SOURCE_DIGEST: str | None = None


def source_digest(roots=None) -> str:
    """SHA-256 of the files (.py, .toml, .npz, .json) under `roots` (default: the
    `dipole` and `render` packages), names and contents, in a fixed order."""
    global _SOURCE_DIGEST
    if roots is None and _SOURCE_DIGEST is not None:
        return _SOURCE_DIGEST
    if roots is None:
        import importlib

        use = [os.path.dirname(importlib.import_module(p).__file__) for p in _PACKAGES]
    else:
        use = [os.fspath(r) for r in roots]
    h = hashlib.sha256()
    for root in use:
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for name in sorted(filenames):
                if not name.endswith((".py", ".toml", ".npz", ".json")):
                    continue
                path = os.path.join(dirpath, name)
                h.update(os.path.relpath(path, os.path.dirname(root)).encode())
                with open(path, "rb") as f:
                    h.update(hashlib.sha256(f.read()).digest())
    digest = h.hexdigest()
    if roots is None:
        _SOURCE_DIGEST = digest
    return digest


def _plain(value) -> bool:
    import enum

    if isinstance(value, (bool, int, float, str, type(None), enum.Enum)):
        return True
    return isinstance(value, tuple) and all(_plain(v) for v in value)


def eligible(args) -> bool:
    """Whether `args` can key a stored program: every leaf a JAX array (the jit's inputs),
    and one process (over several, each compiles its own)."""
    import jax

    return jax.process_count() == 1 and all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(args))


def program_key(args, static) -> str:
    """The key of the program that `jax.jit(f)(*args)` compiles, for an `f` of this code
    whose other inputs are `static` (a value with a repr that says all of it)."""
    import jax
    import jaxlib
    from jax._src import config as jax_config

    leaves, treedef = jax.tree_util.tree_flatten((tuple(args), {}))
    trace_context = tuple(v if _plain(v) else type(v).__name__ for v in jax_config.trace_context())
    parts = (
        FORMAT,
        source_digest(),
        jax.__version__,
        jaxlib.__version__,
        sys.version_info[:2],
        jax.default_backend(),
        tuple((d.platform, d.device_kind, d.id) for d in jax.devices()),
        jax.process_count(),
        os.environ.get("XLA_FLAGS", ""),
        bool(jax.config.jax_enable_x64),
        trace_context,
        str(treedef),
        tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)), str(x.sharding)) for x in leaves),
        repr(static),
    )
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def load(directory, key: str, args):
    """The stored program for `key` as a `jax.stages.Compiled` that takes `args`, or None
    (no entry, or one that does not load)."""
    import jax
    from jax.experimental import serialize_executable

    path = os.path.join(os.fspath(directory), key + SUFFIX)
    try:
        with open(path, "rb") as f:
            entry = pickle.load(f)
        if not isinstance(entry, dict) or entry.get("key") != key or entry.get("format") != FORMAT:
            return None
        in_tree = jax.tree_util.tree_structure((tuple(args), {}))
        compiled = serialize_executable.deserialize_and_load(entry["executable"], in_tree, entry["out_tree"])
    except FileNotFoundError:
        return None
    except Exception:  # a damaged or foreign entry: a miss, replaced by the next store
        return None
    try:
        os.utime(path)  # most recently used
    except OSError:
        pass
    return compiled


def store(directory, key: str, compiled, *, max_entries: int = MAX_ENTRIES) -> str | None:
    """Write `compiled` (a `jax.stages.Compiled`) as the entry for `key`. Returns None when
    it was written, otherwise why not (a program that cannot be serialized, a directory
    that cannot be written: nothing is stored and the render goes on). Keeps the newest
    `max_entries` entries."""
    from jax.experimental import serialize_executable

    directory = os.fspath(directory)
    try:
        executable, _, out_tree = serialize_executable.serialize(compiled)
        data = pickle.dumps({"format": FORMAT, "key": key, "executable": executable, "out_tree": out_tree})
    except Exception as e:
        return f"the program could not be serialized ({type(e).__name__}: {e})"
    tmp = os.path.join(directory, f".{key}.{os.getpid()}.tmp")
    try:
        os.makedirs(directory, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, os.path.join(directory, key + SUFFIX))
    except OSError as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        return f"{directory} cannot be written ({e.strerror or e})"
    _prune(directory, max_entries)
    return None


_HITS = [0]
_LISTENING = [False]


def _count_hits(event, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS[0] += 1


@contextlib.contextmanager
def fresh_compile():
    """Compile inside this without JAX's persistent compilation cache, and say whether
    the program was compiled here (``with fresh_compile() as fresh: ...; fresh()``).

    A program that JAX read from its persistent cache does not serialize whole (jaxlib
    0.10 on the CPU: the stored copy loads, then fails with "Function ... not found" when
    it runs), so only a program compiled here may be stored. JAX's cache is turned off for
    the compilation and on again after it (`reset_cache` makes JAX read the setting
    again); a cache hit seen anyway (JAX's monitoring events) makes ``fresh()`` False."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    if not _LISTENING[0]:
        import jax.monitoring

        jax.monitoring.register_event_listener(_count_hits)
        _LISTENING[0] = True
    hits = _HITS[0]
    was = bool(jax.config.jax_enable_compilation_cache)
    if was:
        jax.config.update("jax_enable_compilation_cache", False)
        cc.reset_cache()
    try:
        yield lambda: _HITS[0] == hits
    finally:
        if was:
            jax.config.update("jax_enable_compilation_cache", True)
            cc.reset_cache()


def _prune(directory: str, max_entries: int) -> None:
    try:
        entries = [e for e in os.scandir(directory) if e.name.endswith(SUFFIX)]
        if len(entries) <= max_entries:
            return
        entries.sort(key=lambda e: e.stat().st_mtime, reverse=True)
        for e in entries[max_entries:]:
            os.unlink(e.path)
    except OSError:  # another process pruned first
        pass
