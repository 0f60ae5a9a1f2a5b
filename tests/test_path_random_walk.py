"""The random walk under path transport (transport = "path" with model = "random_walk"):
against Whitted transport where no diffuse surface is in the scene, against a furnace
(a non-absorbing medium on a white floor under a uniform sky: the image is the sky),
against absorbing glass where the medium does not scatter (a floor seen through it, a
diffuse ball inside it), determinism, forward-mode gradients against same-key finite
differences, the ray queries the bench counts, and the glass of milk against Mitsuba 3."""

from __future__ import annotations

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _bench
from render._integrator import COMPONENTS

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32, F64 = jnp.float32, jnp.float64


def _medium(sigma_a, sigma_s, *, g=0.0, ior=1.3):
    return {"type": "translucent", "sigma_a": sigma_a, "sigma_s": sigma_s, "g": g, "ior": ior, "model": "random_walk"}


MILK = _medium([0.05, 0.1, 0.2], [1.0, 1.5, 2.0], g=0.3)
BALL = {"type": "sphere", "center": [0.0, 1.0, 0.0], "radius": 1.0, "material": "m"}
FLOOR = {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "floor"}
SKY_AND_SUN = [{"type": "environment", "radiance": 0.5},
               {"type": "sphere", "center": [3.0, 5.0, 3.0], "radius": 1.5, "radiance": 5.0}]


def _scene(materials, shapes, *, lights=SKY_AND_SUN, transport="path", size=8, spp=64, dtype=F32,
           eye=(0.0, 2.5, 6.0), look_at=(0.0, 0.8, 0.0), fov=30.0, **settings):
    d = {"camera": {"eye": list(eye), "look_at": list(look_at), "up": [0.0, 1.0, 0.0], "fov": fov,
                    "width": size, "height": size},
         "render": {"spp": spp, "transport": transport, "chunk_size": 256, "max_depth": 8, **settings},
         "lights": list(lights), "materials": materials, "shapes": shapes}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optical thinness, a ball inside a solid
        return render.scene_from_dict(d, dtype=dtype)


@eqx.filter_jit
def _aovs(scene, key):
    return render.render(scene, key, aovs=True)


def _image(scene, key):
    out = _aovs(scene, jax.random.key(key))
    return sum(np.asarray(out[k], np.float64) for k in COMPONENTS), {k: np.asarray(v) for k, v in out.items()}


def _means(scene, keys):
    """Image means (K, 3) of renders with the keys."""
    return np.array([_image(scene, k)[0].mean(axis=(0, 1)) for k in keys])


def _z(a, b):
    """Per channel: difference of the mean image means of a (K, 3) and b (K', 3) over its
    standard error from both sides' spread over keys."""
    se = np.sqrt(a.var(0, ddof=1) / len(a) + b.var(0, ddof=1) / len(b))
    return (a.mean(0) - b.mean(0)) / se


# -- input -----------------------------------------------------------------------------------


def test_path_transport_with_a_random_walk_loads():
    s = render.load_scene(os.path.join(SCENES, "glass_of_milk.toml"), transport="path", sss_model="random_walk")
    assert s.settings.transport == "path" and s.structure.material("milk").model == "random_walk"
    # the refusal that remains (a ray tree cannot follow a walk) still names the key
    d = {"camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]}, "render": {"branching": "tree"},
         "materials": {"m": MILK}, "shapes": [BALL]}
    with pytest.raises(render.SceneError, match=r'^t.toml: \[render\] branching = "tree" is not available with random-walk'):
        render.scene_from_dict(d, source="t.toml")
    d["render"]["transport"] = "path"
    with pytest.raises(render.SceneError, match=r'^t.toml: \[render\] transport = "path" follows one branch per path'):
        render.scene_from_dict(d, source="t.toml")


# -- no diffuse surface: path transport is Whitted transport ---------------------------------


def test_without_diffuse_surfaces_path_and_whitted_agree():
    """A milk sphere under a sky and a sphere light, nothing diffuse: path transport adds
    nothing to Whitted transport (the walk is the whole transport inside the medium). The
    same key gives the same image (the same random numbers drive both); independent keys
    agree within the noise of both sides, and the components agree too (all specular)."""
    path = _scene({"m": MILK}, [BALL])
    whitted = _scene({"m": MILK}, [BALL], transport="whitted")
    a, va = _image(path, 1)
    b, vb = _image(whitted, 1)
    assert a.mean() > 0.1 and np.all(np.isfinite(a))
    np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
    for k in ("specular", "diffuse", "walk_events", "walk_iterations"):
        np.testing.assert_allclose(va[k], vb[k], rtol=2e-5, atol=1e-6)
    assert va["walk_events"].mean() > 0.3  # the walk ran
    z = _z(_means(path, range(10, 14)), _means(whitted, range(20, 24)))
    assert np.all(np.abs(z) < 4.5), z


