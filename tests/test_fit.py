"""fit.fit_materials and `glassmilk fit`: recovery of known coefficients, bad inputs, the
fitted TOML round trip.

The precise recovery tests (slow) share one configuration, milk_sphere at 16x16 px,
16 spp, 32 sss samples, one light sample, float32, loaded from the same file so that the
fit compiles once for them; the fast tests share a smaller one (12x12, 4 spp, 8 sss) and
check the plumbing (API, CLI, report, TOML) rather than the precision.
"""

from __future__ import annotations

import json
import os
import re
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import OpenImageIO as oiio
import pytest

import dipole
import fit
import render
from glassmilk.__main__ import main as cli_main
from render._image_io import ImageError, read_image, write_image

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32 = jnp.float32
SKIM = dipole.presets["skimmilk"]


def _read_toml(path):
    with open(path, "rb") as f:
        return tomllib.load(f)


def _scene_text(name, width, height, **render_table):
    with open(os.path.join(SCENES, name + ".toml"), "rb") as f:
        data = tomllib.load(f)
    data["camera"]["width"], data["camera"]["height"] = width, height
    data.setdefault("render", {}).update(render_table)
    return data


def _write_toml(path, data):
    """A scene dict as TOML (only the value kinds the example scenes use)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    for key in ("camera", "render"):
        lines.append(f"[{key}]")
        lines += [f"{k} = {val(v)}" for k, v in data.get(key, {}).items()]
    for light in data.get("lights", []):
        lines.append("[[lights]]")
        lines += [f"{k} = {val(v)}" for k, v in light.items()]
    for name, mat in data.get("materials", {}).items():
        lines.append(f"[materials.{name}]")
        lines += [f"{k} = {val(v)}" for k, v in mat.items()]
    for shape in data.get("shapes", []):
        lines.append("[[shapes]]")
        lines += [f"{k} = {val(v)}" for k, v in shape.items()]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return str(path)


@pytest.fixture(scope="module")
def milk16(tmp_path_factory):
    """milk_sphere (whole milk) at 16x16, 16 spp, 32 sss samples, 1 light sample."""
    d = tmp_path_factory.mktemp("milk16")
    return _write_toml(d / "milk16.toml", _scene_text("milk_sphere", 16, 16, spp=16, sss_samples=32, light_samples=1))


@pytest.fixture(scope="module")
def milk12(tmp_path_factory):
    """milk_sphere (whole milk) at 12x12, 4 spp, 8 sss samples, 1 light sample."""
    d = tmp_path_factory.mktemp("milk12")
    return _write_toml(d / "milk12.toml", _scene_text("milk_sphere", 12, 12, spp=4, sss_samples=8, light_samples=1))


def _skim_render(path):
    """The skim-milk render of the scene at `path` with the fit's key (seed 0)."""
    scene = render.load_scene(path, dtype=F32)
    return np.asarray(render.render(scene.with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)))


@pytest.fixture(scope="module")
def skim_target(milk16):
    return _skim_render(milk16)


@pytest.fixture(scope="module")
def skim_target12(milk12):
    return _skim_render(milk12)


# --- recovery --------------------------------------------------------------------------


