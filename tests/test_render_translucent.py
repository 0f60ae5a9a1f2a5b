"""Translucent material: the dipole against its closed form, on every shape, and against
Mitsuba's volumetric path tracer."""

import os
import re
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render
from render._image_io import read_image

from _model_error import ACCURACY_SPP, ACCURACY_SSS, DIPOLE_VS_VOLPATH, LADDER, LADDER_SETTINGS, PRINTED_TO, ModelError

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


@pytest.mark.parametrize("seed, view_deg", [(0, 0.0), (1, 0.0), (0, 70.0)])
def test_slab_matches_closed_form_total_diffuse_reflectance(seed, view_deg):
    """L = F_t(cos_o) F_t(1) E R_d,trunc / pi on a semi-infinite slab lit at normal
    incidence (J01 eq. 5 with S_d = F_t R_d F_t / pi; R_d,trunc is the profile's integral
    up to the sampling radius, >= 0.999 of the closed-form total), seen along the normal
    at two seeds and at 70 degrees from it (where F_t(cos_o) = 0.88: the exit Fresnel
    term is visible). Bound: 4 standard errors of the image mean (pixels are independent:
    the SE is their spread / sqrt(64), about 0.6% per channel here: on a plane only the
    probe rays along the normal find the surface, so each probe weighs 0 or 2 R_d; 1.3% at
    70 degrees, where the path also reflects with probability F_r = 0.12) plus
    2e-3 for F_t(cos_o) taken at the central view ray (the 1 degree field of view moves
    it by +-1.5% across the image, linearly to 1e-4) and float32 accumulation."""
    data = slab()
    t = np.radians(view_deg)
    data["camera"].update(eye=[0, 50 * float(np.cos(t)), 50 * float(np.sin(t))], fov=1.0)
    scene = render.scene_from_dict(data, spp=16, sss_samples=64, dtype=F32)
    img = np.asarray(render.render(scene, jax.random.key(seed)), np.float64)
    p = dipole.presets["skimmilk"]
    rd = np.asarray(dipole.truncated_diffuse_reflectance(p.sigma_a, p.sigma_s, p.g, 1.3))
    ft1 = float(dipole.fresnel_transmittance(1.0, 1.3))
    ft_o = float(dipole.fresnel_transmittance(float(np.cos(t)), 1.3))
    expected = ft_o * ft1 * 2.0 * rd / np.pi
    px = img.reshape(-1, 3)
    mean = px.mean(0)
    se = px.std(0, ddof=1) / np.sqrt(px.shape[0])
    assert np.all(4 * se + 2e-3 * expected < 0.06 * expected)  # the bound sees a 6% error (measured: 2.6%; 5.4% at 70 deg)
    assert np.all(np.abs(mean - expected) <= 4 * se + 2e-3 * expected), (mean / expected - 1, se / expected)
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


# The dipole (diffusion + single scattering) against Mitsuba 3's volumetric path tracer on
# 8x8 blocks (our render at 1/8 resolution, whose pixels are 8x8 block averages), checked
# against the documented model error (the README's accuracy table, read by tests/_model_error.py)
# with a bound from the noise of both renders, so that it holds for any seed.
VOLPATH = {
    # name: (reference file, its notes, the block size of the render the file's pixels are)
    "milk_sphere": ("milk_sphere_volpath_x8.exr", "milk_sphere_volpath", 8),
    "skim_vs_whole": ("skim_vs_whole_volpath_x8.exr", "skim_vs_whole_volpath", 8),
    "marble_scales": ("marble_scales_volpath_x8.exr", "marble_scales_volpath", 8),
    "milk_in_glass_sphere": ("milk_in_glass_sphere_volpath_x8.exr", "milk_in_glass_sphere_volpath", 8),
    "glass_of_milk": ("glass_of_milk_volpath_half_x4.exr", "glass_of_milk_volpath_half", 4),
}
SLOW = {"glass_of_milk"}
VOLPATH_SPP, VOLPATH_SSS = 64, 16  # per render; two renders (independent keys) per test
K_SE = 4.0  # standard errors: a false alarm is rarer than 1 in 10^4 per check


def _reference_noise(notes: str, block: int) -> float:
    """The reference's relative noise per pixel of the pooled file (its notes: RMSE of
    two independent halves of the samples, scaled to the whole render, per block)."""
    with open(os.path.join(HERE, "data", notes + ".noise.txt")) as f:
        m = re.search(rf"block{block}x{block}: rmse \S+ relative_to_mean ([\d.]+)%", f.read())
    return float(m.group(1)) / 100


def volpath_statistics(img_a, img_b, ref, ref_noise):
    """Mean error and squared RMSE of the average c of two independent renders a, b
    against the reference r, with the noise of both sides.

    Returns a dict of relative quantities (divided by mean(r)):

    - `mean_error` and its standard errors `se_ours` (from the per-pixel half difference
      (a - b)/2, which has the variance of c's noise and mean zero) and `se_ref` (the
      reference's noise per pixel from its notes / sqrt(pixels)), treating a pixel's three
      channels as fully correlated;
    - `rmse2` = mean((c - r)^2) and `var_ours` = mean(((a - b)/2)^2), the part of it that
      is our noise; `excess` = rmse2 - var_ours estimates model^2 + the reference's noise^2
      (our noise removed), `se_excess` its standard error from the per-pixel spread."""
    a, b, r = (np.asarray(x, np.float64) for x in (img_a, img_b, ref))
    m = r.mean()
    c = 0.5 * (a + b)
    half = 0.5 * (a - b) / m
    npix = half.shape[0] * half.shape[1]
    e2 = (((c - r) / m) ** 2).mean(-1).ravel()  # per pixel
    h2 = (half**2).mean(-1).ravel()
    return dict(mean_error=float((c.mean() - m) / m), se_ours=float(np.sqrt(np.sum(np.mean(half, -1) ** 2)) / npix),
                se_ref=float(ref_noise / np.sqrt(npix)), rmse2=float(e2.mean()), var_ours=float(h2.mean()),
                excess=float((e2 - h2).mean()), se_excess=float((e2 - h2).std(ddof=1) / np.sqrt(npix)))


