"""The fit's least-squares loop and its report: the Jacobian it materialises, what it
prints per step, when it stops, the error budget and what the image determines.

One tiny configuration (milk_sphere at 12x12, 4 spp, 8 sss samples, 1 light sample,
float32, skim target from whole milk), compiled once for the module; the report tests
on synthetic covariances need no render.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dipole
import fit
import render
from fit._determination import determination_lines, pair_lines, undetermined_directions
from fit._lm import gauss_newton_gain, residuals_and_jacobian
from fit._params import initial_params
from fit._solve import _freeze_sampling, _make_args

SCENES = os.path.join(os.path.dirname(__file__), "..", "examples", "scenes")
SKIM = dipole.presets["skimmilk"]


@pytest.fixture(scope="module")
def scene():
    return render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=jnp.float32, spp=4, sss_samples=8,
                             light_samples=1).with_camera(width=12, height=12)


@pytest.fixture(scope="module")
def target(scene):
    return np.asarray(render.render(scene.with_material("milk", sigma_a=SKIM.sigma_a, sigma_s=SKIM.sigma_s)))


@pytest.fixture(scope="module")
def fitted(scene, target):
    seen = []
    res = fit.fit_materials(scene, target, "milk", max_steps=40, resample=0, on_step=seen.append)
    return res, seen


def test_jacobian_equals_the_linearisation(scene, target):
    """The chunk-by-chunk forward-mode Jacobian (jax.jacfwd through the render's chunk
    loop) is the derivative optimistix's jax.linearize gives, column by column."""
    y = initial_params(scene, ["milk"], 1, False)
    args = _make_args(_freeze_sampling([scene], y, ["milk"]), [jax.random.key(0)], [target],
                      [np.ones((12, 12), bool)], ["milk"], False)
    r, J = residuals_and_jacobian(y, args)
    r_lin, lin = jax.linearize(lambda p: fit.residuals(p, args), y)
    flat, unravel = jax.flatten_util.ravel_pytree(y)
    cols = [np.asarray(lin(unravel(e))) for e in np.eye(flat.shape[0])]
    np.testing.assert_array_equal(np.asarray(r), np.asarray(r_lin))
    np.testing.assert_allclose(np.asarray(J), np.stack(cols, axis=1), rtol=1e-5, atol=1e-7 * np.abs(cols).max())
    assert np.abs(np.asarray(J)).max() > 0


def test_every_step_is_reported(fitted):
    """One StepInfo per step: the first compares with the start's loss (not 0), each
    accepted trial becomes the next step's reference, rejected ones do not, the history
    is the loss of the current point, and the line says loss, step, damping, verdict."""
    res, seen = fitted
    assert len(seen) == res.num_steps == len(res.steps) and seen
    assert seen[0].current == res.loss_history[0] > 0
    for a, b in zip(seen, seen[1:]):
        assert b.current == (a.loss if a.accepted else a.current)
    best = [seen[0].current] + [s.loss if s.accepted else s.current for s in seen]
    np.testing.assert_array_equal(res.loss_history, best)
    assert all(s.damping > 0 and s.step_norm > 0 for s in seen)
    line = seen[0].line()
    assert f"from {seen[0].current:.6g}" in line and "damping" in line and ("accepted" in line or "rejected" in line)
    assert "(from 0)" not in line


def test_it_stops_by_itself_and_never_repeats_a_trial(fitted):
    """With 40 steps allowed the solve stops on its own (noise floor, or the trust
    region collapsed), and no two trial losses in a row are identical."""
    res, seen = fitted
    st = res.stages[-1]
    assert res.success and st.num_steps < 40, st
    assert st.stop.startswith(("noise floor", "the trust region collapsed", "Cauchy")), st.stop
    trials = [s.loss for s in seen]
    assert all(a != b for a, b in zip(trials, trials[1:]))
    # at the stop the Gauss-Newton step predicts at most the noise floor (or the region collapsed)
    assert st.stop.startswith("the trust region collapsed") or res.loss_history[-1] <= res.loss_history[0]


