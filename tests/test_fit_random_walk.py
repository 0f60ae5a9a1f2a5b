"""Fits with the random walk (exact transport inside the medium) and the model ladder.

Compared against:
- the truth of an inverse crime: a target rendered by the random walk itself, at known
  coefficients, with the fit's key and its sampling frozen where the fit freezes it, so
  that the target is exactly the fit's function at the truth: the fit must return the
  truth (to 1 %, from 1.5x off);
- `render.load_scene(..., sss_model=...)` (a fit's change of model gives the same scene);
- a random-walk fit that completes (reverse mode through the walk's while_loop raises:
  a finished fit never took a reverse-mode derivative of the walk; BFGS, which would, is
  refused up front);
- the ladder's own rungs: the second starts at the first's solution (same loss at the
  same point), the exact model fits a random-walk target better than the dipole, and
  the written TOML and summary.json name the model of every solve.

The acceptance fits against Mitsuba's volumetric references are measured by
`benchmarks/fit_random_walk.py` (docs/fitting.md, "Exact-transport fits").
"""

from __future__ import annotations

import json
import os
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fit
import render
from fit._ladder import Rung, parse_models, with_model
from glassmilk.__main__ import main
from render._image_io import write_image

F32 = jnp.float32
TRUTH = dict(sigma_a=np.array([0.1, 0.2, 0.4]), sigma_s=np.array([4.0, 6.0, 8.0]))
START = dict(sigma_a=[0.15, 0.3, 0.6], sigma_s=[2.7, 4.0, 5.3])  # the scene file's values

# a sphere of optical radius 4-8 lit from the side by a point light (next-event estimation
# through the boundary: low noise) and a dim sky; 6x6 px, 8 walks per pixel
SCENE = f"""
[camera]
eye = [0.0, 0.0, 6.0]
look_at = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 22
width = 6
height = 6

[render]
spp = 8
light_samples = 1
sss_samples = 8
walk_events = 256
chunk_size = 1024
seed = 3

[[lights]]
type = "environment"
radiance = 0.1

[[lights]]
type = "point"
position = [4.0, 1.0, 1.0]
intensity = 40.0

[materials.m]
type = "translucent"
sigma_a = {START["sigma_a"]}
sigma_s = {START["sigma_s"]}
g = 0.0
ior = 1.3
model = "random_walk"

[[shapes]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "m"
"""


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("rwfit") / "rw_sphere.toml"
    path.write_text(SCENE)
    return str(path)


def _crime_target(scene):
    """The fit's own function at the truth: sampling frozen at the fit's start (exactly
    as `fit_materials` freezes it), the fit's key."""
    y0 = fit.initial_params(scene, ["m"], 1, False)
    frozen = fit.apply_params(scene, y0, ["m"]).with_frozen_sampling()
    at_truth = frozen.with_material("m", **TRUTH)
    return np.asarray(render.render(at_truth, jax.random.key(scene.settings.seed)))


def test_change_of_model_equals_loading_with_sss_model(scene_file):
    """`with_model` gives the scene `load_scene(..., sss_model=...)` builds: same
    structure (the model of every translucent material) and the same numbers."""
    for model in ("dipole", "pbd", "random_walk"):
        loaded = render.load_scene(scene_file, dtype=F32, sss_model=model)
        for start in ("dipole", "random_walk"):
            changed = with_model(render.load_scene(scene_file, dtype=F32, sss_model=start), model)
            assert changed.structure == loaded.structure and changed.settings == loaded.settings
            la, lb = jax.tree_util.tree_leaves(changed), jax.tree_util.tree_leaves(loaded)
            assert len(la) == len(lb) and all(np.array_equal(a, b) for a, b in zip(la, lb))
    with pytest.raises(fit.FitError, match="unknown model 'walk'"):
        with_model(loaded, "walk")


def test_random_walk_refuses_what_it_cannot_render(scene_file):
    dip = render.load_scene(scene_file, dtype=F32, sss_model="dipole")
    with pytest.raises(fit.FitError, match='branching = "tree"'):
        with_model(dip.with_settings(branching="tree"), "random_walk")
    assert with_model(dip.with_settings(transport="path"), "random_walk").settings.transport == "path"


def test_models_are_parsed_and_checked():
    assert parse_models(None) is None
    assert parse_models("random_walk") == (Rung("random_walk"),)
    assert parse_models(["dipole", "random_walk:256"]) == (Rung("dipole"), Rung("random_walk", 256))
    for bad, needle in (([], "at least one"), ("randomwalk", "did you mean 'random_walk'"),
                        ("random_walk:0", ">= 1"), ("random_walk:x", "MODEL:SPP"), (3, "must be a model name")):
        with pytest.raises(fit.FitError, match=needle):
            parse_models(bad)


