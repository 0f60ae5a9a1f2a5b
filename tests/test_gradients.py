"""Gradient checks of the whole render: forward (jax.jvp) and reverse (jax.grad) mode
against central finite differences, in float64, with the same key (common random numbers).

Two kinds of scene parameter behave differently under a fixed key:

* Parameters that enter no sampling decision (light radiance; the ior of glass with
  ``branching = "tree"``, where no Fresnel choice is drawn) make the fixed-key render a
  smooth function: AD must equal the same-key finite difference pixel by pixel.
* The translucent coefficients (sigma_a, sigma_s, g, ior of milk) also steer the BSSRDF
  sampling: radii and scattering distances are drawn from the current (detached)
  coefficients, sheet sec. 3.4 rule (a). AD then differentiates the estimator with the
  samples held fixed, which is the derivative of the EXPECTED image; the fixed-key render
  itself moves its samples and jumps (e.g. the real/virtual monopole choice), so its
  finite difference at tiny eps differs (by tens of per cent: the fixed-key render is a
  staircase whose steps have the wrong slope, compensated by rare jumps). These are
  checked in two parts: per key, AD equals the derivative of the render with its
  sampling frozen (the samples AD holds fixed), exactly; and over 24 keys the frozen
  render's same-key difference at a wide eps has the expectation of the ordinary
  render's, within 4 standard errors of the paired difference. With `Scene.with_frozen_sampling` (what the fitter
  uses) the samples no longer move, and the fixed-key render is smooth: then AD equals
  the same-key finite difference pixel by pixel, as for light radiance.

Step sizes follow optimistix tests/helpers.py: eps = sqrt(float64 eps) * scale for the
smooth checks.
"""

from __future__ import annotations

import os
import tomllib
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F64 = jnp.float64
EPS64 = float(np.finfo(np.float64).eps)
EPS = float(np.sqrt(EPS64))  # 1.5e-8
# How many ulps a float64 render's pixel may be off from the exact value of its own
# formula (sums over samples and bounces, transcendental functions): bounds the central
# difference's rounding, k eps64 |f| / step. 8 ulps at step 3.6e-8 is 5e-8 of the pixel's
# value, far below any error of the derivative itself (a physics mutant moves it by >= 1%).
ROUNDING_ULPS = 8


def _data(name):
    with open(os.path.join(SCENES, name + ".toml"), "rb") as f:
        return tomllib.load(f)


def _tiny(data, w=8, h=8, **settings):
    scene = render.scene_from_dict(data, dtype=F64, **settings)
    return scene.with_camera(width=w, height=h)


def _central(f, x, t, eps):
    return (f(x + eps * t) - f(x - eps * t)) / (2 * eps)


# Module-level jitted maps of (setter, scene, key, x): a setter is a plain module-level
# function (static, hashed by identity) placing the parameter vector x into the scene, so
# tests with the same scene structure share one compilation.


@eqx.filter_jit
def _value(setter, scene, key, x):
    return render.render(setter(scene, x), key)


@eqx.filter_jit
def _jvp(setter, scene, key, x, t):
    return jax.jvp(lambda x: render.render(setter(scene, x), key), (x,), (t,))


@eqx.filter_jit
def _grad(setter, scene, key, x, w):
    return jax.grad(lambda x: jnp.sum(w * render.render(setter(scene, x), key)))(x)


