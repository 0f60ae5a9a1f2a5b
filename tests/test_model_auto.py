"""`model = "auto"` (render/_auto.py): the rules pick the documented model on constructed
media and objects, the command line prints the choice (render, bench and fit on stderr,
trace on stdout), the override and the tolerance reach the loader, bad input exits 2
before JAX is imported, the rules' table is the measured one in docs/benchmarks.md, and
where auto picks a cheaper model its render is within the tolerance of the random walk's
(exact transport) on the same scene, with a bound from both renders' noise."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest

import dipole
import render
from render import _auto

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def sphere_scene(material: dict, radius: float, *, glass: bool = False, transport: str | None = None, res: int = 8):
    """A translucent sphere of `material` (mm_per_unit 1 unless given) at the origin, in
    air or (glass=True) inside a glass sphere 10 % larger."""
    mat = {"type": "translucent", "model": "auto"} | material
    shapes = [{"type": "sphere", "center": [0, 0, 0], "radius": radius, "material": "m", "priority": 1}]
    mats = {"m": mat}
    if glass:
        mats["glass"] = {"type": "dielectric", "ior": 1.5}
        shapes.append({"type": "sphere", "center": [0, 0, 0], "radius": 1.1 * radius, "material": "glass"})
    d = {"camera": {"eye": [0, 0, 6.0 * radius], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 22,
                    "width": res, "height": res},
         "lights": [{"type": "directional", "direction": [0.5, -0.5, -1.0], "irradiance": 3.0}],
         "materials": mats, "shapes": shapes}
    if transport:
        d["render"] = {"transport": transport}
    return d


def choice(d, **kw) -> _auto.ModelChoice:
    (c,) = _check(d, **kw).models
    return c


def _check(d, **kw):
    """The loader's checks without building the scene (no JAX)."""
    from render._loader import check_dict

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", render.DipoleValidityWarning)
        return check_dict(d, **kw)


# -- the rules on constructed cases (plain Python, no JAX) ----------------------------------
def test_a_thick_milk_sphere_does_not_get_the_random_walk():
    c = choice(sphere_scene({"preset": "wholemilk"}, radius=10.0))  # 25-38 transport mfp in radius
    assert c.model in ("dipole", "pbd"), c.line()
    assert c.boundary == "air" and c.size == pytest.approx(25.5, rel=0.01)
    assert c.error(c.model) <= 3.0


@pytest.mark.parametrize("material, radius", [
    ({"preset": "ketchup"}, 2.0),                      # reduced albedo 0.02 in blue
    ({"preset": "merlot"}, 5.0),                       # wine: almost no scattering
    ({"preset": "marble", "mm_per_unit": 0.2}, 1.0),   # marble 0.2 mm in radius: 0.44 mfp
    ({"sigma_a": 0.3, "sigma_s": 0.7, "ior": 1.3}, 2.0),  # a small low-albedo sphere
], ids=["ketchup", "wine", "thin-marble", "small-low-albedo"])
def test_ketchup_wine_thin_marble_and_a_small_low_albedo_sphere_get_the_random_walk(material, radius):
    c = choice(sphere_scene(material, radius))
    assert c.model == "random_walk", c.line()


def test_a_thin_marble_slab_gets_the_random_walk():
    d = sphere_scene({"preset": "marble", "ior": 1.5}, radius=1.0)
    d["shapes"] = [{"type": "cylinder", "base": [0, 0, 0], "axis": [0, 0, 1], "radius": 10.0, "height": 0.2,
                    "material": "m"}]  # 0.2 mm thick: half-height 0.1 mm, 0.22 mfp
    c = choice(d)
    assert c.model == "random_walk" and c.size == pytest.approx(0.1 * 2.192, rel=0.01), c.line()


def test_a_plane_is_semi_infinite():
    d = sphere_scene({"preset": "wholemilk"}, radius=1.0)
    d["shapes"] = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "m"}]
    c = choice(d)
    assert math.isinf(c.size) and "semi-infinite" in c.line()
    # the table's thickest column holds beyond it
    assert c.error("dipole") == pytest.approx(_auto.expected_error("dipole", "air", *_auto_reduced("wholemilk", 1e9)))


def _auto_reduced(preset, extent_mm):
    p = dipole.preset_table()[preset]
    albedo, st = _auto.reduced(p.sigma_a, p.sigma_s, p.g)
    return albedo, st * extent_mm


