"""TOML scene files (docs/scenes.md) to validated `Scene` pytrees, in plain Python.

Every mistake raises `SceneError` (a `ValueError`) whose message names the file, the
table and key, and what was expected, before anything is traced.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import sys
import tomllib
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

import dipole

# plain Python: a scene file is validated before JAX is imported (the array pytrees and
# JAX itself are imported in the array-building step, `_build`)
from ._scene import (
    BRANCHING,
    MODEL_CHOICES,
    TRANSLUCENT_MODELS,
    MIS,
    SAMPLERS,
    TRANSPORTS,
    MaterialInfo,
    RenderSettings,
    ShapeInfo,
    Structure,
)

if TYPE_CHECKING:
    from ._scene_tree import Scene


class SceneError(ValueError):
    """A scene file or dictionary that does not follow the scene contract."""


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def _index_note(text: str) -> str:
    """For a message that names [[shapes]] or [[lights]] tables by index (which counts
    from 0), the note that says which tables they are: `` (indices count from 0:
    shapes[2] is the 3rd [[shapes]] table)``; empty when it names none."""
    seen = list(dict.fromkeys(re.findall(r"\[(shapes|lights)\[(\d+)\]\]", text)))
    if not seen:
        return ""
    parts = [f"{kind}[{i}] is the {_ordinal(int(i) + 1)} [[{kind}]] table" for kind, i in seen]
    return f" (indices count from 0: {', '.join(parts)})"


def _fail(source: str, where: str, msg: str):
    prefix = f"{source}: " if source else ""
    loc = f"[{where}] " if where else ""
    raise SceneError(f"{prefix}{loc}{msg}{_index_note(loc + msg)}")


def _suggest(word, valid) -> str:
    near = difflib.get_close_matches(str(word), [str(v) for v in valid], n=1, cutoff=0.5)
    return f" (did you mean {near[0]!r}?)" if near else ""


def _show(value) -> str:
    """A value as it would be written in TOML (true, not True; 1979-05-27, not
    datetime.date(1979, 5, 27)), shortened when long."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    elif isinstance(value, (int, float)):
        text = repr(value)
    elif isinstance(value, list):
        text = "[" + ", ".join(_show(v) for v in value) + "]"
    elif isinstance(value, dict):
        text = "{" + ", ".join(f"{k} = {_show(v)}" for k, v in value.items()) + "}"
    elif hasattr(value, "isoformat"):
        text = value.isoformat()
    else:
        text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _kind_of(value) -> str:
    """The TOML name of a value's type, for messages."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    if hasattr(value, "isoformat"):
        return "a date/time"
    return type(value).__name__


def _check_keys(table: dict, valid, source: str, where: str, what: str = "key"):
    if not isinstance(table, dict):
        _fail(source, where, f"expected a table, got {_kind_of(table)} ({_show(table)})")
    for key in table:
        if key not in valid:
            _fail(source, where, f"unknown {what} {key!r}{_suggest(key, valid)}; valid {what}s: {', '.join(sorted(valid))}")


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _as_float(value) -> float:
    """float(value), or inf for an integer too large for a float."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _not_finite(key, value) -> str:
    ints = value if isinstance(value, list) else [value]
    if any(isinstance(x, int) and not math.isfinite(_as_float(x)) for x in ints):
        return f"{key} is too large to be a number of this renderer (beyond 1.8e308), got {_show(value)}"
    return f"{key} must be finite, got {_show(value)}"


def _number(value, source, where, key, *, positive=False, nonneg=False, finite=True) -> float:
    if not _is_number(value):
        _fail(source, where, f"{key} must be a number, got {_kind_of(value)} ({_show(value)})")
    v = _as_float(value)
    if finite and not math.isfinite(v):
        _fail(source, where, _not_finite(key, value))
    if positive and not v > 0:
        _fail(source, where, f"{key} must be > 0, got {_show(value)}")
    if nonneg and not v >= 0:
        _fail(source, where, f"{key} must be >= 0, got {_show(value)}")
    return v


INT64_MAX = 2**63 - 1
INT32_MAX = 2**31 - 1


def _integer(value, source, where, key, *, minimum=None, maximum=INT64_MAX) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        _fail(source, where, f"{key} must be an integer, got {_kind_of(value)} ({_show(value)})")
    if minimum is not None and value < minimum:
        _fail(source, where, f"{key} must be >= {minimum}, got {_show(value)}")
    if minimum is None and value < -maximum:
        _fail(source, where, f"{key} must be >= {-maximum}, got {_show(value)}")
    if value > maximum:
        _fail(source, where, f"{key} must be <= {maximum}, got {_show(value)}")
    return int(value)


def _vec3(value, source, where, key, *, nonzero=False) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3 or not all(_is_number(x) for x in value):
        _fail(source, where, f"{key} must be a list of 3 numbers, got {_kind_of(value)} ({_show(value)})")
    v = np.array([_as_float(x) for x in value], dtype=np.float64)
    if not np.all(np.isfinite(v)):
        _fail(source, where, _not_finite(key, value))
    if nonzero and not np.any(v != 0):
        _fail(source, where, f"{key} must not be the zero vector")
    return v


def _unit(v: np.ndarray) -> np.ndarray:
    """v / |v| for any finite nonzero v, without overflow or underflow in |v|."""
    w = v / np.max(np.abs(v))
    return w / np.linalg.norm(w)


def _rgb(value, source, where, key, *, nonneg=True) -> np.ndarray:
    if _is_number(value):
        v = np.full(3, _as_float(value))
    elif isinstance(value, list) and len(value) == 3 and all(_is_number(x) for x in value):
        v = np.array([_as_float(x) for x in value], dtype=np.float64)
    else:
        _fail(source, where, f"{key} must be a number or a list of 3 numbers (RGB), got {_kind_of(value)} ({_show(value)})")
    if not np.all(np.isfinite(v)):
        _fail(source, where, _not_finite(key, value))
    if nonneg and np.any(v < 0):
        _fail(source, where, f"{key} must be >= 0 in every channel, got {_show(value)}")
    return v