def _check_fwd_rev(setter, scene, key, x, t, *, rtol, atol_frac, key_weights=0, reverse=True, eps=None):
    """Compares jvp of the image w.r.t. x along t with the central difference per pixel,
    and grad of <w, image> (w fixed random weights) dotted with t with the difference of
    <w, image>. Tolerance: |AD - FD| <= rtol |FD| + atol_frac max|FD| + the central
    difference's own rounding, ROUNDING_ULPS eps64 |image| / step (a value rounded to k
    ulps moves the difference quotient by up to k eps64 |f| / step). Default step
    sqrt(eps64) * max(1, |x|)."""
    eps = EPS * max(1.0, float(jnp.max(jnp.abs(x)))) if eps is None else eps
    y, dy = _jvp(setter, scene, key, x, t)
    fd = _central(lambda x: _value(setter, scene, key, x), x, t, eps)
    dy, fd = np.asarray(dy), np.asarray(fd)
    assert np.all(np.isfinite(dy)) and np.all(np.isfinite(fd))
    scale = np.max(np.abs(fd))
    assert scale > 0, "the check needs a parameter the image depends on"
    err = np.abs(dy - fd)
    rounding = ROUNDING_ULPS * EPS64 * np.abs(np.asarray(y)) / eps
    bound = rtol * np.abs(fd) + atol_frac * scale + rounding
    assert np.all(err <= bound), f"jvp vs FD: worst excess {np.max(err - bound):.3g} (scale {scale:.3g})"
    if not reverse:
        return dy, fd
    w = jax.random.uniform(jax.random.key(key_weights), y.shape, F64)
    g = _grad(setter, scene, key, x, w)
    rev = float(jnp.dot(g, t))
    fd_s = float(np.sum(np.asarray(w) * fd))
    fwd_s = float(np.sum(np.asarray(w) * dy))
    assert abs(rev - fwd_s) <= 1e-9 * max(abs(fwd_s), 1e-300) + 1e-12, (rev, fwd_s)  # fwd and rev agree
    rounding_s = float(np.sum(np.asarray(w) * rounding))
    assert abs(rev - fd_s) <= rtol * abs(fd_s) + atol_frac * scale * w.size + rounding_s, (rev, fd_s)
    return dy, fd


# --- parameters outside every sampling decision: exact per pixel -------------------------


@pytest.mark.slow
def test_light_radiance_gradients_match_finite_differences():
    """milk_sphere: environment and sphere-light radiance (the image is linear in them,
    so FD is exact up to rounding): 1e-7 relative."""
    scene = _tiny(_data("milk_sphere"), spp=2, sss_samples=4, light_samples=1)
    x = jnp.concatenate([scene.environment.radiance, scene.sphere_lights.radiance[0]])
    for t in (jnp.array([1.0, 0, 0, 0, 0, 0]), jnp.array([0, 0, 0, 0, 1.0, 0]), jnp.ones(6)):
        _check_fwd_rev(_set_radiance, scene, jax.random.key(3), x, t, rtol=1e-7, atol_frac=1e-9)


def _set_radiance(scene, x):  # x = [environment RGB, lamp RGB]
    s = eqx.tree_at(lambda s: s.environment.radiance, scene, x[:3])
    return eqx.tree_at(lambda s: s.sphere_lights.radiance, s, x[None, 3:])


def _absorbing_glass_sphere(ior):
    return {
        "camera": {"eye": [0.0, 0.0, 4.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 35},
        "render": {"spp": 2, "max_depth": 2, "branching": "tree"},
        "lights": [{"type": "environment", "radiance": 1.0}],
        "materials": {"glass": {"type": "dielectric", "ior": ior, "absorption": [0.6, 0.3, 0.1]}},
        "shapes": [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "glass"}],
    }


def _set_glass_ior(scene, x):
    return scene.with_material("glass", ior=x[0])


@pytest.mark.parametrize("ior", [1.5, 1.02, 2.4])
def test_glass_ior_gradients_match_finite_differences(ior):
    """An absorbing glass sphere in a constant sky, full ray tree (no Fresnel choice is
    drawn, so nothing random depends on ior): ior moves the refracted paths and the
    Fresnel weights, never the silhouette. Ordinary (1.5), nearly index-matched (1.02)
    and strongly refracting (2.4). Tolerance 1e-5 relative + 1e-7 of the largest."""
    scene = _tiny(_absorbing_glass_sphere(ior))
    _check_fwd_rev(_set_glass_ior, scene, jax.random.key(5), jnp.array([ior], F64), jnp.ones(1), rtol=1e-5, atol_frac=1e-7)


