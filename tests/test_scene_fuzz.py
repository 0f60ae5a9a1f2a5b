"""Fuzzing the scene loader: whatever the document, `scene_from_dict` and `load_scene`
return a Scene or raise `render.SceneError`, never any other exception (nor a warning
other than the dipole-validity one, which pytest turns into an error here).

Documents are random nested tables of valid keys mixed with junk and values of every TOML
type, plausible scenes with random fields, mutations of the example scenes (a key
deleted, a value's type changed, a number's sign flipped), and corrupted TOML text. The
`tomli_w` package is not a dependency, so `dumps` below writes TOML (inline tables, one
line per top-level key) and is checked to round-trip through `tomllib`.
"""

from __future__ import annotations

import datetime
import math
import pathlib
import re
import tomllib
import warnings

import jax.numpy as jnp
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import render
from render import _loader

EXAMPLES = sorted((pathlib.Path(__file__).parent.parent / "examples" / "scenes").glob("*.toml"))
EXAMPLE_DOCS = [tomllib.loads(p.read_text()) for p in EXAMPLES]

FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# -- a small TOML writer ----------------------------------------------------------------
def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\b\t\n\f\r":
            out.append({"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _string(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (datetime.datetime, datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"not a TOML value: {v!r}")


def dumps(doc: dict) -> str:
    return "".join(f"{_key(k)} = {_value(v)}\n" for k, v in doc.items())


def same(a, b) -> bool:
    """Equality that treats NaN as equal to NaN and keeps bool apart from int."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return a == b


# -- strategies -------------------------------------------------------------------------
VALID_KEYS = sorted(
    set(_loader.TOP_KEYS) | set(_loader.CAMERA_KEYS) | set(_loader.RENDER_KEYS) | set(_loader.COMMON_SHAPE_KEYS)
    | {k for ks in _loader.LIGHT_KEYS.values() for k in ks} | {k for ks in _loader.MATERIAL_KEYS.values() for k in ks}
    | {k for ks in _loader.SHAPE_KEYS.values() for k in ks} | {"size", "albedo"}
)
NAMES = ["glass", "milk", "air", "m"]
WORDS = (NAMES + list(_loader.LIGHT_KEYS) + list(_loader.MATERIAL_KEYS) + list(_loader.SHAPE_KEYS)
         + ["wholemilk", "skimmilk", "marble", "wholemlik", "cmj", "stratified", "independent", "tree", "random"])

keys = st.one_of(st.sampled_from(VALID_KEYS), st.text(max_size=8))
scalars = st.one_of(
    st.booleans(),
    st.integers(-10, 10),
    st.integers(),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(-10, 10),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-320, 1e-45, 3.5e38, 1e300, -1e300, 1.7976931348623157e308]),
    st.text(max_size=10),
    st.sampled_from(WORDS),
    st.dates(),
    st.times(),
    st.datetimes(),
)
values = st.recursive(scalars, lambda children: st.one_of(st.lists(children, max_size=4),
                                                          st.dictionaries(keys, children, max_size=4)), max_leaves=12)
numbers = st.one_of(st.integers(-3, 3), st.floats(-5, 5), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0, 1e-300, 1e300, 2**70, -(2**70)]))
junk = st.one_of(numbers, st.lists(numbers, max_size=5), st.sampled_from(WORDS), values)

# a valid value for each key of the scene contract (docs/scenes.md)
_pos = st.lists(st.floats(-10, 10), min_size=3, max_size=3)
_dir = st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: any(abs(x) > 1e-3 for x in v))
_colour = st.one_of(st.floats(0, 5), st.lists(st.floats(0, 5), min_size=3, max_size=3))
VALID = {
    **{k: _pos for k in ("eye", "look_at", "position", "center", "base", "point")},
    **{k: _dir for k in ("up", "normal", "axis", "direction", "u_axis")},
    **{k: _colour for k in ("intensity", "irradiance", "radiance", "albedo", "reflectance", "absorption", "sigma_a", "sigma_s")},
    "fov": st.floats(1, 179), "width": st.integers(1, 64), "height": st.floats(0.01, 5),
    "spp": st.integers(1, 8), "max_depth": st.integers(0, 8), "light_samples": st.integers(1, 4),
    "sss_samples": st.integers(1, 8), "single_samples": st.integers(1, 8), "seed": st.integers(0, 2**40), "chunk_size": st.integers(1, 4096),
    "sampler": st.sampled_from(["independent", "stratified", "cmj"]),
    "branching": st.sampled_from(["random", "tree"]),
    "transport": st.sampled_from(["whitted", "path"]), "mis": st.sampled_from(["power", "balance", "nee", "bsdf"]),
    "g": st.one_of(st.floats(-0.99, 0.99), st.lists(st.floats(-0.99, 0.99), min_size=3, max_size=3)),
    "ior": st.floats(0.5, 3.0), "radius": st.floats(0.01, 5), "mm_per_unit": st.floats(0.1, 10),
    "preset": st.sampled_from(["wholemilk", "skimmilk", "marble", "ketchup", "regular_milk"]),
    "single_scattering": st.booleans(),
    "model": st.sampled_from(["dipole", "random_walk"]), "walk_events": st.integers(1, 64), "walk_nee": st.booleans(),
    "checker": st.fixed_dictionaries({"albedo": _colour, "size": st.floats(0.1, 3)}),
    "priority": st.integers(-2, 2), "material": st.sampled_from(NAMES),
}
REQUIRED = {
    **{t: ks for t, ks in _loader.LIGHT_KEYS.items()},
    **{t: ks for t, ks in _loader.SHAPE_KEYS.items()},
    "sphere": ("center", "radius", "radiance"),  # a sphere light's or a sphere shape's
    "camera": ("eye", "look_at", "up"), "dielectric": ("ior",), "translucent": ("preset",),
}


FAULT = 0.03  # chance of each kind of fault, per value and per table


@st.composite
def near_valid_table(draw, rng, keys_of_type, extra=(), materials=NAMES):
    """A table of one type with valid values, with a few faults now and then: a junk
    value, a junk key, a required key missing, a junk type."""
    t = rng.choice(list(keys_of_type))
    d = {} if t == "camera" else {"type": t}
    for k in tuple(keys_of_type[t]) + tuple(extra):
        if k in REQUIRED.get(t, ()) or k == "material" or rng.random() < 0.5:
            valid = st.integers(1, 64) if (t, k) == ("camera", "height") else VALID[k]
            if k == "material" and materials:
                valid = st.sampled_from(list(materials))
            d[k] = draw(valid) if rng.random() > FAULT else draw(junk)
    if rng.random() < FAULT:
        d[draw(keys)] = draw(values)
    if d and rng.random() < FAULT:
        del d[rng.choice(list(d))]
    if "type" in d and rng.random() < FAULT:
        d["type"] = draw(scalars)
    return d


@st.composite
def plausible(draw):
    """A scene that is valid more often than not."""
    rng = draw(st.randoms(use_true_random=True))
    doc = {"camera": draw(near_valid_table(rng, {"camera": _loader.CAMERA_KEYS}))}
    if rng.random() < 0.5:
        doc["render"] = {k: draw(VALID[k])
                         for k in rng.sample(_loader.RENDER_KEYS, rng.randint(0, 4))}
        doc["render"] = {k: v if rng.random() > FAULT else draw(junk) for k, v in doc["render"].items()}
    doc["lights"] = [draw(near_valid_table(rng, _loader.LIGHT_KEYS)) for _ in range(rng.randint(0, 2))]
    doc["materials"] = {name: draw(near_valid_table(rng, _loader.MATERIAL_KEYS))
                        for name in rng.sample(NAMES, rng.randint(0, len(NAMES)))}
    doc["shapes"] = [draw(near_valid_table(rng, _loader.SHAPE_KEYS, extra=("material", "priority"),
                                           materials=doc["materials"] if rng.random() > FAULT else NAMES))
                     for _ in range(rng.randint(0, 4))]
    if rng.random() < FAULT:
        doc[draw(keys)] = draw(values)
    return doc


documents = st.one_of(plausible(), st.dictionaries(keys, values, max_size=6))


def _paths(node, prefix=()):
    """Every path (tuple of keys/indices) into a document, the root excluded."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _retype(v, draw):
    """The same information with another type."""
    if isinstance(v, bool):
        return draw(st.sampled_from([int(v), str(v).lower(), [v]]))
    if isinstance(v, (int, float)):
        return draw(st.sampled_from([str(v), [v], [v, v], float(v) if isinstance(v, int) else int(v) if math.isfinite(v) else v, bool(v), {"value": v}]))
    if isinstance(v, str):
        return draw(st.sampled_from([[v], {v: v}, len(v), v.upper(), v[:-1]]))
    if isinstance(v, list):
        return draw(st.sampled_from([v[0] if v else 0, v + v[:1], v[:-1], {str(i): x for i, x in enumerate(v)}, str(v)]))
    if isinstance(v, dict):
        return draw(st.sampled_from([list(v.values()), [v, v], {}, "table"]))
    return str(v)


@st.composite
def mutated_examples(draw):
    import copy

    rng = draw(st.randoms(use_true_random=True))
    doc = copy.deepcopy(rng.choice(EXAMPLE_DOCS))
    for _ in range(rng.randint(1, 3)):
        paths = list(_paths(doc))
        path = rng.choice(paths)
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        last = path[-1]
        old = parent[last]
        op = rng.choice(["delete", "retype", "negate", "replace", "zero"])
        if op == "delete":
            del parent[last]
        elif op == "retype":
            parent[last] = _retype(old, draw)
        elif op == "negate":
            if isinstance(old, (int, float)) and not isinstance(old, bool):
                parent[last] = -old
            elif isinstance(old, list) and old and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in old):
                i = rng.randrange(len(old))
                parent[last] = old[:i] + [-old[i]] + old[i + 1:]
        elif op == "zero":
            parent[last] = 0 if not isinstance(old, list) else [0] * len(old)
        else:
            parent[last] = draw(values)
    return doc


# -- the property -----------------------------------------------------------------------
def outcome(fn):
    """'ok' or the SceneError message; any other exception propagates and fails the test,
    and so does any warning except `render.DipoleValidityWarning` (a valid scene with an
    optically thin translucent solid is warned about, once per material and file: whether
    it fires here depends on what ran before) and `render.SceneWarning` (random solids
    overlap opaque ones)."""
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=render.DipoleValidityWarning)
            warnings.filterwarnings("ignore", category=render.SceneWarning)
            scene = fn()
    except render.SceneError as e:
        assert str(e), "a SceneError must say what is wrong"
        return "error"
    assert isinstance(scene, render.Scene)
    return "ok"


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz") / "scene.toml"


