"""Next-event estimation to sphere lights and the environment from inside random-walk
media (render/_random_walk.py `_nee`, `exclusion`): the image with it (`walk_nee = true`)
and without it (the paths find those lights by themselves) must be the same in
expectation, with bounds from the spread over independent keys of both renders; its
noise must be lower; against Mitsuba 3's volumetric path tracer; its gradients against
same-key finite differences."""

from __future__ import annotations

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from test_random_walk import _jvp, _value  # the same log-coefficient parameterisation

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32, F64 = jnp.float32, jnp.float64


def _medium(sigma_a, sigma_s, *, g=0.0, ior=1.3):
    return {"type": "translucent", "sigma_a": sigma_a, "sigma_s": sigma_s, "g": g, "ior": ior,
            "model": "random_walk"}


MILKY = _medium([0.05, 0.1, 0.2], [1.5, 2.0, 2.5], g=0.3)  # per scene unit: optical radius 1.5-2.5
BALL = [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "m"}]


def _scene(shapes, *, nee, medium=MILKY, light_radius=0.3, light_center=(2.0, 2.5, 2.0), radiance=20.0, env=0.3,
           materials=None, eye=(0.0, 0.0, 5.0), look_at=(0.0, 0.0, 0.0), fov=28.0, size=6, spp=64,
           dtype=F32, **settings):
    """One sphere light and a uniform environment (radiance and size are numbers: the
    cases of a test share one compiled program per value of `nee`)."""
    d = {"camera": {"eye": list(eye), "look_at": list(look_at), "up": [0.0, 1.0, 0.0], "fov": fov,
                    "width": size, "height": size},
         "render": {"chunk_size": 4096, "spp": spp, "walk_nee": nee, **settings},
         "lights": [{"type": "environment", "radiance": env},
                    {"type": "sphere", "center": list(light_center), "radius": light_radius, "radiance": radiance}],
         "materials": {"m": medium, **(materials or {})},
         "shapes": shapes}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", render.DipoleValidityWarning)
        return render.scene_from_dict(d, dtype=dtype)


@eqx.filter_jit
def _render(scene, key):
    return render.render(scene, key)


def _keys(scene, keys):
    return np.stack([np.asarray(_render(scene, jax.random.key(k)), np.float64) for k in keys])


def _agree(on, off, k=4.5):
    """z per channel of the difference of the image means (on (K1, H, W, 3), off (K2, ...)),
    its standard error from the spread of the per-key means of each side."""
    a, b = on.mean(axis=(1, 2)), off.mean(axis=(1, 2))
    se = np.sqrt(a.var(axis=0, ddof=1) / len(a) + b.var(axis=0, ddof=1) / len(b))
    z = (a.mean(0) - b.mean(0)) / se
    return z, a.mean(0), b.mean(0), se


def _pixel_se(imgs):
    return imgs.std(axis=0, ddof=1) / np.sqrt(len(imgs))


# -- the same image with and without ----------------------------------------------------------

# (light radius, environment radiance): a small light with the sky, a medium one without
CASES = [(0.25, 0.3), (0.9, 0.0)]


@pytest.mark.parametrize("light_radius, env", CASES)
def test_sphere_light_and_environment_nee_is_the_same_image_in_expectation(light_radius, env):
    on = _keys(_scene(BALL, nee=True, light_radius=light_radius, env=env, radiance=20.0 * 0.25 / light_radius),
               range(0, 4))
    off = _keys(_scene(BALL, nee=False, light_radius=light_radius, env=env, radiance=20.0 * 0.25 / light_radius),
                range(100, 164))
    z, m_on, m_off, se = _agree(on, off)
    print(f"light {light_radius}, env {env}: on {m_on} off {m_off} +- {se}, z {z}")
    # the noise drops: per-pixel standard error of one render with NEE against without,
    # over the pixels of the ball (the mean over keys of each side's per-pixel variance)
    ball = np.zeros(on.shape[1:3], bool)
    ball[1:-1, 1:-1] = True
    ratio = np.sqrt(np.mean(off.var(axis=0, ddof=1)[ball]) / np.mean(on.var(axis=0, ddof=1)[ball]))
    print(f"per-pixel noise without / with NEE: {ratio:.2f}")
    assert np.all(np.abs(z) < 4.5), (z, m_on, m_off)
    # not vacuous: resolves an 11 % error of the image with the sky, 30 % of the light alone
    # (the paths without NEE find the medium-sized light rarely: their noise sets these)
    assert np.all(se < (0.025 if env else 0.07) * m_on), (m_on, se)
    assert ratio > (2.0 if env == 0 else 1.5), ratio


