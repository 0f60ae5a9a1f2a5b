"""The public Python API: image I/O from `render`, no private names in examples or docs,
and docs/scenes.md true to the repository (links, the table of presets)."""

from __future__ import annotations

import glob
import importlib.util
import os
import re
import tomllib

import numpy as np
import pytest

import render

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SCENES_MD = os.path.join(ROOT, "docs", "scenes.md")


def _presets_table():
    spec = importlib.util.spec_from_file_location("presets_table", os.path.join(ROOT, "docs", "presets_table.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_image_io_is_public(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.random((5, 7, 3)).astype(np.float32) * 4
    render.write_image(tmp_path / "a.exr", img)
    np.testing.assert_array_equal(render.read_image(tmp_path / "a.exr"), img)
    render.write_image(tmp_path / "a.png", img, exposure=-2)
    back = render.read_image(tmp_path / "a.png")  # 8-bit sRGB: within half a code value
    assert back.shape == img.shape and np.max(np.abs(back - np.clip(img / 4, 0, 1))) < 0.01
    with pytest.raises(render.ImageError, match=r"a\.tif.*extension"):
        render.write_image(tmp_path / "a.tif", img)
    assert issubclass(render.ImageError, ValueError)


PRIVATE = re.compile(r"\b(?:render|fit|dipole)\._[A-Za-z]")


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(ROOT, "examples", "*.py"))
                                        + glob.glob(os.path.join(ROOT, "docs", "*.md"))), ids=os.path.basename)
def test_no_private_names_in_examples_and_docs(path):
    with open(path, encoding="utf-8") as f:
        text = f.read()
    found = [(i + 1, line.strip()) for i, line in enumerate(text.splitlines()) if PRIVATE.search(line)]
    found += [(i + 1, line.strip()) for i, line in enumerate(text.splitlines())
              if re.search(r"from (?:render|fit|dipole)\._", line)]
    assert not found, f"{path}: private names (a leading underscore) in {found}"


def test_scenes_doc_links_files_that_exist():
    with open(SCENES_MD, encoding="utf-8") as f:
        text = f.read()
    links = re.findall(r"\]\(([^)#]+)\)", text)
    assert links, "docs/scenes.md links the scene files and the preset table"
    for link in links:
        assert os.path.exists(os.path.join(ROOT, "docs", link)), f"docs/scenes.md links {link}, which does not exist"
    assert "reference/materials.toml" not in text
    assert not re.search(r"(?<![/\w])scenes/", text.replace("examples/scenes/", "")), "a scenes/ folder that is not there"


def test_scenes_doc_lists_every_preset_as_the_table_gives_it():
    with open(SCENES_MD, encoding="utf-8") as f:
        text = f.read()
    table = _presets_table()
    assert table.current(text) == table.block(), "docs/scenes.md's presets are stale: python docs/presets_table.py --write"
    # and, read independently of the generator and of dipole: the rows are the file's
    with open(os.path.join(ROOT, "dipole", "data", "materials.toml"), "rb") as f:
        data = tomllib.load(f)
    rows = {}
    for line in table.current(text).splitlines():
        m = re.match(r"\| `(\w+)` \| [^|]+ \| ([^|]+) \| ([^|]+) \| ([^|]+) \| ([^|]+) \|", line)
        if m:
            rows[m.group(1)] = [[float(x) for x in m.group(k).split(",")] for k in range(2, 6)]
    expected = {}
    for name, row in {**data["jensen2001"], **data["narasimhan2006"]}.items():
        sigma_s = row["sigma_s_prime"] if "g" not in row else row["sigma_s"]
        g = row.get("g", [0.0])
        expected[name] = [row["sigma_a"], sigma_s, g if len(set(g)) > 1 else [g[0]], [row["eta"]]]
    assert rows == expected
