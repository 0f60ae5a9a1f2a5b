"""The photon-beam-diffusion model (``model = "pbd"``) in the renderer: a semi-infinite
slab against the profile's own integral (computed here by quadrature, independently of
the renderer's probe sampling), the model key's validation, and finite derivatives."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render

F32 = jnp.float32


def slab(model="pbd", **milk):
    mat = {"type": "translucent", "preset": "skimmilk", "ior": 1.3, "model": model}
    mat.update(milk)
    return {
        "camera": {"eye": [0, 50, 0.0], "look_at": [0, 0, 0], "up": [0, 0, -1], "fov": 4, "width": 8, "height": 8},
        "lights": [{"type": "directional", "direction": [0, -1, 0], "irradiance": 2.0}],
        "materials": {"milk": mat},
        "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "milk"}],
    }


def _profile_integrals(name, eta):
    """(int R_ms dA, int R_ss dA) of the PBD profile up to its sampling radius, by the
    trapezoid rule on a fine radial grid (float64)."""
    with jax.enable_x64(True):
        p = dipole.presets[name]
        sa, ss = jnp.asarray(p.sigma_a, jnp.float64), jnp.asarray(p.sigma_s, jnp.float64)
        tab = dipole.pbd_tables(jnp.float64(eta), jnp.asarray(p.g, jnp.float64))
        r_max = np.asarray(dipole.pbd_max_radius(sa, ss, tab))
        prof = jax.jit(jax.vmap(lambda r: dipole.pbd_profile(r, sa, ss, tab)))
        out = []
        for c in range(3):
            rs = np.concatenate([np.geomspace(1e-9, 1e-3, 3000), np.linspace(1e-3, 1, 20001)[1:]]) * r_max[c]
            ms, s1 = (np.asarray(x)[:, c] for x in prof(jnp.asarray(rs)))
            out.append([np.trapezoid(v * 2 * np.pi * rs, rs) for v in (ms, s1)])
        return np.asarray(out).T  # (2, 3)


def test_slab_matches_the_integral_of_the_profile():
    """At normal incidence on a semi-infinite slab, L = F_t(cos_o) F_t(1) E int R dA / pi
    for each part (the renderer's F_t(x_o)/pi int R E_t dA with E_t = F_t(1) E), where
    int R dA is the profile's integral up to r_max. The camera sees the slab within 2
    degrees of the normal, so F_t(cos_o) = F_t(1) to 1e-5. The renderer samples probe
    radii from the table's piecewise-linear density; any error in that density, its pdf,
    the table selection or the profile scaling shows up here."""
    scene = render.scene_from_dict(slab(), spp=16, sss_samples=64, dtype=F32)
    parts = render.render(scene, aovs=True)
    ms_int, ss_int = _profile_integrals("skimmilk", 1.3)
    ft1 = float(dipole.fresnel_transmittance(1.0, 1.3))
    for key, integral in (("diffusion", ms_int), ("single", ss_int)):
        mean = np.asarray(parts[key], np.float64).reshape(-1, 3).mean(0)
        expected = ft1 * ft1 * 2.0 * integral / np.pi
        np.testing.assert_allclose(mean, expected, rtol=0.01, err_msg=key)


def test_unknown_model_is_refused_naming_the_key():
    with pytest.raises(render.SceneError, match=r"materials\.milk.*model must be one of 'dipole', 'pbd', 'random_walk', got \"pdb\""):
        render.scene_from_dict(slab("pdb"))


def test_gradients_are_finite_and_match_finite_differences_under_frozen_sampling():
    """d image / d sigma_s (blue) of a tiny PBD sphere with sampling frozen: autodiff against
    a same-key central difference (the fixed-key image is smooth in the coefficients)."""
    d = {
        "camera": {"eye": [0, 0, 40.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 30, "width": 6, "height": 6},
        "render": {"spp": 2, "sss_samples": 4, "light_samples": 1},
        "lights": [{"type": "environment", "radiance": 0.3}, {"type": "point", "position": [20, 20, 20], "intensity": 400.0}],
        "materials": {"milk": {"type": "translucent", "preset": "wholemilk", "ior": 1.3, "model": "pbd"}},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "milk"}],
    }
    with jax.enable_x64(True):
        scene = render.scene_from_dict(d, dtype=jnp.float64).with_frozen_sampling()
        base = scene.translucent.sigma_s

        def f(x):
            s = scene.with_material("milk", sigma_s=base[0].at[2].set(x))
            return jnp.sum(render.render(s, jax.random.key(0)))

        x0 = base[0, 2]
        g = jax.jit(jax.grad(f))(x0)
        h = 1e-5 * x0
        fd = (f(x0 + h) - f(x0 - h)) / (2 * h)
        assert np.isfinite(float(g))
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-4)
        assert abs(float(g)) > 0