def test_bfgs_is_refused_with_the_random_walk(scene_file):
    """BFGS needs a reverse-mode gradient, which the walk's while_loop has not."""
    scene = render.load_scene(scene_file, dtype=F32)
    target = np.full((6, 6, 3), 0.1, np.float32)
    with pytest.raises(fit.FitError, match="reverse mode.*random_walk"):
        fit.fit_materials(scene, target, "m", solver="bfgs")
    dip = render.load_scene(scene_file, dtype=F32, sss_model="dipole")
    with pytest.raises(fit.FitError, match="reverse mode.*random_walk"):
        fit.fit_materials(dip, target, "m", solver="bfgs", models="random_walk")


def test_random_walk_fit_recovers_an_inverse_crime(scene_file, tmp_path):
    """The random-walk fit of its own render at the truth (coefficients 1.5x off at the
    start) returns the truth to 1 % (the target is the fit's function at the truth: the
    loss goes to zero), and writes the model it used. Its standard errors carry the
    render noise of two other keys; at 8 walks per pixel most of them are infinite (the
    Jacobian is noise only at the other keys) and are not asserted here."""
    scene = render.load_scene(scene_file, dtype=F32, sss_model="dipole")  # the fit switches the model
    target = _crime_target(with_model(scene, "random_walk"))
    res = fit.fit_materials(scene, target, "m", models="random_walk", resample=0, jacobian_keys=2, max_steps=40)
    print(res.summary())
    m = res.materials["m"]
    assert res.model == "random_walk" and m.model == "random_walk"
    assert [st.model for st in res.stages] == ["random_walk"]
    for key in ("sigma_a", "sigma_s"):
        got, want = getattr(m, key), TRUTH[key]
        assert np.all(np.abs(got / want - 1) < 0.01), (key, got, want)
    assert res.loss_history[-1] < 1e-6 * res.loss_history[0]
    out = tmp_path / "fitted.toml"
    fit.write_fitted_toml(out, res)
    table = tomllib.loads(out.read_text())["materials"]["m"]
    assert table["model"] == "random_walk"
    back = render.scene_from_dict({**tomllib.loads(SCENE), "materials": {"m": table}}, dtype=F32)
    assert back.structure.material("m").model == "random_walk"
    np.testing.assert_array_equal(np.asarray(back.material_params("m")["sigma_s"]), m.sigma_s.astype(np.float32))


def test_ladder_from_the_command_line(scene_file, tmp_path, capsys):
    """`glassmilk fit --models dipole,random_walk` fits the dipole, then the random walk
    from the dipole's solution, and reports both; against a random-walk target the exact
    model ends with the lower loss."""
    scene = render.load_scene(scene_file, dtype=F32)
    tpath = str(tmp_path / "target.exr")
    write_image(tpath, _crime_target(scene))
    out, rep = tmp_path / "fitted.toml", tmp_path / "report"
    rc = main(["fit", scene_file, "--target", tpath, "--material", "m", "--models", "dipole,random_walk",
               "--max-steps", "15", "--resample", "0", "--jacobian-keys", "1", "--spp", "8", "-o", str(out), "--report", str(rep),
               "-q"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "model ladder" in printed and "rung 0: dipole" in printed and "rung 1: random_walk" in printed
    summary = json.loads((rep / "summary.json").read_text())
    assert [r["model"] for r in summary["ladder"]] == ["dipole", "random_walk"]
    assert summary["model"] == "dipole -> random_walk"
    assert [s["model"] for s in summary["stages"]] == ["dipole", "random_walk"]
    assert summary["inputs"]["models"] == ["dipole", "random_walk"]
    d, w = summary["ladder"]
    assert w["loss"] < d["loss"]
    assert summary["materials"]["m"]["sigma_s"] == w["materials"]["m"]["sigma_s"]
    # the second rung starts where the first ended: the loss of the random walk at the
    # dipole's solution, with its sampling frozen there, is the second rung's first loss
    sa, ss = d["materials"]["m"]["sigma_a"], d["materials"]["m"]["sigma_s"]
    again = fit.fit_materials(with_model(scene, "random_walk"), tpath, "m", init={"m": {"sigma_a": sa, "sigma_s": ss}},
                              max_steps=1, resample=0, jacobian_keys=0)
    np.testing.assert_allclose(again.loss_history[0], w["loss_start"], rtol=1e-4)
    text = out.read_text()
    assert tomllib.loads(text)["materials"]["m"]["model"] == "random_walk"
    assert "# rung 0 (dipole)" in text and "# rung 1 (random_walk)" in text