def _glass_half_space(angle_lo, angle_hi, ior=1.5):
    """The camera inside a glass half-space (y < 0) looking up at angles from the
    surface normal between angle_lo and angle_hi degrees; the floor of the glass is a
    black plane, so a pixel shows the sky through the surface: L = F_t(theta) * sky."""
    mid = np.radians(0.5 * (angle_lo + angle_hi))
    look = [float(np.sin(mid)), -1.0 + float(np.cos(mid)), 0.0]
    return {
        "camera": {"eye": [0.0, -1.0, 0.0], "look_at": look, "up": [0.0, 0.0, 1.0],
                   "fov": float(angle_hi - angle_lo)},
        "render": {"spp": 2, "max_depth": 1, "branching": "tree"},
        "lights": [{"type": "environment", "radiance": 1.0}],
        "materials": {"glass": {"type": "dielectric", "ior": ior}, "floor": {"type": "diffuse", "albedo": 0.0}},
        "shapes": [
            {"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "glass"},
            {"type": "plane", "point": [0.0, -3.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "floor"},
        ],
    }


def test_glass_ior_gradient_near_the_critical_angle():
    """Just below the critical angle (41.8 deg for ior 1.5) F_t falls steeply to 0:
    rays between 37.5 and 41 deg (0.8 deg or more from it). The vertical fov spans the
    angle range; the corners of the square image reach a little further from the
    normal, still below 41.3 deg. Tolerance 1e-4 relative + 1e-6 of the largest (the
    curvature of F_t near the critical angle costs FD accuracy). Forward mode only: reverse
    mode is checked on the sphere (one compilation less)."""
    scene = _tiny(_glass_half_space(37.5, 40.5))
    dy, fd = _check_fwd_rev(_set_glass_ior, scene, jax.random.key(5), jnp.array([1.5], F64), jnp.ones(1),
                            rtol=1e-4, atol_frac=1e-6, reverse=False)
    assert np.all(np.abs(fd) > 0)  # every pixel transmits: the check is not vacuous


def test_glass_ior_gradient_is_zero_under_total_internal_reflection():
    """Beyond the critical angle every camera ray is reflected totally onto the black
    floor: the image and its derivative are exactly 0, and finite (no NaN from the
    sqrt of a negative cos_t^2)."""
    scene = _tiny(_glass_half_space(44.0, 50.0))
    x, key = jnp.array([1.5], F64), jax.random.key(5)
    y, dy = _jvp(_set_glass_ior, scene, key, x, jnp.ones(1))
    assert np.all(np.asarray(y) == 0)
    assert np.all(np.asarray(dy) == 0)


# --- translucent coefficients: AD is the derivative of the expected image ----------------

MILK_PARAMS = ("log_sigma_a", "log_sigma_s", "g", "ior")


def _milk_scene(sigma_a=None, sigma_s=None, g=None, ior=None, *, spp=2, sss=8, w=8):
    """milk_sphere at w x w pixels; max_depth 0: the camera path ends in the BSSRDF (no
    specular bounce to follow, one path per sample)."""
    data = _data("milk_sphere")
    m = data["materials"]["milk"]
    for k, v in (("sigma_a", sigma_a), ("sigma_s", sigma_s), ("g", g), ("ior", ior)):
        if v is not None:
            m[k] = v
    data["render"]["max_depth"] = 0
    return _tiny(data, w=w, h=w, spp=spp, sss_samples=sss, light_samples=1)


def _set_milk(scene, x):
    """x = [sigma_a (3), sigma_s (3), g, ior] of milk."""
    return scene.with_material("milk", sigma_a=x[0:3], sigma_s=x[3:6], g=x[6], ior=x[7])


def _milk_x(scene):
    p = scene.material_params("milk")
    return jnp.concatenate([p["sigma_a"], p["sigma_s"], p["g"][:1], p["ior"][None]])


# one compilation each for every milk test (same scene structure)
@eqx.filter_jit
def _milk_sum(scene, key, x):
    return jnp.sum(render.render(_set_milk(scene, x), key), axis=(0, 1))


@eqx.filter_jit
def _milk_sum_jac(scene, key, x):
    return jax.jacfwd(lambda x: jnp.sum(render.render(_set_milk(scene, x), key), axis=(0, 1)))(x)


@eqx.filter_jit
def _milk_sum_grad(scene, key, x, w):
    return jax.grad(lambda x: jnp.dot(w, jnp.sum(render.render(_set_milk(scene, x), key), axis=(0, 1))))(x)


# (name, scene arguments, reason it is an extreme)
MILK_POINTS = [
    ("wholemilk", {}),
    # reduced albedo 1 - 4e-6: sigma_a 1e-5 / mm
    ("albedo_near_1", {"sigma_a": [1e-5, 1e-5, 1e-5]}),
    # optically thin: sigma_t = 0.05 / mm in a 20 mm sphere (optical diameter 1)
    ("optically_thin", {"sigma_a": [0.002, 0.002, 0.002], "sigma_s": [0.05, 0.05, 0.05]}),
]


K_KEYS = 24
FD_EPS = 0.2
K_EXACT = 2  # keys on which AD is compared with the frozen render's small-step difference
EXACT_EPS = 1e-5


def _expected_jacobians(scene):
    """Jacobians of the image sum (3 channels) w.r.t. x = [log sigma_a (3), log sigma_s (3),
    g, ior], each (K, 3, 8):

    - `ad`: forward-mode AD (jax.jacfwd) of the ordinary render, for K_KEYS keys;
    - `fd`: same-key central differences of the ordinary render at eps = FD_EPS (its
      samples move with x);
    - `fz`: the same differences of the render with its sampling frozen at x0 (samples
      held fixed, reweighted by the profile at x), same keys and eps;
    - `fz_small`: the frozen render's central difference at eps = EXACT_EPS, for the
      first K_EXACT keys (the frozen render is smooth: this is its derivative)."""
    x0 = _milk_x(scene)
    frozen = scene.with_frozen_sampling()
    is_log = np.arange(8) < 6
    chain = np.where(is_log, np.asarray(x0), 1.0)  # d sigma / d log sigma = sigma

    def shifted(e):  # x0 moved by e in [log sigma_a, log sigma_s, g, ior]
        return jnp.asarray(np.where(is_log, np.asarray(x0) * np.exp(e), np.asarray(x0) + e))

    def central(sc, key, eps):
        cols = [(np.asarray(_milk_sum(sc, key, shifted(eps * np.eye(8)[i])))
                 - np.asarray(_milk_sum(sc, key, shifted(-eps * np.eye(8)[i])))) / (2 * eps) for i in range(8)]
        return np.stack(cols, axis=1)

    ad, fd, fz, fz_small = [], [], [], []
    for k in range(K_KEYS):
        key = jax.random.key(100 + k)
        ad.append(np.asarray(_milk_sum_jac(scene, key, x0)) * chain)
        fd.append(central(scene, key, FD_EPS))
        fz.append(central(frozen, key, FD_EPS))
        if k < K_EXACT:
            fz_small.append(central(frozen, key, EXACT_EPS))
    return np.array(ad), np.array(fd), np.array(fz), np.array(fz_small)


_CACHE: dict = {}


def _jacobians(name):
    if name not in _CACHE:
        with warnings.catch_warnings():  # the optically thin sphere is flagged (dipole not valid): intended
            warnings.filterwarnings("ignore", message=".*optically thin.*")
            _CACHE[name] = _expected_jacobians(_milk_scene(**dict(MILK_POINTS)[name]))
    return _CACHE[name]


def _assert_expected(name, ad, fd, fz, fz_small):
    """The claim "AD of the fixed-key render is the derivative of the expected image",
    split into two checks without allowances:

    1. Exact, per key: AD equals the derivative of the render with its sampling frozen at
       the current coefficients (the samples AD holds fixed), i.e. the frozen render's
       central difference at eps = 1e-5, to 1e-5 relative + 1e-7 of the largest entry.
       Any error of AD beyond that fails: a 10% error, a wrong sign, a missing term.
    2. In expectation: the frozen render stays unbiased when the coefficients move, so its
       same-key difference at eps = 0.2 has the expectation of the ordinary render's
       (whose samples move): |mean(fz - fd)| <= 4 SE of the paired difference over
       K = 24 keys. Both sides have the same O(eps^2) truncation in expectation, so no
       allowance is needed. Together: E[AD] = d E[image] / dx + O(eps^2 of the
       frozen function), the bias of the frozen estimator bounded by 4 SE.
    The power of check 2 (the smallest bias it detects, 4 SE relative to the derivative)
    is printed per entry; docs/testing.md lists it."""
    scale = np.max(np.abs(fz_small))
    k = fz_small.shape[0]
    err = np.abs(ad[:k] - fz_small)
    bound = 1e-5 * np.abs(fz_small) + 1e-7 * scale
    assert np.all(err <= bound), (
        f"{name}: AD differs from the frozen render's derivative at (key, channel, parameter) "
        f"{np.argwhere(err > bound).tolist()}:\nAD {ad[:k]}\nfrozen FD {fz_small}")
    d = fz - fd
    mean_d = d.mean(0)
    se = d.std(0, ddof=1) / np.sqrt(K_KEYS)
    mean_fd = fd.mean(0)
    power = 4 * se / np.maximum(np.abs(mean_fd), 1e-300)
    print(f"{name}: smallest detectable relative bias per (channel, parameter) {MILK_PARAMS}:\n{np.round(power, 3)}")
    assert np.all(se > 0)
    assert np.all(np.abs(mean_d) <= 4 * se), (
        f"{name}: the frozen render's expected difference departs from the ordinary one at (channel, "
        f"parameter) {np.argwhere(np.abs(mean_d) > 4 * se).tolist()}:\nfrozen {fz.mean(0)}\nordinary {mean_fd}\n"
        f"z {mean_d / se}")


@pytest.mark.parametrize("name", [p[0] for p in MILK_POINTS])
def test_milk_gradients_are_derivatives_of_the_expected_image(name):
    """log sigma_a and log sigma_s (per channel), g and ior of milk, at an ordinary point
    (whole milk), reduced albedo near 1 and an optically thin sphere: AD (jax.jacfwd of
    the image sum per channel) is the frozen-sample derivative exactly, and the frozen
    render is unbiased in expectation off its freezing point (`_assert_expected`)."""
    ad, fd, fz, fz_small = _jacobians(name)
    assert np.all(np.isfinite(ad))
    _assert_expected(name, ad, fd, fz, fz_small)


@pytest.mark.parametrize("name", [p[0] for p in MILK_POINTS])
def test_milk_gradients_with_frozen_sampling_match_same_key_differences(name):
    """With frozen sampling (`Scene.with_frozen_sampling`) the fixed-key render is a
    smooth function of the milk coefficients: per key and per pixel, jvp along log
    sigma_a, log sigma_s (all channels at once), g and ior equals the same-key central
    difference to 1e-5 relative + 1e-7 of the largest entry (step 1e-5: balances the
    O(eps^2) truncation against rounding, since the albedo-near-1 image depends on log
    sigma_a only at 1e-3 of its size), and
    reverse mode agrees with forward mode, at the ordinary point and both extremes."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*optically thin.*")
        scene = _milk_scene(**dict(MILK_POINTS)[name]).with_frozen_sampling()
    x0 = _milk_x(scene)
    x0 = jnp.concatenate([jnp.log(x0[:6]), x0[6:]])
    unit = jnp.eye(8, dtype=F64)
    for i, t in enumerate((unit[0] + unit[1] + unit[2], unit[3] + unit[4] + unit[5], unit[6], unit[7])):
        _check_fwd_rev(_set_milk_log, scene, jax.random.key(0), x0, t, rtol=1e-5, atol_frac=1e-7, reverse=i == 0,
                       eps=1e-5)


def _set_milk_log(scene, x):
    """x = [log sigma_a (3), log sigma_s (3), g, ior] of milk."""
    return scene.with_material("milk", sigma_a=jnp.exp(x[0:3]), sigma_s=jnp.exp(x[3:6]), g=x[6], ior=x[7])


def test_frozen_sampling_at_the_current_values_changes_nothing():
    """Frozen at the material's own coefficients, the samples are the ones the render
    draws anyway: the image is bit-identical."""
    scene = _milk_scene()
    key = jax.random.key(2)
    np.testing.assert_array_equal(np.asarray(_value(_set_milk, scene, key, _milk_x(scene))),
                                  np.asarray(_value(_set_milk, scene.with_frozen_sampling(), key, _milk_x(scene))))


def test_frozen_sampling_elsewhere_is_unbiased():
    """Sampling frozen at coefficients 2x off (sigma_a and sigma_s doubled, g 0.3, ior
    1.2) draws other samples but stays unbiased: the mean image over 8 keys agrees with
    the unfrozen one within 4 standard errors of the paired difference, per channel of
    the image sum; and it is a different estimate (not the same samples)."""
    scene = _milk_scene(spp=4, sss=8)
    x = _milk_x(scene)
    off = _set_milk(scene, jnp.concatenate([2 * x[:6], jnp.array([0.3, 1.2], F64)])).with_frozen_sampling()
    off = eqx.tree_at(lambda s: s.translucent, off, scene.translucent)  # the coefficients back, sampling stays off
    d = []
    for k in range(8):
        key = jax.random.key(40 + k)
        a = np.asarray(_milk_sum(scene, key, x))
        b = np.asarray(_milk_sum(off, key, x))
        d.append(b - a)
    d = np.array(d)
    se = d.std(0, ddof=1) / np.sqrt(len(d))
    assert np.all(se > 0)
    assert np.all(np.abs(d.mean(0)) <= 4 * se), (d.mean(0), se)


def test_unfrozen_fixed_key_render_is_not_smooth_in_sigma_a():
    """Why fits freeze the sampling: without it the samples move with sigma_a and the
    same-key difference quotient at a tiny step disagrees with AD (the derivative of the
    expected image) by more than 1%. If this starts passing, sampling no longer depends
    on the coefficients and the docs of `with_frozen_sampling` are out of date."""
    scene = _milk_scene()
    x0, key = _milk_x(scene), jax.random.key(0)
    t = jnp.zeros(8, F64).at[0:3].set(x0[0:3])
    _, dy = _jvp(_set_milk, scene, key, x0, t)
    fd = _central(lambda x: _value(_set_milk, scene, key, x), x0, t, 1e-6)
    rel = abs(float(jnp.sum(dy)) - float(jnp.sum(fd))) / abs(float(jnp.sum(fd)))
    assert rel > 0.01, rel


# --- finite gradients wherever the value is finite --------------------------------------

EXTREMES = [
    # (label, milk overrides)
    ("sigma_a_1e-9", {"sigma_a": [1e-9, 1e-9, 1e-9]}),
    ("sigma_a_0", {"sigma_a": [0.0, 0.0, 0.0]}),
    ("thin_sigma_s_1e-4", {"sigma_a": [1e-3, 1e-3, 1e-3], "sigma_s": [1e-4, 1e-4, 1e-4]}),
    ("forward_g_0.95", {"g": 0.95}),
    ("backward_g_-0.9", {"g": -0.9}),
    ("index_matched_ior_1", {"ior": 1.0}),
    ("ior_1_plus_1e-9", {"ior": 1.0 + 1e-9}),
    ("dense_sigma_s_1e3", {"sigma_s": [1e3, 1e3, 1e3]}),
]


@pytest.mark.parametrize("label,over", EXTREMES, ids=[e[0] for e in EXTREMES])
def test_gradient_is_finite_wherever_the_value_is(label, over):
    """Forward-mode derivatives (jacfwd) w.r.t. sigma_a, sigma_s, g and ior of milk are
    finite at extreme values where the image is finite (checked on the channel sums: one
    NaN or infinite pixel derivative makes its sum non-finite)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*optically thin.*")
        scene = _milk_scene(**over)
    x0, key = _milk_x(scene), jax.random.key(1)
    y = _milk_sum(scene, key, x0)
    J = _milk_sum_jac(scene, key, x0)
    assert np.all(np.isfinite(np.asarray(y)))
    bad = np.argwhere(~np.isfinite(np.asarray(J)))
    assert bad.size == 0, f"{label}: non-finite jvp at (channel, param) {bad.tolist()}"


@pytest.mark.slow
def test_reverse_gradient_is_finite_wherever_the_value_is():
    """The same extremes in reverse mode (jax.grad of a weighted channel sum); it also
    equals the forward Jacobian contracted with the weights, to 1e-9."""
    w = jnp.array([0.3, 0.5, 0.2], F64)
    for label, over in EXTREMES:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*optically thin.*")
            scene = _milk_scene(**over)
        x0, key = _milk_x(scene), jax.random.key(1)
        g = np.asarray(_milk_sum_grad(scene, key, x0, w))
        assert np.all(np.isfinite(g)), f"{label}: non-finite grad {g}"
        J = np.asarray(_milk_sum_jac(scene, key, x0))
        np.testing.assert_allclose(g, np.asarray(w) @ J, rtol=1e-9, atol=1e-12 * np.max(np.abs(g)), err_msg=label)