# -- a furnace: the medium and the floor exchange light --------------------------------------

WHITE = {"floor": {"type": "diffuse", "albedo": 1.0}}
FURNACE_SKY = [{"type": "environment", "radiance": [0.6, 0.8, 1.0]}]


def _furnace(transport, medium, **kw):
    return _scene({"m": medium, **WHITE}, [BALL | {"center": [0.0, 1.02, 0.0]}, FLOOR], lights=FURNACE_SKY,
                  transport=transport, max_depth=30, **kw)


@pytest.mark.parametrize("medium, mis", [(_medium(0.0, [0.5, 1.5, 4.0], g=[0.0, 0.4, -0.3], ior=1.3), "power"),
                                         pytest.param(_medium(0.0, 2.0, ior=1.0), "bsdf", marks=pytest.mark.slow)])
def test_furnace_white_floor_and_non_absorbing_medium_is_the_sky(medium, mis):
    """A non-absorbing medium (every channel; chromatic, anisotropic and behind a
    refracting boundary, or grey and index-matched) resting on a white floor under a
    uniform sky L: no light is lost anywhere, so every pixel is L in expectation. Light
    scattered out of the medium onto the floor and back, and floor light into the medium,
    must both be there: Whitted transport, which ends paths at the floor, is darker."""
    sky = np.array(FURNACE_SKY[0]["radiance"])
    scene = _furnace("path", medium, mis=mis)
    imgs = np.stack([_image(scene, k)[0] for k in (1, 2, 3, 4)])
    per_key = imgs.mean(axis=(1, 2))  # (4, 3)
    se = np.sqrt(per_key.var(0, ddof=1) / 4) + 1e-7
    z = (per_key.mean(0) - sky) / se
    assert np.all(np.abs(z) < 4.5), (per_key.mean(0), sky, se)
    assert np.all(se < 0.01 * sky)  # a resolving test: the Whitted deficit below is far larger
    views = _image(scene, 1)[1]
    assert float(np.max(views["walk_capped"])) == 0.0 and views["walk_events"].mean() > 0.5
    assert views["diffuse"].mean() > 0.1 and views["specular"].mean() > 0.1
    w = np.stack([_image(_furnace("whitted", medium, mis=mis), k)[0] for k in (5, 6)]).mean(axis=(0, 1, 2))
    assert np.all(w < sky - 0.03 * sky - 5 * se), (w, sky)


# -- no scattering: the walk is absorbing glass ------------------------------------------------

SA = [0.1, 0.3, 0.6]
FLOOR_MAT = {"floor": {"type": "diffuse", "albedo": 0.7, "checker": {"albedo": 0.3, "size": 0.5}}}


def _pair(geometry, ior, glass_scale=1.0):
    """A random-walk medium that absorbs and does not scatter, and the dielectric with the
    same index and Beer-Lambert coefficient (times `glass_scale`), in one geometry: "floor"
    (a ball on a checkered floor: the floor's light through the ball, the ball's shadow,
    caustics) or "inside" (a diffuse ball inside a larger absorbing sphere: the walk ends
    on a diffuse surface and the path goes on from there)."""
    rw = _medium(SA, 0.0, ior=ior)
    glass = {"type": "dielectric", "ior": ior, "absorption": [glass_scale * x for x in SA]}
    if geometry == "floor":
        shapes, mats = [BALL | {"center": [0.0, 1.02, 0.0]}, FLOOR], FLOOR_MAT
    else:
        shapes = [BALL | {"radius": 1.6}, {"type": "sphere", "center": [0.3, 1.0, 0.0], "radius": 0.6, "material": "floor"}]
        mats = {"floor": {"type": "diffuse", "albedo": [0.8, 0.6, 0.4]}}
    return _scene({"m": rw, **mats}, shapes), _scene({"m": glass, **mats}, shapes)