def test_error_budget_and_the_cheap_setting_warning(fitted):
    """A target of the fit's own setting (same key, same samples): the fit's render noise
    is as large as anything the target has, so the budget warns in one line; the budget's
    parts are non-negative and the summary carries the budget and the correlations."""
    res, _ = fitted
    b = res.budget
    assert b.keys == 4 and b.render > 0 and b.target >= 0 and b.model >= 0
    assert len(b.warnings) == 1 and "render noise" in b.warnings[0] and "\n" not in b.warnings[0]
    assert any(line.startswith("warning: the fit's own render noise") for line in res.summary().splitlines())
    se_new = np.sqrt(np.diag(res.covariance))
    assert np.all(se_new[np.isfinite(se_new)] > 0)
    assert "error budget" in res.summary() and "correlation of the fitted log-parameters" in res.summary()


NAMES = tuple(f"log_sigma_{k}[milk][{c}]" for k in "as" for c in "RGB")


def _cov(pairs):
    """A covariance of the six log-parameters: per channel (se_a, se_s, rho)."""
    C = np.zeros((6, 6))
    for i, (sa, ss, rho) in enumerate(pairs):
        C[i, i], C[i + 3, i + 3] = sa * sa, ss * ss
        C[i, i + 3] = C[i + 3, i] = rho * sa * ss
    return C


def test_weak_directions_in_words():
    """Blue's sigma_a and sigma_s 40% each but correlated +0.9987 (their difference, the
    albedo, to 2%): the words say so, the common scale is undetermined; red and green are
    reported plainly and are not listed."""
    C = _cov([(0.05, 0.04, 0.1), (0.03, 0.03, -0.2), (0.4, 0.4, 1 - 2 * (0.02 / 0.4) ** 2 / 2)])
    lines = pair_lines(C, NAMES)
    assert lines[0].startswith("milk R: sigma_a to 5%, sigma_s' to 4%")
    assert "determined together to 2%" in lines[2] and "separately to 40% and 40%" in lines[2]
    assert "fixes the albedo, not the diffusion length" in lines[2]
    und = undetermined_directions(C, NAMES)
    assert len(und) == 1 and abs(und[0][0] - np.sqrt(0.4**2 * 2 - 0.02**2)) < 1e-3
    assert "milk sigma_a B" in und[0][1] and "milk sigma_s B" in und[0][1]
    # opposite signs: the image fixes the scale, not the albedo
    C2 = _cov([(0.05, 0.04, 0.1), (0.03, 0.03, -0.2), (0.4, 0.4, -0.999)])
    assert "fixes the diffusion length, not the albedo" in pair_lines(C2, NAMES)[2]
    # nothing above the threshold: nothing undetermined
    assert undetermined_directions(_cov([(0.05, 0.04, 0.1)] * 3), NAMES) == []
    text = "\n".join(determination_lines(C, NAMES))
    assert "undetermined (error 57% > 30%)" in text


def _fake(cov):
    m = fit.MaterialFit("milk", SKIM.sigma_a, SKIM.sigma_s, 0.1 * SKIM.sigma_a, 0.1 * SKIM.sigma_s, np.zeros(3), 1.3,
                        1.0, True)
    return fit.FitResult(materials={"milk": m}, exposure=None, exposure_err=None, loss_history=np.ones(2),
                         history_stage=np.zeros(2, int), trial_losses=np.ones(1), success=True, result="",
                         num_steps=1, stages=(), covariance=cov, param_names=NAMES, images=(), targets=(), masks=(),
                         rel_rmse=np.zeros(1), time_s=0.0, step_time_s=0.0, solver="lm", loss="l2")


def test_converged_is_qualified_when_a_direction_is_undetermined():
    """The verdict says plainly "converged" only when nothing is undetermined."""
    good = _fake(_cov([(0.05, 0.04, 0.1)] * 3)).summary()
    assert "converged after 1 steps" in good and "undetermined" not in good
    bad = _fake(_cov([(0.05, 0.04, 0.1), (0.03, 0.03, 0.0), (0.5, 0.5, 0.99)])).summary()
    assert "converged, but 1 direction(s) undetermined" in bad and "undetermined (error" in bad


def test_gauss_newton_gain():
    """0.5 |P_J r|^2 against a closed form: r in the span of J is gained whole, r
    orthogonal to it not at all."""
    J = np.array([[1.0, 0], [0, 2.0], [0, 0]])
    assert gauss_newton_gain(np.array([3.0, 4.0, 0]), J) == pytest.approx(12.5)
    assert gauss_newton_gain(np.array([0, 0, 5.0]), J) == pytest.approx(0.0)
