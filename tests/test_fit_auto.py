"""`fit_materials(..., models="auto")` / `glassmilk fit --models auto`: the fit runs with
the models `model = "auto"` chose, applies the rule (render._auto) again at the fitted
coefficients and, where the rule then demands another model, polishes with it.

Compared against: the rule itself (`ModelChoice.rechoose` at the fitted coefficients
decides whether a second rung exists and which model it has), and the target's own model
(a random-walk target of a dark medium, which the dipole fits outside the tolerance)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fit
import render
from glassmilk.__main__ import main

F32 = jnp.float32

SCENE = """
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
sigma_a = [0.1, 0.2, 0.4]
sigma_s = [4.0, 6.0, 8.0]
g = 0.0
ior = 1.3
model = "auto"

[[shapes]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 1.0
material = "m"
"""
DARK = dict(sigma_a=np.array([2.0, 2.0, 2.0]), sigma_s=np.array([4.0, 6.0, 8.0]))  # albedo 0.67-0.8


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("autofit") / "auto_sphere.toml"
    path.write_text(SCENE)
    return str(path)


@pytest.mark.slow  # a dipole fit and a random-walk polish (about 1 min of CPU, 3 min on loaded cores)
def test_auto_fit_polishes_with_the_model_the_rule_demands(scene_file):
    scene = render.load_scene(scene_file, dtype=F32, sss_tolerance=10)
    choice = scene.structure.model_choices()["m"]
    assert choice.model == "dipole"  # at the start: 8.5 % expected, within 10 %
    truth = render.load_scene(scene_file, dtype=F32, sss_model="random_walk").with_material("m", **DARK)
    target = np.asarray(render.render(truth.with_settings(spp=64), jax.random.key(11)))
    res = fit.fit_materials(scene, target, "m", models="auto", max_steps=8, resample=0, jacobian_keys=0)
    first = res.ladder[0]
    fitted = first.materials["m"]
    again = choice.rechoose(fitted.sigma_a, fitted.sigma_s, fitted.g)
    assert first.model == "dipole"
    assert again.model != "dipole", ("the dipole's fit of a dark medium should leave its tolerance", again.line())
    assert len(res.ladder) == 2 and res.ladder[1].model == again.model
    assert res.materials["m"].model == again.model and res.model == f"dipole -> {again.model}"
    assert [s.model for s in res.stages] == ["dipole", again.model]


def test_auto_fit_without_a_change_is_one_rung(scene_file):
    """A target the chosen model fits within the rule: no polish."""
    scene = render.load_scene(scene_file, dtype=F32, sss_tolerance=50)
    target = np.asarray(render.render(scene, jax.random.key(5)))
    res = fit.fit_materials(scene, target, "m", models="auto", max_steps=2, resample=0, jacobian_keys=0)
    assert len(res.ladder) == 1 and res.model == "dipole"


def test_auto_fit_needs_the_rules_choices(scene_file):
    scene = render.load_scene(scene_file, dtype=F32, sss_model="dipole")
    target = np.full((6, 6, 3), 0.1, np.float32)
    with pytest.raises(fit.FitError, match="sss_model='auto'"):
        fit.fit_materials(scene, target, "m", models="auto")
    with pytest.raises(fit.FitError, match="ladder by itself"):
        fit.fit_materials(scene, target, "m", models=("auto", "random_walk"))


def test_cli_models_auto_alone(scene_file, tmp_path, capsys):
    rc = main(["fit", scene_file, "--target", str(tmp_path / "t.exr"), "--material", "m",
               "--models", "auto,random_walk", "-o", str(tmp_path / "f.toml")])
    assert rc == 2 and "give --models auto alone" in capsys.readouterr().err