def test_tolerance_50_percent_takes_the_dipole_and_a_tiny_one_the_random_walk():
    d = sphere_scene({"preset": "marble", "mm_per_unit": 2.0, "ior": 1.5}, radius=1.0)  # marble_scales' small one
    assert choice(d, sss_tolerance=50).model == "dipole"
    assert choice(d, sss_tolerance=1e-3).model == "random_walk"
    milk = sphere_scene({"preset": "wholemilk"}, radius=10.0)
    assert choice(milk, sss_tolerance=50).model == "dipole"
    assert choice(milk, sss_tolerance=0.01).model == "random_walk"


def test_the_default_tolerance_is_3_percent_and_monotone():
    d = sphere_scene({"preset": "skimmilk"}, radius=5.0)
    assert choice(d).tolerance == 3.0
    # a tighter tolerance never picks a cheaper model
    order = [_auto.COST_ORDER.index(choice(d, sss_tolerance=t).model) for t in (100, 30, 10, 3, 1, 0.3, 0.01)]
    assert order == sorted(order) and order[0] == 0 and order[-1] == 2


def test_nested_in_glass_uses_the_nested_rows():
    c = choice(sphere_scene({"preset": "skimmilk"}, radius=8.0, glass=True))
    assert c.boundary == "nested"
    assert c.error("pbd") == pytest.approx(_auto.expected_error("pbd", "nested", *_auto_reduced("skimmilk", 8.0)))
    free = choice(sphere_scene({"preset": "skimmilk"}, radius=8.0))
    assert free.boundary == "air"


def test_index_matched_medium_uses_the_matched_rows():
    c = choice(sphere_scene({"preset": "wholemilk", "ior": 1.0}, radius=10.0))
    assert c.boundary == "matched"


def test_without_the_random_walk_auto_takes_the_least_error_and_says_why():
    c = choice(sphere_scene({"preset": "ketchup"}, radius=2.0, transport="path"))
    assert c.model == "random_walk"  # path transport walks random-walk media too
    c = choice(sphere_scene({"preset": "ketchup"}, radius=2.0), branching="tree")
    assert c.model in ("dipole", "pbd")
    assert 'random walk not available: branching = "tree"' in c.line()


def test_expected_error_is_the_table_at_its_points_and_between_them():
    """At a grid point the expected error is that cell's |error|; between two it lies
    between them; below the smallest albedo or size there is none."""
    t = _auto.ERRORS["air"]["dipole"]
    for i, a in enumerate(_auto.ALBEDOS):
        for j, s in enumerate(_auto.SIZES):
            assert _auto.expected_error("dipole", "air", a, s) == pytest.approx(abs(t[i][j]))
    mid = _auto.expected_error("dipole", "air", 0.99, math.sqrt(10 * 30))
    lo, hi = sorted((abs(t[3][2]), abs(t[3][3])))
    assert lo <= mid <= hi
    assert _auto.expected_error("dipole", "air", 0.4, 10) is None
    assert _auto.expected_error("pbd", "air", 0.99, 0.5) is None
    assert _auto.expected_error("random_walk", "air", 0.1, 0.1) == 0.0
    # the worst channel counts
    rgb = _auto.expected_error("dipole", "air", [0.999, 0.999, 0.5], [30, 30, 30])
    assert rgb == pytest.approx(max(abs(t[4][3]), abs(t[0][3])))


def test_the_rules_table_is_the_measured_table_in_docs_benchmarks():
    """ERRORS is the table `python benchmarks/auto_rules.py` printed, as published in
    docs/benchmarks.md: one cell changed in either place fails here."""
    with open(os.path.join(ROOT, "docs", "benchmarks.md"), encoding="utf-8") as f:
        text = f.read()
    rows = re.findall(r"^\| (matched|air|nested) \| ([\d.]+) \| ([\d.]+) \| ([+-][\d.]+)% \+- [\d.]+% "
                      r"\| ([+-][\d.]+)% \+- [\d.]+% \|", text, flags=re.M)
    assert len(rows) == len(_auto.BOUNDARIES) * len(_auto.ALBEDOS) * len(_auto.SIZES)
    for b, a, s, dip, pbd in rows:
        i, j = _auto.ALBEDOS.index(float(a)), _auto.SIZES.index(float(s))
        assert _auto.ERRORS[b]["dipole"][i][j] == float(dip), (b, a, s)
        assert _auto.ERRORS[b]["pbd"][i][j] == float(pbd), (b, a, s)


