"""Translucent material: the dipole against its closed form, on every shape, and against
Mitsuba's volumetric path tracer."""

import os
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render
from render._image_io import read_image
from render._metrics import relative_mean_error, relative_rmse

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32 = jnp.float32


def slab(**milk):
    mat = {"type": "translucent", "preset": "skimmilk", "ior": 1.3, "single_scattering": False}
    mat.update(milk)
    return {
        "camera": {"eye": [0, 50, 0.0], "look_at": [0, 0, 0], "up": [0, 0, -1], "fov": 4, "width": 8, "height": 8},
        "lights": [{"type": "directional", "direction": [0, -1, 0], "irradiance": 2.0}],
        "materials": {"milk": mat},
        "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "milk"}],
    }


def test_slab_matches_closed_form_total_diffuse_reflectance():
    """L = F_t(cos_o) F_t(1) E R_d,trunc / pi on a semi-infinite slab at normal incidence
    (J01 eq. 5 with S_d = F_t R_d F_t / pi; R_d,trunc is the profile's integral up to the
    sampling radius, >= 0.999 of the closed-form total)."""
    scene = render.scene_from_dict(slab(), spp=16, sss_samples=64, dtype=F32)
    img = np.asarray(render.render(scene), np.float64)
    p = dipole.presets["skimmilk"]
    rd = np.asarray(dipole.truncated_diffuse_reflectance(p.sigma_a, p.sigma_s, p.g, 1.3))
    ft1 = float(dipole.fresnel_transmittance(1.0, 1.3))
    # view rays are within 2 degrees of the normal: F_t(cos_o) ~ F_t(1) to 1e-5
    expected = ft1 * ft1 * 2.0 * rd / np.pi
    mean = img.reshape(-1, 3).mean(0)
    np.testing.assert_allclose(mean, expected, rtol=0.01)
    closed = np.asarray(dipole.total_diffuse_reflectance(p.sigma_a, p.sigma_s, p.g, 1.3))
    assert np.all(rd <= closed) and np.all(rd >= 0.999 * closed)


def test_slab_scales_with_mm_per_unit_invariance():
    """The same material at another scene scale, with the scene scaled to match, gives
    the same image (mm_per_unit converts scene units to the coefficients' mm)."""
    a = slab()
    b = slab(mm_per_unit=10.0)
    b["camera"]["eye"] = [0, 5.0, 0]
    ia = np.asarray(render.render(render.scene_from_dict(a, spp=8, sss_samples=32, dtype=F32)))
    ib = np.asarray(render.render(render.scene_from_dict(b, spp=8, sss_samples=32, dtype=F32)))
    np.testing.assert_allclose(ia.mean((0, 1)), ib.mean((0, 1)), rtol=0.01)


def _side_on(shape):
    shapes = {"sphere": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "marble"},
              "cylinder": {"type": "cylinder", "base": [0, -3, 0], "axis": [0, 1, 0], "radius": 1.0, "height": 6.0,
                           "material": "marble"}}
    return {
        # a thin horizontal strip through the centre, 2.2 radii wide
        "camera": {"eye": [0, 0, 30], "look_at": [0, 0, 0], "up": [0, 1, 0],
                   "fov": float(np.degrees(2 * np.arctan(1.1 * 5 / 48 / 30))), "width": 48, "height": 5},
        "lights": [{"type": "environment", "radiance": 0.5}],
        "materials": {"marble": {"type": "translucent", "preset": "marble", "mm_per_unit": 10.0}},
        "shapes": [shapes[shape]],
    }


def test_marble_sphere_and_cylinder_match_side_on_and_are_never_black():
    imgs = {}
    for shape in ("sphere", "cylinder"):
        scene = render.scene_from_dict(_side_on(shape), spp=16, sss_samples=16, dtype=F32)
        imgs[shape] = np.asarray(render.render(scene), np.float64)
    # the strip crosses both objects through their centre; average its 5 rows and bins of
    # 4 columns to beat the per-pixel noise
    prof = {k: v[..., 1].mean(0).reshape(12, 4).mean(1) for k, v in imgs.items()}
    xs = ((np.arange(12) + 0.5) / 12 * 2 - 1) * 1.1  # bin centres in object radii
    on = np.abs(xs) < 0.9
    assert np.all(prof["sphere"][on] > 0.1) and np.all(prof["cylinder"][on] > 0.1)  # not black (env 0.5)
    np.testing.assert_allclose(prof["cylinder"][on], prof["sphere"][on], rtol=0.08)
    # every pixel of the cylinder's visible side is lit
    cols = np.abs(((np.arange(48) + 0.5) / 48 * 2 - 1) * 1.1) < 0.95
    assert np.all(imgs["cylinder"][:, cols, :] > 0.05)


def _reduced(name, k, **over):
    """The scene at 1/k resolution: with the box filter its pixels are k x k block
    averages of the full-resolution render."""
    scene = render.load_scene(os.path.join(SCENES, name + ".toml"), dtype=F32, **over)
    return scene.with_camera(width=scene.camera.width // k, height=scene.camera.height // k)


# Relative RMSE and mean error of the dipole (diffusion + single scattering) against
# Mitsuba 3's volumetric path tracer on 8x8 blocks (rendered here at 1/8 resolution,
# 64 spp, 16 sss samples, seed 0: a deterministic configuration, so these are exact
# regression values; they include our own Monte Carlo noise at this setting). The
# model's error at convergence is in the README ("Accuracy"; benchmarks/accuracy.py).
VOLPATH = {
    # name: (reference file, recorded rel. RMSE, recorded mean error)
    "milk_sphere": ("milk_sphere_volpath_x8.exr", 0.0890, -0.0152),
    "skim_vs_whole": ("skim_vs_whole_volpath_x8.exr", 0.1024, -0.0260),
    "marble_scales": ("marble_scales_volpath_x8.exr", 0.1948, -0.0528),
    "milk_in_glass_sphere": ("milk_in_glass_sphere_volpath_x8.exr", 0.2561, +0.0474),
    "glass_of_milk": ("glass_of_milk_volpath_half_x4.exr", 0.1770, -0.1150),
}
SLOW = {"glass_of_milk"}


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in sorted(VOLPATH)]
)
def test_dipole_against_volumetric_reference(name):
    ref_file, rmse_rec, bias_rec = VOLPATH[name]
    ref = read_image(os.path.join(HERE, "data", ref_file))
    scene = _reduced(name, 8, spp=64, sss_samples=16)
    img = np.asarray(render.render(scene))
    rmse = relative_rmse(img, ref)
    bias = relative_mean_error(img, ref)
    print(f"{name}: rel. RMSE {rmse:.4f}, mean error {bias:+.4f}")
    assert rmse < rmse_rec + 0.01
    assert abs(bias - bias_rec) < 0.01