@pytest.mark.slow
def test_recovers_skim_milk_from_whole_milk(milk16):
    """Noise-free inverse crime: the target is the fit's own deterministic function at
    the truth (same key, BSSRDF sampling frozen where the fit freezes it: at its start,
    whole milk). From whole milk (sigma_s 3.6x, sigma_a 0.8-1x the truth),
    Levenberg-Marquardt recovers all six skim milk coefficients to 1e-4 relative (the
    README's claim; the render is smooth, so LM converges as on a closed form, and the
    only error left is float32 rounding of the residuals, ~1e-6 here) within 8 steps
    (the README's number: a fit allowed 8 steps), the loss falls by orders of magnitude
    and never rises. Left to stop by itself, the fit ends at the same values: after the
    sixth step the loss is float32 rounding (~1e-12), and how many more trials it takes
    there before no step moves is rounding too (measured 7 and 13 steps in all, the same
    code with and without held values)."""
    scene = render.load_scene(milk16, dtype=F32)
    truth = scene.with_frozen_sampling().with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)
    target = np.asarray(render.render(truth))
    res8 = fit.fit_materials(scene, target, "milk", resample=0, max_steps=8)
    assert res8.num_steps <= 8, res8.num_steps
    np.testing.assert_allclose(res8.materials["milk"].sigma_a, SKIM.sigma_a, rtol=1e-4)
    np.testing.assert_allclose(res8.materials["milk"].sigma_s, SKIM.sigma_s, rtol=1e-4)
    res = fit.fit_materials(scene, target, "milk", resample=0)
    m = res.materials["milk"]
    print(res.summary())
    assert res.success and res.num_steps < 40, res.num_steps
    np.testing.assert_allclose(m.sigma_a, SKIM.sigma_a, rtol=1e-4)
    np.testing.assert_allclose(m.sigma_s, SKIM.sigma_s, rtol=1e-4)
    h = res.loss_history
    assert h[0] > 1.0 and h[-1] < 1e-6 * h[0]
    assert np.all(np.diff(h) <= 1e-6 * h[0])  # LM keeps the best point: the loss never rises
    assert len(h) == res.num_steps + 1 and len(res.stages) == 1
    assert res.images[0].shape == (16, 16, 3) and res.rel_rmse[0] < 1e-3


@pytest.mark.slow
def test_same_key_target_with_resampling_rounds(milk16):
    """The everyday inverse crime: the target rendered the ordinary way (sampling from
    the true coefficients, the fit's key). The fit's samples follow its start, so it
    re-freezes them at each solution (`resample`) and approaches the target's samples:
    after the rounds every coefficient is within 3% of the truth (measured 0.2-1.2% after
    4-8 rounds; the floor is set by samples that change branch when the frozen
    coefficients move), each round one StageInfo, and the last round's loss below the
    first's."""
    scene = render.load_scene(milk16, dtype=F32)
    truth = scene.with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)
    target = np.asarray(render.render(truth))
    res = fit.fit_materials(scene, target, "milk", resample=8, resample_tol=2e-3)
    m = res.materials["milk"]
    print(res.summary())
    np.testing.assert_allclose(m.sigma_a, SKIM.sigma_a, rtol=0.03)
    np.testing.assert_allclose(m.sigma_s, SKIM.sigma_s, rtol=0.03)
    assert [st.round for st in res.stages] == list(range(len(res.stages))) and len(res.stages) > 1
    assert res.stages[-1].loss < res.stages[0].loss


@pytest.mark.slow
def test_noisy_target_within_four_standard_errors(milk16):
    """A target from another seed (independent noise, 16 spp): every fitted coefficient
    lies within 4 standard errors of the truth, the errors being the Gauss-Newton ones
    scaled by the residual variance (which is the two renders' noise). Measured: z within
    [-3.0, 1.2], blue the furthest (sigma_a and sigma_s of blue moved together); the
    standard errors are 14-29% on sigma_a (skim milk's sigma_a and sigma_s are nearly
    degenerate in this small image)."""
    scene = render.load_scene(milk16, dtype=F32)
    truth = scene.with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)
    target = np.asarray(render.render(truth, jax.random.key(7)))
    res = fit.fit_materials(scene, target, "milk")
    m = res.materials["milk"]
    print(res.summary())
    z = np.concatenate([(m.sigma_a - SKIM.sigma_a) / m.sigma_a_err, (m.sigma_s - SKIM.sigma_s) / m.sigma_s_err])
    print("z", z)
    assert np.all(np.abs(z) < 4), z
    assert np.all(m.sigma_a_err > 0) and np.all(m.sigma_s_err > 0)


