"""Collimated beams (a directional light with `beam_origin` and `beam_radius`,
docs/scenes.md): the loader's checks, closed forms for the light a beam delivers, the
dipole's image of a beam against the dipole's R_d(r) integrated over the beam (pure
physics, `dipole.profile`), and the random walk's and PBD's beams against what they must
equal."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render
from render import _media
from render._bssrdf import irradiance_in


def _beam_scene(material, *, radius=0.5, direction=(0.0, -1.0, 0.0), origin=(0.0, 0.0, 0.0), beam=True,
                width=8, height=8, half_width=4.0, center=(0.0, 0.0), **render_kw):
    """A plane y <= 0 of `material` (a table of [materials]) lit by a beam, a camera 200
    units straight above (x, z) = center whose image spans 2 half_width vertically."""
    light = {"type": "directional", "direction": list(direction), "irradiance": 10.0}
    if beam:
        light.update(beam_origin=list(origin), beam_radius=radius)
    fov = float(2 * np.degrees(np.arctan(half_width / 200.0)))
    data = {
        "camera": {"eye": [center[0], 200.0, center[1]], "look_at": [center[0], 0.0, center[1]], "up": [0.0, 0.0, -1.0],
                   "fov": fov, "width": width, "height": height},
        "render": {"spp": 4, "sss_samples": 8, "light_samples": 1, **render_kw},
        "lights": [light],
        "materials": {"slab": material},
        "shapes": [{"type": "plane", "point": [0.0, 0.0, 0.0], "normal": [0.0, 1.0, 0.0], "material": "slab"}],
    }
    return data


MARBLE = {"type": "translucent", "preset": "marble", "single_scattering": False}


# -- the loader ----------------------------------------------------------------------------
@pytest.mark.parametrize("light, message", [
    ({"beam_radius": -1.0, "beam_origin": [0, 0, 0]}, "[lights[0]] beam_radius must be > 0, got -1"),
    ({"beam_radius": 0, "beam_origin": [0, 0, 0]}, "beam_radius must be > 0"),
    ({"beam_radius": 1.0}, "beam_radius needs beam_origin"),
    ({"beam_origin": [0, 0, 0]}, "beam_origin needs beam_radius"),
    ({"beam_origin": [0, 0], "beam_radius": 1.0}, "beam_origin must be a list of 3 numbers"),
    ({"beam_radius": "wide", "beam_origin": [0, 0, 0]}, "beam_radius must be a number"),
    ({"beam_radiu": 1.0}, "unknown key 'beam_radiu'"),
    ({"beam_radius": 1e-60, "beam_origin": [0, 0, 0]}, "beam_radius = 1e-60 rounds to 0 in float32"),
])
def test_bad_beam_keys_are_refused_naming_the_key(light, message):
    data = _beam_scene(MARBLE, beam=False)
    data["lights"][0].update(light)
    with pytest.raises(render.SceneError) as e:
        render.scene_from_dict(data, source="beam.toml", dtype=jnp.float32)
    assert message in str(e.value) and "beam.toml" in str(e.value)


def test_beam_keys_belong_to_directional_lights_only():
    data = _beam_scene(MARBLE, beam=False)
    data["lights"] = [{"type": "point", "position": [0, 5, 0], "intensity": 1.0, "beam_radius": 1.0}]
    with pytest.raises(render.SceneError, match="unknown key 'beam_radius'"):
        render.scene_from_dict(data)


def test_a_scene_without_beams_carries_no_beam_leaves():
    """No beam: the directional lights have no beam fields (nothing is computed for them);
    with one beam the other directional lights have radius inf (they light everything)."""
    plain = render.scene_from_dict(_beam_scene(MARBLE, beam=False))
    assert plain.directional_lights.beam_radius is None and plain.directional_lights.beam_origin is None
    data = _beam_scene(MARBLE)
    data["lights"].append({"type": "directional", "direction": [0, -1, 0], "irradiance": 1.0})
    both = render.scene_from_dict(data)
    np.testing.assert_array_equal(np.asarray(both.directional_lights.beam_radius), [0.5, np.inf])


# -- closed forms --------------------------------------------------------------------------
@pytest.mark.parametrize("theta", [0.0, 50.0])
def test_power_entering_the_slab_is_E_pi_R2_Ft(theta):
    """The irradiance a beam transmits into a flat surface, integrated over the surface,
    is E pi R^2 F_t(theta): the footprint is an ellipse of area pi R^2 / cos(theta) lit by
    E cos(theta), times the Fresnel transmittance at theta. Grid quadrature (600 x 600)."""
    t = np.radians(theta)
    d = (np.sin(t), -np.cos(t), 0.0)
    R = 0.7
    scene = render.scene_from_dict(_beam_scene(MARBLE, radius=R, direction=d, origin=(0.3, 5.0, -0.2)))
    table = _media.media_table(scene)
    ior = scene.translucent.ior[0]
    # the footprint's centre: where the axis meets y = 0
    o = np.array([0.3, 5.0, -0.2])
    c = o + (o[1] / np.cos(t)) * np.array(d)
    n_grid = 600
    ax = R / np.cos(t) * 1.2
    xs = c[0] + np.linspace(-ax, ax, n_grid, endpoint=False) + ax / n_grid
    zs = c[2] + np.linspace(-1.2 * R, 1.2 * R, n_grid, endpoint=False) + 1.2 * R / n_grid
    X, Z = np.meshgrid(xs, zs)
    pts = jnp.asarray(np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1), scene.dtype)
    n = jnp.asarray([0.0, 1.0, 0.0], scene.dtype)
    u = jnp.zeros((0, 2), scene.dtype)
    E = jax.jit(jax.vmap(lambda p: irradiance_in(scene, table, p, n, 0, ior, u)))(pts)
    power = float(np.sum(np.asarray(E)[:, 0])) * (2 * ax / n_grid) * (2.4 * R / n_grid)
    ft = float(dipole.fresnel_transmittance(np.cos(t), float(ior)))
    expected = 10.0 * np.pi * R * R * ft
    assert abs(power / expected - 1) < 5e-3, (power, expected)
    # full inside, zero outside
    assert float(jnp.max(E)) == pytest.approx(10.0 * np.cos(t) * ft, rel=1e-5)
    assert float(jnp.min(E)) == 0.0


@pytest.mark.parametrize("transport", ["whitted", pytest.param("path", marks=pytest.mark.slow)])
def test_a_diffuse_floor_is_lit_inside_the_beam_only(transport):
    """A diffuse plane under a beam: radiance albedo / pi E cos(theta) at every pixel
    wholly inside the footprint, 0 at every pixel wholly outside it."""
    t = np.radians(30.0)
    data = _beam_scene({"type": "diffuse", "albedo": 0.5}, radius=2.0, direction=(np.sin(t), -np.cos(t), 0.0),
                       origin=(0.0, 0.0, 0.0), width=16, height=16, half_width=4.0, transport=transport)
    scene = render.scene_from_dict(data)
    img = np.asarray(render.render(scene))[..., 0]
    px = 8.0 / 16
    cx = (np.arange(16) + 0.5) * px - 4.0  # pixel centres, x to the right, z down the image
    X, Z = np.meshgrid(cx, cx)
    # distance from the beam axis of a point (x, 0, z): the axis passes the origin along d
    dist = np.sqrt((X * np.cos(t)) ** 2 + Z**2)
    half_diag = px / np.sqrt(2)
    inside, outside = dist < 2.0 - half_diag, dist > 2.0 + half_diag
    assert inside.sum() > 20 and outside.sum() > 20
    np.testing.assert_allclose(img[inside], 0.5 / np.pi * 10.0 * np.cos(t), rtol=1e-5)
    assert np.all(img[outside] == 0)


# -- the dipole's image against its profile --------------------------------------------------
@jax.jit
def _profiles(r, sa, ss, eta):
    return jax.vmap(lambda x: dipole.profile(x, sa, ss, jnp.zeros(3), eta))(r)


def _disk_integral(x, z, R, sa, ss, eta, n_phi=128, n_s=32):
    """Integral of R_d(|p - y|) over the disk |y| <= R (in the plane), per channel, for
    the points p = (x, z) (arrays (P,)): polar coordinates about p, Gauss-Legendre along
    each ray. Returns (P, 3)."""
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    ux, uz = np.cos(phi)[None, :], np.sin(phi)[None, :]
    b = x[:, None] * ux + z[:, None] * uz  # (P, phi)
    c = (x * x + z * z - R * R)[:, None]
    disc = b * b - c
    ok = disc > 0
    sq = np.sqrt(np.where(ok, disc, 0))
    s0, s1 = np.maximum(-b - sq, 0), np.maximum(-b + sq, 0)
    g, w = np.polynomial.legendre.leggauss(n_s)
    s = 0.5 * (s1 - s0)[..., None] * (g + 1) + s0[..., None]  # (P, phi, s)
    ws = 0.5 * (s1 - s0)[..., None] * w
    prof = np.asarray(_profiles(jnp.asarray(s.ravel(), jnp.float32), jnp.asarray(sa, jnp.float32),
                                jnp.asarray(ss, jnp.float32), jnp.float32(eta)), np.float64).reshape(*s.shape, 3)
    inner = np.sum((ws * s)[..., None] * prof, axis=2)  # (P, phi, 3)
    return np.sum(np.where(ok[..., None], inner, 0), axis=1) * (2 * np.pi / n_phi)


def _reference(scene, R, E=10.0, sub=4):
    """What the renderer's dipole must give at each pixel: F_t(cos_o) / pi x E F_t(1) x the
    disk integral of R_d, integrated over the pixel by sub x sub Gauss-Legendre (pinhole camera)."""
    cam = scene.camera
    eye = np.asarray(cam.eye, np.float64)
    h, w = cam.height, cam.width
    tan_half = np.tan(np.radians(float(cam.fov)) / 2)
    m = scene.translucent
    sa, ss, eta = np.asarray(m.sigma_a[0], np.float64), np.asarray(m.sigma_s[0], np.float64), float(m.ior[0])
    g, gw = np.polynomial.legendre.leggauss(sub)
    j, jw = (g + 1) / 2, gw / 2  # Gauss-Legendre in the pixel (the profile is steep near the beam)
    row, col, jy, jx = np.meshgrid(np.arange(h), np.arange(w), j, j, indexing="ij")
    wgt = (jw[:, None] * jw[None, :])[None, None]
    # forward -y, right +x, image up -z (camera up (0, 0, -1))
    x = (2 * (col + jx) / w - 1) * tan_half * (w / h)
    y = (1 - 2 * (row + jy) / h) * tan_half
    d = np.stack([x, -np.ones_like(x), -y], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p = eye + (eye[1] / -d[..., 1:2]) * d
    ft_o = np.asarray(dipole.fresnel_transmittance(jnp.asarray(-d[..., 1]), eta), np.float64)
    integral = _disk_integral(p[..., 0].ravel(), p[..., 2].ravel(), R, sa, ss, eta).reshape(*x.shape, 3)
    per = (wgt * ft_o / np.pi)[..., None] * integral
    return per.sum(axis=(2, 3)) * E * float(dipole.fresnel_transmittance(1.0, eta))


@pytest.mark.parametrize("R, model", [(0.3, "dipole"), pytest.param(3.0, "dipole", marks=pytest.mark.slow)])
def test_dipole_image_of_a_beam_is_its_profile_over_the_beam(R, model):
    """The dipole's image of a beam of radius R on marble (no single scattering), a row of
    pixels from the beam's centre outwards, against F_t / pi E F_t(1) x the integral of
    dipole.profile over the disk (independent quadrature): per group of pixels within
    4.5 standard errors of 8 keys. R = 0.3 mm: the beam's points carry it; R = 3 mm: the
    probe points and the beam's points share it (the multiple-importance weights); pixels
    outside the beam."""
    data = _beam_scene(MARBLE, radius=R, width=12, height=2, half_width=1.0, center=(5.0, 0.0), spp=2 if R < 1 else 8)
    scene = render.scene_from_dict(data)
    imgs = np.stack([np.asarray(render.render(scene, jax.random.key(k)), np.float64) for k in range(8)])
    ref = _reference(scene, R, sub=4)
    # pixel c covers x in [c - 1, c] mm; the groups start outside the beam
    groups = [slice(2, 4), slice(4, 6), slice(6, 9), slice(9, 12)] if R < 1 else [slice(5, 7), slice(7, 9), slice(9, 12)]
    for gcols in groups:
        per_key = imgs[:, :, gcols, :].mean(axis=(1, 2))  # (keys, 3)
        mean, se = per_key.mean(0), per_key.std(0, ddof=1) / np.sqrt(per_key.shape[0])
        r = ref[:, gcols, :].mean(axis=(0, 1))
        z = (mean - r) / se
        assert np.all(se / r < 0.05), (gcols, se / r)  # the test has power: 5 % or better
        assert np.all(np.abs(z) < 4.5), (gcols, mean, r, z)


# -- the random walk and PBD -------------------------------------------------------------
@pytest.mark.slow
def test_random_walk_beam_zero_outside_and_wide_beam_is_the_plain_light():
    """The walk's next-event estimate through the plane: a beam wider than everything the
    image sees gives the plain directional light's image (to float rounding, the same
    key), and a beam 100 diffusion lengths away gives exactly 0."""
    mat = {"type": "translucent", "sigma_a": 0.05, "sigma_s": 2.0, "model": "random_walk"}
    kw = dict(width=4, height=4, half_width=2.0, spp=2)
    plain = np.asarray(render.render(render.scene_from_dict(_beam_scene(mat, beam=False, **kw))))
    wide = np.asarray(render.render(render.scene_from_dict(_beam_scene(mat, radius=1e4, **kw))))
    far = np.asarray(render.render(render.scene_from_dict(_beam_scene(mat, radius=1.0, origin=(300.0, 0, 0), **kw))))
    assert plain.mean() > 0
    np.testing.assert_allclose(wide, plain, rtol=1e-5, atol=1e-7)
    assert np.all(far == 0)


@pytest.mark.slow
def test_pbd_wide_beam_is_the_plain_light():
    """PBD with a beam wider than the image sees (probe points and beam points weighted
    by the balance heuristic) against the plain directional light: the same image within
    4.5 standard errors of 6 keys each (pixel groups)."""
    mat = {"type": "translucent", "preset": "marble", "model": "pbd", "single_scattering": False}
    kw = dict(width=4, height=4, half_width=4.0, spp=2)
    plain = render.scene_from_dict(_beam_scene(mat, beam=False, **kw))
    wide = render.scene_from_dict(_beam_scene(mat, radius=1e3, **kw))
    a = np.stack([np.asarray(render.render(plain, jax.random.key(k))).mean(axis=(0, 1)) for k in range(6)])
    b = np.stack([np.asarray(render.render(wide, jax.random.key(10 + k))).mean(axis=(0, 1)) for k in range(6)])
    se = np.sqrt(a.var(0, ddof=1) / 6 + b.var(0, ddof=1) / 6)
    assert np.all(np.abs(a.mean(0) - b.mean(0)) < 4.5 * se + 1e-6 * a.mean(0)), (a.mean(0), b.mean(0), se)
