"""README.md's tables against the same computation, rerun: the accuracy table (the dipole
against Mitsuba's volumetric references, both column groups), the model ladder (dipole,
dipole + single scattering, PBD, random walk) and the glass of milk under Whitted and
path transport.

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
import re
import sys

import jax
import numpy as np
import pytest

import jax.numpy as jnp
import render
from render._image_io import read_image
from _model_error import (ACCURACY, ACCURACY_NOISE, ACCURACY_SPP, ACCURACY_SSS, DIFFUSION_VS_VOLPATH, LADDER,
                          LADDER_NOISE, LADDER_SETTINGS, ModelError)
from _readme import README, percent, printed_to, table
from test_render_translucent import (K_SE, VOLPATH, _reference_noise, assert_within_model_error, doc_variance,
                                     volpath_statistics)

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
import accuracy  # noqa: E402
import ladder  # noqa: E402
import transport  # noqa: E402

SEED = 10  # keys 10 and 11: independent of the keys the tables were measured with (0, 1)
# per-render settings of the reruns where the table's own are too slow for CI
DIFFUSION_SPP, DIFFUSION_SSS = 64, 16  # the accuracy table's diffusion-only columns (glass_of_milk: 32)
WALK_SPP = 64  # the ladder's random-walk rows (README: 256, one render)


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


# --- reruns: slow ------------------------------------------------------------------

_renders: dict = {}


def _pair(name: str, model: str, spp: int, sss: int):
    """Two renders of the table's scene (1/8 resolution, the benchmark's own scene
    construction) with keys SEED and SEED + 1; shared between the tables' checks."""
    key = (name, model, spp, sss)
    if key not in _renders:
        scene = ladder.scene_for(name, model, spp, sss)
        _renders[key] = tuple(np.asarray(render.render(scene, jax.random.key(SEED + i))) for i in range(2))
    return _renders[key]


def _check(name, model, spp, sss, doc: ModelError, doc_var: float, what: str):
    ref, noise = accuracy.reference(name)
    a, b = _pair(name, model, spp, sss)
    st = volpath_statistics(a, b, ref, noise)
    print(what, name, model, spp, sss, {k: round(v, 5) for k, v in st.items()})
    assert_within_model_error(st, doc, f"{what}: {name} {model}", doc_var)


@pytest.fixture(scope="module", autouse=True)
def _drop_renders():
    yield
    _renders.clear()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(DIFFUSION_VS_VOLPATH))
def test_accuracy_table_diffusion_only_columns(name):
    """The accuracy table's "diffusion only" columns (README's setting: one render at
    ACCURACY_SPP x ACCURACY_SSS) against two renders at 64 x 16 (glass_of_milk 32 x 16)
    of diffusion alone; the "+ single scattering" columns are checked in the default run
    (test_render_translucent.py::test_dipole_against_volumetric_reference)."""
    spp = DIFFUSION_SPP // 2 if name == "glass_of_milk" else DIFFUSION_SPP
    _check(name, "dipole", spp, DIFFUSION_SSS, DIFFUSION_VS_VOLPATH[name],
           doc_variance(ACCURACY_SPP, ACCURACY_SSS, spp, DIFFUSION_SSS), "accuracy table, diffusion only")


LADDER_CASES = [k for k in LADDER if k[1] != "random_walk"]
WALK_CASES = [k for k in LADDER if k[1] == "random_walk"]


@pytest.mark.slow
@pytest.mark.parametrize("name, model", LADDER_CASES)
def test_ladder_bssrdf_rows_at_the_readme_setting(name, model):
    """The ladder's dipole, dipole+ss and PBD rows: two renders at the table's own
    setting (one render there, so its variance is twice that of our average)."""
    s = LADDER_SETTINGS
    _check(name, model, s.spp, s.sss_samples, LADDER[name, model],
           doc_variance(s.spp, s.sss_samples, s.spp, s.sss_samples), "ladder")


@pytest.mark.slow
@pytest.mark.parametrize("name, model", WALK_CASES)
def test_ladder_random_walk_rows(name, model):
    """The ladder's random-walk rows (one render at walk_spp) against two renders at
    WALK_SPP each: at the README's 256 spp the table's own noise is at most that of our
    average, so the bound holds; it is wide (the walk's noise per block is most of its
    RMSE), and the mean error is the claim it checks (README: "within 1.5 %")."""
    s = LADDER_SETTINGS
    _check(name, model, WALK_SPP, s.sss_samples, LADDER[name, model],
           doc_variance(s.walk_spp, s.sss_samples, WALK_SPP, s.sss_samples), "ladder")


# --- the glass of milk, Whitted against path transport ---------------------------------


