"""The fitter chooses its sampling (fit/_sampling.py, `fit_materials(sampling="auto",
budget=...)`, `glassmilk fit --budget --render-noise`).

Compared against: the closed form of the choice (the smallest spp0 x 2^i with
spp0 v_e / (spp v_t) <= goal^2, v_e(spp) = v_e(spp0) spp0 / spp), the time the budget
leaves, the standard error of the neighbour-difference estimate checked by simulation
through `fit._uncertainty`'s own estimator (Gaussian noise of known variance), the flags
given on the command line, and (slow) the truth of an inverse crime: within 3 standard
errors, or named by the summary as undetermined.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

import fit
from fit._errors import FitError
from fit._sampling import MAX_FACTOR, check_options, choose_spp, predicted_ratio, target_noise_detected

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
MILK = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")


# --- the choice -----------------------------------------------------------------------------


def test_choice_is_the_smallest_power_of_two_that_meets_the_goal():
    spp0, goal, t = 16, 0.5, 0.01
    for r in (0.001, 0.0025, 0.003, 0.01, 0.04, 0.1, 0.5):
        c = choose_spp(spp0, r, t, goal, eval_s=1.0, n_evals=10, time_left=None)
        needed = spp0 * r / (goal ** 2 * t)
        assert c.spp >= spp0 and c.spp / spp0 == 2 ** round(math.log2(c.spp / spp0))
        assert c.needed_spp == pytest.approx(needed)
        if c.limit == "":
            assert c.ratio <= goal * (1 + 1e-12) and c.spp >= needed
            assert c.spp == spp0 or c.spp / 2 < needed  # half as many would not do
        else:
            assert c.limit == "cap" and c.spp == MAX_FACTOR * spp0 and needed > c.spp
        assert c.ratio == pytest.approx(math.sqrt(r * spp0 / c.spp / t))
        assert c.time_s == pytest.approx(10 * c.spp / spp0)


def test_choice_is_monotone_in_the_noise_and_in_the_time_left():
    ratios = np.geomspace(1e-4, 10, 40)
    spps = [choose_spp(8, r, 0.01, 0.5, 0.1, 20, None).spp for r in ratios]
    assert all(a <= b for a, b in zip(spps, spps[1:])) and spps[0] == 8 and spps[-1] == MAX_FACTOR * 8
    times = np.geomspace(1, 1e4, 40)
    spps = [choose_spp(8, 1.0, 0.01, 0.5, 0.1, 20, tl).spp for tl in times]
    assert all(a <= b for a, b in zip(spps, spps[1:]))
    for tl in times:
        c = choose_spp(8, 1.0, 0.01, 0.5, 0.1, 20, tl)
        assert c.time_s <= tl or c.spp == 8  # within the budget, or the scene's samples
        assert c.limit == "budget" or c.spp == MAX_FACTOR * 8


def test_a_noise_free_target_needs_the_cap_and_a_quiet_render_keeps_the_scenes():
    c = choose_spp(4, 0.01, 0.0, 0.5, 1.0, 10, None)
    assert c.needed_spp == math.inf and c.limit == "cap" and c.spp == 4 * MAX_FACTOR
    assert choose_spp(4, 0.0, 0.0, 0.5, 1.0, 10, None).spp == 4
    assert choose_spp(4, 1e-6, 0.01, 0.5, 1.0, 10, None).spp == 4  # never fewer than the scene's
    assert predicted_ratio(0.0, 0.0, 4, 4) == 0.0 and predicted_ratio(1.0, 0.0, 4, 4) == math.inf


@pytest.mark.parametrize("args, needle", [
    ((0, 0.1, 0.1, 0.5), "spp0 must be a positive integer"),
    ((4, -0.1, 0.1, 0.5), "render_var must be a finite variance >= 0"),
    ((4, 0.1, float("nan"), 0.5), "target_var must be a finite variance >= 0"),
    ((4, 0.1, 0.1, 0.0), "the render-noise goal must be > 0"),
])
def test_choice_refuses_bad_numbers(args, needle):
    with pytest.raises(FitError, match=needle):
        choose_spp(*args, eval_s=1.0, n_evals=1, time_left=None)


# --- the estimate of the target's noise: is it above zero? ------------------------------------


def _white_estimate(rng, vt, ve, shape=(24, 24), keys=5):
    """`fit._uncertainty`'s estimate from `keys` keys of Gaussian noise: target noise of
    variance vt (the same in every key) plus render noise of variance ve (per key)."""
    from fit._uncertainty import _white_variance

    h, w = shape
    n = h * w * 3
    t = rng.normal(0, math.sqrt(vt), n)
    R = t + rng.normal(0, math.sqrt(ve), (keys, n))
    used = np.ones(n, bool)
    render = float(np.var(R, axis=0, ddof=1).mean())
    white, _ = _white_variance(R.mean(axis=0), [shape], [np.ones(shape, bool)], used)
    return max(white - render / keys, 0.0), render, n


def test_target_noise_detection_against_simulated_noise():
    """Pure render noise: detected in at most 2% of 300 draws (3 standard errors: 0.13%
    expected); target noise of 6 of the estimate's standard errors (at that variance):
    in at least 95% (99.9% expected)."""
    rng = np.random.default_rng(0)
    ve = 0.04
    false = sum(target_noise_detected(*_white_estimate(rng, 0.0, ve)) for _ in range(300))
    assert false <= 6, false
    n = 24 * 24 * 3
    vt = 0.0
    for _ in range(50):  # vt = 6 SE(vt)
        vt = 6 * math.sqrt(2 / n) * math.sqrt((vt + ve / 5) ** 2 + (ve / 5) ** 2 / 4)
    hits = sum(target_noise_detected(*_white_estimate(rng, vt, ve)) for _ in range(300))
    assert hits >= 285, hits
    assert not target_noise_detected(0.0, 0.0, 0) and not target_noise_detected(float("nan"), 0.1, 100)


def test_target_noise_estimate_is_unbiased_where_the_render_noise_is_not_uniform():
    """A disc of informative pixels whose rim has 25x the render variance of its inside
    (the silhouette of a sphere): `noise_from_keys` recovers the target's variance within
    4 standard errors of its mean over 40 draws, where subtracting the global mean of the
    render's variance (as if every residual had as many neighbours) comes out low."""
    from fit._sampling import noise_from_keys
    from fit._uncertainty import _white_variance

    rng = np.random.default_rng(1)
    h = w = 24
    yy, xx = np.mgrid[:h, :w]
    rad = np.hypot(yy - 11.5, xx - 11.5)
    disc = rad < 10
    rim = disc & (rad >= 8.5)
    mask = np.ones((h, w), bool)
    used = np.repeat(disc.ravel(), 3)
    ve = np.repeat(np.where(rim, 0.25, 0.01).ravel(), 3)
    vt, K = 0.004, 5
    ours, naive = [], []
    for _ in range(40):
        t = rng.normal(0, math.sqrt(vt), used.size)
        R = (t + rng.normal(0, 1, (K, used.size)) * np.sqrt(ve)) * used
        rv, tv = noise_from_keys(R, [(h, w)], [mask], used)
        ours.append(tv)
        white, _ = _white_variance(R.mean(axis=0), [(h, w)], [mask], used)
        naive.append(white - rv / K)
    ours, naive = np.array(ours), np.array(naive)
    se = ours.std(ddof=1) / math.sqrt(len(ours))
    assert abs(ours.mean() - vt) < 4 * se, (ours.mean(), se)
    assert naive.mean() < vt - 4 * naive.std(ddof=1) / math.sqrt(len(naive)), naive.mean()


