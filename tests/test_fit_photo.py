"""Targets that are photographs: exposure, white-balance gains and light scales fitted as
nuisance parameters, masks that select the object, sRGB/JPEG decoding, and the command
line's checks of these inputs.

Compared against: the known nuisances and coefficients of noise-free inverse-crime
targets (the fit's own deterministic function at the truth: recovered to 1e-4, float32
rounding being ~1e-6), the renderer's linearity in each light's emission (what makes a
light scale a parameter of the image, and one light's scale the exposure), the projected
area of a sphere (the coverage mask), bit-for-bit equality of fits whose targets differ
only under the mask, and the IEC 61966-2-1 sRGB formula written out here (JPEG decoding).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib

import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

import dipole
import fit
import render
from fit._nuisance import make_nuisances
from render._image_io import read_image

HERE = os.path.dirname(__file__)
ROOT = os.path.join(HERE, "..")
SCENES = os.path.join(ROOT, "examples", "scenes")
SKIM = dipole.presets["skimmilk"]
F32 = jnp.float32

# the truth of the inverse crimes, in the parameterisation the fit uses with the exposure
# free (green gain and the first light, the environment, held at 1)
EXPOSURE, GAINS, LAMP = 0.7, (1.2, 1.0, 0.8), 1.3


def _scene_file(tmp_path, width=12, height=12, one_light=False, **render_table):
    with open(os.path.join(SCENES, "milk_sphere.toml")) as f:
        text = f.read()
    text = text.replace("width = 192", f"width = {width}").replace("height = 192", f"height = {height}")
    table = {"spp": 4, "sss_samples": 8, "light_samples": 1, **render_table}
    text = re.sub(r"\[render\]\n(.*\n)*?\n", "[render]\n" + "".join(f"{k} = {v}\n" for k, v in table.items()) + "\n",
                  text, count=1)
    if one_light:
        text = text.replace('[[lights]]\ntype = "environment"\nradiance = 0.25\n', "")
    path = tmp_path / ("one_light.toml" if one_light else "milk12.toml")
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def milk12(tmp_path_factory):
    return _scene_file(tmp_path_factory.mktemp("photo"))


def _params(nz, exposure=EXPOSURE, gains=GAINS, lamp=LAMP):
    """The nuisances' params entries for `nz` at the given truth (held entries left out)."""
    p = {}
    if nz.exposure:
        p["log_exposure"] = jnp.log(jnp.full((nz.n_targets,), exposure))
    if nz.gains:
        p["log_wb_gain"] = jnp.log(jnp.asarray([gains[c] for c in nz.gains]))
    if nz.light_scales:
        scales = {"environment": 1.0, "sphere": lamp}
        p["log_light_scale"] = jnp.log(jnp.asarray([scales[nz.lights[k].split(":")[-1].split()[0]]
                                                    for k in nz.light_scales]))
    return p


def _photo_target(scene, nz, params):
    """Noise-free: skim milk rendered with the fit's key and its BSSRDF sampling frozen
    where the fit freezes it (its start, the scene's whole milk), with the nuisances."""
    truth = scene.with_frozen_sampling().with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)
    img = render.render(nz.apply_to_scene(truth, params))
    return np.asarray(nz.apply_to_image(img, params, 0))


def _assert_skim(res, rtol=1e-4):
    m = res.materials["milk"]
    np.testing.assert_allclose(m.sigma_a, SKIM.sigma_a, rtol=rtol)
    np.testing.assert_allclose(m.sigma_s, SKIM.sigma_s, rtol=rtol)


ALL = dict(fit_exposure=True, fit_white_balance=True, fit_light_scale=True)
FAST = dict(resample=0, jacobian_keys=0, max_steps=40)


@pytest.fixture(scope="module")
def photo(milk12):
    """The scene, the nuisances with all three free, and the noise-free target."""
    scene = render.load_scene(milk12, dtype=F32)
    nz = make_nuisances([scene], 1, exposure=True, white_balance=True, light_scale=True)
    return scene, nz, _photo_target(scene, nz, _params(nz))


# --- recovery ------------------------------------------------------------------------------