@pytest.mark.parametrize("geometry, ior", [pytest.param("floor", 1.5, marks=pytest.mark.slow), ("inside", 1.0)])
def test_non_scattering_walk_is_absorbing_glass_under_path_transport(geometry, ior):
    """sigma_s = 0: the walk is Beer-Lambert behind the boundary, so path transport with
    the random walk must give the image of path transport with an absorbing dielectric
    (an independent code path: no walk) in expectation: the means over the pixels that
    first see each shape (and over the whole image) within 4.5 standard errors of both
    sides' noise; 30 % more absorption is seen."""
    rw, glass = _pair(geometry, ior)
    n = 4 if geometry == "inside" else 10  # keys per side: enough for the spread's estimate of the noise
    a = np.stack([_image(rw, k)[0] for k in range(1, 1 + n)])
    b = np.stack([_image(glass, k)[0] for k in range(11, 11 + n)])
    views = _image(rw, 1)[1]
    shape = views["shape"][..., 0]
    regions = [r for r in (shape == 0, shape == 1) if r.sum() >= 6] + [np.ones_like(shape, bool)]
    assert len(regions) == (3 if geometry == "floor" else 2)
    for region in regions:
        z = _z(a[:, region].mean(axis=1), b[:, region].mean(axis=1))
        assert np.all(np.abs(z) < 4.5), z
    assert views["diffuse"].mean() > 0.02 and views["walk_iterations"].mean() > 0.3
    darker = _pair(geometry, ior, 1.3)[1]
    c = np.stack([_image(darker, k)[0] for k in range(11, 15)])
    assert np.max(np.abs(_z(a.mean(axis=(1, 2)), c.mean(axis=(1, 2))))) > 6


# -- determinism, finiteness, gradients ----------------------------------------------------------


POINT = [{"type": "point", "position": [-2.0, 4.0, 2.0], "intensity": 20.0}]


def test_same_key_same_image_no_nan_and_the_specular_component():
    """Same key, same image; no NaN in any view; the components add up to the image. Up
    to its first diffuse surface a path-transport path is the Whitted one (the same
    random numbers): with the same key the "specular" components (light before any
    diffuse surface: the walk's next-event estimates of the point light included) are
    equal, and path transport's "diffuse" holds more (the floor's inter-reflection)."""
    scene = _scene({"m": MILK, **FLOOR_MAT}, [BALL | {"center": [0.0, 1.02, 0.0]}, FLOOR], lights=SKY_AND_SUN + POINT)
    a, va = _image(scene, 3)
    b, _ = _image(scene, 3)
    c, _ = _image(scene, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert all(np.all(np.isfinite(v)) for v in va.values())
    np.testing.assert_allclose(sum(va[k] for k in COMPONENTS), a, rtol=1e-6, atol=1e-7)
    whitted = _scene({"m": MILK, **FLOOR_MAT}, [BALL | {"center": [0.0, 1.02, 0.0]}, FLOOR],
                     lights=SKY_AND_SUN + POINT, transport="whitted")
    _, vw = _image(whitted, 3)
    assert va["specular"].mean() > 0.02
    np.testing.assert_allclose(va["specular"], vw["specular"], rtol=2e-5, atol=1e-6)
    assert va["diffuse"].mean() > 1.02 * vw["diffuse"].mean()


def _set(scene, x):
    return scene.with_material("m", sigma_s=jnp.exp(x))


@eqx.filter_jit
def _value(scene, key, x):
    return render.render(_set(scene, x), key)


@eqx.filter_jit
def _jvp(scene, key, x, t):
    return jax.jvp(lambda x: render.render(_set(scene, x), key), (x,), (t,))


def test_frozen_sampling_gradient_matches_same_key_differences():
    """Forward-mode derivative in log sigma_s (all channels) of a fixed-key render of milk
    on a diffuse floor (walks, floor bounces into and out of the medium), with frozen
    sampling, against the same-key central difference, per pixel. max_depth 3 keeps the
    path's Russian roulette (after 3 bounces) out: its survival probability follows the
    current throughput (a stop-gradient), so the jvp is the derivative of the expected
    image there, not of the fixed-key one."""
    scene = _scene({"m": MILK, **FLOOR_MAT}, [BALL | {"center": [0.0, 1.02, 0.0]}, FLOOR], size=4, spp=4,
                   dtype=F64, walk_events=512, max_depth=3).with_frozen_sampling()
    x0 = jnp.log(jnp.asarray([1.0, 1.5, 2.0], F64))
    key = jax.random.key(0)
    t = jnp.ones(3, F64)
    y, dy = _jvp(scene, key, x0, t)
    eps = 1e-5
    fd = (_value(scene, key, x0 + eps * t) - _value(scene, key, x0 - eps * t)) / (2 * eps)
    dy, fd = np.asarray(dy), np.asarray(fd)
    scale = np.max(np.abs(fd))
    assert scale > 0 and np.all(np.isfinite(dy)) and np.all(np.isfinite(np.asarray(y)))
    assert np.all(np.abs(dy - fd) <= 1e-5 * np.abs(fd) + 1e-7 * scale), np.max(np.abs(dy - fd)) / scale


# -- the bench counts the walks' ray queries ----------------------------------------------------


@pytest.mark.parametrize("transport", ["path", "whitted"])
def test_bench_counts_walk_iterations(transport):
    """A non-scattering, index-matched sphere filling the view: every camera path walks
    exactly once, one iteration (the flight to the far side, where it leaves), so the walk
    adds exactly one ray query per sample. A grey non-absorbing one (no roulette, no
    internal reflection): a walk's iterations are its scattering events plus the exit."""
    sph = [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 2.0, "material": "m"}]
    kw = dict(lights=[{"type": "environment", "radiance": 1.0}], transport=transport, size=4, spp=4,
              eye=(0.0, 0.0, 6.0), look_at=(0.0, 0.0, 0.0), fov=5.0)
    absorber = _scene({"m": _medium(0.3, 0.0, ior=1.0)}, sph, **kw)
    assert _bench.walk_iterations_per_sample(absorber) == 1.0
    assert _bench.walk_queries_per_iteration(absorber) == 1
    assert _bench.walk_ray_queries_per_sample(absorber) == 1.0
    grey = _scene({"m": _medium(0.0, 1.0, ior=1.0)}, sph, **kw)
    views = _image(grey, 0)[1]
    events = float(np.mean(views["walk_events"]))
    assert events > 1.5
    assert _bench.walk_iterations_per_sample(grey, jax.random.key(0)) == pytest.approx(events + 1, rel=1e-6)
    lit = _scene({"m": _medium(0.3, 0.0, ior=1.0)}, sph, **(kw | {"lights": kw["lights"] + [
        {"type": "point", "position": [0.0, 5.0, 0.0], "intensity": 1.0},
        {"type": "directional", "direction": [0.0, -1.0, 0.0], "irradiance": 1.0}]}))
    assert _bench.walk_queries_per_iteration(lit) == 3  # + a shadow ray per delta light
    r = _bench.bench(absorber, repeat=1)
    assert r.walk_iterations_per_sample == 1.0
    assert r.ray_queries_per_sample == _bench.ray_queries_per_sample(absorber) + 1.0
    assert "random-walk iterations" in _bench.format_result(r)


