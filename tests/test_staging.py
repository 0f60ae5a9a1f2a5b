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


# -- held values (`_staging.hold`) -------------------------------------------------------------

HASH_CONSTANT = "constant(2146121005)"  # 0x7FEB352D, the first multiplier of the hash (`_sampling._mix`)


def _compiled(scene, key, hold: bool, monkeypatch):
    from render._bench import compile_render

    monkeypatch.setattr(_staging, "HOLD", hold)
    jax.clear_caches()
    c = compile_render(scene, key)
    image = np.asarray(c(scene, key))
    jax.clear_caches()
    return c.compiled.compiled.as_text(), image


def test_hold_is_the_identity_and_stages_a_conditional_only_while_holding():
    x = (jnp.arange(3.0), jnp.asarray([True, False]))
    assert _staging.hold(x) is x  # outside `holding`: nothing staged
    def f(seed, v):
        with _staging.holding(seed):
            return _staging.hold(jax.vmap(lambda a: a * 2.0)(v))
    jaxpr = jax.make_jaxpr(jax.vmap(f, in_axes=(None, 0)))(jnp.uint32(7), jnp.ones((4, 3)))
    assert _primitives(jaxpr.jaxpr).count("cond") == 1  # the seed is unbatched: a conditional, not a select
    for seed in (7, 0x9E3779B9):  # either branch
        np.testing.assert_array_equal(np.asarray(jax.jit(f)(jnp.uint32(seed), jnp.arange(3.0))), [0.0, 2.0, 4.0])

    # derivatives pass the tangent on: the value held once, no conditional of their own
    loss = lambda v: jnp.sum(f(jnp.uint32(7), v) ** 2)
    v = jnp.asarray([1.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(jax.grad(loss)(v)), 8 * np.asarray(v))
    assert _primitives(jax.make_jaxpr(jax.grad(loss))(v).jaxpr).count("cond") == 1

    # a held value without a tangent keeps none: the square root of a held 0 has a
    # finite derivative in forward and reverse mode (an instantiated zero gives 0 * inf)
    def h(v):
        with _staging.holding(jnp.uint32(7)):
            a, b = _staging.hold((2.0 * v, jnp.zeros(3)))
        return jnp.sum(a + jnp.sqrt(b))
    assert np.all(np.isfinite(np.asarray(jax.jvp(h, (v,), (jnp.ones(3),))[1])))
    np.testing.assert_array_equal(np.asarray(jax.grad(h)(v)), 2.0 * np.ones(3))
    np.testing.assert_array_equal(np.asarray(jax.jacfwd(h)(v)), 2.0 * np.ones(3))

    def g(seed, v):
        with _staging.holding(seed):
            return _staging.unheld(lambda w: _staging.hold(w * 2.0))(v)
    assert "cond" not in _primitives(jax.make_jaxpr(g)(jnp.uint32(7), jnp.ones(3)).jaxpr)


@pytest.mark.parametrize("name, kw", [("glass_sphere", {}), ("milk_sphere", {}),
                                      pytest.param("milk_sphere", dict(sss_model="random_walk"), marks=pytest.mark.slow)],
                         ids=["glass_sphere", "milk_sphere", "milk_sphere-random_walk"])
def test_held_values_are_computed_once_and_change_only_rounding(monkeypatch, name, kw):
    """With `hold` the random numbers' hash is compiled into a few fusions, not into
    every one that reads them (XLA duplicates cheap producers), and the float64 image is
    the same up to rounding (XLA fuses the arithmetic differently). The random walk's
    body is `unheld`: there the hash is held only outside the walk."""
    scene = render.load_scene(os.path.join(SCENES, f"{name}.toml"), width=8, height=6, spp=2,
                              dtype=jnp.float64, **kw)
    key = jax.random.key(3)
    held_text, held = _compiled(scene, key, True, monkeypatch)
    plain_text, plain = _compiled(scene, key, False, monkeypatch)
    n_held, n_plain = held_text.count(HASH_CONSTANT), plain_text.count(HASH_CONSTANT)
    walk = kw.get("sss_model") == "random_walk"
    assert 1 <= n_held < n_plain and (walk or (n_held <= 8 and n_plain >= 3 * n_held)), (n_held, n_plain)
    assert held_text.count(" conditional(") > plain_text.count(" conditional(")
    assert np.all(np.isfinite(held)) and np.any(held > 0)
    np.testing.assert_allclose(held, plain, rtol=1e-12, atol=1e-15)