def test_exposure_white_balance_and_light_scale_recovered_from_a_noise_free_target(photo):
    """All three nuisances free at once, from whole milk and every nuisance at 1: the
    exposure, the R and B gains, the lamp's scale relative to the environment and the six
    coefficients come back to 1e-4; the held green gain and environment scale are
    reported as 1 +- 0, and the summary says how the level is parameterised."""
    scene, nz, target = photo
    assert nz.gains == (0, 2) and [nz.lights[k] for k in nz.light_scales] == ["1:sphere"]
    res = fit.fit_materials(scene, target, "milk", **ALL, **FAST)
    print(res.summary())
    _assert_skim(res)
    np.testing.assert_allclose(res.exposure, [EXPOSURE], rtol=1e-4)
    np.testing.assert_allclose(res.white_balance, GAINS, rtol=1e-4)
    assert res.white_balance_err[1] == 0 and res.white_balance[1] == 1
    assert res.lights == ("1:sphere", "0:environment")  # array order: sphere lights, then the environment
    np.testing.assert_allclose(res.light_scale, [LAMP, 1.0], rtol=1e-4)
    assert res.light_scale_err[1] == 0
    se = np.sqrt(np.diag(res.covariance))
    assert res.covariance.shape == (10, 10) and np.all(np.isfinite(se))  # no exact degeneracy left
    text = res.summary()
    assert "white-balance gain R G B:" in text and "1 (held)" in text and "0:environment 1 (held)" in text
    assert "the green gain is held at 1" in text and "light 0:environment keeps scale 1" in text
    assert res.param_names[0] == "log_exposure[0]" and res.param_names[1] == "log_light_scale[1:sphere]"
    assert res.as_dict()["white_balance"] == pytest.approx(list(res.white_balance))


def test_garbage_under_the_mask_changes_nothing_and_without_it_does(photo):
    """The background (the environment seen directly, outside the sphere) replaced by
    random colours: fitted with `mask_object` the result is bit-for-bit that of the clean
    target (coefficients, nuisances, covariance with the noise estimate at another key,
    loss history); without the mask the garbage moves the fit."""
    scene, nz, target = photo
    cover = fit.object_coverage(scene, "milk")
    inside = cover >= 1
    assert 0 < inside.sum() < inside.size
    rng = np.random.default_rng(3)
    garbage = target.copy()
    garbage[~inside] = rng.uniform(0, 2 * target.max(), size=(int((~inside).sum()), 3))
    kw = dict(**ALL, resample=0, jacobian_keys=1, max_steps=40)
    clean = fit.fit_materials(scene, target, "milk", mask_object=True, **kw)
    dirty = fit.fit_materials(scene, garbage, "milk", mask_object=True, **kw)
    for key in ("sigma_a", "sigma_s"):
        np.testing.assert_array_equal(getattr(clean.materials["milk"], key), getattr(dirty.materials["milk"], key))
    np.testing.assert_array_equal(clean.white_balance, dirty.white_balance)
    np.testing.assert_array_equal(clean.light_scale, dirty.light_scale)
    np.testing.assert_array_equal(clean.covariance, dirty.covariance)
    np.testing.assert_array_equal(clean.loss_history, dirty.loss_history)
    np.testing.assert_array_equal(clean.masks[0], inside)
    _assert_skim(clean)
    unmasked = fit.fit_materials(scene, garbage, "milk", **ALL, **FAST)
    m, t = unmasked.materials["milk"], clean.materials["milk"]
    moved = max(np.max(np.abs(m.sigma_s / t.sigma_s - 1)), np.max(np.abs(m.sigma_a / t.sigma_a - 1)),
                abs(unmasked.exposure[0] / clean.exposure[0] - 1))
    assert moved > 1e-2, moved


def test_coverage_mask_matches_the_projected_area_of_the_sphere(milk12):
    """The sphere (radius 10 at distance 60, fov 30 deg) covers pi (tan(asin(10/60)) /
    tan(15 deg) x 6 px)^2 = 45.0 of the 12x12 pixels; the coverage (16 x 16 rays per
    pixel) sums to that within the grid's edge error, is 1 at the centre and 0 in the
    corners, and names no other material."""
    scene = render.load_scene(milk12, dtype=F32)
    cover = fit.object_coverage(scene, "milk", samples=16)
    area = np.pi * (np.tan(np.arcsin(10 / 60)) / np.tan(np.radians(15)) * 6) ** 2
    assert abs(cover.sum() - area) < 0.01 * area, (cover.sum(), area)
    assert cover[5:7, 5:7].min() == 1 and cover[0, 0] == 0 and cover[-1, -1] == 0
    assert fit.object_coverage(scene, "nothing").sum() == 0