# -- the glass of milk against Mitsuba 3 ----------------------------------------------------------


@pytest.mark.slow
def test_glass_of_milk_matches_mitsuba_volumetric_reference():
    """examples/scenes/glass_of_milk.toml with path transport and the random walk against
    Mitsuba 3's volpathmis (tests/data/glass_of_milk_volpath_half_x4.exr: 8x8 blocks of the
    full resolution, rendered here at 1/8 resolution, 30x40): the image mean within 3 %,
    with our standard error of the mean (from two independent keys) under 1 % so that
    the check has room, and the RMSE per block at the noise of both renders (ours from
    the two keys, the reference's 3.84 % per pixel from its notes). max_depth 40: the
    file's 10 ends paths that the reference follows (reflections inside the glass wall,
    table and milk lighting each other): -3.3 % of the image at 10, -0.4 % at 24 against
    40, measured with the same keys (benchmarks/glass_of_milk.py --max-depth; docs/
    benchmarks.md). GLASSMILK_GOM_SPP (64) samples per pixel per key: the mean's standard
    error about 0.8 % (docs/benchmarks.md); 84 s here with the walks compacted. At 128
    (before the compaction: 6.7 CPU-minutes, 14 min wall on 2 loaded cores), mean +0.31
    +- 0.62 %, RMSE 26.8 % against a combined noise of 27.4 %."""
    from render._image_io import read_image

    ref = np.asarray(read_image(os.path.join(HERE, "data", "glass_of_milk_volpath_half_x4.exr")), np.float64)
    spp = int(os.environ.get("GLASSMILK_GOM_SPP", "64"))
    scene = render.load_scene(os.path.join(SCENES, "glass_of_milk.toml"), transport="path", sss_model="random_walk",
                              spp=spp, max_depth=40, chunk_size=64, dtype=F32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    assert ref.shape == (scene.camera.height, scene.camera.width, 3)
    a, b = (np.asarray(render.render(scene, jax.random.key(k)), np.float64) for k in (21, 22))
    m_ref = ref.mean()
    img = 0.5 * (a + b)
    d = (a - b).mean(axis=-1)
    se = np.std(d, ddof=1) / np.sqrt(d.size) / 2 / m_ref  # of the image mean, relative
    rel_mean = img.mean() / m_ref - 1
    noise = np.hypot(np.sqrt(np.mean((a - b) ** 2) / 4) / m_ref, 0.03843)
    rmse = np.sqrt(np.mean((img - ref) ** 2)) / m_ref
    print(f"spp {spp}: mean {rel_mean:+.4f} +- {se:.4f}, rmse {rmse:.4f}, combined noise {noise:.4f}")
    assert np.all(np.isfinite(img)) and se < 0.01
    assert abs(rel_mean) < 0.03
    assert rmse < 1.3 * noise
