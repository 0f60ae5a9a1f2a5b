"""Compaction of finished walks (render/_random_walk.py `walk_batch`, under Whitted and
path transport): it skips the iterations a batched while_loop spends on lanes whose walk
has ended, and changes no path's numbers. Each method ("tiles", "pool" and "narrow") is
compared against the plain batched while_loop ("off"), the same scene and key: the
walks' counters are equal exactly, the images and the forward-mode derivatives the
fitter uses (`jax.jvp` through the gathers and scatters) to rounding."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
import render._random_walk as rw

# a sphere of optical radius 2-8 with a point light (next-event estimation through the
# boundary in the walk's body) and a sky; 64-ray chunks: widths 64 then 8
SCENE = {
    "camera": {"eye": [0.0, 0.0, 6.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 22,
               "width": 6, "height": 6},
    "render": {"spp": 8, "chunk_size": 64, "walk_events": 256, "seed": 3},
    "lights": [{"type": "environment", "radiance": 0.3},
               {"type": "point", "position": [4.0, 1.0, 1.0], "intensity": 40.0}],
    "materials": {"m": {"type": "translucent", "sigma_a": [0.1, 0.2, 0.4], "sigma_s": [2.0, 4.0, 8.0], "g": 0.3,
                        "ior": 1.3, "model": "random_walk"}},
    "shapes": [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "m"}],
}


def _scene(dtype=jnp.float32):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return render.scene_from_dict(SCENE, dtype=dtype)


def _each(fn, monkeypatch, methods=("off", "tiles", "pool", "narrow")):
    """fn() traced with each compaction method, a name or (name, {setting of
    render._random_walk: value}) (the settings are read when traced: caches cleared so
    that each is traced again)."""
    out = []
    for m in methods:
        name, settings = (m, {}) if isinstance(m, str) else m
        with monkeypatch.context() as mp:
            mp.setattr(rw, "COMPACTION", name)
            for k, v in settings.items():
                mp.setattr(rw, k, v)
            jax.clear_caches()
            out.append(jax.tree_util.tree_map(np.asarray, fn()))
    jax.clear_caches()
    return out


def test_widths():
    assert rw.compaction_widths(64) == (64, 8)
    assert rw.compaction_widths(1024) == (1024, 128)
    assert rw.compaction_widths(32) == (32,)  # 4 lanes would save nothing


def test_first_lanes_are_the_set_ones_in_order_then_the_others():
    on = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 0], bool)
    for width in (1, 3, 5, 7, 10):
        got = np.asarray(rw._first_lanes(jnp.asarray(on), width))
        want = np.concatenate([np.flatnonzero(on), np.flatnonzero(~on)])[:width]
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(rw._first_lanes(jnp.zeros(4, bool), 2)), [0, 1])


@pytest.mark.parametrize("width", [1, 3, 8, 40])
def test_pool_loop_gives_every_lane_the_plain_loops_iterations(width):
    """A toy walk: lane i runs n_i iterations, each of which mixes its value with the
    iteration count (order matters). The pool loop at any width gives every lane the
    plain batched loop's result exactly."""
    n = jnp.asarray(np.random.default_rng(0).integers(0, 30, 40), jnp.int32)
    c0 = (jnp.zeros(40, jnp.int32), jnp.arange(40, dtype=jnp.float32), n)

    def vactive(c):
        return c[0] < c[2]

    def masked(c):
        on = vactive(c)
        new = (c[0] + 1, c[1] * 1.5 + c[0].astype(jnp.float32), c[2])
        return jax.tree_util.tree_map(lambda a, b: jnp.where(on, a, b), new, c)

    plain = jax.lax.while_loop(lambda c: jnp.any(vactive(c)), masked, c0)
    pooled = jax.jit(lambda c: rw._pool_loop(c, vactive, masked, width))(c0)
    for a, b in zip(plain, pooled):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(pooled[0]), np.asarray(n))


def _toy_walk(n_lanes, seed=0):
    """Lane i runs n_i iterations (0 to 29), each of which mixes its value with the
    iteration count (order matters); (carry, active, unmasked body, masked body)."""
    n = jnp.asarray(np.random.default_rng(seed).integers(0, 30, n_lanes), jnp.int32)
    c0 = (jnp.zeros(n_lanes, jnp.int32), jnp.arange(n_lanes, dtype=jnp.float32), n, jnp.zeros((n_lanes, 2), bool))

    def vactive(c):
        return c[0] < c[2]

    def vbody(c):
        return c[0] + 1, c[1] * 1.5 + c[0].astype(jnp.float32), c[2], c[3] ^ (c[0] % 2 == 0)[:, None]

    def masked(c):
        on = vactive(c)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(on.reshape(on.shape + (1,) * (a.ndim - 1)), a, b), vbody(c), c)

    return c0, vactive, vbody, masked


