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


def milk_in_glass(g=None, model="pbd"):
    """Skim milk (priority 2) inside a glass shell (priority 1): the milk's surface meets
    glass, never air, and air is still a candidate for any PBD surface."""
    milk = {"type": "translucent", "preset": "skimmilk", "ior": 1.3, "model": model}
    if g is not None:
        milk["g"] = g
    return {
        "camera": {"eye": [0, 0, 70.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 30, "width": 4, "height": 4},
        "lights": [{"type": "environment", "radiance": 0.25}],
        "materials": {"glass": {"type": "dielectric", "ior": 1.5}, "milk": milk},
        "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 12.0, "material": "glass", "priority": 1},
                   {"type": "sphere", "center": [0, 0, 0], "radius": 8.0, "material": "milk", "priority": 2}],
    }


@pytest.mark.parametrize("g", [None, [0.0, 0.3, 0.6]], ids=["same g", "g per channel"])
def test_tables_are_the_profile_of_each_outside_index(g):
    """The renderer's tables (`attach_tables`, built for every outside index a PBD surface
    can meet) against `dipole.pbd_table` evaluated directly at eta = ior / n_out for each
    index and channel: milk inside glass must get the table of eta = 1.3 / 1.5, not that of
    milk in air. The bound is float32 rounding (the same formula evaluated twice); the
    tables of the two indices differ by far more, so a table of the wrong index fails."""
    from render._pbd import attach_tables

    scene = render.scene_from_dict(milk_in_glass(g), dtype=F32)
    tb = jax.jit(lambda s: attach_tables(s).sss_tables)(scene)
    np.testing.assert_array_equal(np.asarray(tb.n_out), [1.0, 1.5])
    direct = jax.jit(dipole.pbd_table)
    ior, gs = scene.translucent.ior[0], scene.translucent.g[0]
    for k, n in enumerate(np.asarray(tb.n_out)):
        for c in range(3):
            want = direct(ior / F32(n), gs[c])
            for part in ("ms", "ss"):
                got, w = np.asarray(getattr(tb.value, part)[0, k, c]), np.asarray(getattr(want, part))
                np.testing.assert_allclose(got, w, rtol=1e-5, atol=1e-6 * w.max(), err_msg=f"{part} n_out {n} channel {c}")
            np.testing.assert_allclose(float(tb.value.c[0, k, c]), float(want.c), rtol=1e-6)
    air, glass = np.asarray(tb.value.ms[0, 0, 0]), np.asarray(tb.value.ms[0, 1, 0])
    assert np.max(np.abs(air - glass)) > 100 * 1e-6 * air.max()  # the check can tell the indices apart


def test_outside_indices_come_from_lower_priorities():
    """Air always; a medium only if some shape of it has a lower priority than a PBD shape
    (the only way it can surround a PBD surface)."""
    from render._pbd import _candidates

    glass = render.scene_from_dict(milk_in_glass(), dtype=F32)
    np.testing.assert_array_equal(np.asarray(_candidates(glass)), [1.0, 1.5])
    d = milk_in_glass()
    d["shapes"] = [dict(s, priority=0, center=[30.0 * i, 0, 0]) for i, s in enumerate(d["shapes"])]  # apart
    apart = render.scene_from_dict(d, dtype=F32)
    np.testing.assert_array_equal(np.asarray(_candidates(apart)), [1.0])


@pytest.mark.slow
def test_below_unit_relative_index_matches_the_random_walk():
    """A skim-milk sphere of relative index 1.3 / 1.5 < 1 in a uniform outside medium (so
    the outside is the semi-infinite medium PBD assumes, as if the milk sat in glass with
    the camera and lights in the glass too): PBD's mean image against the exact random
    walk, within 4 standard errors of the walk's mean plus 3 % (PBD's claimed accuracy
    here; measured -1.0 %, the dipole -7.4 %). About 2 min here."""
    import equinox as eqx

    def scene(model):
        d = {"camera": {"eye": [0.0, 0.0, 70.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 15.0, "width": 16, "height": 16},
             "render": {"spp": 64, **({"chunk_size": 256} if model == "random_walk" else {"sss_samples": 16, "light_samples": 1})},
             "lights": [{"type": "environment", "radiance": 0.25},
                        {"type": "sphere", "center": [30.0, 40.0, 30.0], "radius": 12.0, "radiance": 20.0}],
             "materials": {"m": {"type": "translucent", "preset": "skimmilk", "ior": 1.3 / 1.5, "model": model}},
             "shapes": [{"type": "sphere", "center": [0.0, 0, 0], "radius": 8.0, "material": "m"}]}
        return render.scene_from_dict(d, dtype=F32)

    f = eqx.filter_jit(lambda s, k: render.render(s, k))
    walk = np.stack([np.asarray(f(scene("random_walk"), jax.random.key(k)), np.float64) for k in range(4)])
    per_key = walk.mean(axis=(1, 2, 3))
    se = per_key.std(ddof=1) / np.sqrt(len(per_key))
    pbd = float(np.asarray(f(scene("pbd"), jax.random.key(0)), np.float64).mean())
    print(f"pbd {pbd:.5f}, random walk {per_key.mean():.5f} +- {se:.5f}")
    assert abs(pbd - per_key.mean()) < 4 * se + 0.03 * per_key.mean()