@pytest.mark.slow
def test_recovers_marble_from_every_coefficient_off_by_2x():
    """Noise-free inverse crime on the middle sphere of marble_scales (10 mm per unit;
    36x16 px, 16 spp, 32 sss; sampling frozen at the fit's start in both the target and
    the fit): from sigma_a and sigma_s both x2 (same reduced albedo, half the diffusion
    length: the direction the image constrains least), recover all six to 1e-3 relative
    (noise-free: what is left is float32 rounding along that weakly constrained
    direction; measured about 1e-4)."""
    scene = render.load_scene(os.path.join(SCENES, "marble_scales.toml"), dtype=F32, spp=16, sss_samples=32,
                              light_samples=1).with_camera(width=36, height=16)
    p = scene.material_params("marble_mid")
    sa, ss = np.asarray(p["sigma_a"], np.float64), np.asarray(p["sigma_s"], np.float64)
    start = scene.with_material("marble_mid", sigma_a=2 * sa, sigma_s=2 * ss)
    target = np.asarray(render.render(eqx.tree_at(lambda s: s.translucent, start.with_frozen_sampling(),
                                                  scene.translucent)))
    res = fit.fit_materials(start, target, "marble_mid", resample=0, max_steps=60)
    m = res.materials["marble_mid"]
    print(res.summary())
    np.testing.assert_allclose(m.sigma_a, sa, rtol=1e-3)
    np.testing.assert_allclose(m.sigma_s, ss, rtol=1e-3)


# Fit of the dipole to Mitsuba 3's volumetric path tracing of milk_sphere (whole milk,
# sigma_t = sigma_a + sigma_s', isotropic), 8x8 blocks = the scene at 1/8 resolution
# (24x24), 16 spp, 32 sss samples, seed 0, from the measured coefficients. The README's
# table ("| fitted / measured | R | G | B |", read from README.md by tests/_readme.py) and
# sentence ("The relative RMSE left is X (Y at the measured values") are this code's own
# output: a REGRESSION GUARD (the configuration is deterministic), printed in the README
# and docs/fitting.md. The independent checks are the qualitative claims (far less
# absorption, 15-46% less scattering) and that the fit does not leave more error than the
# measured coefficients do.


def _mitsuba_fit_table():
    """{"sigma_a": [(ratio, se, ratio's printed digit), ...R, G, B], "sigma_s'": ...} and
    the two RMSEs of the README's sentence."""
    from _readme import README, printed_to, table

    t = table("fitted / measured", "R", "G", "B")
    out = {}
    for row in t.rows:
        cells = []
        for cell in row[1:4]:
            m = re.fullmatch(r"([\d.]+)\s*\(\+-\s*([\d.]+)\)", cell.strip())
            assert m, f"README.md: fitted / measured table: {cell!r} is not 'RATIO (+- SE)'"
            cells.append((float(m.group(1)), float(m.group(2)), printed_to(m.group(1))))
        out[row[0]] = cells
    with open(README, encoding="utf-8") as f:
        m = re.search(r"relative RMSE left is ([\d.]+) \(([\d.]+) at the measured values", f.read())
    assert m, "README.md: the sentence 'The relative RMSE left is X (Y at the measured values' is not found"
    return out, (m.group(1), m.group(2))


def test_mitsuba_fit_table_reads():
    """The README's Mitsuba-fit table and RMSE sentence parse (checked by the slow fit
    below; this keeps a reworded table from silently escaping it)."""
    rows, (rmse, at_measured) = _mitsuba_fit_table()
    assert set(rows) == {"sigma_a", "sigma_s'"} and all(len(v) == 3 for v in rows.values())
    assert float(rmse) <= float(at_measured)


