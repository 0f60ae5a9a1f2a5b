"""Code traced once instead of several times (to compile less) computes what the copies
computed: the dipole radius sampler's coefficients shared by every sample and pdf of a
shading point, and the probe pdf's three axes as one vmapped body."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import render
from render import _bssrdf
from render._geometry import all_hits, dot, slot_normal
from render._sampling import onb, unit_circle

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")

MATERIALS = ("wholemilk", "marble", "merlot")  # merlot: alpha' = 0 in G and B


def _coeffs(name, dtype):
    p = dipole.preset(name)
    return tuple(jnp.asarray(x, dtype) for x in (p.sigma_a, p.sigma_s, p.g, p.eta))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("name", MATERIALS)
def test_dipole_sampler_rows_are_the_one_shot_functions_bit_for_bit(name, dtype):
    """`dipole_sampler` once, then `dipole_sample_radius_rows` / `dipole_radius_pdf_rows`
    per sample, give what `sample_radius` / `radius_pdf` / `max_radius` give from scratch,
    bit for bit (the same operations)."""
    coeffs = _coeffs(name, dtype)
    xi = jnp.asarray(np.random.default_rng(0).random((64, 2)), dtype)

    @jax.jit
    def both(xi):
        smp = dipole.dipole_sampler(*coeffs)
        r_rows = jax.vmap(lambda a, b: dipole.dipole_sample_radius_rows(a, b, smp))(xi[:, 0], xi[:, 1])
        r_one = jax.vmap(lambda a, b: dipole.sample_radius(a, b, *coeffs))(xi[:, 0], xi[:, 1])
        r = jnp.concatenate([r_one[:, 0], r_one[:, 2], jnp.asarray([0.0, 1e6], dtype)])  # and beyond r_max
        p_rows = jax.vmap(lambda x: dipole.dipole_radius_pdf_rows(x, smp))(r)
        p_one = jax.vmap(lambda x: dipole.radius_pdf(x, *coeffs))(r)
        return r_rows, r_one, p_rows, p_one, smp.r_max, dipole.max_radius(*coeffs)

    r_rows, r_one, p_rows, p_one, r_max, r_max_one = (np.asarray(a) for a in both(xi))
    np.testing.assert_array_equal(r_rows, r_one)
    np.testing.assert_array_equal(p_rows, p_one)
    np.testing.assert_array_equal(r_max, r_max_one)
    assert np.all(p_one[-1] == 0) and np.all(np.isfinite(p_one)) and np.any(p_one[:-1] > 0)
    assert r_rows.dtype == dtype and p_rows.dtype == dtype


def _one_shot_sampler(coeffs_sg):
    """The dipole's radius sampler as it was written before: each call from scratch."""
    sa, ss, g, eta = coeffs_sg
    return _bssrdf.RadiusSampler(lambda u0, u1: dipole.sample_radius(u0, u1, sa, ss, g, eta),
                                 dipole.max_radius(sa, ss, g, eta), lambda r: dipole.radius_pdf(r, sa, ss, g, eta))


def _per_axis_probe(scene, x_o, n_o, slot, u, sampler, mm):
    """`_bssrdf._probe` as it was written before (one `sampler.pdf` call per axis)."""
    s_ax, t_ax = onb(n_o)
    a = u[0]
    vz = jnp.where(a < 0.5, n_o, jnp.where(a < 0.75, s_ax, t_ax))
    vx = jnp.where(a < 0.5, s_ax, jnp.where(a < 0.75, t_ax, n_o))
    vy = jnp.where(a < 0.5, t_ax, jnp.where(a < 0.75, n_o, s_ax))
    ch = jnp.clip(jnp.floor(u[1] * 3).astype(jnp.int32), 0, 2)
    r = sampler.sample(u[2], u[3])[ch]
    r_max = sampler.r_max[ch]
    h = jnp.sqrt(jnp.maximum(r_max * r_max - r * r, 0)) / mm
    cp, sp = unit_circle(u[4])  # the azimuth as `_probe` takes it
    start = x_o + (r / mm) * (cp * vx + sp * vy) - h * vz
    t0, t1, p0, p1 = all_hits(scene, start, vz)
    t0, t1, p0, p1 = t0[slot], t1[slot], p0[slot], p1[slot]
    ok0 = (t0 >= 0) & (t0 <= 2 * h)
    ok1 = (t1 >= 0) & (t1 <= 2 * h) & jnp.isfinite(t1)
    n_found = ok0.astype(x_o.dtype) + ok1.astype(x_o.dtype)
    take1 = jnp.where(ok0 & ok1, u[5] >= 0.5, ok1)
    t = jnp.where(take1, t1, t0)
    part = jnp.where(take1, p1, p0)
    t = jnp.where(jnp.isfinite(t), t, 0.0)
    x_i = start + t * vz
    n_i = slot_normal(scene, x_i, slot, part)
    d = (x_i - x_o) * mm
    pdf = 0.0
    for axis, pa in zip((n_o, s_ax, t_ax), _bssrdf._AXIS_P):
        along = dot(d, axis)
        r_a = jnp.sqrt(jnp.maximum(dot(d, d) - along * along, 0))
        pc = sampler.pdf(r_a)
        pdf = pdf + pa * jnp.mean(pc) * jnp.abs(dot(n_i, axis))
    valid = (n_found > 0) & (r < r_max) & (pdf > 0)
    pdf = jnp.where(valid, pdf / jnp.where(n_found > 0, n_found, 1.0), 1.0)
    return x_i, n_i, pdf, valid