def check(doc, scene_file, dtype=None):
    from_dict = outcome(lambda: render.scene_from_dict(doc, dtype=dtype))
    text = dumps(doc)
    assert same(tomllib.loads(text), doc), text  # the writer is faithful
    scene_file.write_text(text, encoding="utf-8")
    from_file = outcome(lambda: render.load_scene(scene_file, dtype=dtype))
    assert from_dict == from_file


@FUZZ
@given(doc=documents, dtype=st.sampled_from([None, jnp.float32]))
def test_random_documents(scene_file, doc, dtype):
    check(doc, scene_file, dtype)


@FUZZ
@given(doc=mutated_examples(), dtype=st.sampled_from([None, jnp.float32]))
def test_mutated_examples(scene_file, doc, dtype):
    check(doc, scene_file, dtype)


@FUZZ
@given(data=st.data())
def test_corrupted_text(scene_file, data):
    """Bytes deleted, inserted or replaced in an example file: a Scene or a SceneError."""
    raw = bytearray(data.draw(st.sampled_from(EXAMPLES)).read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        op = data.draw(st.sampled_from(["delete", "insert", "replace"]))
        b = data.draw(st.one_of(st.sampled_from(list(b"[]{}=\"'.,#\n -0e")), st.integers(0, 255)))
        if op == "delete":
            del raw[i]
        elif op == "insert":
            raw.insert(i, b)
        else:
            raw[i] = b
    scene_file.write_bytes(bytes(raw))
    outcome(lambda: render.load_scene(scene_file))


def test_examples_survive_the_writer(scene_file):
    for doc in EXAMPLE_DOCS:
        assert same(tomllib.loads(dumps(doc)), doc)
        check(doc, scene_file)
    assert outcome(lambda: render.scene_from_dict(EXAMPLE_DOCS[0])) == "ok"