def _bool(value, source, where, key) -> bool:
    if not isinstance(value, bool):
        _fail(source, where, f"{key} must be true or false, got {_kind_of(value)} ({_show(value)})")
    return value


def _type_name(table, valid, source, where, what):
    """The `type` key of a light, shape or material table, checked against `valid`."""
    if "type" not in table:
        _fail(source, where, f"missing key 'type' (the {what} type: one of {', '.join(valid)})")
    t = table["type"]
    if not isinstance(t, str):
        _fail(source, where, f"type must be a string naming the {what} type (one of {', '.join(valid)}), "
              f"got {_kind_of(t)} ({_show(t)})")
    if t not in valid:
        _fail(source, where, f"unknown {what} type {t!r}{_suggest(t, valid)}; expected one of {', '.join(valid)}")
    return t


# ---------------------------------------------------------------------------------------
TOP_KEYS = ("camera", "render", "lights", "materials", "shapes")
CAMERA_KEYS = ("eye", "look_at", "up", "fov", "width", "height")
RENDER_KEYS = (
    "spp", "max_depth", "light_samples", "sss_samples", "single_samples", "seed",
    "sampler", "branching", "chunk_size", "transport", "mis", "walk_events",
    "walk_nee",
)
LIGHT_KEYS = {
    "point": ("position", "intensity"),
    "directional": ("direction", "irradiance"),
    "sphere": ("center", "radius", "radiance"),
    "environment": ("radiance",),
}
OPTIONAL_LIGHT_KEYS = {
    # a collimated beam: the directional light restricted to the cylinder of radius
    # beam_radius around the axis through beam_origin along direction (render._lights.beam_mask)
    "directional": ("beam_origin", "beam_radius"),
}
MATERIAL_KEYS = {
    "diffuse": ("albedo", "checker"),
    "mirror": ("reflectance",),
    "dielectric": ("ior", "absorption"),
    "translucent": ("ior", "preset", "sigma_a", "sigma_s", "g", "mm_per_unit", "single_scattering", "model"),
}
SHAPE_KEYS = {
    "sphere": ("center", "radius"),
    "plane": ("point", "normal", "u_axis"),
    "cylinder": ("base", "axis", "radius", "height"),
}
COMMON_SHAPE_KEYS = ("type", "material", "priority")


def validate_settings(settings: RenderSettings, source: str = "") -> RenderSettings:
    where = "render"
    for key in ("spp", "light_samples", "sss_samples"):
        _integer(getattr(settings, key), source, where, key, minimum=1)
    if settings.single_samples is not None:
        _integer(settings.single_samples, source, where, "single_samples", minimum=1)
    # chunk_size: camera rays per chunk, or "auto" (stored as None: the integrator picks
    # it from the scene, render.auto_chunk_size)
    chunk = settings.chunk_size
    if isinstance(chunk, str) and chunk == "auto":
        settings = settings.replace(chunk_size=None)
    elif chunk is not None:
        if not isinstance(chunk, int) or isinstance(chunk, bool) or chunk < 1:
            _fail(source, where, f'chunk_size must be a positive integer (camera rays per chunk) or "auto", '
                  f"got {_kind_of(chunk)} ({_show(chunk)})")
    _integer(settings.max_depth, source, where, "max_depth", minimum=0)
    _integer(settings.walk_events, source, where, "walk_events", minimum=1, maximum=INT32_MAX)
    _integer(settings.seed, source, where, "seed", minimum=0)
    _bool(settings.walk_nee, source, where, "walk_nee")
    for key, valid in (("sampler", SAMPLERS), ("branching", BRANCHING), ("transport", TRANSPORTS), ("mis", MIS)):
        value = getattr(settings, key)
        if not isinstance(value, str) or value not in valid:
            hint = _suggest(value, valid) if isinstance(value, str) else ""
            _fail(source, where, f"{key} must be one of {', '.join(repr(v) for v in valid)}, got {_show(value)}{hint}")
    if settings.transport == "path" and settings.branching != "random":
        _fail(source, where, f'transport = "path" follows one branch per path: it needs branching = "random", '
              f"got branching = {_show(settings.branching)}")
    return settings


RGB_PARAMETERS = ("sigma_a", "sigma_s", "g", "albedo", "reflectance", "absorption", "checker_albedo")


def check_material_values(info: MaterialInfo, key: str, value, source: str = "") -> None:
    """Value checks shared by the loader and `Scene.with_material` (skipped for traced
    values, which cannot be checked in Python)."""
    where = f"materials.{info.name}"
    jax = sys.modules.get("jax")  # a traced value exists only once JAX is imported
    if jax is not None and isinstance(value, jax.core.Tracer):
        return
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        v = None
    rgb = key in RGB_PARAMETERS
    if v is None or v.shape not in (((), (3,)) if rgb else ((),)):
        _fail(source, where, f"{key} must be {'a number or 3 numbers (RGB)' if rgb else 'a number'}, "
              f"got {_show(value) if v is None else f'an array of shape {v.shape}'}")
    if not np.all(np.isfinite(v)):
        _fail(source, where, f"{key} must be finite, got {value!r}")
    if key in ("ior", "mm_per_unit") and np.any(v <= 0):
        _fail(source, where, f"{key} must be > 0, got {value!r}")
    if key in ("sigma_a", "sigma_s", "albedo", "reflectance", "absorption", "checker_albedo") and np.any(v < 0):
        _fail(source, where, f"{key} must be >= 0, got {value!r}")
    if key == "g" and np.any(np.abs(v) >= 1):
        _fail(source, where, f"g must satisfy |g| < 1, got {value!r}")
    if key == "checker_size" and np.any(v <= 0):
        _fail(source, where, f"checker size must be > 0, got {value!r}")