@pytest.mark.slow
def test_fit_to_the_mitsuba_volumetric_reference():
    """How the dipole's bias looks to the inverse problem: fitting the dipole to the
    volumetric reference moves sigma_a far below the measured value (its standard errors
    are a large part of it: barely determined) and sigma_s' down by 15-46%, and leaves a
    relative RMSE of 0.149 (0.152 at the measured coefficients; both include our own
    noise at this setting). Regression guard: the README's printed ratios and standard
    errors to their printed digit + 0.005 (the configuration is deterministic; the rest
    is float32 summation order), the RMSEs to theirs + 0.001. Independent of the printed
    numbers: every sigma_a ratio below 0.5 and every sigma_s' ratio below 0.9 (the
    claim), and the fitted RMSE below the RMSE at the measured coefficients (the fit
    minimises it)."""
    from _readme import printed_to

    doc, (doc_rmse, doc_rmse_measured) = _mitsuba_fit_table()
    ref = read_image(os.path.join(HERE, "data", "milk_sphere_volpath_x8.exr"))
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=F32, spp=16, sss_samples=32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    whole = dipole.presets["wholemilk"]  # measured: sigma_s' (g = 0) and sigma_a
    res = fit.fit_materials(scene, ref, "milk", max_steps=60)
    m = res.materials["milk"]
    print(res.summary())
    sp_measured = whole.sigma_s * (1 - whole.g)
    ra, rs = m.sigma_a / whole.sigma_a, m.sigma_s_prime / sp_measured
    # the standard error of sigma_s' = sigma_s (1 - g) at fixed g
    ea, es = m.sigma_a_err / whole.sigma_a, m.sigma_s_err * (1 - whole.g) / sp_measured
    print("fitted / measured: sigma_a", ra, "+-", ea, "sigma_s'", rs, "+-", es, "rel RMSE", res.rel_rmse)
    for key, val, err in (("sigma_a", ra, ea), ("sigma_s'", rs, es)):
        for c in range(3):
            r_doc, e_doc, digit = doc[key][c]
            assert abs(val[c] - r_doc) <= digit + 0.005, (key, "RGB"[c], val[c], r_doc)
            assert abs(err[c] - e_doc) <= digit + 0.005, (key, "RGB"[c], "standard error", err[c], e_doc)
    assert abs(res.rel_rmse[0] - float(doc_rmse)) <= printed_to(doc_rmse) + 0.001
    assert np.all(ra < 0.5) and np.all(rs < 0.9)
    at_measured = render.render(scene)
    from render._metrics import relative_rmse

    rmse_measured = relative_rmse(np.asarray(at_measured), ref)
    assert abs(rmse_measured - float(doc_rmse_measured)) <= printed_to(doc_rmse_measured) + 0.001
    assert res.rel_rmse[0] < rmse_measured


# --- bad input -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_scene(milk16):
    return render.load_scene(milk16, dtype=F32)  # 16x16: the size the error messages name


def _write_exr(path, arr):
    arr = np.asarray(arr, np.float32)
    spec = oiio.ImageSpec(arr.shape[1], arr.shape[0], arr.shape[2], "float")
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), spec)
    out.write_image(arr)
    out.close()
    return str(path)


def test_target_of_the_wrong_size_names_both_sizes(small_scene, tmp_path):
    p = str(tmp_path / "t.png")
    write_image(p, np.full((12, 20, 3), 0.3, np.float32))
    with pytest.raises(fit.FitError, match=r"t\.png.*20x12.*16x16"):
        fit.fit_materials(small_scene, p, "milk")


def test_grey_target_is_refused(small_scene, tmp_path):
    p = _write_exr(tmp_path / "grey.exr", np.full((16, 16, 1), 0.3))
    with pytest.raises(fit.FitError, match=r"grey\.exr.*1 channel.*RGB"):
        fit.fit_materials(small_scene, p, "milk")


def test_all_black_target_is_refused(small_scene, tmp_path):
    p = str(tmp_path / "black.exr")
    write_image(p, np.zeros((16, 16, 3), np.float32))
    with pytest.raises(fit.FitError, match=r"black\.exr.*all black"):
        fit.fit_materials(small_scene, p, "milk")


