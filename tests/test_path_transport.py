"""Path-traced diffuse surfaces (transport = "path") against closed forms: a furnace, a
closed room (the interreflection series truncated at max_depth), a glass slab's
transmitted light (caustic energy), an index-matched solid; MIS against its two
strategies alone; Whitted transport unchanged."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render
from render._integrator import COMPONENTS

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")


def _mean_and_se(img):
    """Image mean and its standard error, for images whose pixels are independent
    estimates of one value (the scenes below are uniform over the view)."""
    v = np.asarray(img, np.float64).reshape(-1, img.shape[-1])
    return v.mean(axis=0), v.std(axis=0, ddof=1) / np.sqrt(v.shape[0])


def _assert_close(img, expected, z=4.5, what=""):
    m, se = _mean_and_se(img)
    assert np.all(se > 0) or np.allclose(m, expected, rtol=1e-9), (what, m, se)
    zs = np.abs(m - expected) / np.where(se > 0, se, 1.0)
    assert np.all(zs < z), f"{what}: mean {m}, expected {expected}, standard error {se}, z = {zs}"


# -- settings ----------------------------------------------------------------------------
def _furnace(albedo=(0.8, 0.5, 0.2), env=(1.0, 0.5, 2.0), size=4):
    return {"camera": {"eye": [0, 0, 4], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 8, "width": size, "height": size},
            "render": {"spp": 4, "light_samples": 2},
            "lights": [{"type": "environment", "radiance": list(env)}],
            "materials": {"d": {"type": "diffuse", "albedo": list(albedo)}},
            "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "d"}]}


def test_transport_is_validated(tmp_path):
    scene = render.scene_from_dict(_furnace())
    assert scene.settings.transport == "whitted" and scene.settings.mis == "power"
    assert render.scene_from_dict(_furnace(), transport="path").settings.transport == "path"
    path = tmp_path / "s.toml"
    path.write_text('[camera]\neye = [0, 0, 4]\nlook_at = [0, 0, 0]\nup = [0, 1, 0]\n[render]\ntransport = "paths"\n')
    with pytest.raises(render.SceneError) as e:
        render.load_scene(path)
    msg = str(e.value)
    assert str(path) in msg and "[render]" in msg and "transport" in msg and "'whitted', 'path'" in msg
    assert "did you mean 'path'" in msg
    assert render.load_scene(path, transport="path").settings.transport == "path"  # the override wins
    with pytest.raises(render.SceneError, match=r"mis must be one of 'power', 'balance', 'nee', 'bsdf'"):
        render.scene_from_dict(_furnace(), transport="path", mis="veach")
    with pytest.raises(render.SceneError, match=r'needs branching = "random"'):
        render.scene_from_dict(_furnace(), transport="path", branching="tree")
    with pytest.raises(render.SceneError, match="transport must be one of"):
        scene.with_settings(transport=1)


# -- Whitted transport is unchanged ------------------------------------------------------
@pytest.mark.parametrize("name", ["glass_sphere", pytest.param("milk_sphere", marks=pytest.mark.slow)])
def test_whitted_is_the_default_bit_for_bit(name):
    """transport omitted and transport = "whitted" give the same image, bit for bit (the
    Whitted image itself is checked against Mitsuba's Whitted reference by
    test_render_forward.py::test_glass_sphere_matches_mitsuba_reference)."""
    kw = dict(spp=2, sss_samples=2, dtype=jnp.float32)
    a = render.load_scene(os.path.join(SCENES, name + ".toml"), **kw).with_camera(width=12, height=10)
    b = render.load_scene(os.path.join(SCENES, name + ".toml"), transport="whitted", **kw).with_camera(width=12, height=10)
    assert a.settings == b.settings
    ia, ib = np.asarray(render.render(a)), np.asarray(render.render(b))
    assert ia.mean() > 0 and np.array_equal(ia, ib)


# -- furnace -----------------------------------------------------------------------------
@pytest.mark.parametrize("mis", ["power", pytest.param("bsdf", marks=pytest.mark.slow),
                                 pytest.param("nee", marks=pytest.mark.slow)])
def test_furnace_convex_diffuse_sphere(mis):
    """A convex diffuse sphere of albedo a under a uniform environment L: every bounce
    sees only the environment, so its radiance is a L at every max_depth, whatever the
    strategy (the two strategies' weights, with two light samples against one BSDF
    sample, must add up to 1: a L exactly)."""
    albedo, env = np.array([0.8, 0.5, 0.2]), np.array([1.0, 0.5, 2.0])
    scene = render.scene_from_dict(_furnace(tuple(albedo), tuple(env)), transport="path", mis=mis, max_depth=5)
    img = np.asarray(render.render(scene))[1:3, 1:3]  # the sphere covers the centre pixels
    np.testing.assert_allclose(img, np.broadcast_to(albedo * env, img.shape), rtol=1e-9)


# -- a closed room: the interreflection series -------------------------------------------
def _room(a, r, Le, **render_kw):
    return render.scene_from_dict(
        {"camera": {"eye": [0, 0, 0.85], "look_at": [0, 0, 1], "up": [0, 1, 0], "fov": 30, "width": 8, "height": 8},
         "render": {"spp": 1024, "light_samples": 2, **render_kw},
         "lights": [{"type": "sphere", "center": [0, 0, 0], "radius": r, "radiance": Le}],
         "materials": {"wall": {"type": "diffuse", "albedo": a}},
         "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "wall"}]})


@pytest.mark.parametrize("max_depth, mis", [(1, "power"), pytest.param(0, "power", marks=pytest.mark.slow),
                                            pytest.param(8, "balance", marks=pytest.mark.slow),
                                            pytest.param(4, "bsdf", marks=pytest.mark.slow)])
def test_closed_room_is_the_truncated_interreflection_series(max_depth, mis):
    """Inside a diffuse sphere of radius 1 and albedo a, with a sphere light of radius r
    and radiance L_e at its centre: every wall point sees the light in a cone about its
    normal that holds s^2 = (r / 1)^2 of the cosine-weighted hemisphere, and the wall
    elsewhere. The wall's radiance is uniform: bounce k adds a L_e s^2 (a (1 - s^2))^k,
    and a diffuse vertex after max_depth bounces is the last, so
        L = a L_e s^2 sum_{k=0}^{max_depth} (a (1 - s^2))^k."""
    a, r, Le = 0.6, 0.7, 2.0  # a large light: both strategies carry weight
    img = np.asarray(render.render(_room(a, r, Le, transport="path", mis=mis, max_depth=max_depth)))
    s2 = r * r
    expected = a * Le * s2 * sum((a * (1 - s2)) ** k for k in range(max_depth + 1))
    _assert_close(img, expected, what=f"max_depth {max_depth}")
    if max_depth == 1:
        # the last term of the series is resolved: one bounce fewer is a different image
        fewer = a * Le * s2 * sum((a * (1 - s2)) ** k for k in range(max_depth))
        m, se = _mean_and_se(img)
        assert np.all(np.abs(m - fewer) > 5 * se)


@pytest.mark.slow
def test_closed_room_derivative_in_the_albedo():
    """Forward-mode derivative of the path-traced room with respect to the wall's albedo
    against the derivative of the truncated series, L_e s^2 sum_k (k + 1) (a (1 - s^2))^k,
    per pixel estimates averaged, within 4.5 standard errors."""
    a, r, Le, N = 0.6, 0.3, 2.0, 4
    scene = _room(a, r, Le, transport="path", max_depth=N)

    def image(albedo):
        return render.render(scene.with_material("wall", albedo=albedo))

    _, tangent = jax.jvp(image, (jnp.asarray(a),), (jnp.asarray(1.0),))
    c = a * (1 - r * r)
    expected = Le * r * r * sum((k + 1) * c**k for k in range(N + 1))
    _assert_close(np.asarray(tangent), expected, what="dL/da")


# -- MIS: the strategies agree -----------------------------------------------------------
def _mis_scene(mis):
    return render.scene_from_dict(
        {"camera": {"eye": [0, 1.5, 4], "look_at": [0, 0.4, 0], "up": [0, 1, 0], "fov": 35, "width": 12, "height": 12},
         "render": {"spp": 64, "light_samples": 2, "transport": "path", "mis": mis, "max_depth": 3},
         "lights": [{"type": "sphere", "center": [1.0, 2.5, 0.5], "radius": 0.8, "radiance": [3.0, 2.5, 2.0]},
                    {"type": "environment", "radiance": [0.2, 0.3, 0.4]},
                    {"type": "point", "position": [-1.5, 2.0, 1.0], "intensity": 1.0}],
         "materials": {"floor": {"type": "diffuse", "albedo": 0.7}, "ball": {"type": "diffuse", "albedo": [0.8, 0.3, 0.2]}},
         "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                    {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "material": "ball"}]})


def _blocks(img, b=4):
    H, W, C = img.shape
    return img.reshape(H // b, b, W // b, b, C).mean(axis=(1, 3))


def _estimate(mis):
    """Mean of two renders with different seeds and the variance of its 4x4 block means,
    from their difference."""
    scene = _mis_scene(mis)
    x, y = (np.asarray(render.render(scene, jax.random.key(seed)), np.float64) for seed in (1, 2))
    return _blocks((x + y) / 2), _blocks((x - y) ** 2 / 4) / 16  # var of the mean of 2 per pixel


@pytest.mark.parametrize("pair", [("power", "nee"), pytest.param(("bsdf", "nee"), marks=pytest.mark.slow),
                                  pytest.param(("balance", "bsdf"), marks=pytest.mark.slow)])
def test_mis_and_single_strategies_agree(pair):
    """Light sampling alone, BSDF sampling alone and their MIS combinations estimate the
    same image (two bounces of light from a sphere light, an environment and a point
    light): every 4x4 block agrees within 5 standard errors (from each side's noise),
    and the image means within 4."""
    (ma, va), (mb, vb) = (_estimate(m) for m in pair)
    z = np.abs(ma - mb) / np.sqrt(va + vb)
    assert np.max(z) < 5, (pair, np.max(z))
    nb = ma.shape[0] * ma.shape[1]
    mean_z = np.abs(ma.mean((0, 1)) - mb.mean((0, 1))) / (np.sqrt(va.sum((0, 1)) + vb.sum((0, 1))) / nb)
    assert np.all(mean_z < 4), (pair, mean_z)
    assert ma.mean() > 0.05


# -- caustic energy: light through a glass slab ------------------------------------------
A_SLAB, N_SLAB, SIN_LIGHT = 0.5, 1.5, 0.6


def _slab(max_depth, glass=True, spp=256):
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}]
    if glass:
        shapes.append({"type": "cylinder", "base": [0, 0.5, 0], "axis": [0, 1, 0], "radius": 100, "height": 0.1,
                       "material": "glass"})
    return render.scene_from_dict(
        {"camera": {"eye": [0, 0.3, 0], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": 20, "width": 16, "height": 16},
         "render": {"spp": spp, "max_depth": max_depth, "transport": "path"},
         "lights": [{"type": "sphere", "center": [0, 50, 0], "radius": 50 * SIN_LIGHT, "radiance": 1.0}],
         "materials": {"floor": {"type": "diffuse", "albedo": A_SLAB}, "glass": {"type": "dielectric", "ior": N_SLAB}},
         "shapes": shapes})


def _slab_closed_form():
    """Radiance of the floor under a thin, wide glass slab (parallel faces) lit by a
    sphere light straight above it (subtending a cone of cos mu_l): with F(mu) the
    unpolarised Fresnel reflectance of one face (the same inside and out),
    * max_depth = 3 (diffuse bounce, two refractions): L_3 = a / pi * 2 pi L_e
      int_{mu_l}^1 (1 - F)^2 mu dmu;
    * max_depth -> inf: the slab transmits (1 - F)^2 sum F^2k = (1 - F) / (1 + F) and
      reflects 2 F / (1 + F) (its cosine-weighted mean over the hemisphere rho), and the
      floor sees its own light in the slab: L = a / pi E_t / (1 - a rho)."""
    mu = np.linspace(0.0, 1.0, 200001)
    F = np.asarray(dipole.fresnel_dielectric(jnp.asarray(mu), jnp.asarray(N_SLAB))[0], np.float64)
    mu_l = np.sqrt(1 - SIN_LIGHT**2)

    def integral(f, lo):
        m = mu >= lo
        return np.trapezoid(f[m] * mu[m], mu[m])

    L3 = A_SLAB * 2 * integral((1 - F) ** 2, mu_l)
    Et = 2 * np.pi * integral((1 - F) / (1 + F), mu_l)
    rho = 2 * integral(2 * F / (1 + F), 0.0)
    return L3, A_SLAB / np.pi * Et / (1 - A_SLAB * rho)


@pytest.mark.parametrize("max_depth", [3, pytest.param(15, marks=pytest.mark.slow)])
def test_light_through_a_glass_slab(max_depth):
    """The floor under a glass slab is lit only through BSDF-sampled paths that refract
    twice (a shadow ray cannot refract): its radiance is the closed form of the
    multiple-reflection series, truncated at max_depth."""
    L3, Linf = _slab_closed_form()
    expected = L3 if max_depth == 3 else Linf
    img = np.asarray(render.render(_slab(max_depth)))[..., :1]
    _assert_close(img, expected, what=f"slab, max_depth {max_depth}")
    other = Linf if max_depth == 3 else L3
    m, se = _mean_and_se(img)
    assert abs(m[0] - other) > 5 * se[0]  # the two closed forms are told apart


# -- an index-matched solid --------------------------------------------------------------
def _matched(with_solid, mis="power"):
    shapes = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"}]
    if with_solid:
        shapes.append({"type": "sphere", "center": [0, 1.5, 0], "radius": 0.5, "material": "air"})
    return render.scene_from_dict(
        {"camera": {"eye": [0, 2.6, 0.01], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": 1, "width": 8, "height": 8},
         "render": {"spp": 128, "max_depth": 4, "transport": "path", "mis": mis},
         "lights": [{"type": "sphere", "center": [0, 5, 0], "radius": 2.0, "radiance": [1.0, 2.0, 3.0]},
                    {"type": "point", "position": [0, 2.8, 0], "intensity": [2.0, 1.0, 0.5]}],
         "materials": {"floor": {"type": "diffuse", "albedo": 0.5}, "air": {"type": "dielectric", "ior": 1.0}},
         "shapes": shapes})


@pytest.mark.parametrize("with_solid", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_index_matched_solid_does_not_block_light(with_solid):
    """A plane under a sphere light (radiance L_e, sin of its half-angle 2/5 from the
    floor) and a point light (intensity I at height 2.8) above it: L = a / pi (pi L_e s^2
    + I / 2.8^2) at the spot the camera sees, through an ior-1 sphere in air (light sampling and
    BSDF sampling both pass it, MIS-weighted, and the camera looks through it) as
    without it."""
    img = np.asarray(render.render(_matched(with_solid)))
    Le, I = np.array([1.0, 2.0, 3.0]), np.array([2.0, 1.0, 0.5])
    expected = 0.5 / np.pi * (np.pi * Le * (2 / 5) ** 2 + I / 2.8**2)
    _assert_close(img, expected, what=f"with the ior-1 sphere: {with_solid}")


# -- caustic of a glass sphere; components ------------------------------------------------
def _caustic_scene(transport):
    return render.scene_from_dict(
        {"camera": {"eye": [0, 4, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 30, "width": 16, "height": 16},
         "render": {"spp": 1024, "max_depth": 5, "transport": transport},
         "lights": [{"type": "sphere", "center": [0, 6, 0], "radius": 1.5, "radiance": 4.0}],
         "materials": {"floor": {"type": "diffuse", "albedo": 0.8}, "glass": {"type": "dielectric", "ior": 1.5}},
         "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                    {"type": "sphere", "center": [0, 1.01, 0], "radius": 1.0, "material": "glass"}]},
        dtype=jnp.float32)


@pytest.mark.slow
def test_glass_sphere_caustic_and_components_add_up():
    """A glass sphere on a floor under a sphere light (1024 spp): with Whitted transport the floor
    right under it is in full shadow (0), with path transport it holds the light the
    sphere focuses. The components still add up to the image, the caustic is in
    "diffuse", and light seen through the sphere along specular chains is "specular"."""
    scene = _caustic_scene("path")
    img = np.asarray(render.render(scene))
    views = {k: np.asarray(v) for k, v in render.render(scene, aovs=True).items()}
    np.testing.assert_allclose(sum(views[k] for k in COMPONENTS), img, rtol=1e-5, atol=1e-6)
    whitted = np.asarray(render.render(_caustic_scene("whitted")))
    # pixels whose first hit is the floor, in Whitted's full shadow
    floor = views["shape"][..., 0] == 0
    shadow = floor & (whitted.sum(-1) == 0)
    assert shadow.sum() >= 4
    lit = img[shadow].sum(-1)
    again = np.asarray(render.render(scene, jax.random.key(7)))[shadow].sum(-1)  # another key: the noise
    se = np.sqrt(np.sum((lit - again) ** 2 / 2)) / lit.size
    assert lit.mean() > 5 * se, (lit.mean(), se)
    assert np.array_equal(views["diffuse"][shadow], img[shadow])  # no specular chain ends there
    assert views["specular"].max() > 0