def _camera(table, source):
    where = "camera"
    _check_keys(table, CAMERA_KEYS, source, where)
    for key in ("eye", "look_at", "up"):
        if key not in table:
            _fail(source, where, f"missing required key {key!r}")
    eye = _vec3(table["eye"], source, where, "eye")
    look_at = _vec3(table["look_at"], source, where, "look_at")
    up = _vec3(table["up"], source, where, "up", nonzero=True)
    view = look_at - eye
    if not np.any(view != 0):
        _fail(source, where, "eye and look_at must differ (the view direction is undefined)")
    if not np.all(np.isfinite(view)):
        _fail(source, where, "eye and look_at are too far apart (look_at - eye overflows)")
    if np.linalg.norm(np.cross(_unit(view), _unit(up))) < 1e-6:
        _fail(source, where, "up must not be parallel to the view direction look_at - eye")
    fov = _number(table.get("fov", 40.0), source, where, "fov", positive=True)
    if not fov < 180:
        _fail(source, where, f"fov must be in (0, 180) degrees, got {fov}")
    width = _integer(table.get("width", 256), source, where, "width", minimum=1)
    height = _integer(table.get("height", 256), source, where, "height", minimum=1)
    return dict(eye=eye, look_at=look_at, up=up, fov=fov, width=width, height=height)


def _settings(table, source, overrides):
    where = "render"
    _check_keys(table, RENDER_KEYS, source, where)
    values = dict(table)
    values.update({k: v for k, v in overrides.items() if v is not None})
    for key in values:
        if key not in RENDER_KEYS:
            _fail(source, where, f"unknown render setting {key!r}{_suggest(key, RENDER_KEYS)}")
    settings = RenderSettings(**values)
    return validate_settings(settings, source)


def _translucent(name, table, source, where):
    preset = None
    if "preset" in table:
        pname = table["preset"]
        if not isinstance(pname, str):
            _fail(source, where, f"preset must be a string, got {pname!r}")
        presets = dipole.preset_table()  # plain NumPy: no JAX before the arrays are built
        if pname not in presets:
            _fail(source, where, f"unknown preset {pname!r}{_suggest(pname, presets)}; "
                  f"known presets: {', '.join(sorted(presets))}")
        preset = presets[pname]
    g = _rgb(table["g"], source, where, "g", nonneg=False) if "g" in table else None
    if g is not None and np.any(np.abs(g) >= 1):
        _fail(source, where, f"g must satisfy |g| < 1, got {table['g']!r}")
    if preset is not None:
        p_sa = np.asarray(preset.sigma_a, np.float64)
        p_ss = np.asarray(preset.sigma_s, np.float64)
        p_g = np.asarray(preset.g, np.float64)
        if g is not None:
            # keep the measured reduced coefficient: sigma_s = sigma_s' / (1 - g)
            p_ss = p_ss * (1 - p_g) / (1 - g)
        else:
            g = p_g
        p_eta = float(preset.eta)
    else:
        for key in ("sigma_a", "sigma_s"):
            if key not in table:
                _fail(source, where, f"a translucent material needs {key!r} or a 'preset'")
        p_sa = p_ss = None
        p_eta = 1.3
        if g is None:
            g = np.zeros(3)
    sigma_a = _rgb(table["sigma_a"], source, where, "sigma_a") if "sigma_a" in table else p_sa
    sigma_s = _rgb(table["sigma_s"], source, where, "sigma_s") if "sigma_s" in table else p_ss
    ior = _number(table["ior"], source, where, "ior", positive=True) if "ior" in table else p_eta
    mm = _number(table.get("mm_per_unit", 1.0), source, where, "mm_per_unit", positive=True)
    ss = _bool(table.get("single_scattering", True), source, where, "single_scattering")
    if not np.any(sigma_a + sigma_s > 0):
        _fail(source, where, "sigma_a + sigma_s must be > 0 in some channel (the medium is empty)")
    return dict(sigma_a=sigma_a, sigma_s=sigma_s, g=g, ior=ior, mm_per_unit=mm), ss, table.get("preset")


def _material(name, table, source):
    where = f"materials.{name}"
    if not isinstance(table, dict):
        _fail(source, where, f"expected a table [materials.{name}], got {_kind_of(table)} ({_show(table)})")
    mtype = _type_name(table, tuple(MATERIAL_KEYS), source, where, "material")
    _check_keys(table, ("type",) + MATERIAL_KEYS[mtype], source, where)
    has_checker, ss, preset = False, True, None
    if mtype == "diffuse":
        albedo = _rgb(table.get("albedo", 0.8), source, where, "albedo")
        checker = table.get("checker")
        c_albedo, c_size = np.zeros(3), 1.0
        if checker is not None:
            _check_keys(checker, ("albedo", "size"), source, where + ".checker")
            for key in ("albedo", "size"):
                if key not in checker:
                    _fail(source, where + ".checker", f"missing key {key!r}")
            c_albedo = _rgb(checker["albedo"], source, where + ".checker", "albedo")
            c_size = _number(checker["size"], source, where + ".checker", "size", positive=True)
            has_checker = True
        params = dict(albedo=albedo, checker_albedo=c_albedo, checker_size=c_size)
    elif mtype == "mirror":
        params = dict(reflectance=_rgb(table.get("reflectance", 1.0), source, where, "reflectance"))
    elif mtype == "dielectric":
        if "ior" not in table:
            _fail(source, where, "missing key 'ior'")
        params = dict(
            ior=_number(table["ior"], source, where, "ior", positive=True),
            absorption=_rgb(table.get("absorption", 0.0), source, where, "absorption"),
        )
    else:
        params, ss, preset = _translucent(name, table, source, where)
    return mtype, params, has_checker, ss, preset