def test_fireflies_do_not_hide_the_targets_noise():
    """Gaussian render noise (variance 0.04) and target noise (0.004) on 24x24x3
    residuals at 5 keys, plus 5 fireflies of 1000x the render's standard deviation in
    one key: the target's variance within 25%, the render's within 15% plus what the
    clipped fireflies leave (each at CLIP robust standard deviations: (CLIP sigma)^2 / K
    of sample variance); without clipping the render's variance comes out ~580x too large
    and the target's at 0."""
    from fit._sampling import CLIP, noise_from_keys

    rng = np.random.default_rng(2)
    n, K = 24 * 24 * 3, 5
    t = rng.normal(0, math.sqrt(0.004), n)
    R = t + rng.normal(0, 0.2, (K, n))
    R[1, rng.choice(n, 5, replace=False)] += 200.0
    rv, tv = noise_from_keys(R, [(24, 24)], [np.ones((24, 24), bool)], np.ones(n, bool))
    left = 5 * (CLIP * 0.2) ** 2 / K / n
    assert 0.85 * 0.04 < rv < 1.15 * 0.04 + left and abs(tv / 0.004 - 1) < 0.25, (rv, tv, left)


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, needle", [
    (dict(budget=-5), "budget must be a positive number of seconds, got -5"),
    (dict(budget=0), "budget must be a positive number of seconds, got 0"),
    (dict(budget=float("inf")), "budget must be a positive number of seconds"),
    (dict(budget="60"), "budget must be a positive number of seconds"),
    (dict(render_noise=0), "render_noise must be a positive fraction"),
    (dict(render_noise=float("nan")), "render_noise must be a positive fraction"),
    (dict(sampling="more"), "sampling must be 'auto'"),
])
def test_bad_options_are_refused_before_anything_renders(kw, needle):
    opts = dict(sampling="auto", budget=None, render_noise=0.5)
    opts.update(kw)
    with pytest.raises(FitError, match=needle):
        check_options(opts["sampling"], opts["budget"], opts["render_noise"])
    # and by fit_materials itself, before the target is even read
    import render

    scene = render.load_scene(MILK)
    with pytest.raises(FitError, match=needle):
        fit.fit_materials(scene, "/nonexistent.exr", "milk", **{"sampling": "auto", **kw})


def test_zero_target_noise_is_refused():
    import render

    scene = render.load_scene(MILK)
    with pytest.raises(FitError, match="target_noise must be a positive number"):
        fit.fit_materials(scene, np.ones((192, 192, 3)), "milk", sampling="auto", target_noise=0.0)


