"""Reruns of README.md's model-error tables (tests/test_readme_*.py): two renders of a
table's scene with independent keys, by the benchmark's own scene construction
(benchmarks/ladder.py's `scene_for`, 1/8 resolution), compared with the printed numbers
by `assert_within_model_error` (test_render_translucent.py)."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

import render
from _model_error import ModelError
from test_render_translucent import assert_within_model_error, volpath_statistics

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))
import accuracy  # noqa: E402
import ladder  # noqa: E402
import transport  # noqa: E402

WALK_SPP = 64  # per render, for the ladder's random-walk rows (README: one render at 256)
SEED = 10  # keys 10 and 11: independent of the keys the tables were measured with (0, 1)

_renders: dict = {}


def pair(name: str, model: str, spp: int, sss: int):
    """Two renders of the table's scene with keys SEED and SEED + 1 (cached for the
    module that asks; `clear()` drops them)."""
    key = (name, model, spp, sss)
    if key not in _renders:
        scene = ladder.scene_for(name, model, spp, sss)
        _renders[key] = tuple(np.asarray(render.render(scene, jax.random.key(SEED + i))) for i in range(2))
    return _renders[key]


def clear():
    _renders.clear()


def check(name, model, spp, sss, doc: ModelError, doc_var: float, what: str):
    ref, noise = accuracy.reference(name)
    a, b = pair(name, model, spp, sss)
    st = volpath_statistics(a, b, ref, noise)
    print(what, name, model, spp, sss, {k: round(v, 5) for k, v in st.items()})
    assert_within_model_error(st, doc, f"{what}: {name} {model}", doc_var)