def test_light_scale_is_linear_and_one_light_is_the_exposure(photo):
    """What the parameterisation rests on: the render is linear in each light's emission
    (the lamp alone x b plus the environment alone x a equals the render with both
    scaled), so scaling the only light is exactly an exposure. Same key, float32."""
    scene, nz, _ = photo
    scene = scene.with_frozen_sampling()  # the structure the target was rendered with: nothing recompiles
    p = {"log_light_scale": jnp.log(jnp.asarray([2.0]))}  # the lamp x 2, the environment held
    full = make_nuisances([scene], 1, light_scale=True)  # every light fitted: (sphere, environment)
    both = np.asarray(render.render(full.apply_to_scene(scene, {"log_light_scale": jnp.log(jnp.asarray([2.0, 0.5]))})))
    lamp = np.asarray(render.render(full.apply_to_scene(scene, {"log_light_scale": jnp.log(jnp.asarray([1.0, 1e-30]))})))
    env = np.asarray(render.render(full.apply_to_scene(scene, {"log_light_scale": jnp.log(jnp.asarray([1e-30, 1.0]))})))
    np.testing.assert_allclose(both, 2.0 * lamp + 0.5 * env, rtol=1e-4, atol=1e-6 * both.max())
    base = np.asarray(render.render(scene))
    scaled = np.asarray(render.render(nz.apply_to_scene(scene, p)))
    np.testing.assert_allclose(scaled, base + lamp, rtol=1e-4, atol=1e-6 * base.max())
    assert np.abs(lamp).max() > 0 and np.abs(env).max() > 0


# --- degeneracies --------------------------------------------------------------------------


def test_parameterisation_has_no_exact_degeneracy_and_refuses_what_cannot_be_determined(milk12, tmp_path):
    scene = render.load_scene(milk12, dtype=F32)
    one = render.load_scene(_scene_file(tmp_path, one_light=True), dtype=F32)
    # exposure carries the level: green gain and the first light of the file held
    nz = make_nuisances([scene], 2, exposure=True, white_balance=True, light_scale=True)
    assert nz.gains == (0, 2) and nz.light_scales == (0,) and nz.lights == ("1:sphere", "0:environment")
    assert nz.param_names(["milk"])[:3] == ["log_exposure[0]", "log_exposure[1]", "log_light_scale[1:sphere]"]
    # white balance carries it: all gains, the first light held
    nz = make_nuisances([scene], 1, white_balance=True, light_scale=True)
    assert nz.gains == (0, 1, 2) and nz.light_scales == (0,) and not nz.exposure
    # light scales alone carry it: every light; one light alone is allowed (it is the exposure)
    assert make_nuisances([scene], 1, light_scale=True).light_scales == (0, 1)
    assert make_nuisances([one], 1, light_scale=True).light_scales == (0,)
    assert make_nuisances([scene], 1, white_balance=True).gains == (0, 1, 2)
    for kw, flag in ((dict(exposure=True), "fit_exposure"), (dict(white_balance=True), "fit_white_balance")):
        with pytest.raises(fit.FitError, match=f"fit_light_scale with {flag}: .*one_light.toml has one light"):
            make_nuisances([one], 1, light_scale=True, **kw)
    # the exact degeneracy that holding the green gain removes: (e a, g / a) is the same image
    img = jnp.ones((2, 2, 3), F32)
    free = make_nuisances([scene], 1, white_balance=True)  # gains on all three channels
    a = 1.7
    g = jnp.log(jnp.asarray([1.2, 1.0, 0.8]))
    x = free.apply_to_image(img, {"log_wb_gain": g}, 0) * EXPOSURE
    y = free.apply_to_image(img, {"log_wb_gain": g - jnp.log(a)}, 0) * (EXPOSURE * a)
    np.testing.assert_allclose(x, y, rtol=1e-6)
    with pytest.raises(fit.FitError, match="mask_object must be True, False or a coverage fraction"):
        fit.fit_materials(scene, np.ones((12, 12, 3)), "milk", mask_object=1.5)
    with pytest.raises(fit.FitError, match="fit_white_balance must be True or False"):
        fit.fit_materials(scene, np.ones((12, 12, 3)), "milk", fit_white_balance="yes")