def _light(i, table, source):
    where = f"lights[{i}]"
    if not isinstance(table, dict):
        _fail(source, where, "expected a table ([[lights]])")
    ltype = _type_name(table, tuple(LIGHT_KEYS), source, where, "light")
    _check_keys(table, ("type",) + LIGHT_KEYS[ltype] + OPTIONAL_LIGHT_KEYS.get(ltype, ()), source, where)
    for key in LIGHT_KEYS[ltype]:
        if key not in table:
            _fail(source, where, f"missing key {key!r} for a {ltype} light")
    if ltype == "point":
        return ltype, dict(position=_vec3(table["position"], source, where, "position"),
                           intensity=_rgb(table["intensity"], source, where, "intensity"))
    if ltype == "directional":
        d = _vec3(table["direction"], source, where, "direction", nonzero=True)
        params = dict(direction=_unit(d), irradiance=_rgb(table["irradiance"], source, where, "irradiance"))
        beam = [k for k in OPTIONAL_LIGHT_KEYS["directional"] if k in table]
        if len(beam) == 1:
            missing = ({"beam_origin", "beam_radius"} - set(beam)).pop()
            _fail(source, where, f"{beam[0]} needs {missing}: a beam is given by both beam_origin (a point on its "
                  f"axis, a list of 3 numbers) and beam_radius (> 0, scene units)")
        if beam:
            params["beam_origin"] = _vec3(table["beam_origin"], source, where, "beam_origin")
            params["beam_radius"] = _number(table["beam_radius"], source, where, "beam_radius", positive=True)
        return ltype, params
    if ltype == "sphere":
        return ltype, dict(center=_vec3(table["center"], source, where, "center"),
                           radius=_number(table["radius"], source, where, "radius", positive=True),
                           radiance=_rgb(table["radiance"], source, where, "radiance"))
    return ltype, dict(radiance=_rgb(table["radiance"], source, where, "radiance"))


def _shape(i, table, source, materials):
    where = f"shapes[{i}]"
    if not isinstance(table, dict):
        _fail(source, where, "expected a table ([[shapes]])")
    kind = _type_name(table, tuple(SHAPE_KEYS), source, where, "shape")
    _check_keys(table, COMMON_SHAPE_KEYS + SHAPE_KEYS[kind], source, where)
    for key in SHAPE_KEYS[kind] + ("material",):
        if key not in table and key != "u_axis":
            _fail(source, where, f"missing key {key!r} for a {kind}")
    mat = table["material"]
    if not isinstance(mat, str) or mat not in materials:
        shown = repr(mat) if isinstance(mat, str) else f"{_kind_of(mat)} ({_show(mat)})"
        _fail(source, where, f"unknown material {shown}{_suggest(mat, materials) if isinstance(mat, str) else ''}; "
              f"defined materials: {', '.join(materials) or '(none)'}")
    priority = _integer(table.get("priority", 0), source, where, "priority", maximum=INT32_MAX)
    if kind == "sphere":
        params = dict(center=_vec3(table["center"], source, where, "center"),
                      radius=_number(table["radius"], source, where, "radius", positive=True))
    elif kind == "plane":
        n = _vec3(table["normal"], source, where, "normal", nonzero=True)
        n = _unit(n)
        if "u_axis" in table:
            u = _unit(_vec3(table["u_axis"], source, where, "u_axis", nonzero=True))
        else:
            u = np.array([0.0, 0.0, 1.0]) if abs(n[0]) > 0.999 else np.array([1.0, 0.0, 0.0])
        u = u - np.dot(u, n) * n
        if not np.linalg.norm(u) > 1e-9:
            _fail(source, where, "u_axis must not be parallel to the normal")
        params = dict(point=_vec3(table["point"], source, where, "point"), normal=n, u_axis=_unit(u))
    else:
        a = _vec3(table["axis"], source, where, "axis", nonzero=True)
        params = dict(base=_vec3(table["base"], source, where, "base"), axis=_unit(a),
                      radius=_number(table["radius"], source, where, "radius", positive=True),
                      height=_number(table["height"], source, where, "height", positive=True))
    return kind, params, mat, priority


_POSITIVE_LEAVES = ("radius", "height", "checker.size", "ior", "mm_per_unit", "beam_radius")


def _fits(name, value, dtype, source, where) -> None:
    """Fail unless `value` (float64) stays finite, and positive where it must be, in `dtype`."""
    if name == "beam_radius" and value == math.inf:  # a light without a beam in a scene with beams
        return
    cast = np.asarray(value, np.float64).astype(dtype)
    name = name.replace("checker_", "checker.")  # as written in the file
    if not np.all(np.isfinite(cast)):
        _fail(source, where, f"{name} = {_show(np.asarray(value).tolist())} does not fit in {dtype.name} "
              f"(largest finite value {np.finfo(dtype).max:.4g})")
    if name in _POSITIVE_LEAVES and not np.all(cast > 0):
        _fail(source, where, f"{name} = {_show(np.asarray(value).tolist())} rounds to 0 in {dtype.name}")


def _device(values, dtype):
    """A JAX array of `values` in `dtype`, converted by NumPy first: a plain copy to the
    device (`jax.device_put`), where ``jnp.asarray`` compiles a small program for each new
    shape (7 of them, 0.13 s, for a small scene: a warm start's time)."""
    import jax

    return jax.device_put(np.asarray(values, dtype=dtype))


def _stack(rows: list[tuple[str, dict]], fields: dict[str, tuple[int, ...]], dtype, source, host: bool = False):
    """Stack the (where, params) rows of one kind into arrays of `dtype`, one per field
    (NumPy arrays with ``host=True``)."""
    out = {}
    for name, shape in fields.items():
        if rows:
            for where, r in rows:
                _fits(name, r[name], dtype, source, where)
            arr = np.stack([np.broadcast_to(np.asarray(r[name], np.float64), shape) for _, r in rows])
        else:
            arr = np.zeros((0, *shape))
        out[name] = np.asarray(arr, dtype) if host else _device(arr, dtype)
    return out


