"""Tracing without nested jits (`render._staging`): the loops stay loops, jax.numpy's
jitted helpers leave no nested program, and the render computes the same image bit for
bit as when traced with them."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _staging

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")


def _primitives(jaxpr):
    """Names of every primitive in a jaxpr, nested programs included."""
    out = []
    for e in jaxpr.eqns:
        out.append(e.primitive.name)
        for p in e.params.values():
            for sub in p if isinstance(p, (list, tuple)) else [p]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out += _primitives(inner)
    return out


def _loops(x):
    """jnp.where (a jitted helper) inside every kind of staged loop, under vmap."""
    def body(c, _):
        return jnp.where(c > 0, c * 0.5, c + 1.0), None

    a, _ = _staging.scan(body, x, None, length=3)
    b = _staging.fori_loop(0, 4, lambda i, c: jnp.where(c > 1, c - 1.0, c), x)
    c = _staging.while_loop(lambda c: c < 10.0, lambda c: jnp.where(c > 0, c * 2.0, 1.0), x)
    return a + b + c


@pytest.mark.parametrize("enabled", [True, False])
def test_loops_stay_loops_and_nested_jits_are_gone(monkeypatch, enabled):
    monkeypatch.setattr(_staging, "ENABLED", enabled)
    f = _staging.inlined(jax.vmap(_loops))
    x = jnp.asarray([-1.5, 0.25, 3.0])
    prims = _primitives(jax.make_jaxpr(f)(x).jaxpr)
    # one loop each, not unrolled (jax.disable_jit alone would run them in Python)
    assert prims.count("scan") == 2 and prims.count("while") == 1  # fori_loop with fixed bounds is a scan
    assert ("jit" in prims) != enabled  # jnp.where's own jit: gone only when inlined
    expect = np.asarray(jax.vmap(_loops)(x))  # traced plainly
    np.testing.assert_array_equal(np.asarray(jax.jit(f)(x)), expect)


CASES = {
    "glass": ("glass_sphere", {}),
    # the walk's while loops and, with next-event estimation, the refracted connections'
    # fori loops; path transport's own bounce loop
    "random walk, nee, path": ("milk_in_glass_sphere", dict(sss_model="random_walk", walk_nee=True,
                                                               transport="path")),
}


@pytest.mark.parametrize("case", ["glass", pytest.param("random walk, nee, path", marks=pytest.mark.slow)])
def test_the_render_is_the_same_bit_for_bit(monkeypatch, case):
    """A glass scene (the bounce loop, the pixel sampler's loop) and random-walk media in
    glass with path transport (every loop kind, shadow rays through dielectrics) render
    the same image either way (benchmarks/compile_time.py compares the dipole scenes: the
    same images bit for bit, docs/benchmarks.md "Compile time")."""
    name, kw = CASES[case]
    scene = render.load_scene(os.path.join(SCENES, f"{name}.toml"), width=8, height=8, spp=1, **kw)
    key = jax.random.key(5)
    images = {}
    for enabled in (True, False):
        monkeypatch.setattr(_staging, "ENABLED", enabled)
        jax.clear_caches()
        images[enabled] = np.asarray(render.render(scene, key))
    jax.clear_caches()
    assert np.all(np.isfinite(images[True])) and np.any(images[True] > 0)
    np.testing.assert_array_equal(images[True], images[False])


def test_every_loop_of_the_renderer_is_staged():
    """A `jax.lax` loop called directly beneath `_staging.inlined` would be unrolled
    (`jax.disable_jit` runs it in Python): the renderer and the physics stage every loop
    through `render/_staging.py` (the chunk loops, which call the inlined function, say
    so on their line)."""
    import glob
    import re

    root = os.path.join(HERE, "..")
    loop = re.compile(r"\blax\.(scan|fori_loop|while_loop|map)\(")
    found = []
    for path in sorted(glob.glob(os.path.join(root, "render", "*.py")) + glob.glob(os.path.join(root, "dipole", "*.py"))):
        if os.path.basename(path) == "_staging.py":
            continue
        with open(path, encoding="utf-8") as f:
            for i, line in enumerate(f, 1):
                code = line.split("#")[0]
                if loop.search(code) and "above _staging.inlined" not in line:  # the chunk loops
                    found.append(f"{os.path.basename(path)}:{i}: {line.strip()}")
    assert not found, found
