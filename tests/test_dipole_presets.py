"""Measured presets: completeness against the TOML table, conventions, lookup errors."""

import importlib.resources
import tomllib

import equinox as eqx
import jax
import numpy as np
import pytest

import dipole

TABLE = tomllib.loads(
    importlib.resources.files("dipole").joinpath("data", "materials.toml").read_text()
)
JENSEN = sorted(TABLE["jensen2001"])
NARASIMHAN = sorted(TABLE["narasimhan2006"])

total_rd = jax.jit(dipole.total_diffuse_reflectance, static_argnames="fdr")


def test_every_row_present():
    assert set(dipole.presets) == set(JENSEN) | set(NARASIMHAN)
    assert len(JENSEN) == 12 and len(NARASIMHAN) == 35
    for name in JENSEN + NARASIMHAN:
        p = dipole.preset(name)
        assert isinstance(p, dipole.Preset) and isinstance(p, eqx.Module)
        assert p.name == name
        for leaf in (p.sigma_a, p.sigma_s, p.g):
            assert np.shape(leaf) == (3,)
        assert np.shape(p.eta) == ()
        # Array leaves (dynamic), descriptive fields static.
        assert len(jax.tree_util.tree_leaves(p)) == 4


@pytest.mark.parametrize("name", JENSEN)
def test_jensen_rows_store_reduced_scattering_with_g_zero(name):
    # J01's table gives sigma_s' only: stored as sigma_s = sigma_s', g = 0.
    row, p = TABLE["jensen2001"][name], dipole.preset(name)
    np.testing.assert_array_equal(p.sigma_s, row["sigma_s_prime"])
    np.testing.assert_array_equal(p.g, 0.0)
    np.testing.assert_array_equal(p.sigma_a, row["sigma_a"])
    assert float(p.eta) == row["eta"]
    assert p.table == "jensen2001"


@pytest.mark.parametrize("name", NARASIMHAN)
def test_narasimhan_rows_store_unreduced_scattering_and_g(name):
    row, p = TABLE["narasimhan2006"][name], dipole.preset(name)
    np.testing.assert_array_equal(p.sigma_s, row["sigma_s"])
    np.testing.assert_array_equal(p.g, row["g"])
    np.testing.assert_array_equal(p.sigma_a, row["sigma_a"])
    # sigma_s (1 - g) agrees with pbrt-v3's sigma_s' column up to Mitsuba's rounding.
    np.testing.assert_allclose(p.sigma_s * (1 - p.g), row["sigma_s_prime"], rtol=2e-2, atol=2e-5)


def test_wholemilk_matches_the_table():
    # J01 measured parameters as stored in pbrt-v3 src/core/medium.cpp (mm^-1), eta 1.3
    # from Mitsuba 0.6 src/medium/materials.h.
    p = dipole.preset("wholemilk")
    np.testing.assert_array_equal(p.sigma_s, [2.55, 3.21, 3.77])
    np.testing.assert_array_equal(p.sigma_a, [0.0011, 0.0024, 0.014])
    np.testing.assert_array_equal(p.g, [0.0, 0.0, 0.0])
    assert float(p.eta) == 1.3


def test_unknown_name_suggests_nearest():
    with pytest.raises(dipole.UnknownPresetError) as info:
        dipole.preset("wholemlik")
    assert isinstance(info.value, ValueError) and not isinstance(info.value, KeyError)
    assert "'wholemilk'" in str(info.value).split("Valid names")[0]
    with pytest.raises(ValueError, match="Unknown material preset"):
        dipole.preset("no such thing at all")


@pytest.mark.parametrize("name", JENSEN)
def test_closed_form_reflectance_reproduces_the_table(name):
    # materials.toml's Rd_closed_form was computed with the J01 F_dr fit (file header),
    # rounded to 3 decimals.
    p, row = dipole.preset(name), TABLE["jensen2001"][name]
    rd_fit = total_rd(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="fit")
    np.testing.assert_allclose(rd_fit, row["Rd_closed_form"], atol=2e-3)
    # The exact F_dr moves it very little.
    rd_exact = total_rd(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="exact")
    np.testing.assert_allclose(rd_exact, rd_fit, atol=2e-4)


@pytest.mark.parametrize("name", NARASIMHAN)
def test_closed_form_reflectance_narasimhan(name):
    p, row = dipole.preset(name), TABLE["narasimhan2006"][name]
    np.testing.assert_allclose(
        total_rd(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="fit"), row["Rd_closed_form"], atol=2e-3
    )


@pytest.mark.parametrize("name", [n for n in JENSEN if "Rd_secondary" in TABLE["jensen2001"][n]])
def test_jensen_printed_reflectance(name):
    # Rd_secondary: J01's own Rd column as transcribed in third-party presets; the TOML
    # says it agrees with the closed form to about +-0.01 (cream R is 0.976 vs 0.987).
    row = TABLE["jensen2001"][name]
    p = dipole.preset(name)
    np.testing.assert_allclose(
        total_rd(p.sigma_a, p.sigma_s, p.g, p.eta, fdr="fit"), row["Rd_secondary"], atol=0.012
    )


@pytest.mark.parametrize("name", JENSEN + NARASIMHAN)
def test_validity_flag_agrees_with_table_notes(name):
    p = dipole.preset(name)
    flagged = any("dipole is inaccurate" in note for note in p.notes)
    assert p.dipole_valid == (not flagged)
    notes = dipole.validity_notes(name)
    assert set(p.notes) <= set(notes)
    assert any("inaccurate" in n for n in notes) == (not p.dipole_valid)


def test_presets_work_under_jit():
    p = dipole.preset("regular_milk")
    out = jax.jit(lambda q: dipole.total_diffuse_reflectance(q.sigma_a, q.sigma_s, q.g, q.eta))(p)
    assert out.shape == (3,) and np.all(np.isfinite(out))
