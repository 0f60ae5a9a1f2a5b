"""The random-walk model of a translucent material against closed forms of radiative
transfer (furnace, Beer-Lambert, Chandrasekhar's H-function for a half-space), against
glass with the same absorption, against Mitsuba 3's volumetric path tracer, and its
gradients against same-key finite differences (frozen sampling)."""

from __future__ import annotations

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render._camera import camera_ray

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
F32, F64 = jnp.float32, jnp.float64


def _scene(material, shapes, *, env=1.0, eye=(0.0, 0.0, 10.0), look_at=(0.0, 0.0, 0.0), fov=30.0, size=8,
           dtype=F32, lights=(), spp=64, **settings):
    """A one-material scene under a uniform environment; the defaults (64 spp, 8x8) are
    shared by most tests so that they share one compiled program."""
    d = {"camera": {"eye": list(eye), "look_at": list(look_at), "up": [0.0, 1.0, 0.0], "fov": fov,
                    "width": size, "height": size},
         "render": {"chunk_size": 1024, "spp": spp, **settings},
         "lights": [{"type": "environment", "radiance": env}, *lights],
         "materials": {"m": material},
         "shapes": shapes}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", render.DipoleValidityWarning)
        return render.scene_from_dict(d, dtype=dtype)


def _medium(sigma_a, sigma_s, *, g=0.0, ior=1.0, **extra):
    return {"type": "translucent", "sigma_a": sigma_a, "sigma_s": sigma_s, "g": g, "ior": ior,
            "model": "random_walk", **extra}


SPHERE = [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 2.0, "material": "m"}]


@eqx.filter_jit
def _render(scene, key):
    return render.render(scene, key)


@eqx.filter_jit
def _render_aovs(scene, key):
    return render.render(scene, key, aovs=True)


def _average(scene, keys):
    return np.mean([np.asarray(_render(scene, jax.random.key(k)), np.float64) for k in keys], axis=0)


def _mean_and_error(img):
    """Per-channel mean over pixels and its standard error (pixels independent)."""
    px = np.asarray(img, np.float64).reshape(-1, 3)
    return px.mean(axis=0), px.std(axis=0, ddof=1) / np.sqrt(px.shape[0])


# -- energy conservation ------------------------------------------------------------------


def test_furnace_grey_medium_is_the_environment_exactly():
    # sigma_a = 0, grey: every walk weight is exactly 1 and every path escapes, so every
    # pixel is the environment radiance with no noise at all (index-matched or not)
    # (the walk alone: next-event estimation, tests/test_random_walk_nee.py, gives the
    # same image in expectation, with noise)
    for ior, g in ((1.0, 0.0), (1.5, 0.7), (1.3, -0.5)):
        scene = _scene(_medium(0.0, 1.5, g=g, ior=ior), SPHERE, env=0.7, walk_nee=False)
        img = np.asarray(_render(scene, jax.random.key(0)))
        np.testing.assert_allclose(img, 0.7, rtol=2e-5)


@pytest.mark.parametrize("ior", [1.0, 1.4])
def test_furnace_chromatic_medium_conserves_energy_within_noise(ior):
    # a chromatic non-absorbing medium (sigma_t 0.4..5 per unit across channels, g per
    # channel) under a uniform environment must look like the environment: with channel
    # MIS the per-path weights vary but average to 1 in every channel
    scene = _scene(_medium(0.0, [0.4, 2.0, 5.0], g=[0.0, 0.5, -0.3], ior=ior), SPHERE)
    aov = _render_aovs(scene, jax.random.key(1))
    img = sum(np.asarray(aov[k]) for k in ("specular", "diffuse", "diffusion", "single"))
    mean, se = _mean_and_error(img)
    assert np.all(np.abs(mean - 1.0) < 4.5 * se + 1e-6), (mean, se)
    assert np.all(se < 0.03)  # bounded weights: no fireflies (per-event weights gave 0.14)
    assert np.all(np.asarray(aov["walk_capped"]) == 0)
    assert float(np.max(aov["walk_events"])) > 1


def test_furnace_catches_a_missing_absorption():
    # the same check sees an absorption of 0.1 per unit: the test is not vacuous
    scene = _scene(_medium(0.1, [0.4, 2.0, 5.0], ior=1.0), SPHERE)
    mean, se = _mean_and_error(_render(scene, jax.random.key(1)))
    assert np.any(np.abs(mean - 1.0) > 5 * se)