def _directional_fields(rows) -> dict:
    """The fields of the directional lights' arrays: the beam's only where some light has one
    (a scene without beams carries none and pays nothing)."""
    fields = {"direction": (3,), "irradiance": (3,)}
    if any("beam_radius" in r for _, r in rows):
        fields.update(beam_origin=(3,), beam_radius=())
    return fields


def _beam_rows(rows):
    """Directional light rows; where some light is a beam, the others get radius inf."""
    if not any("beam_radius" in r for _, r in rows):
        return rows
    return [(w, {"beam_origin": np.zeros(3), "beam_radius": math.inf, **r}) for w, r in rows]


class CheckedScene(NamedTuple):
    """What `check_scene` returns: the validated settings and the image size."""

    settings: RenderSettings
    width: int
    height: int
    # the choices of model = "auto" (render._auto.ModelChoice), one per material that asked
    models: tuple = ()


RESOLUTION_KEYS = ("width", "height")  # overrides of the camera's image size


def _sss_model(name, table, source, override):
    """The model of translucent material `name`: its `model` key (default "dipole"), or
    `override` (every translucent material) when that is given."""
    where = f"materials.{name}"
    model = table.get("model", "dipole") if override is None else override
    key = "model" if override is None else "sss_model"
    if not isinstance(model, str) or model not in MODEL_CHOICES:
        hint = _suggest(model, MODEL_CHOICES) if isinstance(model, str) else ""
        _fail(source, where, f"{key} must be one of {', '.join(repr(m) for m in TRANSLUCENT_MODELS)}, got {_show(model)}{hint}; "
              f"or 'auto' (the cheapest model within --sss-tolerance, docs/scenes.md)")
    return model


def _tolerance(value) -> float:
    """The `sss_tolerance` keyword (percent; None: the default), checked."""
    from ._auto import DEFAULT_TOLERANCE

    if value is None:
        return DEFAULT_TOLERANCE
    if not _is_number(value) or not math.isfinite(_as_float(value)) or not _as_float(value) > 0:
        shown = _show(value) if isinstance(value, (int, float, str, bool, list, dict)) else repr(value)
        raise SceneError(f"sss_tolerance must be a positive number (percent, e.g. 3 for 3 %), got {shown}")
    return _as_float(value)


def _nested(where: str, info: ShapeInfo, params: dict, shapes) -> bool:
    """Whether a translucent solid shares volume with another medium (a dielectric or
    translucent solid): milk in a glass. Non-parallel cylinders, whose overlap is not
    cheap to decide, count as nested."""
    for w, other, p in shapes:
        if w == where or other.mtype not in ("dielectric", "translucent"):
            continue
        shared = _overlap(info.kind, params, other.kind, p)
        if shared is None or bool(shared):
            return True
    return False


def _extent(kind: str, params: dict) -> float:
    """A solid's smallest extent, the depth the dipole's half-space must fit: a sphere's
    radius, the smaller of a cylinder's radius and half-height, inf for a plane."""
    if kind == "sphere":
        return float(params["radius"])
    if kind == "cylinder":
        return min(float(params["radius"]), float(params["height"]) / 2)
    return math.inf


def _choose_auto(infos, mat_params, shapes, settings, tolerance: float, source: str):
    """Replace the model of every material that asked for "auto" by the one the rules of
    render._auto pick for it (its coefficients and the solids made of it)."""
    from ._auto import choose

    for k, info in enumerate(infos):
        if info.mtype != "translucent" or info.model != "auto":
            continue
        params = mat_params[info.name]
        mine = [(w, s, p) for w, s, p in shapes if s.material == info.name]
        why = ""
        if not np.all(np.asarray(params["sigma_a"]) + np.asarray(params["sigma_s"]) > 0):
            why = "a channel with sigma_a + sigma_s = 0"
        elif settings.branching == "tree":
            why = 'branching = "tree"'
        c = choose(info.name, params["sigma_a"], params["sigma_s"], params["g"], params["ior"], params["mm_per_unit"],
                   [_extent(s.kind, p) for _, s, p in mine], any(_nested(w, s, p, shapes) for w, s, p in mine),
                   tolerance, random_walk=why, single_scattering=info.single_scattering)
        infos[k] = dataclasses.replace(info, model=c.model, choice=c)


def _check_random_walk(name, params, settings, source):
    where = f"materials.{name}"
    sigma_t = np.asarray(params["sigma_a"]) + np.asarray(params["sigma_s"])
    if not np.all(sigma_t > 0):
        _fail(source, where, f"a random-walk medium needs sigma_a + sigma_s > 0 in every channel, got "
              f"{_show(sigma_t.tolist())} (an empty channel never scatters nor absorbs; use a dielectric)")
    if settings.branching == "tree":
        _fail(source, "render", 'branching = "tree" is not available with random-walk materials '
              f'(material {name!r}); use branching = "random"')


def scene_from_dict(data: dict[str, Any], *, source: str = "<dict>", dtype=None, sss_model: str | None = None,
                    sss_tolerance: float | None = None, **overrides) -> Scene:
    """Build a validated `Scene` from a dictionary with the layout of a scene file.

    `overrides` replace keys of the [render] table (spp, max_depth, light_samples,
    sss_samples, seed, sampler, branching, chunk_size, transport, mis) and the camera's
    `width` and `height`; None is ignored (chunk_size="auto" asks for the automatic chunk size).
    `dtype` is the floating type of every leaf (default: float64 when jax x64 is enabled,
    else float32). `sss_model` ("dipole", "pbd", "random_walk" or "auto") replaces the `model` of
    every translucent material; `sss_tolerance` (percent, default 3) is what "auto" accepts. Raises `SceneError` for anything that does not follow docs/scenes.md.
    """
    import jax
    import jax.numpy as jnp

    dtype = jnp.result_type(float) if dtype is None else dtype
    # numbers are validated as float64 and again in `dtype`; overflow and underflow in
    # between are caught by those checks, not by numpy warnings
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        return _scene_from_dict(data, source, np.dtype(jax.dtypes.canonicalize_dtype(dtype)), overrides, sss_model,
                                sss_tolerance=sss_tolerance)