@pytest.mark.parametrize("name", ["wholemilk", "marble"])
def test_probe_with_one_pdf_body_equals_the_per_axis_probe(name):
    """The probe with the shared sampler and the vmapped three-axis pdf against the
    earlier probe (one-shot sampler, a pdf call per axis), at 256 random probes of a
    sphere: the same points bit for bit, the same pdf within float32 rounding (the same
    operations, batched)."""
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), width=2, height=2)
    coeffs = _coeffs(name, jnp.float32)
    u = jnp.asarray(np.random.default_rng(1).random((256, 6)), jnp.float32)
    n_o = jnp.asarray([0.0, 0.6, 0.8], jnp.float32)
    x_o, mm, slot = 10.0 * n_o, jnp.asarray(1.0, jnp.float32), jnp.asarray(0)

    @jax.jit
    @jax.vmap
    def both(u):
        new = _bssrdf._probe(scene, x_o, n_o, slot, u, _bssrdf.dipole_sampler(coeffs), mm)
        old = _per_axis_probe(scene, x_o, n_o, slot, u, _one_shot_sampler(coeffs), mm)
        return new, old

    (x_i, n_i, pdf, valid), (x_ref, n_ref, pdf_ref, valid_ref) = jax.tree_util.tree_map(np.asarray, both(u))
    np.testing.assert_array_equal(valid, valid_ref)
    assert valid.mean() > 0.5
    np.testing.assert_array_equal(x_i, x_ref)
    np.testing.assert_array_equal(n_i, n_ref)
    np.testing.assert_allclose(pdf, pdf_ref, rtol=4e-7, atol=0)


@pytest.mark.slow
def test_milk_sphere_image_equals_the_earlier_probe_image(monkeypatch):
    """The whole render against the same render with the earlier probe and sampler
    (same key): equal within float32 rounding (XLA fuses the two programs differently,
    so bit equality is not claimed)."""
    scene = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), width=6, height=6, spp=2, sss_samples=4,
                              light_samples=1)
    key = jax.random.key(3)
    jax.clear_caches()
    new = np.asarray(render.render(scene, key, devices=1))
    monkeypatch.setattr(_bssrdf, "dipole_sampler", _one_shot_sampler)
    monkeypatch.setattr(_bssrdf, "_probe", _per_axis_probe)
    jax.clear_caches()
    old = np.asarray(render.render(scene, key, devices=1))
    jax.clear_caches()
    assert np.all(np.isfinite(new)) and new.mean() > 0
    np.testing.assert_allclose(new, old, rtol=1e-5, atol=1e-6 * new.max())


def _image_with_options(scene, key, options: dict):
    import equinox as eqx

    fn = eqx.filter_jit(lambda sc, k: render.render(sc, k, devices=1))
    return np.asarray(fn.lower(scene, key).compile(options)(scene, key))


@pytest.mark.parametrize("name", ["glass_sphere", pytest.param("milk_sphere", marks=pytest.mark.slow)])
def test_the_render_compiler_options_give_the_same_image(name):
    """The CPU render program's compiler options (`_integrator.COMPILER_OPTIONS`: XLA's
    elemental fusion emitters and LLVM's optimisation level 1, which compile faster, and
    YNNPACK for dots and convolutions but not for reductions, which renders faster)
    against each of them at XLA's default (its MLIR fusion emitters; level 2; YNNPACK's
    reductions too), same key: the
    same computation rounded differently, checked in float64, where that rounding is
    ~1e-15 of a value: rtol 1e-12 leaves a thousandfold margin over it and fails any
    change of the arithmetic above 1e-12. (In float32 the programs, fused differently,
    differed by 1-9 ulp in a few of the 144 values of milk_sphere, and by up to 3e-7
    relative in 23 of glass_sphere's since the render is traced without nested jits,
    `render._staging`; bit for bit before.)"""
    if jax.default_backend() != "cpu":
        pytest.skip("CPU compiler options")
    from render._integrator import compiler_options

    ours_opts = compiler_options("cpu")
    assert ours_opts["xla_cpu_use_fusion_emitters"] is False
    assert "REDUCE" not in ours_opts["xla_cpu_experimental_ynn_fusion_type"]
    assert ours_opts["xla_backend_optimization_level"] == 1
    over = dict(spp=2, sss_samples=2, light_samples=1) if name == "milk_sphere" else dict(spp=2)
    scene = render.load_scene(os.path.join(SCENES, f"{name}.toml"), width=8, height=6, dtype=jnp.float64, **over)
    key = jax.random.key(5)
    ours = _image_with_options(scene, key, ours_opts)
    assert np.all(np.isfinite(ours)) and ours.max() > 0 and ours.dtype == np.float64
    emitters = _image_with_options(scene, key, dict(ours_opts, xla_cpu_use_fusion_emitters=True))
    np.testing.assert_allclose(ours, emitters, rtol=1e-12, atol=0)
    level2 = _image_with_options(scene, key, dict(ours_opts, xla_backend_optimization_level=2))
    np.testing.assert_allclose(ours, level2, rtol=1e-12, atol=0)
    ynn = _image_with_options(scene, key, {k: v for k, v in ours_opts.items() if k != "xla_cpu_experimental_ynn_fusion_type"})
    np.testing.assert_allclose(ours, ynn, rtol=1e-12, atol=0)