def test_furnace_with_nee_is_the_environment_within_noise():
    # a non-absorbing chromatic medium under a uniform sky (the light off): with NEE
    # every pixel is the sky's radiance in expectation (energy conservation of the
    # estimate and its exclusion together; same compiled program as above)
    scene = _scene(BALL, nee=True, medium=_medium(0.0, [1.0, 2.0, 4.0], g=[0.0, 0.5, -0.3]), radiance=0.0, env=0.5,
                   light_center=(50.0, 50.0, 50.0))  # the dark light far away: 3e-6 of the sky
    imgs = _keys(scene, range(30, 38))
    px = imgs.reshape(-1, 3)  # every pixel has the same expectation: independent samples of it
    mean, se = px.mean(0), px.std(0, ddof=1) / np.sqrt(len(px))
    print(f"furnace with NEE: {mean} +- {se}")
    assert np.all(np.abs(mean - 0.5) < 4.5 * se), (mean, se)
    assert np.all(se < 0.007)  # resolves a 6 % loss or gain of energy


def test_the_switch_is_validated():
    with pytest.raises(render.SceneError, match=r"^t.toml: \[render\] walk_nee must be true or false, got"):
        render.scene_from_dict({"camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]},
                                "render": {"walk_nee": "yes"}, "materials": {"m": MILKY}, "shapes": BALL},
                               source="t.toml")
    s = _scene(BALL, nee=True)
    assert s.settings.walk_nee and not s.with_settings(walk_nee=False).settings.walk_nee
    with pytest.raises(render.SceneError, match=r"walk_nee must be true or false"):
        s.with_settings(walk_nee=1)


