"""README.md's model ladder ("| scene | model | rel. RMSE (8x8) | mean error | ..."): the
PBD rows at the table's own setting and the random-walk rows at a quarter of its samples
per render, rerun and compared with the printed numbers within the noise of both
measurements and the reference's (tests/_rerun.py). The "dipole" rows are checked in
test_readme_tables.py, the "dipole+ss" rows in the default run
(test_render_translucent.py::test_dipole_against_volumetric_reference). Slow: CI runs
them."""

from __future__ import annotations

import pytest

import _rerun
from _model_error import LADDER, LADDER_SETTINGS
from _rerun import WALK_SPP
from test_render_translucent import doc_variance



@pytest.fixture(scope="module", autouse=True)
def _drop_renders():
    yield
    _rerun.clear()


PBD_CASES = [k for k in LADDER if k[1] == "pbd"]
WALK_CASES = [k for k in LADDER if k[1] == "random_walk"]


@pytest.mark.slow
@pytest.mark.parametrize("name, model", PBD_CASES)
def test_ladder_pbd_rows_at_the_readme_setting(name, model):
    """The ladder's PBD rows: two renders at the table's own setting (one render there,
    so its variance is twice that of our average)."""
    s = LADDER_SETTINGS
    _rerun.check(name, model, s.spp, s.sss_samples, LADDER[name, model],
                 doc_variance(s.spp, s.sss_samples, s.spp, s.sss_samples), "ladder")


@pytest.mark.slow
@pytest.mark.parametrize("name, model", WALK_CASES)
def test_ladder_random_walk_rows(name, model):
    """The ladder's random-walk rows (one render at walk_spp) against two renders at
    WALK_SPP each: at the README's 256 spp the table's own noise is at most that of our
    average, so the bound holds; it is wide (the walk's noise per block is most of its
    RMSE), and the mean error is the claim it checks (README: "within 1.5 %")."""
    s = LADDER_SETTINGS
    _rerun.check(name, model, WALK_SPP, s.sss_samples, LADDER[name, model],
                 doc_variance(s.walk_spp, s.sss_samples, WALK_SPP, s.sss_samples), "ladder")
