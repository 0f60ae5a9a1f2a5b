"""README.md's tables against the same computation, rerun: the accuracy table (the dipole
against Mitsuba's volumetric references: the "diffusion only" columns here, the "+ single
scattering" ones in test_render_translucent.py's default-run test) and the model ladder's
"dipole" rows (the same renders); the ladder's PBD and random-walk rows are in
test_readme_ladder.py, the glass of milk under Whitted and path transport in
test_readme_transport.py, and the ladder's "dipole+ss" rows in the default run's
test_render_translucent.py::test_dipole_against_volumetric_reference (the same renders as
the accuracy table's "+ single scattering" columns).

The tables are read from README.md by their headers (tests/_readme.py), and their
settings from the command printed above them, so a stale README fails and a pasted new
table is what gets checked. Each check renders the table's scene twice with independent
keys and bounds the difference to the printed number by the noise of both measurements
and the reference's (`assert_within_model_error` in test_render_translucent.py); the
times are benchmarks, not checked. The reruns are `slow` (CI runs them); the checks that
need no rendering are in the default run.
"""

from __future__ import annotations

import os

import pytest

import _rerun
from _model_error import (ACCURACY, ACCURACY_NOISE, ACCURACY_SPP, ACCURACY_SSS, DIFFUSION_VS_VOLPATH, LADDER,
                          LADDER_NOISE, LADDER_SETTINGS)
from _readme import README, percent, printed_to, table
from _rerun import WALK_SPP, ladder
from test_render_translucent import VOLPATH, _reference_noise, doc_variance

# per-render settings of the diffusion-only rerun (the README's: one render at 128 x 32)
DIFFUSION_SPP, DIFFUSION_SSS = 64, 16  # glass_of_milk: 16 spp


# --- no rendering: the default run --------------------------------------------------


def test_reference_noise_columns_are_the_notes():
    """Both tables' "reference noise" column is the reference's notes
    (tests/data/*.noise.txt: RMSE of two independent halves per block), to the printed
    digit."""
    for name, noise in ACCURACY_NOISE.items():
        _, notes, block = VOLPATH[name]
        assert abs(noise - _reference_noise(notes, block)) <= 0.0005 + 1e-12, name
    for (name, model), noise in LADDER_NOISE.items():
        _, notes, block = VOLPATH[name]
        assert abs(noise - _reference_noise(notes, block)) <= 0.0005 + 1e-12, (name, model)


def test_tables_name_known_scenes_models_and_settings():
    """Every row names a scene with a reference and (ladder) a model the script knows;
    the accuracy table covers every scene with a reference; the settings the commands
    above the tables name are at least the reruns' (so the reruns' noise bounds theirs)."""
    assert {row[0] for row in ACCURACY.rows} == set(VOLPATH)
    assert set(LADDER_SETTINGS.scenes) <= set(VOLPATH)
    assert set(LADDER_SETTINGS.models) <= set(ladder.MODELS)
    doc_variance(ACCURACY_SPP, ACCURACY_SSS, DIFFUSION_SPP, DIFFUSION_SSS)
    doc_variance(LADDER_SETTINGS.walk_spp, LADDER_SETTINGS.sss_samples, WALK_SPP, LADDER_SETTINGS.sss_samples)


def test_readme_parser_reads_by_header(tmp_path):
    """The table reader finds a table by its header wherever it is, keys rows by cells,
    reads the command above it, and refuses a missing table or a non-percentage."""
    p = tmp_path / "R.md"
    p.write_text("text\n`python benchmarks/ladder.py --spp 8 --scenes a,b --quick`\n\n"
                 "| scene | model | rel. RMSE (8x8) |\n|---|---|---|\n| a | m | +1.5 % |\n| b | m | 12% |\n\nend\n")
    t = table("scene", "model", path=str(p))
    assert t.command("ladder.py") == {"--spp": "8", "--scenes": "a,b", "--quick": ""}
    rec = t.records("scene", "model")
    assert percent(rec[("a", "m")][2]) == pytest.approx(0.015) and percent(rec[("b", "m")][2]) == pytest.approx(0.12)
    assert printed_to("12%") == pytest.approx(0.005) and printed_to("0.31") == pytest.approx(0.005)
    with pytest.raises(AssertionError, match="expected one table"):
        table("scene", "nothing", path=str(p))
    with pytest.raises(AssertionError, match="percentage"):
        percent("256*")
    assert os.path.exists(README)


# --- reruns: slow ------------------------------------------------------------


@pytest.fixture(scope="module", autouse=True)
def _drop_renders():
    yield
    _rerun.clear()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(DIFFUSION_VS_VOLPATH))
def test_accuracy_table_diffusion_only_columns(name):
    """The accuracy table's "diffusion only" columns (README's setting: one render at
    ACCURACY_SPP x ACCURACY_SSS) against two renders at 64 x 16 (glass_of_milk 16 x 16)
    of diffusion alone; the "+ single scattering" columns are checked in the default run
    (test_render_translucent.py::test_dipole_against_volumetric_reference)."""
    spp = DIFFUSION_SPP // 4 if name == "glass_of_milk" else DIFFUSION_SPP
    _rerun.check(name, "dipole", spp, DIFFUSION_SSS, DIFFUSION_VS_VOLPATH[name],
                 doc_variance(ACCURACY_SPP, ACCURACY_SSS, spp, DIFFUSION_SSS), "accuracy table, diffusion only")


@pytest.mark.slow
@pytest.mark.parametrize("name", [k[0] for k in LADDER if k[1] == "dipole"])
def test_ladder_dipole_rows(name):
    """The ladder's "dipole" rows (diffusion alone, one render at the ladder's setting)
    against two renders at that setting, shared with the diffusion-only columns above
    when the settings agree."""
    s = LADDER_SETTINGS
    _rerun.check(name, "dipole", s.spp, s.sss_samples, LADDER[name, "dipole"],
                 doc_variance(s.spp, s.sss_samples, s.spp, s.sss_samples), "ladder")