# -- the scene API and the override -------------------------------------------------------
def test_choice_is_static_exposed_and_the_override_works():
    d = sphere_scene({"preset": "wholemilk", "model": "dipole"}, radius=10.0)
    scene = render.scene_from_dict(d, sss_model="auto")
    (c,) = scene.structure.model_choices().values()
    info = scene.structure.material("m")
    assert info.model == c.model and info.choice is c
    # the file's "auto" replaced by an explicit model: no choice is recorded
    d2 = sphere_scene({"preset": "wholemilk"}, radius=10.0)
    fixed = render.scene_from_dict(d2, sss_model="pbd")
    assert fixed.structure.material("m").model == "pbd" and fixed.structure.model_choices() == {}
    # the choice does not take part in equality: same models, same compiled program
    explicit = render.scene_from_dict(sphere_scene({"preset": "wholemilk", "model": c.model}, radius=10.0))
    assert explicit.structure == scene.structure and hash(explicit.structure) == hash(scene.structure)


def test_rechoose_applies_the_same_rule_to_other_coefficients():
    """What a fitter needs: the rule again at fitted coefficients, on the same solids."""
    c = choice(sphere_scene({"preset": "wholemilk"}, radius=10.0))
    p = dipole.preset_table()["wholemilk"]
    same = c.rechoose(p.sigma_a, p.sigma_s, p.g)
    assert same == c
    k = dipole.preset_table()["ketchup"]
    assert c.rechoose(k.sigma_a, k.sigma_s, k.g).model == "random_walk"
    assert c.rechoose(p.sigma_a, p.sigma_s, p.g, tolerance=0.01).model == "random_walk"
    glass = choice(sphere_scene({"preset": "wholemilk"}, radius=10.0, glass=True))
    assert glass.rechoose(p.sigma_a, p.sigma_s, p.g).boundary == "nested"


def test_load_scene_takes_the_tolerance(tmp_path):
    path = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")
    loose = render.check_scene(path, sss_model="auto", sss_tolerance=50)
    tight = render.check_scene(path, sss_model="auto", sss_tolerance=0.01)
    assert [c.model for c in loose.models] == ["dipole"] and [c.model for c in tight.models] == ["random_walk"]


@pytest.mark.parametrize("value", [0, -1, float("nan"), float("inf"), "3", True])
def test_a_bad_tolerance_is_refused_naming_the_keyword(value):
    with pytest.raises(render.SceneError, match=r"sss_tolerance must be a positive number"):
        _check(sphere_scene({"preset": "wholemilk"}, radius=10.0), sss_tolerance=value)


def test_an_unknown_model_names_the_file_key_and_auto(tmp_path):
    d = sphere_scene({"preset": "wholemilk", "model": "Auto"}, radius=10.0)
    with pytest.raises(render.SceneError, match=r"<dict>: \[materials\.m\] model must be one of 'dipole', 'pbd', "
                                                r"'random_walk', got \"Auto\" \(did you mean 'auto'\?\); or 'auto'"):
        _check(d)


# -- the command line ---------------------------------------------------------------------
def _env():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS",)}
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["GLASSMILK_NO_CACHE"] = "1"
    return env


def _run(*args):
    return subprocess.run([sys.executable, "-X", "importtime", "-m", "glassmilk", *args], capture_output=True,
                          text=True, env=_env(), timeout=300, cwd=ROOT)


def _lines(stderr):
    return [ln for ln in stderr.splitlines() if not ln.startswith("import time:")]


def _imported(stderr):
    return {m.group(1).split(".")[0] for m in re.finditer(r"import time:\s+\d+ \|\s+\d+ \|\s+(\S+)", stderr)}


MILK = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")