def doc_variance(doc_spp: int, doc_sss: int, spp: int, sss: int) -> float:
    """A bound on the variance of a documented measurement (one render at doc_spp x
    doc_sss) in units of the variance of the average of our two renders at spp x sss:
    1 when it had at least twice our camera samples and as many sss samples, 2 when it
    had at least ours of each (one render at our setting)."""
    if doc_sss >= sss and doc_spp >= 2 * spp:
        return 1.0
    if doc_sss >= sss and doc_spp >= spp:
        return 2.0
    raise AssertionError(f"README.md: the table was measured at {doc_spp} spp x {doc_sss} sss samples, fewer than "
                         f"the test's {spp} x {sss}: its noise is not bounded by ours (raise the table's setting)")


def assert_within_model_error(st, doc: ModelError, name: str, doc_var: float = 1.0):
    """Mean error: |ours - documented| <= K_SE sqrt((1 + doc_var) se_ours^2 + se_ref^2) +
    rounding. Our noise enters for this measurement and, scaled, for the documented one:
    `doc_var` bounds the documented measurement's variance in units of ours (1: taken
    with at least twice the camera samples of one of our two renders and as many sss
    samples, so with at most the variance of their average; 2: one render at our
    per-render setting); the reference's noise is common to both (same file) and is
    counted once, to be safe.

    RMSE: the documented rmse_doc^2 = model^2 + ref_noise^2 + var_doc, where var_doc is
    our noise at the documented setting, 0 <= var_doc <= doc_var var_ours. Our `excess`
    estimates model^2 + ref_noise^2, so it lies in [rmse_doc^2 - doc_var var_ours,
    rmse_doc^2], each end widened by K_SE standard errors and the documented value's
    rounding."""
    me = st["mean_error"]
    rounding = getattr(doc, "printed_to", PRINTED_TO)
    se = np.sqrt((1 + doc_var) * st["se_ours"] ** 2 + st["se_ref"] ** 2)
    bound = K_SE * se + rounding
    assert abs(me - doc.mean_error) <= bound, (
        f"{name}: mean error {me:+.4f} vs documented {doc.mean_error:+.4f} (README.md's table): "
        f"|diff| {abs(me - doc.mean_error):.4f} > bound {bound:.4f} ({K_SE:g} SE = {K_SE * se:.4f})")
    slack = K_SE * st["se_excess"]
    hi = (doc.rel_rmse + rounding) ** 2 + slack
    lo = max(doc.rel_rmse - rounding, 0.0) ** 2 - doc_var * st["var_ours"] - slack
    assert lo <= st["excess"] <= hi, (
        f"{name}: relative RMSE {np.sqrt(st['rmse2']):.4f}, our noise {np.sqrt(st['var_ours']):.4f}: the "
        f"model + reference part {st['excess']:.5f} is outside [{lo:.5f}, {hi:.5f}] (documented RMSE "
        f"{doc.rel_rmse:.4f}, README.md)")


# glass_of_milk (slow) costs ~12x milk_sphere per render: one pair of keys at 32 spp
# each keeps it to about 3 minutes of CI's 2 cores; the others run two pairs.
VOLPATH_CASES = [pytest.param("glass_of_milk", 0, marks=pytest.mark.slow)] + [
    (n, seed) for n in sorted(VOLPATH) if n not in SLOW for seed in (0, 2)]


@pytest.mark.parametrize("name, seed", VOLPATH_CASES)
def test_dipole_against_volumetric_reference(name, seed):
    """Two renders with independent keys (seed, seed + 1) at 64 spp (glass_of_milk: 32)
    and 16 sss samples each, averaged, against the reference: the mean error and the
    relative RMSE agree with the README's numbers within the noise of both sides
    (`assert_within_model_error`): the accuracy table's "+ single scattering" columns and
    the model ladder's "dipole+ss" row (read from README.md by tests/_model_error.py)."""
    ref_file, notes, block = VOLPATH[name]
    ref = read_image(os.path.join(HERE, "data", ref_file))
    spp = VOLPATH_SPP // 2 if name in SLOW else VOLPATH_SPP
    scene = _reduced(name, 8, spp=spp, sss_samples=VOLPATH_SSS)
    a = np.asarray(render.render(scene, jax.random.key(seed)))
    b = np.asarray(render.render(scene, jax.random.key(seed + 1)))
    st = volpath_statistics(a, b, ref, _reference_noise(notes, block))
    print(name, seed, {k: round(v, 5) for k, v in st.items()})
    assert_within_model_error(st, DIPOLE_VS_VOLPATH[name], f"{name} (README accuracy table, + single scattering)",
                              doc_variance(ACCURACY_SPP, ACCURACY_SSS, spp, VOLPATH_SSS))
    # the model ladder's "dipole+ss" row is the same computation (one render at the
    # ladder's setting): checked with the same renders
    if (name, "dipole+ss") in LADDER:
        s = LADDER_SETTINGS
        assert_within_model_error(st, LADDER[name, "dipole+ss"], f"{name} (README model ladder, dipole+ss)",
                                  doc_variance(s.spp, s.sss_samples, spp, VOLPATH_SSS))