@pytest.mark.parametrize("n_lanes, width, refill, steps", [
    (40, 1, 0.5, 1), (40, 3, 0.5, 1), (40, 8, 0.5, 1), (40, 8, 0.9, 1), (40, 8, 0.0, 1), (64, 16, 0.5, 1),
    (40, 40, 0.5, 1), (40, 64, 0.5, 1), (40, 8, 0.5, 3), (40, 3, 0.9, 8), (64, 16, 0.0, 4), (40, 8, 0.5, 64)])
def test_tiled_loop_gives_every_lane_the_plain_loops_iterations(n_lanes, width, refill, steps):
    """The tiled loop at any tile width (one that does not divide the batch: padding
    lanes; one wider than the batch: the plain loop), refill fraction (0: packed
    once; 0.9: packed again after almost every sweep) and steps per tile visit (lanes
    that end within them masked; 64: more than any walk) gives every lane the plain
    batched loop's result exactly, in the lanes' own order."""
    c0, vactive, vbody, masked = _toy_walk(n_lanes)
    plain = jax.lax.while_loop(lambda c: jnp.any(vactive(c)), masked, c0)
    tiled = jax.jit(lambda c: rw._tiled_loop(c, vactive, vbody, width, refill, steps))(c0)
    for a, b in zip(plain, tiled):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(tiled[0]), np.asarray(c0[2]))


@pytest.mark.parametrize("n_lanes, width, refill, steps, lengths", [
    (40, 8, 0.5, 1, None), (40, 8, 0.75, 8, None), (64, 16, 0.9, 4, None), (40, 3, 0.0, 3, None),
    (40, 64, 0.5, 8, None), (100, 8, 0.75, 2, None),
    (16, 4, 0.5, 1, [2, 10] * 8)])  # half the lanes end after two sweeps: packed exactly at the refill fraction
def test_tile_schedule_counts_the_loops_lane_iterations(n_lanes, width, refill, steps, lengths):
    """`tile_schedule` (the NumPy replay benchmarks/walk_tiles.py measures occupancy with)
    runs as many lane-iterations as the tiled loop calls its body on: a callback in the
    toy walk's body counts the lanes of every call (the toy walk's random lengths, or
    the given ones)."""
    c0, vactive, _, _ = _toy_walk(n_lanes, seed=3)
    if lengths is not None:
        c0 = c0[:2] + (jnp.asarray(lengths, jnp.int32),) + c0[3:]
    calls = []

    def vbody(c):
        jax.debug.callback(lambda x: calls.append(x.shape[0]), c[0])
        return c[0] + 1, c[1], c[2], c[3]

    jax.block_until_ready(jax.jit(lambda c: rw._tiled_loop(c, vactive, vbody, width, refill, steps))(c0))
    jax.effects_barrier()
    sched = rw.tile_schedule(np.asarray(c0[2]), width, steps, refill)
    assert sum(calls) == sched["run"]
    assert sched["used"] == int(np.asarray(c0[2]).sum())
    if width < n_lanes:
        assert len(calls) == sched["visits"] * steps


def _toy_split_walk(n_lanes, seed=1):
    """A toy walk of two kinds of event, as the random walk's (`_walk_fns`): lane i runs
    n_i iterations; iteration k is a surface event where (7 i + 3 k) % 5 == 0, otherwise a
    scattering event, and the two mix the value differently (order matters). (carry,
    active, masked full body, scatter body, surface body): the scatter body leaves a lane
    whose next event is a surface event as it is, marked pending, and the surface body
    runs only pending lanes."""
    n = jnp.asarray(np.random.default_rng(seed).integers(0, 30, n_lanes), jnp.int32)
    lane = jnp.arange(n_lanes, dtype=jnp.int32)
    c0 = (jnp.zeros(n_lanes, jnp.int32), jnp.arange(n_lanes, dtype=jnp.float32), n, lane, jnp.zeros(n_lanes, bool))

    def vactive(c):
        return c[0] < c[2]

    def surface_next(c):
        return (7 * c[3] + 3 * c[0]) % 5 == 0

    def scattered(c):
        return c[0] + 1, c[1] * 1.5 + c[0].astype(jnp.float32), c[2], c[3], c[4]

    def surfaced(c):
        return c[0] + 1, c[1] * 0.5 - 2.0 * c[0].astype(jnp.float32), c[2], c[3], jnp.zeros_like(c[4])

    def pick(on, a, b):
        return tuple(jnp.where(on, x, y) for x, y in zip(a, b))

    def masked(c):
        return pick(vactive(c), pick(surface_next(c), surfaced(c), scattered(c)), c)

    def vscatter(c):
        go = ~surface_next(c) & ~c[4]
        return pick(go, scattered(c), c[:4] + (c[4] | ~go,))

    def vsurface(c):
        return pick(c[4], surfaced(c), c)

    return c0, vactive, masked, vscatter, vsurface


