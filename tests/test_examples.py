"""Every example script runs with --quick and writes a finite, non-black PNG and EXR."""

from __future__ import annotations

import importlib.util
import os
import sys

import numpy as np
import pytest

from render._image_io import read_image

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
# the examples of issue 7 that render a scene (fit_marble and gradient_image have their own tests)
NAMES = ("glass", "glass_of_water", "skim_vs_whole", "marble_scales", "milk_in_glass_sphere",
         "milk_in_glass_cup", "glass_of_milk", "marble_cylinder")
if EXAMPLES not in sys.path:
    sys.path.insert(0, EXAMPLES)  # the scripts import their helper `_example_common`


def load_example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", NAMES)
def test_example_quick(name, tmp_path, capsys):
    result = load_example(name).main(["--quick", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    png, exr = tmp_path / f"{name}.png", tmp_path / f"{name}.exr"
    assert png.is_file() and exr.is_file()
    assert f"{name}: rendered in " in out
    img = read_image(str(exr))
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[:2] == result["image"].shape[:2]
    assert np.all(np.isfinite(img))
    assert img.mean() > 1e-3, "black image"
    assert read_image(str(png)).shape == img.shape


def test_example_options(tmp_path, capsys):
    """--spp and --seed reach the scene; the default output folder is examples/out/."""
    import _example_common as _common

    args = _common.parser("x").parse_args(["--quick", "--spp", "3", "--seed", "5"])
    scene = _common.load("glass.toml", args)
    assert (scene.settings.spp, scene.settings.seed, scene.settings.max_depth) == (3, 5, 6)
    assert (scene.camera.width, scene.camera.height) == (30, 40)
    full = _common.load("glass.toml", _common.parser("x").parse_args([]))
    s = full.settings
    assert (s.spp, s.max_depth, s.light_samples, full.camera.width) == (20, 6, 15, 240)  # the seed's Figure 1
    assert os.path.abspath(_common.parser("x").parse_args([]).out) == os.path.abspath(os.path.join(EXAMPLES, "out"))
