"""examples/fit_marble.py, fit_milk.py, fit_photo.py, fit_beam.py and gradient_image.py run with --quick and write their
files (finite images; the fitted TOML loads back)."""

from __future__ import annotations

import importlib.util
import os
import sys
import tomllib

import numpy as np

from render._image_io import read_image

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
if EXAMPLES not in sys.path:
    sys.path.insert(0, EXAMPLES)  # the scripts import their helper `_example_common`


def _read_toml(path):
    with open(path, "rb") as f:
        return tomllib.load(f)


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fit_marble_quick(tmp_path, capsys):
    out = _load("fit_marble").main(["--quick", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert "fit_marble: done in" in text and "sigma_a" in text
    for key in ("png", "loss", "exr", "toml"):
        assert os.path.getsize(out[key]) > 0
    img = read_image(out["exr"])
    assert img.shape == (16, 36, 3) and np.all(np.isfinite(img)) and img.mean() > 1e-3
    table = _read_toml(out["toml"])["materials"]["marble_mid"]
    assert table["type"] == "translucent" and table["mm_per_unit"] == 10.0
    res = out["result"]
    assert res.num_steps <= 3 and res.loss_history[-1] < res.loss_history[0]


def test_gradient_image_quick(tmp_path, capsys):
    out = _load("gradient_image").main(["--quick", "--out", str(tmp_path)])
    assert "gradient_image: jvp in" in capsys.readouterr().out
    d = read_image(out["exr"])
    assert d.shape == (24, 24, 3) and np.all(np.isfinite(d))
    assert np.all(d[..., 1:] == 0)  # green and blue do not depend on red sigma_a
    assert np.abs(d[..., 0]).max() > 0
    assert os.path.getsize(out["png"]) > 0 and os.path.getsize(out["render_png"]) > 0


def test_fit_milk_quick(tmp_path, capsys):
    out = _load("fit_milk").main(["--quick", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert "fit_milk: done in" in text and "sigma_a" in text
    for key in ("png", "loss", "exr", "toml"):
        assert os.path.getsize(out[key]) > 0
    img = read_image(out["exr"])
    assert img.shape == (8, 8, 3) and np.all(np.isfinite(img)) and img.mean() > 1e-3
    assert _read_toml(out["toml"])["materials"]["milk"]["type"] == "translucent"
    res = out["result"]
    assert res.num_steps <= 3 and res.loss_history[-1] < res.loss_history[0]


def test_fit_photo_quick(tmp_path, capsys):
    """The photograph example: a JPEG target, a mask PNG, the fit's scene file, and the
    recovered nuisances printed; the target decodes to the camera's size."""
    out = _load("fit_photo").main(["--quick", "--lamp", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert "fit_photo: done in" in text and "white-balance gain R G B" in text and "lamp 1:sphere" in text
    assert "standard errors of the truth" in text
    for key in ("png", "loss", "exr", "toml", "target", "mask", "scene"):
        assert os.path.getsize(out[key]) > 0
    assert read_image(out["target"]).shape == (12, 12, 3) and out["target"].endswith(".jpg")
    res = out["result"]
    assert res.num_steps <= 3 and res.loss_history[-1] < res.loss_history[0]
    assert res.white_balance[1] == 1 and res.exposure is not None and 0 < res.masks[0].sum() < 144


def test_fit_beam_quick(tmp_path, capsys):
    """The beam example (Jensen's measurement set-up): two strips of the photograph,
    one target per band of columns, a fit that lowers the loss and a row per coefficient."""
    out = _load("fit_beam").main(["--quick", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert "fit_beam: done in" in text and "sigma_s'" in text
    run = out["marble"]
    res = run["result"]
    assert res.num_steps <= 3 and res.loss_history[-1] < res.loss_history[0]
    assert len(run["rows"]) == 6 and all(np.isfinite(r[3]) for r in run["rows"])
    assert os.path.getsize(run["png"]) > 0