# --- the command line -----------------------------------------------------------------------


def _argv(tmp_path, *extra):
    return ["fit", MILK, "--target", str(tmp_path / "t.exr"), "--material", "milk", "-o", str(tmp_path / "f.toml"),
            *extra]


@pytest.mark.parametrize("extra, needle", [
    (["--budget", "-5"], "--budget must be > 0, got -5"),
    (["--budget", "0"], "--budget must be > 0, got 0"),
    (["--budget", "soon"], "--budget must be a number, got 'soon'"),
    (["--render-noise", "0"], "--render-noise must be > 0, got 0"),
    (["--render-noise", "0.3", "--spp", "8"], "--render-noise sets the goal of the sampling the fitter chooses, "
                                              "but --spp sets it"),
])
def test_bad_flags_exit_2_with_one_line(extra, needle, tmp_path, capsys):
    from glassmilk.__main__ import main

    assert main(_argv(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err


from test_fit_cli_flags import _Stop, captured  # noqa: E402,F401  (the fixture that stops `glassmilk fit` at fit.fit_materials)


@pytest.mark.parametrize("extra, mode", [
    ([], "auto"),
    (["--budget", "120", "--render-noise", "0.3"], "auto"),
    (["--schedule", "4,1"], "auto"),
    (["--spp", "8"], "scene"),
    (["--sss-samples", "8"], "scene"),
    (["--schedule", "4:32,1"], "scene"),
    (["--schedule", "4::16,1"], "scene"),
    (["--models", "dipole,random_walk:64"], "scene"),
])
def test_the_fitter_chooses_unless_the_samples_are_set(extra, mode, captured, tmp_path, capsys):
    from glassmilk.__main__ import main

    assert main(_argv(tmp_path, "-q", *extra)) == 2 and "stopped before fitting" in capsys.readouterr().err
    assert captured["sampling"] == mode
    if "--budget" in extra:
        assert captured["budget"] == 120.0 and captured["render_noise"] == 0.3
    else:
        assert "budget" not in captured and "render_noise" not in captured
    if "--spp" in extra:
        assert captured["scene"].settings.spp == 8  # respected as given


# --- a real fit: the budget stops it, explicit settings stay --------------------------------


@pytest.fixture(scope="module")
def tiny():
    import jax.numpy as jnp

    import render

    scene = render.load_scene(MILK, dtype=jnp.float32, spp=1, sss_samples=1,
                              light_samples=1).with_camera(width=6, height=6)
    target = np.random.default_rng(3).uniform(0.05, 0.3, (6, 6, 3))
    return scene, target


def test_a_spent_budget_stops_the_fit_and_says_so(tiny):
    """Budget 1 ms: the first solve runs (its steps are not capped), then nothing else;
    the report says why. With sampling="scene" (the default) the scene's spp is kept
    and the re-freezing rounds are what the budget skips."""
    scene, target = tiny
    res = fit.fit_materials(scene, target, "milk", sampling="auto", budget=1e-3, max_steps=2, jacobian_keys=0)
    assert [s.spp for s in res.stages] == [1] and res.sampling.mode == "auto"
    text = res.summary()
    assert "sampling chosen by the fitter (spp / sss_samples not set for the fit)" in text
    assert "spent by the first solve: no noise measured" in text and "budget: stage 1 and what follows skipped" in text
    res = fit.fit_materials(scene, target, "milk", budget=1e-3, max_steps=2, jacobian_keys=0)
    assert [s.spp for s in res.stages] == [1] and res.sampling.mode == "scene"
    text = res.summary()
    assert "sampling as set (sampling='scene'), budget 0 s" in text
    assert "budget: stage 0 round 1 and what follows skipped" in text
    assert res.as_dict()["sampling"]["mode"] == "scene"


# --- slow: the inverse crime, small -----------------------------------------------------------


@pytest.mark.slow
def test_auto_sampling_lands_within_three_standard_errors_or_says_undetermined():
    """benchmarks/fit_sampling.py's case at 24x24 (4 spp x 8 sss x 1 light sample, target
    64 spp; at 16x16 the target's noise is not measurably above 0 and nothing is
    chosen), two target/fit seeds, the defaults with sampling="auto": every coefficient
    within 3 standard errors of the truth, or named in a direction the summary reports
    undetermined; and the fitter measured the noise (at this size it may find the target's
    not measurably above 0 and keep the scene's spp: seen at seed 1)."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from fit_sampling import run_case

    for seed in (1, 2):
        res, z, _ = run_case(24, 64, seed, 1000 + seed, spp=4, sss=8, light_samples=1)
        names = [f"milk sigma_{k} {c}" for k in "as" for c in "RGB"]
        und = " ".join(d for _, d in res.undetermined_directions())
        print(seed, np.round(z, 2), [(r.spp, r.ratio) for r in res.sampling.rows], und)
        assert res.sampling.mode == "auto" and res.sampling.rows[0].ratio_source == "measured", res.sampling.lines()
        for name, zi in zip(names, z):
            assert abs(zi) <= 3 or name in und, (name, zi, und)
