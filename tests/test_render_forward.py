"""Forward renderer: energy conservation, the Mitsuba reference, determinism, every scene."""

import glob
import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _integrator
from render._image_io import read_image
from render._metrics import block_average, relative_mean_error, relative_rmse

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32 = jnp.float32


def furnace(nested: bool, *, ior=1.5, absorption=0.0, env=0.7):
    shapes = [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "glass", "priority": 1}]
    if nested:
        shapes.append({"type": "sphere", "center": [0.2, 0.1, 0], "radius": 0.5, "material": "water", "priority": 2})
    return {
        "camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0], "width": 24, "height": 24, "fov": 30},
        "lights": [{"type": "environment", "radiance": env}],
        "materials": {"glass": {"type": "dielectric", "ior": ior, "absorption": absorption},
                      "water": {"type": "dielectric", "ior": 1.33}},
        "shapes": shapes,
    }


def _interior(scene, frac=0.8):
    """Pixels whose centre ray passes within frac * radius of the unit sphere's centre."""
    H, W = scene.camera.height, scene.camera.width
    tan_half = np.tan(np.deg2rad(float(scene.camera.fov)) / 2)
    ys, xs = np.mgrid[0:H, 0:W]
    x = (2 * (xs + 0.5) / W - 1) * tan_half
    y = (1 - 2 * (ys + 0.5) / H) * tan_half
    # distance of the ray from the origin, camera at z = 5
    d = np.stack([x, y, -np.ones_like(x)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.array([0, 0, 5.0])
    perp = o - (d @ o)[..., None] * d
    return np.linalg.norm(perp, axis=-1) < frac


@pytest.mark.parametrize("nested", [False, True])
def test_white_furnace_tree_is_exact(nested):
    scene = render.scene_from_dict(furnace(nested), spp=1, branching="tree", max_depth=12, dtype=F32)
    img = np.asarray(render.render(scene))
    mask = _interior(scene)
    assert mask.sum() > 100
    err = np.abs(img[mask] / 0.7 - 1)
    assert err.max() < 1e-3, err.max()
    assert np.all(img <= 0.7 * (1 + 1e-4))  # nothing creates energy, edges included


@pytest.mark.parametrize("nested", [False, True])
def test_white_furnace_random_is_unbiased(nested):
    # every Fresnel choice has weight exactly 1, so a path that escapes returns the
    # environment; only paths cut at max_depth (grazing internal reflection) lose energy
    scene = render.scene_from_dict(furnace(nested), spp=8, max_depth=64, dtype=F32)
    img = np.asarray(render.render(scene))
    mask = _interior(scene)
    assert np.abs(img[mask] / 0.7 - 1).max() < 1e-5
    lost = 1 - img.mean() / 0.7
    assert 0 <= lost < 2e-3, lost


def test_furnace_absorbing_glass_is_darker_but_positive():
    scene = render.scene_from_dict(furnace(False, absorption=0.5), spp=2, max_depth=16, dtype=F32)
    img = np.asarray(render.render(scene))
    mask = _interior(scene)
    assert np.all(img[mask] < 0.7 * 0.95) and np.all(img >= 0)


def test_ior_one_sphere_vanishes():
    with_sphere = render.scene_from_dict(furnace(False, ior=1.0), spp=2, dtype=F32)
    d = furnace(False)
    d["shapes"] = []
    without = render.scene_from_dict(d, spp=2, dtype=F32)
    np.testing.assert_allclose(np.asarray(render.render(with_sphere)), np.asarray(render.render(without)), rtol=1e-6)


def test_glass_sphere_matches_mitsuba_reference():
    """Same transport as the Mitsuba 3 'whitted' reference: 4x4-pooled relative RMSE < 1%.

    The reference carries 0.13% noise per 4x4 block; ours at 64 spp about 0.6%."""
    scene = render.load_scene(os.path.join(SCENES, "glass_sphere.toml"), spp=64, dtype=F32)
    img = np.asarray(render.render(scene))
    ref = read_image(os.path.join(HERE, "data", "glass_sphere_whitted_x4.exr"))
    b = block_average(img, 4)
    assert relative_rmse(b, ref) < 0.01
    assert abs(relative_mean_error(b, ref)) < 0.002


def _example_quick_setting() -> tuple[int, dict]:
    """examples/_example_common.py's QUICK_SCALE and QUICK (spp, light_samples,
    sss_samples), the one place they are set."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_example_common", os.path.join(HERE, "..", "examples", "_example_common.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.QUICK_SCALE, dict(module.QUICK)


def _small(path, scale=8, **over):
    with open(path, "rb") as f:
        data = tomllib.load(f)
    cam = data["camera"]
    cam["width"] = max(8, cam.get("width", 256) // scale)
    cam["height"] = max(8, cam.get("height", 256) // scale)
    return render.scene_from_dict(data, source=path, dtype=F32, **over)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SCENES, "*.toml"))), ids=os.path.basename)
def test_every_scene_renders_finite(path):
    # the examples' --quick setting (1/8 resolution): tests/test_examples.py's renders of
    # the same scenes are the same programs, compiled once through the tests' cache
    scale, quick = _example_quick_setting()
    scene = _small(path, scale=scale, **quick)
    img = np.asarray(render.render(scene))
    assert img.shape == (scene.camera.height, scene.camera.width, 3)
    assert np.all(np.isfinite(img)) and np.all(img >= 0)
    assert img.mean() > 0


def test_same_seed_same_image_across_chunk_sizes():
    path = os.path.join(SCENES, "glass_sphere.toml")
    a = np.asarray(render.render(_small(path, spp=4, chunk_size=64)))
    b = np.asarray(render.render(_small(path, spp=4, chunk_size=100000)))
    c = np.asarray(render.render(_small(path, spp=4, chunk_size=64)))
    assert np.array_equal(a, c)  # bit-identical run to run
    # across chunk sizes the random numbers are identical (counter-based), but XLA may
    # vectorise a different batch size differently: equal to a few float32 ulps
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    d = np.asarray(render.render(_small(path, spp=4), jax.random.key(1)))
    assert not np.array_equal(a, d)


def test_changing_numbers_does_not_recompile():
    path = os.path.join(SCENES, "glass_sphere.toml")
    scene = _small(path, spp=1)
    render.render(scene)
    before = _integrator.TRACES
    scene2 = scene.with_material("glass", ior=1.7).with_material("floor", albedo=[0.2, 0.5, 0.1])
    render.render(scene2)
    render.render(eqx_shift_sphere(scene2))
    assert _integrator.TRACES == before


def eqx_shift_sphere(scene):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.spheres.radius, scene, scene.spheres.radius * 0.9)


def test_stratified_and_cmj_beat_independent_sampling():
    """All three pixel patterns converge to the same image; at equal spp the stratified
    patterns have lower error than independent samples (the edges of the sphere, the
    shadow and the checker are what antialiasing resolves)."""
    path = os.path.join(SCENES, "glass_sphere.toml")
    ref = np.asarray(render.render(_small(path, spp=256, sampler="cmj", seed=7)))
    errs = {}
    for sampler in ("independent", "stratified", "cmj"):
        img = np.asarray(render.render(_small(path, spp=16, sampler=sampler)))
        assert abs(relative_mean_error(img, ref)) < 0.01, sampler
        errs[sampler] = relative_rmse(img, ref)
    assert errs["cmj"] < errs["independent"] and errs["stratified"] < errs["independent"], errs


def test_point_light_on_a_diffuse_plane_by_hand():
    """A Lambertian floor (albedo 0.6) under a point light of intensity 5 W/sr at (1, 2, 0),
    its point at the origin seen straight down through one pixel 1e-5 degrees wide:
    L = albedo / pi * I cos / d^2 with d^2 = 5, cos = 2 / sqrt(5). Tolerance 1e-6: the
    pixel's footprint (1.7e-6 units at distance 10) moves d^2 by < 1e-6 relative. An
    opaque sphere put between the light and the floor (off the camera ray) leaves it
    black: shadow rays are blocked by spheres, as by every shape."""
    def scene(blocker):
        shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}]
        if blocker:
            shapes.append({"type": "sphere", "center": [0.5, 1.0, 0], "radius": 0.2, "material": "floor"})
        return render.scene_from_dict({
            "camera": {"eye": [0, 10, 0.0], "look_at": [0, 0, 0], "up": [0, 0, -1], "fov": 1e-5, "width": 1,
                       "height": 1},
            "lights": [{"type": "point", "position": [1.0, 2.0, 0], "intensity": 5.0}],
            "materials": {"floor": {"type": "diffuse", "albedo": 0.6}},
            "shapes": shapes,
        }, spp=1, dtype=jnp.float64)

    lit = np.asarray(render.render(scene(False)))[0, 0]
    d2 = 1.0**2 + 2.0**2
    cos = 2.0 / np.sqrt(d2)
    np.testing.assert_allclose(lit, 0.6 / np.pi * 5.0 * cos / d2, rtol=1e-6)
    assert np.all(np.asarray(render.render(scene(True)))[0, 0] == 0)


def test_sphere_light_on_a_diffuse_plane_by_hand():
    """A sphere light (radius 0.1, radiance 3) at height 2 above a Lambertian floor
    (albedo 0.6), its point below the light's centre seen from the side (the camera ray
    passes 0.2 beside the light): the irradiance of a uniform sphere seen from a point
    on its axis is E = pi L sin^2(alpha), sin(alpha) = r / d, so L_out = albedo L (r/d)^2.
    The cone sampler's estimate varies only with the cosine inside the cone (at most
    1 - cos(alpha) = 1.3e-3): tolerance 1.3e-3."""
    scene = render.scene_from_dict({
        "camera": {"eye": [1.0, 10, 0.0], "look_at": [0, 0, 0], "up": [0, 0, -1], "fov": 1e-5, "width": 1,
                   "height": 1},
        "lights": [{"type": "sphere", "center": [0, 2.0, 0], "radius": 0.1, "radiance": 3.0}],
        "materials": {"floor": {"type": "diffuse", "albedo": 0.6}},
        "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}],
    }, spp=4, light_samples=16, dtype=jnp.float64)
    img = np.asarray(render.render(scene))[0, 0]
    np.testing.assert_allclose(img, 0.6 * 3.0 * (0.1 / 2.0) ** 2, rtol=1.3e-3)