def test_nan_pixels_are_refused(small_scene, tmp_path):
    a = np.full((16, 16, 3), 0.3, np.float32)
    a[3, 5, 1] = np.nan
    p = _write_exr(tmp_path / "nan.exr", a)
    with pytest.raises(fit.FitError, match=r"nan\.exr.*1 NaN or infinite.*x=5, y=3"):
        fit.fit_materials(small_scene, p, "milk")
    with pytest.raises(fit.FitError, match=r"target 0.*NaN"):
        fit.fit_materials(small_scene, a, "milk")


def test_negative_and_misshaped_arrays_are_refused(small_scene):
    with pytest.raises(fit.FitError, match="negative"):
        fit.fit_materials(small_scene, np.full((16, 16, 3), -0.1), "milk")
    with pytest.raises(fit.FitError, match=r"shape \(16, 16\)"):
        fit.fit_materials(small_scene, np.ones((16, 16)), "milk")


def test_missing_target_file_is_an_image_error(small_scene, tmp_path):
    with pytest.raises(ImageError, match="no such file"):
        fit.fit_materials(small_scene, str(tmp_path / "none.exr"), "milk")


def test_unknown_and_non_translucent_materials(small_scene):
    target = np.full((16, 16, 3), 0.3, np.float32)
    with pytest.raises(fit.FitError, match=r"unknown material 'mlk' \(did you mean 'milk'\?\).*milk"):
        fit.fit_materials(small_scene, target, "mlk")
    glass = render.load_scene(os.path.join(SCENES, "milk_in_glass_sphere.toml"), dtype=F32).with_camera(width=16, height=16)
    with pytest.raises(fit.FitError, match=r"'glass' is dielectric, not translucent.*translucent: milk"):
        fit.fit_materials(glass, target, ["milk", "glass"])
    with pytest.raises(fit.FitError, match="more than once"):
        fit.fit_materials(small_scene, target, ["milk", "milk"])
    with pytest.raises(fit.FitError, match="no material"):
        fit.fit_materials(small_scene, target, [])


def test_bad_masks_and_options(small_scene, tmp_path):
    target = np.full((16, 16, 3), 0.3, np.float32)
    with pytest.raises(fit.FitError, match=r"mask.*8x8.*16x16"):
        fit.fit_materials(small_scene, target, "milk", mask=np.ones((8, 8)))
    with pytest.raises(fit.FitError, match="selects no pixel"):
        fit.fit_materials(small_scene, target, "milk", mask=np.zeros((16, 16)))
    dark = target.copy()
    dark[:8] = 0
    mask = np.zeros((16, 16), bool)
    mask[:8] = True
    with pytest.raises(fit.FitError, match="black everywhere inside the mask"):
        fit.fit_materials(small_scene, dark, "milk", mask=mask)
    with pytest.raises(fit.FitError, match="unknown solver"):
        fit.fit_materials(small_scene, target, "milk", solver="adam")
    with pytest.raises(fit.FitError, match="use solver='bfgs'"):
        fit.fit_materials(small_scene, target, "milk", loss="huber")
    with pytest.raises(fit.FitError, match="multiple of 3"):
        fit.fit_materials(small_scene, target, "milk", schedule=["3", "1"])
    with pytest.raises(fit.FitError, match="bad schedule stage"):
        fit.fit_materials(small_scene, target, "milk", schedule=["x2"])
    with pytest.raises(fit.FitError, match="Unknown material preset 'skim'"):
        fit.fit_materials(small_scene, target, "milk", init="skim")
    with pytest.raises(fit.FitError, match="2 scenes for 1 targets"):
        fit.fit_materials([small_scene, small_scene], target, "milk")
    with pytest.raises(fit.FitError, match="resample must be a non-negative integer"):
        fit.fit_materials(small_scene, target, "milk", resample=-1)