# -- Beer-Lambert ----------------------------------------------------------------------------


def _chords(scene, radius, n=64):
    """Mean of e^(-sigma chord) over each pixel (n x n grid of rays per pixel) for a sphere
    at the origin; returns a function of sigma (3,) -> (H, W, 3)."""
    cam = scene.camera
    W, H = cam.width, cam.height
    j = (np.arange(n) + 0.5) / n
    jx, jy = np.meshgrid(j, j)
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    r = np.repeat(rows[..., None], n * n, -1).astype(float)
    c = np.repeat(cols[..., None], n * n, -1).astype(float)
    xs = np.broadcast_to(jx.ravel(), r.shape)
    ys = np.broadcast_to(jy.ravel(), r.shape)
    d = np.asarray(jax.vmap(lambda a, b, x, y: camera_ray(cam, a, b, x, y))(
        jnp.asarray(r.ravel()), jnp.asarray(c.ravel()), jnp.asarray(xs.ravel()), jnp.asarray(ys.ravel())))
    o = np.asarray(cam.eye, float)
    b = d @ o
    disc = b * b - (o @ o - radius**2)
    chord = np.where(disc > 0, 2 * np.sqrt(np.maximum(disc, 0)), 0.0).reshape(H, W, n * n)
    f = lambda sigma: np.mean(np.exp(-chord[..., None] * np.asarray(sigma)), axis=2)  # noqa: E731
    f.covered = np.all(chord > 0.05, axis=2)  # pixels whose every ray crosses the sphere well inside
    return f


def _keys(scene, keys):
    """Renders with independent keys, (K, H, W, 3) float64."""
    return np.stack([np.asarray(_render(scene, jax.random.key(k)), np.float64) for k in keys])


def _z_of_means(imgs, want):
    """Per channel: (mean over pixels of imgs - want) over its standard error, which is
    estimated from the spread of the per-key image means (imgs (K, H, W, 3))."""
    per_key = np.mean(imgs - want, axis=(1, 2))  # (K, 3)
    return np.mean(per_key, axis=0) / (np.std(per_key, axis=0, ddof=1) / np.sqrt(len(per_key)))


def test_absorbing_sphere_follows_beer_lambert():
    # sigma_s = 0, index-matched: every camera ray crosses the sphere on a straight chord
    # and the pixel is the environment times e^(-sigma_a chord), averaged over the pixel
    sa = np.array([0.05, 0.3, 1.0])
    scene = _scene(_medium(list(sa), 0.0), SPHERE)
    imgs = _keys(scene, range(100, 116))  # 1024 samples per pixel
    chords = _chords(scene, 2.0)
    assert np.all(np.abs(_z_of_means(imgs, chords(sa))) < 4.5)
    # per pixel: chi-square against the standard error of the 16 keys' mean, on the
    # pixels inside the silhouette (at the rim a few samples cross a tiny chord, whose
    # rare absorption events the spread over keys does not measure)
    se = np.std(imgs, axis=0, ddof=1) / 4
    on = chords.covered
    assert np.sum(on) >= 16
    assert np.mean(((np.mean(imgs, axis=0) - chords(sa))[on] / se[on]) ** 2) < 1.6
    # a coefficient 10 % off is seen
    assert np.max(np.abs(_z_of_means(imgs, chords(1.1 * sa)))) > 8


def test_absorbing_medium_behind_glass_matches_a_dielectric():
    # sigma_s = 0 behind an ior 1.5 boundary is exactly absorbing glass (reflections, TIR
    # and refraction included): the random walk and the dielectric with the same Beer-
    # Lambert coefficient give the same image in expectation
    sa = [0.1, 0.4, 0.8]
    rw = _keys(_scene(_medium(sa, 0.0, ior=1.5), SPHERE), range(200, 216))
    glass = _keys(_scene({"type": "dielectric", "ior": 1.5, "absorption": sa}, SPHERE), range(300, 316))
    diff = np.mean(rw, axis=(1, 2)) - np.mean(glass, axis=(1, 2))  # (16, 3), independent pairs
    z = np.mean(diff, axis=0) / (np.std(diff, axis=0, ddof=1) / 4)
    assert np.all(np.abs(z) < 4.5), z
    # pixel by pixel: chi-square of the difference against both renders' noise
    var = (np.var(rw, axis=0, ddof=1) + np.var(glass, axis=0, ddof=1)) / 16 + 1e-12
    chi2 = np.mean((np.mean(rw, axis=0) - np.mean(glass, axis=0)) ** 2 / var)
    assert chi2 < 1.6, chi2
    # the same check sees the glass with 20 % more absorption
    glass2 = _keys(_scene({"type": "dielectric", "ior": 1.5, "absorption": [1.2 * x for x in sa]}, SPHERE), range(300, 316))
    diff2 = np.mean(rw, axis=(1, 2)) - np.mean(glass2, axis=(1, 2))
    assert np.max(np.abs(np.mean(diff2, axis=0) / (np.std(diff2, axis=0, ddof=1) / 4))) > 8