@pytest.mark.slow
def test_plane_bounded_medium_nee_is_the_same_image_in_expectation():
    """A half-space of the medium under the light and the sky (hemisphere sampling of
    the environment, the whole light sampled)."""
    plane = [{"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "m"}]
    kw = dict(eye=(0.0, 3.0, 4.0), fov=30.0, light_radius=0.5, light_center=(1.5, 2.0, 0.0), radiance=8.0)
    on = _keys(_scene(plane, nee=True, **kw), range(0, 8))
    off = _keys(_scene(plane, nee=False, **kw), range(100, 228))
    z, m_on, m_off, se = _agree(on, off)
    print(f"half-space: on {m_on} off {m_off} +- {se}, z {z}")
    assert np.all(np.abs(z) < 4.5), (z, m_on, m_off)
    assert np.all(se < 0.03 * m_on), (m_on, se)  # resolves a 14 % error (not vacuous)
    ratio = np.sqrt(np.mean(off.var(axis=0, ddof=1)) / np.mean(on.var(axis=0, ddof=1)))
    print(f"per-pixel noise without / with NEE: {ratio:.2f}")
    assert ratio > 1.5


@pytest.mark.slow
def test_light_behind_glass_matched_and_diffuse_spheres_agree():
    """Between the ball and the light: a glass sphere (ior 1.5: the shadow ray stops,
    the paths through it count), an index-matched sphere (ior 1, no absorption: the
    shadow ray passes, the paths through it must not count twice) and a diffuse sphere.
    With and without NEE the same image in expectation."""
    shapes = BALL + [
        {"type": "sphere", "center": [0.9, 1.2, 0.9], "radius": 0.45, "material": "glass"},
        {"type": "sphere", "center": [1.25, 0.3, 1.0], "radius": 0.4, "material": "matched"},
        {"type": "sphere", "center": [0.2, 1.4, 1.3], "radius": 0.3, "material": "white"},
    ]
    mats = {"glass": {"type": "dielectric", "ior": 1.5}, "matched": {"type": "dielectric", "ior": 1.0},
            "white": {"type": "diffuse", "albedo": 0.8}}
    kw = dict(materials=mats, light_radius=0.6, radiance=10.0, env=0.2)
    on = _keys(_scene(shapes, nee=True, **kw), range(0, 8))
    off = _keys(_scene(shapes, nee=False, **kw), range(100, 228))
    z, m_on, m_off, se = _agree(on, off)
    print(f"occluders: on {m_on} off {m_off} +- {se}, z {z}")
    assert np.all(np.abs(z) < 4.5), (z, m_on, m_off)
    assert np.all(se < 0.03 * m_on), (m_on, se)  # resolves a 14 % error (not vacuous)


# -- against Mitsuba 3 ----------------------------------------------------------------------


@pytest.mark.slow
def test_milk_sphere_with_nee_matches_mitsuba_volumetric_reference():
    """milk_sphere, random walk with NEE, against Mitsuba 3's volpathmis (8x8 blocks,
    rendered at 1/8 resolution): mean within 1 %, block RMSE at the noise of the two
    renders (ours from two independent keys, Mitsuba's 0.86 % from its notes), mean
    within 1 % or 4 standard errors of our mean, whichever is larger. At 64 spp
    (GLASSMILK_RW_NEE_SPP) about 10 min on 2 loaded cores."""
    from render._image_io import read_image

    ref = np.asarray(read_image(os.path.join(HERE, "data", "milk_sphere_volpath_x8.exr")), np.float64)
    spp = int(os.environ.get("GLASSMILK_RW_NEE_SPP", "64"))
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=F32, sss_model="random_walk",
                              spp=spp, chunk_size=16).with_camera(width=24, height=24).with_settings(walk_nee=True)
    assert scene.settings.walk_nee
    a = np.asarray(_render(scene, jax.random.key(11)), np.float64)
    b = np.asarray(_render(scene, jax.random.key(12)), np.float64)
    ours = 0.5 * (a + b)
    noise_ours = np.sqrt(np.mean((a - b) ** 2)) / 2
    noise_ref = 0.0086 * np.mean(ref)
    rmse = np.sqrt(np.mean((ours - ref) ** 2))
    rel_mean = np.mean(ours) / np.mean(ref) - 1
    d = np.mean(a - b, axis=-1)  # per pixel (pixels independent, channels not)
    se_mean = np.std(d) / 2 / np.sqrt(d.size) / np.mean(ref)  # of our image mean
    print(f"spp {spp}: mean {rel_mean:+.4f} +- {se_mean:.4f}, rmse {rmse / np.mean(ref):.4f}, "
          f"noise ours {noise_ours / np.mean(ref):.4f}, ref {noise_ref / np.mean(ref):.4f}")
    assert rmse < 1.25 * np.hypot(noise_ours, noise_ref)
    assert abs(rel_mean) < max(0.01, 4 * se_mean)


# -- gradients ----------------------------------------------------------------------------


@pytest.mark.slow
def test_frozen_sampling_gradients_with_nee_match_same_key_differences():
    """With frozen sampling and NEE the fixed-key render is still a smooth function of
    sigma_a, sigma_s and g: the jvp equals the same-key central difference per pixel.
    (tests/test_random_walk.py's gradient test, in the default run, has a sphere light
    and the sky and so runs with NEE too; this one adds a larger light at 4x4, about
    3 min on 2 loaded cores.)"""
    scene = _scene(BALL, nee=True, size=4, spp=2, dtype=F64, light_radius=0.6, walk_events=256)
    scene = scene.with_frozen_sampling()
    x0 = jnp.asarray(np.r_[np.log([0.05, 0.1, 0.2]), np.log([1.5, 2.0, 2.5]), 0.3], F64)
    key = jax.random.key(0)
    unit = jnp.eye(7, dtype=F64)
    eps = 1e-5
    for t in (unit[0] + unit[1] + unit[2], unit[3] + unit[4] + unit[5], unit[6]):
        _, dy = _jvp(scene, key, x0, t)
        fd = (_value(scene, key, x0 + eps * t) - _value(scene, key, x0 - eps * t)) / (2 * eps)
        dy, fd = np.asarray(dy), np.asarray(fd)
        scale = np.max(np.abs(fd))
        assert scale > 0 and np.all(np.isfinite(dy))
        assert np.all(np.abs(dy - fd) <= 1e-5 * np.abs(fd) + 1e-7 * scale), np.max(np.abs(dy - fd)) / scale


@pytest.mark.slow  # two more compiled programs (path transport), ~2 min on 2 cores
def test_nee_under_path_transport_is_the_same_image_in_expectation():
    """Path transport honours the exclusion flag (render/_path.py `_walk`: a walked
    segment whose light or sky NEE counted adds nothing when it arrives): with NEE on
    and off, the same image in expectation, on a diffuse floor (whose BSDF-sampled paths
    into the medium and out again go through the walk as well)."""
    floor = [{"type": "plane", "point": [0.0, -1.01, 0.0], "normal": [0.0, 1.0, 0.0], "material": "floor"}]
    kw = dict(materials={"floor": {"type": "diffuse", "albedo": [0.6, 0.6, 0.6]}}, transport="path", max_depth=6,
              light_radius=0.25, env=0.3, radiance=20.0, eye=(0.0, 0.5, 5.0))
    on = _keys(_scene(BALL + floor, nee=True, **kw), range(0, 8))
    off = _keys(_scene(BALL + floor, nee=False, **kw), range(100, 164))
    z, m_on, m_off, se = _agree(on, off)
    print(f"path transport: on {m_on} off {m_off} +- {se}, z {z}")
    assert np.all(np.abs(z) < 4.5), (z, m_on, m_off)
    assert np.all(se < 0.03 * m_on), (m_on, se)