def check_dict(data: dict[str, Any], *, source: str = "<dict>", dtype="float32", sss_model: str | None = None,
               sss_tolerance: float | None = None, **overrides) -> CheckedScene:
    """Every check of `scene_from_dict` (`dtype`: the floating type the leaves must fit,
    a NumPy name) without building the scene: plain Python and NumPy, no JAX."""
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        return _scene_from_dict(data, source, np.dtype(dtype), overrides, sss_model, build=False,
                                sss_tolerance=sss_tolerance)


def _scene_from_dict(data, source, dtype, overrides, sss_model=None, build=True, sss_tolerance=None):
    sss_tolerance = _tolerance(sss_tolerance)
    if not isinstance(data, dict):
        _fail(source, "", f"a scene must be a table, got {_kind_of(data)}")
    _check_keys(data, TOP_KEYS, source, "", what="top-level table")
    if "camera" not in data:
        _fail(source, "", "missing table [camera]")
    cam = _camera(data["camera"], source)
    for key in RESOLUTION_KEYS:  # load_scene(path, width=64, height=48)
        if overrides.get(key) is not None:
            cam[key] = _integer(overrides[key], "", "", f"the {key} override", minimum=1)
    overrides = {k: v for k, v in overrides.items() if k not in RESOLUTION_KEYS}
    for key in ("eye", "look_at", "up", "fov"):
        _fits(key, cam[key], dtype, source, "camera")
    settings = _settings(data.get("render", {}), source, overrides)

    mats_in = data.get("materials", {})
    if not isinstance(mats_in, dict):
        _fail(source, "materials", f"expected tables [materials.NAME], got {_kind_of(mats_in)}")
    mat_rows: dict[str, list] = {t: [] for t in MATERIAL_KEYS}
    infos = []
    for name, table in mats_in.items():
        mtype, params, has_checker, ss, preset = _material(name, table, source)
        model = "dipole"
        if mtype == "translucent":
            model = _sss_model(name, table, source, sss_model)
            if model == "random_walk":  # "auto" is decided once the shapes are read
                _check_random_walk(name, params, settings, source)
        infos.append(MaterialInfo(name, mtype, len(mat_rows[mtype]), has_checker, ss, preset, model))
        mat_rows[mtype].append((f"materials.{name}", params))
    by_name = {m.name: m for m in infos}

    lights_in = data.get("lights", [])
    if not isinstance(lights_in, list):
        _fail(source, "lights", f"expected an array of tables [[lights]], got {_kind_of(lights_in)}")
    light_rows: dict[str, list] = {t: [] for t in LIGHT_KEYS}
    for i, table in enumerate(lights_in):
        ltype, params = _light(i, table, source)
        light_rows[ltype].append((f"lights[{i}]", params))
    if len(light_rows["environment"]) > 1:
        _fail(source, "lights", "at most one environment light is allowed")

    shapes_in = data.get("shapes", [])
    if not isinstance(shapes_in, list):
        _fail(source, "shapes", f"expected an array of tables [[shapes]], got {_kind_of(shapes_in)}")
    shape_rows: dict[str, list] = {k: [] for k in SHAPE_KEYS}
    shape_infos, in_order = [], []
    for i, table in enumerate(shapes_in):
        kind, params, mat, priority = _shape(i, table, source, by_name)
        m = by_name[mat]
        info = ShapeInfo(kind, len(shape_rows[kind]), mat, m.mtype, m.index, priority)
        shape_infos.append(info)
        shape_rows[kind].append((f"shapes[{i}]", params))
        in_order.append((f"shapes[{i}]", info, params))
    _check_priorities(in_order, source)
    if any(m.model == "auto" for m in infos):
        _choose_auto(infos, {m.name: p for m, (_, p) in zip(infos, _rows_by_info(infos, mat_rows))}, in_order,
                     settings, sss_tolerance, source)
    _warn_thin(in_order, {m.name: (m, params) for m, (_, params) in zip(infos, _rows_by_info(infos, mat_rows))}, source)

    env = light_rows["environment"]
    if not build:  # validation only: the dtype checks `_stack` makes, and no arrays
        for rows in (*shape_rows.values(), *light_rows.values(), *mat_rows.values()):
            for where, r in rows:
                for name, value in r.items():
                    if _is_number(value) or isinstance(value, np.ndarray):
                        _fits(name, value, dtype, source, where)
        return CheckedScene(settings, cam["width"], cam["height"], tuple(m.choice for m in infos if m.choice is not None))

    import jax.numpy as jnp

    from ._scene_tree import (
        Camera,
        Cylinders,
        Dielectric,
        Diffuse,
        DirectionalLights,
        Environment,
        Mirror,
        Planes,
        PointLights,
        Scene,
        SphereLights,
        Spheres,
        Translucent,
    )

    def stack(rows, fields):
        return _stack(rows, fields, dtype, source)

    scene = Scene(
        camera=Camera(
            eye=_device(cam["eye"], dtype), look_at=_device(cam["look_at"], dtype),
            up=_device(cam["up"], dtype), fov=_device(cam["fov"], dtype),
            width=cam["width"], height=cam["height"],
        ),
        spheres=Spheres(**stack(shape_rows["sphere"], {"center": (3,), "radius": ()})),
        planes=Planes(**stack(shape_rows["plane"], {"point": (3,), "normal": (3,), "u_axis": (3,)})),
        cylinders=Cylinders(**stack(shape_rows["cylinder"], {"base": (3,), "axis": (3,), "radius": (), "height": ()})),
        point_lights=PointLights(**stack(light_rows["point"], {"position": (3,), "intensity": (3,)})),
        directional_lights=DirectionalLights(**stack(_beam_rows(light_rows["directional"]), _directional_fields(light_rows["directional"]))),
        sphere_lights=SphereLights(**stack(light_rows["sphere"], {"center": (3,), "radius": (), "radiance": (3,)})),
        environment=Environment(radiance=_device(
            _stack(env, {"radiance": (3,)}, dtype, source, host=True)["radiance"][0] if env else np.zeros(3), dtype)),
        diffuse=Diffuse(**stack(mat_rows["diffuse"], {"albedo": (3,), "checker_albedo": (3,), "checker_size": ()})),
        mirror=Mirror(**stack(mat_rows["mirror"], {"reflectance": (3,)})),
        dielectric=Dielectric(**stack(mat_rows["dielectric"], {"ior": (), "absorption": (3,)})),
        translucent=Translucent(**stack(mat_rows["translucent"], {"sigma_a": (3,), "sigma_s": (3,), "g": (3,), "ior": (), "mm_per_unit": ()})),
        structure=Structure(tuple(shape_infos), tuple(infos)),
        settings=settings,
        has_environment=bool(env),
        source=source,
    )
    _warn_opaque_overlap(in_order, source)
    return scene