# -- Chandrasekhar's half-space -----------------------------------------------------------


def chandrasekhar_h(albedo, mu, nodes=256, iterations=20000):
    """H(mu) of isotropic scattering with single-scattering albedo `albedo`, from its
    integral equation (Chandrasekhar, Radiative Transfer, 1950, ch. V)

        H(mu) = 1 + mu H(mu) int_0^1 (albedo / 2) H(mu') / (mu + mu') dmu',

    iterated from H = 1 (monotone convergence) on Gauss-Legendre nodes, then evaluated
    at `mu` from the same equation (Nystrom)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    x, w = 0.5 * (x + 1), 0.5 * w
    H = np.ones(nodes)
    for _ in range(iterations):
        H_new = 1 / (1 - x * np.sum(0.5 * albedo * w * H / (x[:, None] + x), axis=1))
        if np.max(np.abs(H_new - H)) < 1e-13:
            break
        H = H_new
    mu = np.asarray(mu, float)
    return 1 / (1 - mu * np.sum(0.5 * albedo * w * H / (mu[..., None] + x), axis=-1))


def test_chandrasekhar_h_function_against_his_table_and_moment():
    # Chandrasekhar 1950, Table XIII (conservative isotropic scattering): H(1) = 2.90781,
    # H(0.5) = 2.01294, H(0) = 1 (the conservative iteration converges slowly: 3e-4)
    np.testing.assert_allclose(chandrasekhar_h(1.0, [1.0, 0.5, 0.0]), [2.90781, 2.01294, 1.0], atol=3e-4)
    # zeroth moment: int_0^1 H dmu = (2 / albedo) (1 - sqrt(1 - albedo)) (ibid., eq. V.19)
    x, w = np.polynomial.legendre.leggauss(64)
    for a in (0.5, 0.8, 0.95):
        h0 = np.sum(0.5 * w * chandrasekhar_h(a, 0.5 * (x + 1)))
        np.testing.assert_allclose(h0, 2 / a * (1 - np.sqrt(1 - a)), rtol=1e-6)


HALF_SPACE = [{"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "m"}]


@pytest.mark.parametrize("albedo", [0.5, 0.8, 0.95])
def test_half_space_under_uniform_sky_matches_chandrasekhar(albedo):
    # index-matched, isotropic, semi-infinite: the radiance leaving it under a uniform
    # sky of radiance 1 is 1 - sqrt(1 - albedo) H(mu) (Chandrasekhar 1950, the law of
    # diffuse reflection for isotropic incident intensity), mu = cosine of the view angle
    scene = _scene(_medium(1 - albedo, albedo), HALF_SPACE, eye=(0.0, 3.0, 4.0), fov=40.0)
    img = _average(scene, range(40, 44))
    cam = scene.camera
    rows, cols = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    d = np.asarray(jax.vmap(lambda r, c: camera_ray(cam, r, c, 0.5, 0.5))(
        jnp.asarray(rows.ravel(), F32), jnp.asarray(cols.ravel(), F32))).reshape(8, 8, 3)
    mu = -d[..., 1]
    assert np.all(mu > 0.2)
    want = 1 - np.sqrt(1 - albedo) * chandrasekhar_h(albedo, mu)
    err = img - want[..., None]
    mean, se = _mean_and_error(err)
    assert np.all(np.abs(mean) < 4.5 * se + 2e-3), (mean, se, want.mean())
    # the comparison resolves an albedo 0.05 off
    a2 = min(albedo + 0.05, 1.0)
    other = 1 - np.sqrt(1 - a2) * chandrasekhar_h(a2, mu)
    assert np.abs(np.mean(other - want)) > 5 * np.max(se)


# -- against Mitsuba 3 ----------------------------------------------------------------------


@pytest.mark.slow
def test_milk_sphere_matches_mitsuba_volumetric_reference():
    """milk_sphere with the random walk against Mitsuba 3's volpathmis (8x8 blocks,
    rendered here at 1/8 resolution): mean within 1 %, block RMSE at the noise of the
    two renders (ours from two independent keys, Mitsuba's from its notes: 0.86 %).
    At the default 1024 spp (GLASSMILK_RW_SPP) about 11 min on 2 loaded cores: mean
    +0.22 %, block RMSE 8.9 % against a combined noise of 10.8 %."""
    from render._image_io import read_image

    ref = np.asarray(read_image(os.path.join(HERE, "data", "milk_sphere_volpath_x8.exr")), np.float64)
    spp = int(os.environ.get("GLASSMILK_RW_SPP", "1024"))
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=F32, sss_model="random_walk",
                              spp=spp, chunk_size=256)
    scene = scene.with_camera(width=24, height=24)
    a = np.asarray(_render(scene, jax.random.key(11)), np.float64)
    b = np.asarray(_render(scene, jax.random.key(12)), np.float64)
    ours = 0.5 * (a + b)
    noise_ours = np.sqrt(np.mean((a - b) ** 2)) / 2  # rms noise of the average
    noise_ref = 0.0086 * np.mean(ref)
    rmse = np.sqrt(np.mean((ours - ref) ** 2))
    rel_mean = np.mean(ours) / np.mean(ref) - 1
    print(f"spp {spp}: mean {rel_mean:+.4f}, rmse {rmse / np.mean(ref):.4f}, "
          f"noise ours {noise_ours / np.mean(ref):.4f}, ref {noise_ref / np.mean(ref):.4f}")
    noise = np.hypot(noise_ours, noise_ref)
    assert rmse < 1.25 * noise
    assert abs(rel_mean) < 0.01


# -- next-event estimation through the boundary ---------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("ior", [1.0, 1.3])
def test_point_light_through_the_boundary_matches_a_small_sphere_light(ior):
    """A point light of intensity L_e pi rho^2 lights the medium only by next-event
    estimation through the refracting boundary (manifold NEE: no path can hit it); a
    sphere light of radius rho and radiance L_e at the same place (the same irradiance
    outside it) is found by the paths themselves. The walk's light must agree in
    expectation up to the light's finite size (angular radius 11.5 degrees here).
    The sphere light's specular highlight on the boundary, which the point light has
    not, is rendered apart (a black medium: all entering light absorbed) and subtracted.
    About 4 minutes on 2 loaded cores."""
    sph = [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "m"}]
    rho, Le, c = 1.0, 10.0, [3.0, 4.0, 0.0]
    kw = dict(env=0.0, size=4, spp=2048, eye=(0.0, 0.0, 6.0), fov=20.0)
    m = _medium([0.02, 0.05, 0.1], [1.0, 1.5, 2.0], g=0.2, ior=ior)
    point = _scene(m, sph, lights=[{"type": "point", "position": c, "intensity": Le * np.pi * rho**2}], **kw)
    sphere_light = [{"type": "sphere", "center": c, "radius": rho, "radiance": Le}]
    sphere = _scene(m, sph, lights=sphere_light, **kw)
    black = _scene(_medium(1e4, 0.0, ior=ior), sph, lights=sphere_light, **kw)

    def means(scene, keys):
        return np.array([np.asarray(_render(scene, jax.random.key(k)), np.float64).mean(axis=(0, 1)) for k in keys])

    p, s, b = means(point, range(4)), means(sphere, range(10, 18)), means(black, range(20, 24))
    walk = s.mean(0) - b.mean(0)
    se = np.sqrt(p.var(0, ddof=1) / len(p) + s.var(0, ddof=1) / len(s) + b.var(0, ddof=1) / len(b))
    print(f"ior {ior}: point NEE {p.mean(0)}, sphere light found {walk} +- {se}")
    assert np.all(p.mean(0) > 0.01)  # a point-lit medium is not black
    assert np.all(np.abs(p.mean(0) - walk) < 4 * se + 0.03 * p.mean(0)), (p.mean(0), walk, se)


# -- gradients --------------------------------------------------------------------------------


def _set(scene, x):
    return scene.with_material("m", sigma_a=jnp.exp(x[0:3]), sigma_s=jnp.exp(x[3:6]), g=x[6])


@eqx.filter_jit
def _value(scene, key, x):
    return render.render(_set(scene, x), key)


@eqx.filter_jit
def _jvp(scene, key, x, t):
    return jax.jvp(lambda x: render.render(_set(scene, x), key), (x,), (t,))


def test_frozen_sampling_gradients_match_same_key_differences():
    """With frozen sampling the fixed-key random-walk render is a smooth function of
    sigma_a, sigma_s and g: jvp equals the same-key central difference per pixel."""
    lights = [{"type": "sphere", "center": [3.0, 4.0, 3.0], "radius": 1.5, "radiance": 4.0}]
    scene = _scene(_medium([0.05, 0.1, 0.2], [0.8, 1.2, 1.6], g=0.3, ior=1.3), SPHERE, spp=4, size=6,
                   dtype=F64, lights=lights, walk_events=512).with_frozen_sampling()
    x0 = jnp.asarray(np.r_[np.log([0.05, 0.1, 0.2]), np.log([0.8, 1.2, 1.6]), 0.3], F64)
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


def test_frozen_sampling_at_the_current_values_changes_nothing():
    scene = _scene(_medium([0.05, 0.1, 0.2], [0.8, 1.2, 1.6], g=0.3, ior=1.3), SPHERE)
    a = np.asarray(_render(scene, jax.random.key(2)))
    b = np.asarray(_render(scene.with_frozen_sampling(), jax.random.key(2)))
    np.testing.assert_array_equal(a, b)


# -- structure and input --------------------------------------------------------------------


def test_dipole_and_glass_scenes_compile_none_of_the_walk(monkeypatch):
    import render._random_walk as rw

    def boom(*a, **k):
        raise AssertionError("the random walk was traced")

    monkeypatch.setattr(rw, "step_batch", boom)
    monkeypatch.setattr(rw, "walk_batch", boom)
    glass = _scene({"type": "dielectric", "ior": 1.5}, SPHERE, spp=1, size=2)
    milk = _scene({"type": "translucent", "preset": "wholemilk"}, SPHERE, spp=1, size=2, sss_samples=1, light_samples=1)
    for s in (glass, milk):
        jax.eval_shape(lambda: render.render(s))  # traces the whole render, compiles nothing
    assert not milk.structure.has_model("random_walk")
    walk = _scene(_medium(0.1, 1.0), SPHERE, spp=1, size=2)
    with pytest.raises(AssertionError, match="the random walk was traced"):  # the check is not vacuous
        jax.eval_shape(lambda: render.render(walk))


def test_sss_model_override_and_default():
    path = os.path.join(SCENES, "milk_sphere.toml")
    assert render.load_scene(path).structure.material("milk").model == "dipole"
    s = render.load_scene(path, sss_model="random_walk")
    assert s.structure.material("milk").model == "random_walk" and s.structure.has_model("random_walk")


@pytest.mark.parametrize("material, over, match", [
    (_medium(0.1, 1.0) | {"model": "walk"}, {}, r"\[materials.m\] model must be one of 'dipole', 'pbd', 'random_walk', got \"walk\""),
    (_medium(0.1, 1.0) | {"model": 3}, {}, r"\[materials.m\] model must be one of"),
    (_medium([0.1, 0.0, 0.1], [1.0, 0.0, 1.0]), {}, r"\[materials.m\] a random-walk medium needs sigma_a \+ sigma_s > 0 in every channel"),
    (_medium(0.1, 1.0, g=1.0), {}, r"\[materials.m\] g must satisfy \|g\| < 1"),
    (_medium(0.1, 1.0, g=-1.0), {}, r"\[materials.m\] g must satisfy \|g\| < 1"),
    (_medium(0.1, 1.0), {"branching": "tree"}, r"\[render\] branching = \"tree\" is not available with random-walk"),
    (_medium(0.1, 1.0), {"walk_events": 0}, r"\[render\] walk_events must be >= 1"),
])
def test_bad_random_walk_input_is_refused_naming_the_key(material, over, match):
    d = {"camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]}, "render": over,
         "materials": {"m": material}, "shapes": SPHERE}
    with pytest.raises(render.SceneError, match=r"^t.toml: " + match):
        render.scene_from_dict(d, source="t.toml")


def test_bad_sss_model_override_is_refused():
    with pytest.raises(render.SceneError, match=r"sss_model must be one of 'dipole', 'pbd', 'random_walk', got \"rw\""):
        render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), sss_model="rw")