def test_cli_bad_input_exits_2(milk16, tmp_path, capsys):
    p = str(tmp_path / "small.png")
    write_image(p, np.full((8, 8, 3), 0.3, np.float32))
    rc = cli_main(["fit", milk16, "--target", p, "--material", "milk", "-o", str(tmp_path / "f.toml")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "glassmilk fit: error:" in err and "8x8" in err and "16x16" in err
    rc = cli_main(["fit", milk16, "--target", p, "--material", "milk", "-o", str(tmp_path / "f.txt")])
    assert rc == 2 and ".toml" in capsys.readouterr().err
    rc = cli_main(["fit", milk16, "--target", p, "--material", "milk", "-o", str(tmp_path / "f.toml"), "--resample", "-1"])
    assert rc == 2 and "--resample must be >= 0" in capsys.readouterr().err


# --- the fitted TOML -------------------------------------------------------------------


def _fake_result(dtype="float64", **material):
    base = dict(name="milk", sigma_a=np.array([0.0013, 0.0021, 0.0133]), sigma_s=np.array([0.71, 1.2, 1.93]),
                sigma_a_err=np.full(3, 1e-5), sigma_s_err=np.full(3, 1e-3), g=np.zeros(3), ior=1.3,
                mm_per_unit=1.0, single_scattering=True, dtype=dtype)
    base.update(material)
    m = fit.MaterialFit(**base)
    z = np.zeros(0)
    return fit.FitResult(materials={m.name: m}, exposure=None, exposure_err=None, loss_history=np.ones(2),
                         history_stage=np.zeros(2, int), trial_losses=np.ones(1), success=True, result="", num_steps=1,
                         stages=(), covariance=np.eye(6), param_names=tuple("abcdef"), images=(), targets=(),
                         masks=(), rel_rmse=z, time_s=0.0, step_time_s=0.0, solver="lm", loss="l2")


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("extra", [{}, {"g": np.array([0.9, 0.85, 0.8]), "mm_per_unit": 10.0, "single_scattering": False}])
def test_fitted_toml_round_trip(dtype, extra, milk16):
    """The [materials.NAME] table pasted into the scene loads back (render.load_scene) to
    exactly the fitted values, in the scene's dtype."""
    res = _fake_result(dtype, **extra)
    text = fit.fitted_toml(res, source="x.toml")
    table = tomllib.loads(text)["materials"]["milk"]
    assert table["type"] == "translucent" and set(table) >= {"sigma_a", "sigma_s", "g", "ior"}
    assert ("mm_per_unit" in table) == ("mm_per_unit" in extra)
    assert ("single_scattering" in table) == ("single_scattering" in extra)
    data = _scene_text("milk_sphere", 16, 16)
    data["materials"]["milk"] = table
    dt = jnp.float64 if dtype == "float64" else jnp.float32
    scene = render.scene_from_dict(data, dtype=dt)
    p = scene.material_params("milk")
    m = res.materials["milk"]
    for key in ("sigma_a", "sigma_s", "g"):
        np.testing.assert_array_equal(np.asarray(p[key]), np.asarray(getattr(m, key), np.dtype(dtype)))
    assert float(p["ior"]) == float(np.asarray(m.ior, np.dtype(dtype)))
    assert float(p["mm_per_unit"]) == float(np.asarray(m.mm_per_unit, np.dtype(dtype)))
    assert scene.structure.material("milk").single_scattering == m.single_scattering
    if dtype == "float32":
        assert "ior = 1.3\n" in text  # not 1.2999999523162842


FAST_STEPS = 8


def test_fit_api_smoke(milk12, skim_target12):
    """A short fit (8 LM steps) from whole milk towards skim: the loss falls and never
    rises, the history has one entry per step plus the start, the standard errors are
    finite and positive, the final render and the fitted scene are returned."""
    scene = render.load_scene(milk12, dtype=F32)
    seen = []
    res = fit.fit_materials(scene, skim_target12, "milk", max_steps=FAST_STEPS, progress=lambda *a: seen.append(a))
    h = res.loss_history
    assert len(h) == res.num_steps + len(res.stages) and len(seen) == res.num_steps  # each solve records its start
    assert h[-1] < 0.5 * h[0]
    for k in range(len(res.stages)):  # within a solve LM keeps the best point: the loss never rises
        hk = h[res.history_stage == k]
        assert np.all(np.diff(hk) <= 1e-6 * hk[0]) and res.stages[k].num_steps <= FAST_STEPS
    m = res.materials["milk"]
    assert np.all(m.sigma_a_err > 0) and np.all(m.sigma_s_err > 0)
    # an infinite standard error (a direction whose Jacobian is noise only) is named as undetermined
    und = " ".join(d for _, d in res.undetermined_directions())
    for key, err in (("sigma_a", m.sigma_a_err), ("sigma_s", m.sigma_s_err)):
        for c, e in zip("RGB", err):
            assert np.isfinite(e) or f"milk {key} {c}" in und, (key, c, und)
    assert res.covariance.shape == (6, 6) and np.allclose(res.covariance, res.covariance.T)
    assert res.images[0].shape == (12, 12, 3) and np.all(np.isfinite(res.images[0]))
    np.testing.assert_allclose(np.asarray(res.scene.material_params("milk")["sigma_a"]), m.sigma_a, rtol=1e-6)
    assert "sigma_a" in res.summary() and res.as_dict()["num_steps"] == res.num_steps


def test_fast_recovery_from_a_noise_free_target(milk12):
    """The default run's recovery check (the configuration of the smoke test: nothing new
    is compiled). Target: the fit's own frozen render at the truth (skim milk; same key,
    BSSRDF sampling frozen at the start, whole milk, as the fit freezes it), so the
    residual is exactly zero at the truth and the only error left is float32 rounding of
    the residuals. Levenberg-Marquardt from whole milk must recover all six coefficients
    to 1e-4 relative (measured: 4e-7, the size of the reported standard errors, which at
    a zero residual measure that rounding), in at most 12 steps (measured 9). A wrong
    Jacobian slows LM but a wrong residual (render) moves the minimum: both fail here."""
    scene = render.load_scene(milk12, dtype=F32)
    truth = scene.with_frozen_sampling().with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)
    target = np.asarray(render.render(truth))
    res = fit.fit_materials(scene, target, "milk", resample=0, max_steps=30)
    m = res.materials["milk"]
    print(res.summary())
    np.testing.assert_allclose(m.sigma_a, SKIM.sigma_a, rtol=1e-4)
    np.testing.assert_allclose(m.sigma_s, SKIM.sigma_s, rtol=1e-4)
    assert res.success and res.num_steps <= 12, res.num_steps
    assert res.loss_history[-1] < 1e-9 * res.loss_history[0]


def test_masked_out_pixels_do_not_count(milk12, skim_target12):
    """With a mask, garbage outside it changes nothing: the fit equals the one on the
    clean target to the last bit (same compiled solve as the smoke test)."""
    scene = render.load_scene(milk12, dtype=F32)
    mask = np.zeros((12, 12), bool)
    mask[:, :7] = True
    dirty = skim_target12.copy()
    dirty[:, 7:] = 50.0
    a = fit.fit_materials(scene, skim_target12, "milk", mask=mask, max_steps=FAST_STEPS)
    b = fit.fit_materials(scene, dirty, "milk", mask=mask, max_steps=FAST_STEPS)
    np.testing.assert_array_equal(a.materials["milk"].sigma_a, b.materials["milk"].sigma_a)
    np.testing.assert_array_equal(a.loss_history, b.loss_history)
    full = fit.fit_materials(scene, skim_target12, "milk", max_steps=FAST_STEPS)
    assert not np.array_equal(full.materials["milk"].sigma_a, a.materials["milk"].sigma_a)


def test_exposure_per_target(milk12, skim_target12):
    """Two targets of the same scene, the second at half the light: with fit_exposure the
    two exposures differ by exactly that factor (each is the least-squares scale of the
    same model image onto its target) and the coefficients are shared."""
    scene = render.load_scene(milk12, dtype=F32)
    res = fit.fit_materials(scene, [skim_target12, 0.5 * skim_target12], "milk", fit_exposure=True,
                            max_steps=FAST_STEPS)
    e = res.exposure
    assert e.shape == (2,) and np.all(res.exposure_err > 0)
    np.testing.assert_allclose(e[1] / e[0], 0.5, rtol=1e-4)
    assert len(res.images) == 2 and res.param_names[:2] == ("log_exposure[0]", "log_exposure[1]")


@pytest.mark.slow
def test_bfgs_robust_loss_with_a_coarse_stage(milk12, skim_target12):
    """solver="bfgs" with the Huber loss and a two-stage schedule (1/2 resolution, then
    full): each stage is recorded with its size, the history is labelled by stage, the
    robust loss falls within the coarse stage, standard errors are finite. (Slow: two
    more compilations, about 45 s.)"""
    scene = render.load_scene(milk12, dtype=F32)
    res = fit.fit_materials(scene, skim_target12, "milk", solver="bfgs", loss="huber", schedule=["2:8", "1"],
                            max_steps=4)
    assert [(st.width, st.height, st.spp, st.round) for st in res.stages][:2] == [(6, 6, 8, 0), (12, 12, 4, 0)]
    # then the last stage again with the sampling re-frozen, rounds counted
    assert all((st.width, st.spp, st.round) == (12, 4, i + 1) for i, st in enumerate(res.stages[2:]))
    st = res.history_stage
    assert set(st.tolist()) == set(range(len(res.stages))) and np.all(np.diff(st) >= 0)
    h0 = res.loss_history[st == 0]
    assert h0[-1] < h0[0]
    assert res.num_steps == sum(s.num_steps for s in res.stages)
    assert np.all(np.isfinite(res.materials["milk"].sigma_s_err)) and res.loss == "huber"


def test_cli_fit_writes_a_loadable_toml_and_the_report(milk12, skim_target12, tmp_path, capsys):
    """`glassmilk fit` end to end (the configuration of the smoke test, so nothing new is
    compiled): prints the coefficients with errors, writes fitted.toml whose table loads
    back in the scene with the fitted values, and the report files."""
    target = str(tmp_path / "skim.exr")
    write_image(target, skim_target12)
    out, rep = str(tmp_path / "fitted.toml"), str(tmp_path / "report")
    rc = cli_main(["fit", milk12, "--target", target, "--material", "milk", "-o", out, "--report", rep, "-q",
                   "--max-steps", str(FAST_STEPS), "--spp", "4"])  # the scene's: the fitter does not choose
    text = capsys.readouterr().out
    assert rc == 0
    assert "sigma_a" in text and "+-" in text and "fit took" in text
    for name in ("side_by_side.png", "loss.png", "summary.json", "summary.txt", "fit_0.exr"):
        assert os.path.getsize(os.path.join(rep, name)) > 0
    with open(os.path.join(rep, "summary.json")) as f:
        summary = json.load(f)
    fitted = _read_toml(out)["materials"]["milk"]
    np.testing.assert_allclose(fitted["sigma_a"], summary["materials"]["milk"]["sigma_a"], rtol=1e-6)
    assert len(summary["loss_history"]) == summary["num_steps"] + len(summary["stages"])
    data = _read_toml(milk12)
    data["materials"]["milk"] = fitted
    scene = render.scene_from_dict(data, dtype=F32)
    np.testing.assert_array_equal(np.asarray(scene.material_params("milk")["sigma_s"]),
                                  np.asarray(fitted["sigma_s"], np.float32))
    assert read_image(os.path.join(rep, "fit_0.exr")).shape == (12, 12, 3)