# --- JPEG and sRGB -------------------------------------------------------------------------


def _srgb_eotf(v):
    """IEC 61966-2-1 decoding of encoded values in [0, 1], written out."""
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def test_jpeg_written_by_openimageio_is_decoded_as_srgb(tmp_path):
    """Flat 16x16 patches of known 8-bit codes, written as a JPEG (quality 95) by
    OpenImageIO: `read_image` returns the sRGB EOTF of the codes (within one code of JPEG
    error per patch, averaged over the patch interior), not the codes / 255."""
    codes = np.array([[12, 64, 128], [200, 30, 90], [255, 180, 5], [100, 100, 100]], np.uint8)
    img = np.zeros((32, 32, 3), np.uint8)
    for i, c in enumerate(codes):
        img[16 * (i // 2):16 * (i // 2) + 16, 16 * (i % 2):16 * (i % 2) + 16] = c
    path = str(tmp_path / "patches.jpg")
    out = oiio.ImageOutput.create(path)
    spec = oiio.ImageSpec(32, 32, 3, "uint8")
    spec.attribute("Compression", "jpeg:95")
    assert out.open(path, spec) and out.write_image(img) and out.close()
    lin = read_image(path)
    assert lin.shape == (32, 32, 3)
    for i, c in enumerate(codes):
        y, x = 16 * (i // 2), 16 * (i % 2)
        got = lin[y + 4:y + 12, x + 4:x + 12].reshape(-1, 3).mean(axis=0)
        lo, hi = _srgb_eotf(np.maximum(c - 1.5, 0) / 255), _srgb_eotf(np.minimum(c + 1.5, 255) / 255)
        assert np.all((got >= lo) & (got <= hi)), (c, got, _srgb_eotf(c / 255))
    assert abs(lin[4:12, 4:12, 2].mean() - 0.2158) < 0.01  # code 128 is 0.216 linear, not 0.5


# --- the command line ----------------------------------------------------------------------


def _imported(importtime_stderr: str) -> set[str]:
    names = set()
    for line in importtime_stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+\d+ \|\s+(\S+)", line)
        if m:
            names.add(m.group(1).split(".")[0])
    return names


def _write_u8(path, h, w, value=0):
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), oiio.ImageSpec(w, h, 3, "uint8"))
    out.write_image(np.full((h, w, 3), value, np.uint8))
    out.close()
    return str(path)


@pytest.mark.parametrize("case", ["mask_size", "mask_empty", "mask_missing", "one_light_exposure",
                                  "one_light_white_balance", "target_size"])
def test_cli_photo_inputs_are_checked_before_jax(case, milk12, tmp_path):
    """Each bad input: exit status 2, one line naming the flag and the file and what was
    expected (a mask of the wrong size: both sizes), and JAX never imported."""
    target = _write_u8(tmp_path / "t.png", 12, 12, 128)
    scene = milk12
    extra = []
    if case == "mask_size":
        extra, needles = ["--mask", _write_u8(tmp_path / "m.png", 8, 10, 255)], ["--mask", "m.png", "10x8", "12x12"]
    elif case == "mask_empty":
        extra, needles = ["--mask", _write_u8(tmp_path / "m.png", 12, 12, 0)], ["--mask", "m.png", "selects no pixel"]
    elif case == "mask_missing":
        extra, needles = ["--mask", str(tmp_path / "nope.png")], ["--mask", "nope.png", "not found"]
    elif case == "target_size":
        target = _write_u8(tmp_path / "t.png", 12, 16, 128)
        needles = ["--target", "t.png", "16x12", "12x12"]
    else:
        scene = _scene_file(tmp_path, one_light=True)
        flag = "--fit-exposure" if case == "one_light_exposure" else "--fit-white-balance"
        extra, needles = ["--fit-light-scale", flag], [f"--fit-light-scale with {flag}", "one_light.toml", "one light"]
    cmd = [sys.executable, "-X", "importtime", "-m", "glassmilk", "fit", scene, "--target", target,
           "--material", "milk", "-o", str(tmp_path / "f.toml"), *extra]
    env = {**os.environ, "PYTHONPATH": os.path.abspath(ROOT)}
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    lines = [ln for ln in out.stderr.splitlines() if not ln.startswith("import time:")]
    assert out.returncode == 2 and len(lines) == 1, out.stderr[-3000:]
    assert lines[0].startswith("glassmilk fit: error: ") and all(n in lines[0] for n in needles), lines
    assert "jax" not in _imported(out.stderr)


def test_cli_fits_the_nuisances_of_a_photograph(photo, milk12, tmp_path, capsys):
    """`glassmilk fit --fit-exposure --fit-white-balance --fit-light-scale --mask-object`
    end to end on the noise-free target as a JPEG-free EXR (the configuration above, so
    nothing new compiles): exit 0, the coefficients to 1e-4 in fitted.toml, the nuisances
    and the parameterisation printed and in summary.json."""
    import json

    from glassmilk.__main__ import main as cli_main

    _, _, target = photo
    path = str(tmp_path / "photo.exr")
    render.write_image(path, target)
    out, rep = str(tmp_path / "fitted.toml"), str(tmp_path / "report")
    rc = cli_main(["fit", milk12, "--target", path, "--material", "milk", "-o", out, "-q", "--resample", "0", "--spp", "4",
                   "--fit-exposure", "--fit-white-balance", "--fit-light-scale", "--mask-object", "--report", rep])
    text = capsys.readouterr().out
    assert rc == 0
    assert "white-balance gain R G B:" in text and "light scale: 0:environment 1 (held)" in text
    assert "parameterisation: white balance: the green gain is held at 1" in text
    with open(out, "rb") as f:
        fitted = tomllib.load(f)["materials"]["milk"]
    np.testing.assert_allclose(fitted["sigma_a"], SKIM.sigma_a, rtol=1e-4)
    np.testing.assert_allclose(fitted["sigma_s"], SKIM.sigma_s, rtol=1e-4)
    with open(os.path.join(rep, "summary.json")) as f:
        summary = json.load(f)
    np.testing.assert_allclose(summary["white_balance"], GAINS, rtol=1e-4)
    np.testing.assert_allclose(summary["light_scale"], [LAMP, 1.0], rtol=1e-4)
    np.testing.assert_allclose(summary["exposure"], [EXPOSURE], rtol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["white_balance", "light_scale", "exposure_light_scale"])
def test_each_nuisance_alone_is_recovered(milk12, which):
    """Each parameterisation on its own, noise-free: white balance alone (all three gains
    carry the level), light scales alone (both lights), the exposure with the lamp's
    scale: nuisances and coefficients to 1e-4."""
    scene = render.load_scene(milk12, dtype=F32)
    kw = {"white_balance": dict(fit_white_balance=True), "light_scale": dict(fit_light_scale=True),
          "exposure_light_scale": dict(fit_exposure=True, fit_light_scale=True)}[which]
    nz = make_nuisances([scene], 1, exposure=kw.get("fit_exposure", False),
                        white_balance=kw.get("fit_white_balance", False), light_scale=kw.get("fit_light_scale", False))
    # the truth in this parameterisation: the level on what carries it
    gains = (1.2 * EXPOSURE, 1.0 * EXPOSURE, 0.8 * EXPOSURE) if which == "white_balance" else GAINS
    p = _params(nz, gains=gains)
    if which == "light_scale":
        p["log_light_scale"] = jnp.log(jnp.asarray([LAMP * EXPOSURE, EXPOSURE]))
    target = _photo_target(scene, nz, p)
    res = fit.fit_materials(scene, target, "milk", **kw, **FAST)
    _assert_skim(res)
    if which == "white_balance":
        np.testing.assert_allclose(res.white_balance, gains, rtol=1e-4)
    elif which == "light_scale":
        np.testing.assert_allclose(res.light_scale, [LAMP * EXPOSURE, EXPOSURE], rtol=1e-4)
    else:
        np.testing.assert_allclose(res.exposure, [EXPOSURE], rtol=1e-4)
        np.testing.assert_allclose(res.light_scale, [LAMP, 1.0], rtol=1e-4)