def _transport_claims():
    """The README's sentence "... the glass of milk's table region goes from A % to B %
    against the reference (whole image C % to D % ...; `python benchmarks/transport.py
    --scene glass_of_milk --spp S --sss-samples N`)": {(transport, region): value} and
    the settings; or the same numbers from the table that script prints, where the README
    has it ("| transport | mean error: image | table | rest | ...")."""
    text = open(README, encoding="utf-8").read()
    try:
        t = table("transport", "mean error: image", "table")
    except AssertionError:
        t = None
    if t is not None:
        flags = t.command("transport.py")
        rows = t.records("transport")
        claims = {(tr, region): percent(rows[(tr,)][t.column(col)])
                  for tr in ("whitted", "path") for region, col in (("image", "mean error: image"), ("table", "table"),
                                                                   ("rest", "rest"))}
        cells = {k: rows[(k[0],)][t.column("mean error: image" if k[1] == "image" else k[1])] for k in claims}
    else:
        m = re.search(r"table region goes from ([+-−]?[\d.]+) ?% to ([+-−]?[\d.]+) ?%.*?whole image\s+"
                      r"([+-−]?[\d.]+) ?% to ([+-−]?[\d.]+) ?%.*?`python benchmarks/transport.py([^`]*)`", text, re.S)
        assert m, "README.md: the glass of milk's Whitted/path sentence (or the transport table) is not found"
        vals = [g.replace("−", "-") for g in m.groups()[:4]]
        keys = [("whitted", "table"), ("path", "table"), ("whitted", "image"), ("path", "image")]
        cells = {k: v + "%" for k, v in zip(keys, vals)}
        claims = {k: float(v) / 100 for k, v in zip(keys, vals)}
        words = m.group(5).split()
        flags = {w: words[i + 1] for i, w in enumerate(words[:-1]) if w.startswith("--")}
    return claims, cells, flags


@pytest.mark.slow
def test_glass_of_milk_whitted_against_path_transport():
    """The glass of milk's mean error over the table's pixels (light through the glass:
    the caustics, path transport only) and the whole image, per transport, as the README
    prints them, against two renders at the README's setting (benchmarks/transport.py's
    computation: pixels whose every sample first meets the table). Bound: 4 standard
    errors of (ours + the README's single render, which has twice our average's
    variance) over the region's pixels, plus the reference's noise per pixel over
    sqrt(pixels), plus the printed digit."""
    claims, cells, flags = _transport_claims()
    assert flags.get("--scene", "glass_of_milk") == "glass_of_milk"
    spp, sss = int(flags.get("--spp", 16)), int(flags.get("--sss-samples", 8))
    ref = np.asarray(read_image(os.path.join(transport.ROOT, "tests", "data",
                                                    transport.REFERENCES["glass_of_milk"])), np.float64)
    _, ref_noise = accuracy.reference("glass_of_milk")
    checked = []
    for tr in ("whitted", "path"):
        imgs, shapes = [], []
        for i in range(2):
            img, shape = _transport_render(tr, spp, sss, SEED + i)
            imgs.append(img)
            shapes.append(shape)
        a, b = imgs
        table_px = (shapes[0] == 0) & (shapes[1] == 0)
        for region, mask in (("image", np.ones_like(table_px)), ("table", table_px)):
            if (tr, region) not in claims:
                continue
            n = int(mask.sum())
            c = 0.5 * (a + b)
            mr = ref[mask].mean()
            me = float(c[mask].mean() / mr - 1)
            half = (0.5 * (a - b) / mr)[mask].mean(-1)
            se_ours = float(np.sqrt(np.sum(half**2)) / n)
            se_ref = ref_noise * ref.mean() / mr / np.sqrt(n)
            bound = K_SE * np.sqrt(3 * se_ours**2 + se_ref**2) + printed_to(cells[tr, region])
            print(tr, region, n, f"ours {me:+.4f} README {claims[tr, region]:+.4f} bound {bound:.4f}")
            checked.append((tr, region, me, claims[tr, region], bound))
    for tr, region, me, doc, bound in checked:
        assert abs(me - doc) <= bound, f"{tr} {region}: {me:+.4f} vs README {doc:+.4f}, bound {bound:.4f}"


def _transport_render(tr: str, spp: int, sss: int, seed: int):
    from render._integrator import COMPONENTS

    scene = render.load_scene(os.path.join(transport.ROOT, "examples", "scenes", "glass_of_milk.toml"), spp=spp,
                              sss_samples=sss, transport=tr, dtype=jnp.float32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    views = {k: np.asarray(v, np.float64) for k, v in render.render(scene, jax.random.key(seed), aovs=True).items()}
    return sum(views[k] for k in COMPONENTS), views["shape"][..., 0]
