"""Numerical extremes: finite images and gradients that obey physical bounds."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render

ENV = 0.6


def _scene(shapes, materials, *, eye=(0, 0, 5), look=(0, 0, 0), lights=None, size=12, dtype=jnp.float32, **over):
    d = {
        "camera": {"eye": list(eye), "look_at": list(look), "up": [0, 1, 0], "width": size, "height": size, "fov": 30},
        "lights": lights if lights is not None else [{"type": "environment", "radiance": ENV}],
        "materials": materials,
        "shapes": shapes,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", render.DipoleValidityWarning)
        return render.scene_from_dict(d, dtype=dtype, **over)


GLASS = {"glass": {"type": "dielectric", "ior": 1.5}, "inner": {"type": "dielectric", "ior": 1.5}}


def sphere(c=(0, 0, 0), r=1.0, m="glass", p=0):
    return {"type": "sphere", "center": list(c), "radius": r, "material": m, "priority": p}


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("ior", [1.0001, 1.5, 3.0])
def test_furnace_any_ior_conserves_energy(dtype, ior):
    s = _scene([sphere()], {"glass": {"type": "dielectric", "ior": ior}}, dtype=dtype, spp=2, max_depth=24)
    img = np.asarray(render.render(s))
    assert np.all(np.isfinite(img)) and np.all(img <= ENV * (1 + 1e-5)) and img.mean() > 0.97 * ENV


def test_equal_index_nested_interface_is_invisible():
    one = _scene([sphere()], GLASS, spp=2)
    two = _scene([sphere(p=1), sphere((0.2, 0.1, 0), 0.5, "inner", 2)], GLASS, spp=2)
    np.testing.assert_allclose(np.asarray(render.render(two)), np.asarray(render.render(one)), rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize("offset, scale", [((1e4, 0, 0), 1.0), ((0, 0, 0), 1e-3)])
def test_far_and_tiny_objects_in_float32(offset, scale):
    """A glass sphere 1e4 units from the origin, or 1e-3 units across, in a furnace."""
    o = np.array(offset, float)
    eye = (o + np.array([0, 0, 5.0]) * scale).tolist()
    s = _scene([sphere(o.tolist(), scale)], {"glass": {"type": "dielectric", "ior": 1.5}}, eye=eye, look=o.tolist(),
               spp=2, max_depth=24)
    img = np.asarray(render.render(s))
    assert np.all(np.isfinite(img)) and np.all(img <= ENV * (1 + 1e-4))
    assert img.mean() > 0.97 * ENV  # no self-intersection loss


@pytest.mark.parametrize("mat", ["glass", "milk"])
def test_camera_inside_a_solid(mat):
    mats = {"glass": {"type": "dielectric", "ior": 1.5},
            "milk": {"type": "translucent", "preset": "wholemilk"}}
    s = _scene([sphere(r=10.0, m=mat)], mats, eye=(0, 0, 1), spp=2, sss_samples=2)
    img = np.asarray(render.render(s))
    assert np.all(np.isfinite(img)) and np.all(img >= 0) and np.all(img <= ENV * (1 + 1e-5))
    if mat == "glass":  # inside a lossless dielectric, every path still escapes
        assert img.mean() > 0.97 * ENV


def test_light_inside_glass_and_max_depth_inside_medium():
    lights = [{"type": "point", "position": [0, 0, 0], "intensity": 5.0}]
    shapes = [sphere(r=1.0), {"type": "plane", "point": [0, -1.5, 0], "normal": [0, 1, 0], "material": "floor"}]
    mats = {"glass": {"type": "dielectric", "ior": 1.5}, "floor": {"type": "diffuse", "albedo": 0.5}}
    for depth in (0, 1, 3):
        s = _scene(shapes, mats, lights=lights, eye=(0, 1, 5), spp=2, max_depth=depth)
        img = np.asarray(render.render(s))
        assert np.all(np.isfinite(img)) and np.all(img >= 0)


@pytest.mark.parametrize("light_inside", [True, False])
def test_sphere_light_seen_through_an_absorbing_medium(light_inside):
    """The camera inside an absorbing dielectric of ior 1 (no refraction, no Fresnel)
    looks at a sphere light 4 units away, inside the same solid or outside it: the pixel
    is the light's radiance times exp(-absorption x path length in the medium), Beer-Lambert
    on the last segment too (4 units inside; 10 - 0 = up to the solid's surface when the
    light is outside it)."""
    a = np.array([0.1, 0.2, 0.3])
    big = 10.0 if light_inside else 3.0
    lights = [{"type": "sphere", "center": [0, 0, -5.0], "radius": 1.0, "radiance": 2.0}]
    s = _scene([sphere(r=big)], {"glass": {"type": "dielectric", "ior": 1.0, "absorption": a.tolist()}},
               eye=(0, 0, 0), look=(0, 0, -1), lights=lights, size=1, dtype=jnp.float64, spp=1)
    s = s.with_camera(fov=1e-4)
    img = np.asarray(render.render(s))[0, 0]
    np.testing.assert_allclose(img, 2.0 * np.exp(-a * (4.0 if light_inside else big)), rtol=1e-6)


def _slab(sigma_a, sigma_s, *, dtype=jnp.float64, radius=None):
    mat = {"type": "translucent", "sigma_a": sigma_a, "sigma_s": sigma_s, "ior": 1.3}
    shape = ({"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "m"} if radius is None
             else {"type": "sphere", "center": [0, 0, 0], "radius": radius, "material": "m"})
    lights = [{"type": "directional", "direction": [0, -1, 0], "irradiance": 1.0}]
    return _scene([shape], {"m": mat}, eye=(0, 20, 0.001), look=(0, 0, 0), lights=lights, dtype=dtype,
                  size=4, spp=1, sss_samples=4)


F64 = pytest.mark.slow  # every case runs in float32; float64 repeats of the cheap limits are slow-marked
CASES = [
    (1e-7, 1.0, None),      # reduced albedo 1 - 1e-7
    (1.0, 1e-3, None),      # reduced albedo 1e-3
    (0.0, 1.0, None),       # no absorption at all
    (1e3, 1e5, None),       # optically thick: sigma_t x size = 1e5 below
    (0.01, 0.05, 0.1),      # optically thin sphere: sigma_t x size << 1 (warned)
    (0.01, 1e5, 1.0),       # optically thick sphere
]


@pytest.mark.parametrize("dtype, sigma_a, sigma_s, radius",
                         [(jnp.float32, *c) for c in CASES]
                         + [pytest.param(jnp.float64, *c, marks=() if i in (0, 4) else F64) for i, c in enumerate(CASES)])
def test_translucent_extremes_finite_values_and_gradients(dtype, sigma_a, sigma_s, radius):
    s = _slab(sigma_a, sigma_s, dtype=dtype, radius=radius)

    def f(sa, ss):
        sc = eqx.tree_at(lambda t: (t.translucent.sigma_a, t.translucent.sigma_s), s, (sa, ss))
        return jnp.mean(render.render(sc))

    val, grads = jax.value_and_grad(f, argnums=(0, 1))(s.translucent.sigma_a, s.translucent.sigma_s)
    assert np.isfinite(float(val)) and 0 <= float(val) <= 1 / np.pi * 1.001  # reflects no more than it receives
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_optically_thin_objects_warn_once():
    d = {"camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]},
         "materials": {"m": {"type": "translucent", "preset": "skimmilk"}},
         "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 0.01, "material": "m"}]}
    with pytest.warns(render.DipoleValidityWarning, match="optically thin"):
        render.scene_from_dict(d, source="thin-test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        render.scene_from_dict(d, source="thin-test")  # once