@pytest.mark.parametrize("n_lanes, width, refill, steps", [
    (40, 8, 0.75, 8), (40, 3, 0.5, 1), (64, 16, 0.9, 4), (40, 64, 0.5, 8), (40, 8, 0.0, 3)])
def test_tiled_loop_with_surface_events_apart_gives_the_plain_loops_iterations(n_lanes, width, refill, steps):
    """`_tiled_loop` with a surface body (`vsurface`: the random walk's surface events,
    one per tile visit after `steps` scattering steps, where a walk that reached the
    surface waits): every lane gets the plain loop's result of the full body exactly,
    its own iterations in their order, at any width, refill and steps."""
    c0, vactive, masked, vscatter, vsurface = _toy_split_walk(n_lanes)
    plain = jax.lax.while_loop(lambda c: jnp.any(vactive(c)), masked, c0)
    n_surface = sum(int(np.sum(((7 * np.arange(n_lanes) + 3 * k) % 5 == 0) & (k < np.asarray(c0[2])))) for k in range(30))
    assert n_surface > n_lanes // 2, "the toy walks need surface events"
    tiled = jax.jit(lambda c: rw._tiled_loop(c, vactive, vscatter, width, refill, steps, vsurface=vsurface))(c0)
    for a, b in zip(plain, tiled):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))


def test_tiles_with_surface_events_apart_change_no_number(monkeypatch):
    """The random walk's surface events stepped apart (`SPLIT_EVENTS`, the default), in the
    tiles and in the narrowing batch (what "auto" picks under path transport), against
    the plain batched loop and the tiles with one body: the walks' counters equal
    exactly and the images to float32 rounding, on the test ball under a sky alone (no
    light for the walk's body to estimate: "tiles" is what "auto" picks), with 64-ray
    chunks in tiles of 16 lanes. The programs are fused differently, so float32
    rounding is allowed for (2e-5: ~170 ulp; here they were equal bit for bit), while
    one path's numbers mixed up with another's would move a pixel by its whole share, an
    eighth of it at 8 spp."""
    d = dict(SCENE, lights=[{"type": "environment", "radiance": 0.3}])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = render.scene_from_dict(d, dtype=jnp.float32)
    assert rw.auto_compaction(scene) == "tiles" and rw.SPLIT_EVENTS

    def f():
        out = render.render(scene, jax.random.key(4), aovs=True)
        return (sum(out[c] for c in ("specular", "diffuse", "diffusion", "single")),
                out["walk_events"], out["walk_iterations"])

    methods = ("off", ("tiles", {"TILE_LANES": 16}), ("tiles", {"TILE_LANES": 16, "SPLIT_EVENTS": False}), "narrow")
    (img0, ev0, it0), *tiled = _each(f, monkeypatch, methods)
    assert ev0.max() > 4 and img0.max() > 0
    for img1, ev1, it1 in tiled:
        np.testing.assert_array_equal(ev1, ev0)
        np.testing.assert_array_equal(it1, it0)
        np.testing.assert_allclose(img1, img0, rtol=2e-5, atol=1e-7)


def test_tiled_loop_with_no_walk_to_run_returns_the_batch_as_it_is():
    c0, vactive, vbody, _ = _toy_walk(40)
    c0 = (c0[0], c0[1], jnp.zeros_like(c0[2]), c0[3])
    tiled = jax.jit(lambda c: rw._tiled_loop(c, vactive, vbody, 8))(c0)
    for a, b in zip(c0, tiled):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))


def test_an_unknown_method_is_refused():
    with pytest.raises(ValueError, match=r"compaction must be one of \('auto', 'tiles', 'pool', 'narrow', 'off'\), got 'fast'"):
        rw.walk_batch(None, None, None, None, None, None, None, jnp.zeros(4), "fast")


