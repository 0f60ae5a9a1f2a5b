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


def _small(path, **over):
    with open(path, "rb") as f:
        data = tomllib.load(f)
    cam = data["camera"]
    cam["width"] = max(8, cam.get("width", 256) // 8)
    cam["height"] = max(8, cam.get("height", 256) // 8)
    return render.scene_from_dict(data, source=path, dtype=F32, **over)


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SCENES, "*.toml"))), ids=os.path.basename)
def test_every_scene_renders_finite(path):
    scene = _small(path, spp=2, sss_samples=2, light_samples=1)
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