def _overlap(kind_a, a, kind_b, b) -> bool | None:
    """Whether two solids share volume: True, False, or None where it is not cheap to
    decide (non-parallel cylinders). Exact for every other pair of kinds."""
    order = ("sphere", "plane", "cylinder")
    if order.index(kind_a) > order.index(kind_b):
        kind_a, a, kind_b, b = kind_b, b, kind_a, a
    if kind_a == "sphere" and kind_b == "sphere":
        return np.linalg.norm(a["center"] - b["center"]) < a["radius"] + b["radius"]
    if kind_a == "sphere" and kind_b == "plane":
        return np.dot(a["center"] - b["point"], b["normal"]) < a["radius"]
    if kind_a == "sphere" and kind_b == "cylinder":
        # distance from the centre to the capped cylinder solid (0 inside it)
        rel = a["center"] - b["base"]
        z = np.dot(rel, b["axis"])
        rho = np.linalg.norm(rel - z * b["axis"])
        dr, dz = max(rho - b["radius"], 0.0), max(-z, z - b["height"], 0.0)
        return math.hypot(dr, dz) < a["radius"]
    if kind_a == "plane" and kind_b == "plane":
        if np.dot(a["normal"], b["normal"]) > -1 + 1e-12:
            return True  # two half-spaces that are not opposite always meet
        return np.dot(b["point"] - a["point"], a["normal"]) < 0
    if kind_a == "plane" and kind_b == "cylinder":
        # the lowest value of n . (x - point) over the cylinder
        na = np.dot(a["normal"], b["axis"])
        low = (np.dot(b["base"] - a["point"], a["normal"]) + min(0.0, b["height"] * na)
               - b["radius"] * math.sqrt(max(0.0, 1 - na * na)))
        return low < 0
    # two cylinders: exact only when their axes are parallel
    cross = np.cross(a["axis"], b["axis"])
    if np.linalg.norm(cross) > 1e-9:
        return None
    sign = 1.0 if np.dot(a["axis"], b["axis"]) > 0 else -1.0
    rel = b["base"] - a["base"]
    z = np.dot(rel, a["axis"])
    lo_b, hi_b = sorted((z, z + sign * b["height"]))
    if not (lo_b < a["height"] and hi_b > 0):
        return False
    return np.linalg.norm(rel - z * a["axis"]) < a["radius"] + b["radius"]


class DipoleValidityWarning(UserWarning):
    """A translucent object outside the dipole's range of validity."""


class SceneWarning(UserWarning):
    """A scene that loads but breaks a rule of docs/scenes.md whose result is undefined
    (an opaque solid overlapping another solid)."""


OPAQUE = ("diffuse", "mirror")


def _penetration(kind_a, a, kind_b, b) -> float | None:
    """How deep two solids overlap (scene units; > 0 when they do), or None where it is
    not cheap to say (two planes, non-parallel cylinders). For a solid and a plane: how
    far the solid reaches behind the plane's surface; for two solids: the smallest
    distance one must move along the line between them (between their axes, or along
    their common axis) to part them, a lower bound where one centre is inside the other."""
    order = ("sphere", "plane", "cylinder")
    if order.index(kind_a) > order.index(kind_b):
        kind_a, a, kind_b, b = kind_b, b, kind_a, a
    if kind_a == "plane" and kind_b == "plane":
        return None  # two walls' half-spaces always meet; their surfaces only cross
    if kind_a == "sphere" and kind_b == "sphere":
        return a["radius"] + b["radius"] - float(np.linalg.norm(a["center"] - b["center"]))
    if kind_a == "sphere" and kind_b == "plane":
        return a["radius"] - float(np.dot(a["center"] - b["point"], b["normal"]))
    if kind_a == "sphere" and kind_b == "cylinder":
        rel = a["center"] - b["base"]
        z = float(np.dot(rel, b["axis"]))
        rho = float(np.linalg.norm(rel - z * b["axis"]))
        dr, dz = max(rho - b["radius"], 0.0), max(-z, z - b["height"], 0.0)
        return a["radius"] - math.hypot(dr, dz)
    if kind_a == "plane" and kind_b == "cylinder":
        na = float(np.dot(a["normal"], b["axis"]))
        low = (float(np.dot(b["base"] - a["point"], a["normal"])) + min(0.0, b["height"] * na)
               - b["radius"] * math.sqrt(max(0.0, 1 - na * na)))
        return -low
    if np.linalg.norm(np.cross(a["axis"], b["axis"])) > 1e-9:
        return None
    sign = 1.0 if np.dot(a["axis"], b["axis"]) > 0 else -1.0
    rel = b["base"] - a["base"]
    z = float(np.dot(rel, a["axis"]))
    lo_b, hi_b = sorted((z, z + sign * b["height"]))
    axial = min(a["height"], hi_b) - max(0.0, lo_b)
    radial = a["radius"] + b["radius"] - float(np.linalg.norm(rel - z * a["axis"]))
    return min(axial, radial)


