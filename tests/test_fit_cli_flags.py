"""`glassmilk fit`'s flags for the fitter's keywords (--models, --noise-tol, --target-noise,
--jacobian-keys, --undetermined): bad values are refused in one line with exit status 2
before JAX is imported, `--help` documents each with the fitter's own default, and the
values reach `fit.fit_materials` as the keywords of the same names.

Compared against: `inspect.signature(fit.fit_materials)` (the defaults the help states),
the flags given (what the fitter receives), `sys.modules` of a fresh process (JAX not
imported when a flag is refused)."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys

import pytest

from glassmilk.__main__ import main

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
MILK = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")


def _argv(tmp_path, *extra):
    return ["fit", MILK, "--target", str(tmp_path / "t.exr"), "--material", "milk", "-o", str(tmp_path / "f.toml"),
            *extra]


BAD = [
    (["--noise-tol", "abc"], "--noise-tol must be a number, got 'abc'"),
    (["--noise-tol", "-0.1"], "--noise-tol must be >= 0, got -0.1"),
    (["--noise-tol", "nan"], "--noise-tol must be a finite number"),
    (["--target-noise", "0"], "--target-noise must be > 0, got 0"),
    (["--target-noise", "inf"], "--target-noise must be a finite number"),
    (["--jacobian-keys", "-1"], "--jacobian-keys must be >= 0, got -1"),
    (["--jacobian-keys", "2.5"], "--jacobian-keys must be an integer, got '2.5'"),
    (["--undetermined", "0"], "--undetermined must be > 0, got 0"),
    (["--models", "dipole,randomwalk"], "unknown model 'randomwalk'"),
    (["--models", "dipole,random_walk:0"], "the samples per pixel after ':' must be an integer >= 1"),
    (["--models", "dipole,random_walk:x"], "the samples per pixel after ':' must be an integer >= 1"),
    (["--models", "dipole", "--sss-model", "pbd"], "give --models or --sss-model, not both"),
    (["--models", "dipole,random_walk", "--solver", "bfgs"], "--solver bfgs needs reverse-mode gradients"),
    (["--sss-model", "random_walk", "--solver", "bfgs"], "--solver bfgs needs reverse-mode gradients"),
]


@pytest.mark.parametrize("extra, needle", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_values_exit_2_with_one_line(extra, needle, tmp_path, capsys):
    assert main(_argv(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not os.listdir(tmp_path)  # nothing written (the target does not even exist)


def test_a_refused_flag_does_not_import_jax(tmp_path):
    """Fresh process: the flag is refused before JAX (or the scene's numbers) load."""
    code = ("import sys; from glassmilk.__main__ import main; "
            f"rc = main({_argv(tmp_path, '--jacobian-keys', '-3')!r}); "
            "print(rc, 'jax' in sys.modules)")
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert out.stdout.split() == ["2", "False"], (out.stdout, out.stderr)
    assert "--jacobian-keys must be >= 0" in out.stderr


def test_help_documents_each_flag_with_the_fitters_default(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fit", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    sig = inspect.signature(__import__("fit").fit_materials).parameters
    for flag, key in (("--noise-tol", "noise_tol"), ("--jacobian-keys", "jacobian_keys"),
                      ("--undetermined", "undetermined")):
        assert flag in text
        assert f"default {sig[key].default:g}" in text, (flag, sig[key].default)
    assert "--target-noise" in text and sig["target_noise"].default is None and "estimated from the residual" in text
    assert "--models" in text and "dipole,random_walk" in text and sig["models"].default is None


class _Stop(ValueError):
    pass


@pytest.fixture
def captured(monkeypatch, tmp_path):
    """Run `glassmilk fit` up to the call of fit.fit_materials; return its keywords."""
    import fit
    from render._image_io import write_image
    import numpy as np

    write_image(str(tmp_path / "t.exr"), np.full((192, 192, 3), 0.3, np.float32))
    seen = {}

    def fake(scene, targets, materials, **kw):
        seen.update(kw, scene=scene)
        raise _Stop("stopped before fitting")

    monkeypatch.setattr(fit, "fit_materials", fake)
    return seen


def test_flags_reach_the_fitter_as_its_keywords(captured, tmp_path, capsys):
    rc = main(_argv(tmp_path, "--noise-tol", "0.5", "--target-noise", "0.03", "--jacobian-keys", "0",
                    "--undetermined", "0.25", "--models", "dipole, random_walk:64", "-q"))
    assert rc == 2 and "stopped before fitting" in capsys.readouterr().err
    assert captured["noise_tol"] == 0.5 and captured["target_noise"] == 0.03
    assert captured["jacobian_keys"] == 0 and isinstance(captured["jacobian_keys"], int)
    assert captured["undetermined"] == 0.25
    assert captured["models"] == ["dipole", "random_walk:64"]


def test_flags_not_given_leave_the_fitters_defaults(captured, tmp_path, capsys):
    assert main(_argv(tmp_path, "-q")) == 2
    for key in ("noise_tol", "target_noise", "jacobian_keys", "undetermined", "models"):
        assert key not in captured
    assert captured["scene"].structure.material("milk").model == "dipole"


def test_sss_model_reaches_the_scene(captured, tmp_path, capsys):
    assert main(_argv(tmp_path, "--sss-model", "random_walk", "-q")) == 2
    assert captured["scene"].structure.material("milk").model == "random_walk"
    assert "models" not in captured