@pytest.mark.parametrize("args, needle", [
    (["render", MILK, "-o", "{dir}/x.png", "--sss-model", "auto", "--sss-tolerance", "0"],
     "--sss-tolerance must be a positive number (percent, e.g. 3), got 0"),
    (["bench", MILK, "--sss-tolerance", "-2"], "--sss-tolerance must be a positive number"),
    (["trace", MILK, "--pixel", "0", "0", "--sss-tolerance", "nan"], "--sss-tolerance must be a positive number"),
    (["render", MILK, "-o", "{dir}/x.png", "--sss-model", "autp"], "argument --sss-model: invalid choice: 'autp'"),
    (["render", "{bad}", "-o", "{dir}/x.png"], "[materials.milk] model must be one of"),
])
def test_bad_model_or_tolerance_exits_2_before_jax(args, needle, tmp_path):
    bad = tmp_path / "bad.toml"
    with open(MILK) as f:
        bad.write_text(f.read().replace('preset = "wholemilk"', 'preset = "wholemilk"\nmodel = "automatic"'))
    args = [a.replace("{bad}", str(bad)).replace("{dir}", str(tmp_path)) for a in args]
    out = _run(*args)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [ln for ln in _lines(out.stderr) if "error:" in ln]
    assert len(lines) == 1 and needle in lines[0], _lines(out.stderr)
    if "{bad}" in " ".join(args) or "bad.toml" in " ".join(args):
        assert str(bad) in lines[0] and "'automatic'" not in lines[0] and '"automatic"' in lines[0]
    assert "jax" not in _imported(out.stderr)


def test_the_command_line_prints_the_choice_once_per_material(capsys):
    """render / bench / fit print one line per auto material on stderr, after the scene
    check and before JAX starts; -q silences it."""
    from glassmilk import common
    from glassmilk.__main__ import build_parser

    scene = os.path.join(ROOT, "examples", "scenes", "skim_vs_whole.toml")
    args = build_parser().parse_args(["render", scene, "-o", "x.png", "--sss-model", "auto"])
    checked = common.check_scene(args)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and len(checked.models) == 2
    for line, c in zip(err, checked.models):
        assert line == f"  model {c.line()}"
        assert re.fullmatch(rf"  model {c.material}: (dipole|pbd|random_walk) \(reduced albedo 0\.99\d+, "
                            rf"[\d.]+ mfp deep, in air: .*\)", line), line
    quiet = build_parser().parse_args(["render", scene, "-o", "x.png", "--sss-model", "auto", "-q"])
    common.check_scene(quiet)
    assert capsys.readouterr().err == ""
    # not auto: nothing printed
    common.check_scene(build_parser().parse_args(["render", scene, "-o", "x.png"]))
    assert capsys.readouterr().err == ""


def test_trace_shows_the_choice(capsys):
    from glassmilk.__main__ import main

    rc = main(["trace", MILK, "--pixel", "96", "96", "--sss-model", "auto", "--sss-tolerance", "50"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    lines = out.out.splitlines()
    assert lines[1].startswith("  model milk: dipole (reduced albedo 0.9963, 25.5 mfp deep, in air: expected error ")
    assert "model milk" not in out.err


# -- physics: where auto picks a cheaper model, it is within the tolerance of the walk ----
def _mean_and_var(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.mean(0.5 * (a + b))), float(np.mean((a - b) ** 2) / (4 * a.size))


def test_a_cheaper_choice_is_within_the_tolerance_of_the_random_walk():
    """A grey sphere of reduced albedo 0.95, 10 transport mean free paths in radius,
    index-matched: auto picks PBD (the dipole is far off there) at the default 3 %. Its
    image mean and the random walk's, each from two renders (keys other than the
    benchmark's), agree within 3 % plus three standard errors of the difference."""
    import jax
    import jax.numpy as jnp

    d = sphere_scene({"sigma_a": 0.5, "sigma_s": 9.5, "ior": 1.0}, radius=1.0, res=12)
    d["render"] = {"spp": 16, "sss_samples": 16, "light_samples": 1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", render.DipoleValidityWarning)
        auto = render.scene_from_dict(d, dtype=jnp.float32)
        (c,) = auto.structure.model_choices().values()
        assert c.model != "random_walk", c.line()
        d["render"]["spp"] = 64
        walk = render.scene_from_dict(d, dtype=jnp.float32, sss_model="random_walk")
    m, v = _mean_and_var(*(render.render(auto, jax.random.key(k)) for k in (11, 12)))
    m_ref, v_ref = _mean_and_var(*(render.render(walk, jax.random.key(k)) for k in (11, 12)))
    ratio = m / m_ref
    se = ratio * math.sqrt(v / m**2 + v_ref / m_ref**2)
    assert abs(ratio - 1) <= c.tolerance / 100 + 3 * se, (ratio, se, c.line())