def _size(kind, p) -> float:
    return float(p["radius"]) if kind == "sphere" else float(max(p["radius"], p["height"])) if kind == "cylinder" else 0.0


def _warn_opaque_overlap(shapes: list[tuple[str, ShapeInfo, dict]], source: str) -> None:
    """Warn (`SceneWarning`) for every solid that overlaps an opaque one (a diffuse or
    mirror sphere, cylinder or plane's half-space): docs/scenes.md leaves the result
    undefined (a glass sphere sunk into a diffuse floor has a floor inside it). Touching
    (within 1e-9 of the solids' size) is not an overlap; two planes are not checked."""
    import warnings

    for i, (wa, a, pa) in enumerate(shapes):
        for wb, b, pb in shapes[i + 1:]:
            if a.mtype not in OPAQUE and b.mtype not in OPAQUE:
                continue
            depth = _penetration(a.kind, pa, b.kind, pb)
            if depth is None or not depth > 1e-9 * max(1.0, _size(a.kind, pa), _size(b.kind, pb)):
                continue
            # name the solid that sinks: the one that is not a plane, else the later one
            (ws, s), (wo, o) = ((wb, b), (wa, a)) if a.kind == "plane" or b.kind != "plane" else ((wa, a), (wb, b))
            into = "behind the surface of" if o.kind == "plane" else "into"
            opaque = "opaque " if o.mtype in OPAQUE else ""
            text = (f"[{ws}] {s.kind} of material {s.material!r} reaches {depth:.4g} units {into} [{wo}] "
                    f"{o.kind} of {opaque}material {o.material!r}")
            warnings.warn(
                f"{source}: {text}; opaque solids must not overlap other solids (docs/scenes.md: the result "
                f"is undefined): move it out by {depth:.4g} (an object standing on a plane is placed a hair "
                f"above it, e.g. 0.01){_index_note(text)}",
                SceneWarning, stacklevel=4)


_WARNED: set = set()


def _rows_by_info(infos, mat_rows):
    return [mat_rows[m.mtype][m.index] for m in infos]


def _warn_thin(shapes, materials, source: str) -> None:
    """Warn once per material and file when a translucent solid is optically thin:
    smallest extent x sigma_t' < 1 in some channel (the dipole assumes a semi-infinite
    medium many transport mean free paths deep; it overestimates light there)."""
    import warnings

    for where, info, params in shapes:
        if info.mtype != "translucent":
            continue
        m, mp = materials[info.material]
        if m.model == "random_walk":
            continue  # exact transport: no half-space assumption
        if info.kind == "sphere":
            size = float(params["radius"])
        elif info.kind == "cylinder":
            size = min(float(params["radius"]), float(params["height"]) / 2)
        else:
            continue  # a half-space is never thin
        sa = np.asarray(mp["sigma_a"], float)
        ssp = np.asarray(mp["sigma_s"], float) * (1 - np.asarray(mp["g"], float))
        depth = size * float(mp["mm_per_unit"]) * float(np.min(sa + ssp))
        key = (source, info.material)
        if depth < 1 and key not in _WARNED:
            _WARNED.add(key)
            warnings.warn(
                f"{source}: [{where}] material {info.material!r} is optically thin here "
                f"(size x sigma_t' = {depth:.3g} < 1): the dipole assumes a semi-infinite medium and "
                f"is not valid; expect too much light{_index_note(f'[{where}]')}", DipoleValidityWarning, stacklevel=3)


def _check_priorities(shapes: list[tuple[str, ShapeInfo, dict]], source: str) -> None:
    """Media (dielectric or translucent solids) that overlap must have different
    priorities (docs/scenes.md, "Nested media and priorities"): with equal ones the medium
    where they overlap is undefined. Checked exactly for every pair of kinds except two
    cylinders whose axes are not parallel, which are let through."""
    media = [(w, info, p) for w, info, p in shapes if info.mtype in ("dielectric", "translucent")]
    for i, (wa, a, pa) in enumerate(media):
        for wb, b, pb in media[i + 1:]:
            if a.priority == b.priority and _overlap(a.kind, pa, b.kind, pb):
                _fail(source, wa, f"overlaps [{wb}] and both have priority {a.priority}; overlapping "
                      f"media need different priorities (the higher one fills the overlap), e.g. set "
                      f"'priority' on the inner one higher")


def _read_toml(path: str) -> dict:
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise SceneError(f"{path}: scene file not found") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, expected a TOML scene file") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot read the scene file ({e.strerror})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: TOML syntax error: {e}") from None


def load_scene(path: str | os.PathLike, *, dtype=None, sss_model: str | None = None, sss_tolerance: float | None = None,
               **overrides) -> Scene:
    """Load and validate a TOML scene file (see docs/scenes.md).

    `overrides` replace [render] keys (spp, seed, max_depth, ...) and the camera's
    resolution (``width=64, height=48``); `sss_model` ("dipole", "pbd", "random_walk" or
    "auto") replaces the model of every translucent material; `sss_tolerance` (percent,
    default 3) is the error that ``model = "auto"`` accepts (the choices:
    ``scene.structure.model_choices()``). Raises `SceneError` naming the file, the key
    and what was expected.
    """
    path = os.fspath(path)
    return scene_from_dict(_read_toml(path), source=path, dtype=dtype, sss_model=sss_model,
                           sss_tolerance=sss_tolerance, **overrides)


def check_scene(path: str | os.PathLike, *, dtype="float32", sss_model: str | None = None,
                sss_tolerance: float | None = None, **overrides) -> CheckedScene:
    """Every check of `load_scene` (same arguments; `dtype` a NumPy name) without
    building the scene, and without importing JAX: the command line runs it first, so a
    bad scene file's error comes at once. Returns the settings, the image size and the
    choices of ``model = "auto"``."""
    path = os.fspath(path)
    return check_dict(_read_toml(path), source=path, dtype=dtype, sss_model=sss_model, sss_tolerance=sss_tolerance,
                      **overrides)