@pytest.mark.slow
def test_compaction_changes_no_number_nor_derivative(monkeypatch):
    """The image and the forward-mode derivatives (what the fitter's Jacobian is made of:
    jvp along log sigma_s and log sigma_a, sampling frozen) with each compaction method
    equal those without, to rounding, and the walk's counters exactly. In float64: the
    programs are fused differently (the tiles are 16 lanes wide), and in float32 one
    pixel of 108 was 1.3e-6 apart with the tiles (15 ulp: a pixel sums the light
    estimates of dozens of scattering events); in float64 the same rounding is below
    1e-12, while one path's numbers mixed up with another's would change a pixel by its
    whole contribution (an eighth of it at 8 spp). Slow: compiles the jvp of the walk
    five times (minutes on the 2-core machine)."""
    scene = _scene(jnp.float64).with_frozen_sampling()

    def f(x):
        s = scene.with_material("m", sigma_s=jnp.exp(x[:3]), sigma_a=jnp.exp(x[3:]))
        out = render.render(s, jax.random.key(2), aovs=True)
        return (sum(out[c] for c in ("specular", "diffuse", "diffusion", "single")),
                out["walk_events"], out["walk_iterations"])

    x = jnp.log(jnp.asarray([2.0, 4.0, 8.0, 0.1, 0.2, 0.4], jnp.float64))
    v = jnp.asarray([1.0, -0.5, 0.25, 0.5, 1.0, -1.0], jnp.float64)
    # the tiles once more at 8 steps per visit (the scene's point light makes its walk's
    # body estimate lights, where a tile runs one step: TILE_STEPS_NEE)
    methods = ("off", "tiles", ("tiles", {"TILE_STEPS_NEE": 8}), "pool", "narrow")
    off, *compacted = _each(lambda: jax.jit(lambda x, v: jax.jvp(f, (x,), (v,)))(x, v), monkeypatch, methods)
    (img0, ev0, it0), (dimg0, _, _) = off
    assert ev0.max() > 4, "the test needs walks long enough to be compacted"
    scale = np.abs(dimg0).max()
    assert scale > 0
    for (img1, ev1, it1), (dimg1, _, _) in compacted:
        np.testing.assert_array_equal(ev1, ev0)
        np.testing.assert_array_equal(it1, it0)
        np.testing.assert_allclose(img1, img0, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(dimg1, dimg0, rtol=1e-10, atol=1e-12 * scale)


def test_auto_pools_where_the_body_does_next_event_estimation_and_tiles_under_whitted():
    """"auto": the pool where the walk's body estimates lights (the dear body, compiled
    once); otherwise tiles under Whitted transport and the narrowing batch under path
    transport (benchmarks/random_walk_compaction.py measured each)."""
    s = _scene()  # a point light outside the sphere: the body connects to it
    assert rw.body_does_nee(s) and rw.pool_width(s, 4096) == rw.POOL_LANES_NEE
    assert rw.auto_compaction(s) == rw.auto_compaction(s.with_settings(transport="path")) == "pool"
    assert rw.tile_width(s, 4096) == rw.TILE_LANES_NEE
    dark = dict(SCENE, lights=[{"type": "environment", "radiance": 0.3}])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sky = render.scene_from_dict(dark, dtype=jnp.float32)
    assert not rw.body_does_nee(sky) and rw.pool_width(sky, 4096) == rw.POOL_LANES
    assert rw.auto_compaction(sky) == "tiles" and rw.tile_width(sky, 4096) == rw.TILE_LANES
    assert rw.auto_compaction(sky.with_settings(transport="path")) == "narrow"
    assert rw.tile_width(sky, 16) == 16
    assert rw.body_does_nee(sky.with_settings(walk_nee=True))  # the sky sampled from inside
    assert rw.pool_width(sky, 16) == 16


@pytest.mark.slow
def test_path_transport_compacts_its_walks_without_changing_a_number(monkeypatch):
    """Path transport walks the batch's paths together (`_path._walk_batch`): with each
    compaction method the image equals the plain batched loop's to rounding and the
    walk's counters exactly, on the test scene with a diffuse floor under it (paths that
    leave the ball come back into it from the floor). In float64: a pixel sums paths of
    dozens of events, each a few rounded products, and in float32 the differently fused
    programs were up to 2.4e-6 apart (about 40 ulp); in float64 the same rounding is
    below 1e-12, while one path's numbers mixed up with another's would change a pixel
    by its whole contribution. Slow: three compilations of path transport's walk."""
    d = dict(SCENE, render=dict(SCENE["render"], transport="path", max_depth=12),
             materials=dict(SCENE["materials"], floor={"type": "diffuse", "albedo": 0.7}),
             shapes=SCENE["shapes"] + [{"type": "plane", "point": [0.0, -1.0, 0.0], "normal": [0.0, 1.0, 0.0],
                                        "material": "floor"}])
    d["camera"] = dict(d["camera"], eye=[0.0, 3.0, 6.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = render.scene_from_dict(d, dtype=jnp.float64)

    def f():
        out = render.render(scene, jax.random.key(5), aovs=True)
        return (sum(out[c] for c in ("specular", "diffuse", "diffusion", "single")),
                out["walk_events"], out["walk_iterations"])

    (img0, ev0, it0), *compacted = _each(f, monkeypatch)
    assert ev0.max() > 4 and img0.max() > 0
    for img1, ev1, it1 in compacted:
        np.testing.assert_array_equal(ev1, ev0)
        np.testing.assert_array_equal(it1, it0)
        np.testing.assert_allclose(img1, img0, rtol=1e-12, atol=1e-14)
