"""The program cache (`render._program_cache`): a compiled render stored by one process and
loaded by the next without tracing.

Compared against: a fresh compile of the same scene (the loaded program's image, bit for
bit, on numbers other than the ones it was compiled with: the numbers are its inputs),
and the key's own definition (what must and must not change it). The command line's use
of it (cold, warm, the compilation cache underneath) is checked on real processes in
tests/test_cli_home.py.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _program_cache as pc
from render._blocks import BlockRender

HERE = os.path.dirname(os.path.abspath(__file__))
GLASS = os.path.join(os.path.dirname(HERE), "examples", "scenes", "glass_sphere.toml")


def _scene(tmp_path, name="s", *, intensity="60.0", radius="1.0", spp="16", width="8"):
    with open(GLASS) as f:
        text = f.read()
    text = (text.replace("width = 256", f"width = {width}").replace("height = 192", "height = 6")
            .replace("intensity = 60.0", f"intensity = {intensity}").replace("radius = 1.0", f"radius = {radius}")
            .replace("spp = 16", f"spp = {spp}"))
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return render.load_scene(str(path))


def _args(scene, seed=0):
    return (scene, jax.random.key(seed), jnp.zeros((), jnp.uint32))


def test_source_digest_follows_every_file(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "t.toml").write_text("k = 1\n")
    d0 = pc.source_digest([pkg])
    (pkg / "__pycache__").mkdir()
    (pkg / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0\1")
    (pkg / "notes.txt").write_text("not code")
    assert pc.source_digest([pkg]) == d0  # bytecode and other files are not the program
    (pkg / "sub" / "t.toml").write_text("k = 2\n")
    d1 = pc.source_digest([pkg])
    assert d1 != d0
    (pkg / "sub" / "t.toml").rename(pkg / "sub" / "u.toml")
    assert pc.source_digest([pkg]) not in (d0, d1)  # a name is part of it
    assert len(pc.source_digest()) == 64  # the packages' own


def test_key_is_the_structure_not_the_numbers(tmp_path):
    base = _scene(tmp_path, "a")
    static = ("BlockRender", False, 1, 8, 1)
    key = pc.program_key(_args(base), static)
    # other numbers (a light, a radius, the seed) in the same file: the same program (the
    # file's name is a static field of the scene, for its messages)
    assert pc.program_key(_args(_scene(tmp_path, "a", intensity="30.0", radius="0.7"), seed=5), static) == key
    # a static setting, another image size, another caller's static arguments: another one
    assert pc.program_key(_args(_scene(tmp_path, "c", spp="4")), static) != key
    assert pc.program_key(_args(_scene(tmp_path, "d", width="10")), static) != key
    assert pc.program_key(_args(base), ("BlockRender", True, 1, 8, 1)) != key
    # another dtype of a leaf
    # (the test processes run with float64: the loader's leaves are float64)
    assert any(x.dtype == jnp.float64 for x in jax.tree_util.tree_leaves(base))
    sc32 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float32) if x.dtype == jnp.float64 else x, base)
    assert pc.program_key(_args(sc32), static) != key
    assert pc.eligible(_args(base))
    assert not pc.eligible((base, 1.5))  # a Python number would be baked into the program


def test_stored_program_renders_new_numbers_as_a_fresh_compile(tmp_path):
    """Also: the program is stored from a compilation of its own even where JAX's
    persistent cache (on in the test processes, tests/conftest.py) holds it already, put
    there by the render without a program cache just before: the copy of a program read
    from JAX's cache fails when it runs ("Function ... not found")."""
    cache = tmp_path / "programs"
    a = _scene(tmp_path, "a")
    BlockRender(a, jax.random.key(0), devices=1)  # into JAX's cache, where it is on
    first = BlockRender(a, jax.random.key(0), devices=1, program_cache=cache)
    assert not first.from_program_cache
    entries = [e for e in os.listdir(cache) if e.endswith(pc.SUFFIX)]
    assert len(entries) == 1 and not [e for e in os.listdir(cache) if e.endswith(".tmp")]
    img_a = first.run()

    b = _scene(tmp_path, "a", intensity="25.0", radius="0.8")  # the file edited
    loaded = BlockRender(b, jax.random.key(3), devices=1, program_cache=cache)
    assert loaded.from_program_cache and loaded.memory_bytes > 0
    fresh = BlockRender(b, jax.random.key(3), devices=1)
    img_b = loaded.run()
    np.testing.assert_array_equal(img_b, fresh.run())
    assert not np.allclose(img_b, img_a)  # the new numbers were used, not the stored ones


def test_damaged_entry_is_a_miss_and_is_replaced(tmp_path):
    cache = tmp_path / "programs"
    a = _scene(tmp_path, "a")
    want = BlockRender(a, jax.random.key(0), devices=1, program_cache=cache).run()
    (entry,) = [cache / e for e in os.listdir(cache)]
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])  # a cut-off write
    again = BlockRender(a, jax.random.key(0), devices=1, program_cache=cache)
    assert not again.from_program_cache
    np.testing.assert_array_equal(again.run(), want)
    assert BlockRender(a, jax.random.key(0), devices=1, program_cache=cache).from_program_cache  # rewritten


def test_store_keeps_the_newest_entries(tmp_path):
    compiled = jax.jit(lambda x: x * 2 + 1).lower(jnp.ones(3)).compile()
    for i, k in enumerate(("k0", "k1", "k2")):
        assert pc.store(tmp_path, k, compiled, max_entries=2) is None
        os.utime(tmp_path / f"{k}{pc.SUFFIX}", (1000 + i, 1000 + i))
    pc._prune(str(tmp_path), 2)
    assert sorted(os.listdir(tmp_path)) == ["k1.program", "k2.program"]
    back = pc.load(tmp_path, "k2", (jnp.ones(3),))
    np.testing.assert_array_equal(np.asarray(back(jnp.arange(3.0))), [1.0, 3.0, 5.0])
    assert pc.load(tmp_path, "k0", (jnp.ones(3),)) is None
    assert pc.load(tmp_path, "k1", (jnp.ones(3),)) is not None
    # an entry under another key's name is not taken
    os.replace(tmp_path / "k1.program", tmp_path / "k9.program")
    assert pc.load(tmp_path, "k9", (jnp.ones(3),)) is None


def test_unwritable_directory_stores_nothing_and_renders(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    a = _scene(tmp_path, "a")
    job = BlockRender(a, jax.random.key(0), devices=1, program_cache=blocker / "programs")
    assert not job.from_program_cache and job.run().shape == (6, 8, 3)
    assert job.store_error and str(blocker) in job.store_error, job.store_error


def test_fresh_compile_turns_jax_cache_off_and_on_again():
    was = jax.config.jax_enable_compilation_cache
    with pc.fresh_compile() as fresh:
        assert not jax.config.jax_enable_compilation_cache
        jax.jit(lambda x: x + 1.25).lower(jnp.ones(2)).compile()
    assert fresh() and jax.config.jax_enable_compilation_cache == was


@pytest.mark.parametrize("seed", [0, 1, 12345, 2**31, 2**32 - 1, 2**32, 2**40 + 3])
def test_key_from_seed_is_jax_random_key(seed):
    """The command line's key (made without compiling) is jax.random.key's, bit for bit,
    in and outside [0, 2**32) (the test processes run with float64, so with 64-bit seeds)."""
    from render._sampling import key_from_seed

    got, want = key_from_seed(seed), jax.random.key(seed)
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(jax.random.key_data(got), jax.random.key_data(want))
