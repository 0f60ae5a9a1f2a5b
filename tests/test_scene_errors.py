"""Bad scene files: each mistake gives one `render.SceneError` (a ValueError) whose message
names the file, the table and key, and what was expected (docs/scenes.md)."""

from __future__ import annotations

import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render

EXAMPLES = sorted((pathlib.Path(__file__).parent.parent / "examples" / "scenes").glob("*.toml"))

BASE = """\
[camera]
eye = [0.0, 1.0, 5.0]
look_at = [0.0, 0.5, 0.0]
up = [0.0, 1.0, 0.0]
width = 8
height = 6

[render]
spp = 4

[[lights]]
type = "point"
position = [0.0, 5.0, 0.0]
intensity = 10.0

[materials.glass]
type = "dielectric"
ior = 1.5

[materials.milk]
type = "translucent"
preset = "wholemilk"

[materials.floor]
type = "diffuse"
albedo = 0.5
checker = { albedo = 0.1, size = 1.0 }

[[shapes]]
type = "sphere"
center = [0.0, 1.0, 0.0]
radius = 1.0
material = "glass"

[[shapes]]
type = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 1.0, 0.0]
material = "floor"

[[shapes]]
type = "cylinder"
base = [3.0, 0.01, 0.0]
axis = [0.0, 1.0, 0.0]
radius = 0.5
height = 1.0
material = "milk"
"""

# (id, text to replace (its first occurrence), replacement, fragments the message must hold)
CASES = [
    ("syntax", "spp = 4", "spp = = 4", ["TOML syntax error", "line 9"]),
    ("unknown-table", "[render]", "[rendr]", ["top-level table", "'rendr'", "did you mean 'render'"]),
    ("unknown-key", "radius = 1.0", "radus = 1.0", ["[shapes[0]]", "unknown key 'radus'", "did you mean 'radius'"]),
    ("unknown-camera-key", "width = 8", "widht = 8", ["[camera]", "'widht'", "did you mean 'width'"]),
    ("unknown-render-key", "spp = 4", "sppp = 4", ["[render]", "'sppp'", "did you mean 'spp'"]),
    ("radius-string", "radius = 1.0", 'radius = "1.0"', ["[shapes[0]]", "radius must be a number", "a string"]),
    ("radius-date", "radius = 1.0", "radius = 1979-05-27", ["[shapes[0]]", "radius must be a number", "1979-05-27"]),
    ("radius-huge-int", "radius = 1.0", "radius = 1" + "0" * 400, ["[shapes[0]]", "radius", "too large"]),
    ("radius-inf", "radius = 1.0", "radius = inf", ["[shapes[0]]", "radius must be finite"]),
    ("intensity-nan", "intensity = 10.0", "intensity = nan", ["[lights[0]]", "intensity must be finite"]),
    ("vector-too-short", "center = [0.0, 1.0, 0.0]", "center = [0.0, 1.0]", ["[shapes[0]]", "center must be a list of 3 numbers"]),
    ("vector-too-long", "eye = [0.0, 1.0, 5.0]", "eye = [0.0, 1.0, 5.0, 1.0]", ["[camera]", "eye must be a list of 3 numbers"]),
    ("vector-string", "normal = [0.0, 1.0, 0.0]", 'normal = "up"', ["[shapes[1]]", "normal must be a list of 3 numbers"]),
    ("vector-of-strings", "position = [0.0, 5.0, 0.0]", 'position = ["0", "5", "0"]', ["[lights[0]]", "position must be a list of 3 numbers"]),
    ("rgb-length", "intensity = 10.0", "intensity = [1.0, 2.0]", ["[lights[0]]", "intensity must be a number or a list of 3 numbers"]),
    ("albedo-bool", "albedo = 0.5", "albedo = true", ["[materials.floor]", "albedo must be a number or a list of 3", "true"]),
    ("zero-radius", "radius = 1.0", "radius = 0.0", ["[shapes[0]]", "radius must be > 0"]),
    ("negative-radius", "radius = 0.5", "radius = -0.5", ["[shapes[2]]", "radius must be > 0", "-0.5"]),
    ("zero-height", "height = 1.0", "height = 0", ["[shapes[2]]", "height must be > 0"]),
    ("negative-height", "height = 1.0", "height = -2.0", ["[shapes[2]]", "height must be > 0"]),
    ("zero-checker-size", "size = 1.0", "size = 0.0", ["[materials.floor.checker]", "size must be > 0"]),
    ("negative-checker-size", "size = 1.0", "size = -1.0", ["[materials.floor.checker]", "size must be > 0"]),
    ("checker-missing-size", "checker = { albedo = 0.1, size = 1.0 }", "checker = { albedo = 0.1 }",
     ["[materials.floor.checker]", "missing key 'size'"]),
    ("zero-normal", "normal = [0.0, 1.0, 0.0]", "normal = [0.0, 0.0, 0.0]", ["[shapes[1]]", "normal must not be the zero vector"]),
    ("zero-axis", "axis = [0.0, 1.0, 0.0]", "axis = [0, 0, 0]", ["[shapes[2]]", "axis must not be the zero vector"]),
    ("zero-up", "up = [0.0, 1.0, 0.0]", "up = [0.0, 0.0, 0.0]", ["[camera]", "up must not be the zero vector"]),
    ("eye-is-look-at", "look_at = [0.0, 0.5, 0.0]", "look_at = [0.0, 1.0, 5.0]", ["[camera]", "eye and look_at must differ"]),
    ("up-along-view", "up = [0.0, 1.0, 0.0]", "up = [0.0, -0.5, -5.0]", ["[camera]", "up must not be parallel to the view"]),
    ("fov-180", "width = 8", "width = 8\nfov = 180", ["[camera]", "fov must be in (0, 180)"]),
    ("camera-missing", "[camera]", "[cam]", ["top-level table 'cam'", "did you mean 'camera'"]),
    ("eye-missing", "eye = [0.0, 1.0, 5.0]\n", "", ["[camera]", "missing required key 'eye'"]),
    ("unknown-material", 'material = "glass"', 'material = "glas"', ["[shapes[0]]", "unknown material 'glas'", "did you mean 'glass'", "floor"]),
    ("material-missing", 'material = "glass"\n', "", ["[shapes[0]]", "missing key 'material'"]),
    ("unknown-preset", 'preset = "wholemilk"', 'preset = "wholemlik"', ["[materials.milk]", "unknown preset 'wholemlik'", "did you mean 'wholemilk'"]),
    ("preset-number", 'preset = "wholemilk"', "preset = 3", ["[materials.milk]", "preset must be a string"]),
    ("no-preset-no-sigma", 'preset = "wholemilk"', "ior = 1.3", ["[materials.milk]", "'sigma_a'", "'preset'"]),
    ("unknown-material-type", 'type = "dielectric"', 'type = "dielectrc"', ["[materials.glass]", "unknown material type", "did you mean 'dielectric'"]),
    ("material-type-array", 'type = "dielectric"', 'type = ["dielectric"]', ["[materials.glass]", "type must be a string", "an array"]),
    ("material-type-missing", 'type = "dielectric"\n', "", ["[materials.glass]", "missing key 'type'", "dielectric"]),
    ("material-not-a-table", "[materials.glass]", "[[materials.glass]]", ["[materials.glass]", "expected a table"]),
    ("unknown-light-type", 'type = "point"', 'type = "spot"', ["[lights[0]]", "unknown light type 'spot'", "point, directional, sphere, environment"]),
    ("light-type-table", 'type = "point"', "type = { a = 1 }", ["[lights[0]]", "type must be a string", "a table"]),
    ("light-type-missing", 'type = "point"\n', "", ["[lights[0]]", "missing key 'type'"]),
    ("light-key-missing", "intensity = 10.0\n", "", ["[lights[0]]", "missing key 'intensity'"]),
    ("unknown-shape-type", 'type = "sphere"', 'type = "spere"', ["[shapes[0]]", "unknown shape type 'spere'", "did you mean 'sphere'"]),
    ("shape-type-number", 'type = "sphere"', "type = 1", ["[shapes[0]]", "type must be a string", "an integer"]),
    ("zero-ior", "ior = 1.5", "ior = 0.0", ["[materials.glass]", "ior must be > 0"]),
    ("negative-ior", "ior = 1.5", "ior = -1.5", ["[materials.glass]", "ior must be > 0"]),
    ("negative-translucent-ior", 'preset = "wholemilk"', 'preset = "wholemilk"\nior = -1.0', ["[materials.milk]", "ior must be > 0"]),
    ("negative-sigma-a", 'preset = "wholemilk"', 'preset = "wholemilk"\nsigma_a = [0.1, -0.2, 0.3]', ["[materials.milk]", "sigma_a must be >= 0"]),
    ("negative-sigma-s", 'preset = "wholemilk"', 'preset = "wholemilk"\nsigma_s = -1.0', ["[materials.milk]", "sigma_s must be >= 0"]),
    ("empty-medium", 'preset = "wholemilk"', "sigma_a = 0.0\nsigma_s = 0.0", ["[materials.milk]", "sigma_a + sigma_s must be > 0"]),
    ("g-one", 'preset = "wholemilk"', 'preset = "wholemilk"\ng = 1.0', ["[materials.milk]", "|g| < 1"]),
    ("g-minus-one", 'preset = "wholemilk"', 'preset = "wholemilk"\ng = [0.0, -1.0, 0.5]', ["[materials.milk]", "|g| < 1"]),
    ("g-large", 'preset = "wholemilk"', 'preset = "wholemilk"\ng = 2.5', ["[materials.milk]", "|g| < 1"]),
    ("negative-absorption", "ior = 1.5", "ior = 1.5\nabsorption = -0.1", ["[materials.glass]", "absorption must be >= 0"]),
    ("mm-per-unit-zero", 'preset = "wholemilk"', 'preset = "wholemilk"\nmm_per_unit = 0', ["[materials.milk]", "mm_per_unit must be > 0"]),
    ("single-scattering-string", 'preset = "wholemilk"', 'preset = "wholemilk"\nsingle_scattering = "yes"',
     ["[materials.milk]", "single_scattering must be true or false"]),
    ("spp-zero", "spp = 4", "spp = 0", ["[render]", "spp must be >= 1"]),
    ("spp-float", "spp = 4", "spp = 4.0", ["[render]", "spp must be an integer", "a float"]),
    ("spp-bool", "spp = 4", "spp = true", ["[render]", "spp must be an integer", "true"]),
    ("max-depth-negative", "spp = 4", "spp = 4\nmax_depth = -1", ["[render]", "max_depth must be >= 0"]),
    ("seed-too-large", "spp = 4", "spp = 4\nseed = 99999999999999999999", ["[render]", "seed must be <="]),
    ("sampler-unknown", "spp = 4", 'spp = 4\nsampler = "cmk"', ["[render]", "sampler must be one of", "did you mean 'cmj'"]),
    ("width-zero", "width = 8", "width = 0", ["[camera]", "width must be >= 1"]),
    ("height-negative", "height = 6", "height = -6", ["[camera]", "height must be >= 1"]),
    ("priority-float", 'material = "glass"', 'material = "glass"\npriority = 1.5', ["[shapes[0]]", "priority must be an integer"]),
    ("priority-too-large", 'material = "glass"', 'material = "glass"\npriority = 99999999999', ["[shapes[0]]", "priority must be <="]),
    ("u-axis-along-normal", "normal = [0.0, 1.0, 0.0]", "normal = [0.0, 1.0, 0.0]\nu_axis = [0.0, 2.0, 0.0]",
     ["[shapes[1]]", "u_axis must not be parallel to the normal"]),
    ("lights-not-an-array", "[[lights]]", "[lights]", ["[lights]", "expected an array of tables"]),
    ("two-environments", "[[lights]]", '[[lights]]\ntype = "environment"\nradiance = 1.0\n\n[[lights]]\ntype = "environment"\nradiance = 1.0\n\n[[lights]]',
     ["[lights]", "at most one environment light"]),
    ("equal-priority-overlap", "center = [0.0, 1.0, 0.0]", "center = [2.7, 1.0, 0.0]",
     ["[shapes[0]]", "[shapes[2]]", "priority 0", "different priorities"]),
]


def one_error(excinfo) -> str:
    """The message of exactly one SceneError (no chained exception behind it)."""
    e = excinfo.value
    assert type(e) is render.SceneError and isinstance(e, ValueError)
    assert e.__cause__ is None
    assert e.__context__ is None or e.__suppress_context__
    return str(e)


def test_base_scene_loads(tmp_path):
    path = tmp_path / "base.toml"
    path.write_text(BASE)
    scene = render.load_scene(path)
    assert scene.source == str(path)
    assert [s.kind for s in scene.structure.shapes] == ["sphere", "plane", "cylinder"]


@pytest.mark.parametrize("old, new, fragments", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_scene_file(tmp_path, old, new, fragments):
    assert old in BASE
    path = tmp_path / "bad.toml"
    path.write_text(BASE.replace(old, new, 1))
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(path)
    msg = one_error(excinfo)
    assert msg.startswith(f"{path}: "), msg
    for fragment in fragments:
        assert fragment in msg, f"{fragment!r} not in {msg!r}"


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(path)
    msg = one_error(excinfo)
    assert str(path) in msg and "not found" in msg


def test_directory_instead_of_a_file(tmp_path):
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(tmp_path)
    msg = one_error(excinfo)
    assert str(tmp_path) in msg and "directory" in msg


def test_not_utf8(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(BASE.replace('"glass"', '"gl\xe4ss"').encode("latin-1"))
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(path)
    msg = one_error(excinfo)
    assert str(path) in msg and "UTF-8" in msg and "byte" in msg


def test_override_checked(tmp_path):
    path = tmp_path / "base.toml"
    path.write_text(BASE)
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(path, spp=0)
    assert "spp must be >= 1" in one_error(excinfo)
    with pytest.raises(render.SceneError, match="max_depth must be >= 0"):
        render.load_scene(path).with_settings(max_depth=-1)


def test_values_must_fit_the_dtype(tmp_path):
    path = tmp_path / "far.toml"
    path.write_text(BASE.replace("center = [0.0, 1.0, 0.0]", "center = [1e300, 1.0, 0.0]"))
    with pytest.raises(render.SceneError) as excinfo:
        render.load_scene(path, dtype=jnp.float32)
    msg = one_error(excinfo)
    assert "[shapes[0]]" in msg and "center" in msg and "float32" in msg
    assert render.load_scene(path, dtype=jnp.float64).spheres.center[0, 0] == 1e300
    path.write_text(BASE.replace("radius = 1.0", "radius = 1e-60"))
    with pytest.raises(render.SceneError, match=r"\[shapes\[0\]\] radius .* rounds to 0 in float32"):
        render.load_scene(path, dtype=jnp.float32)


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_scenes_load(path):
    scene = render.load_scene(path)
    assert scene.source == str(path)
    assert len(scene.structure.shapes) > 0
    assert scene.camera.width >= 1 and scene.camera.height >= 1


def test_example_scenes_found():
    assert len(EXAMPLES) >= 6


def test_overlapping_media_priorities():
    """Equal priorities are fine for media that do not overlap, and for opaque shapes."""
    base = {"camera": {"eye": [0.0, 0.0, 9.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            "materials": {"glass": {"type": "dielectric", "ior": 1.5}, "white": {"type": "diffuse"}}}

    def scene(*shapes):
        return render.scene_from_dict(dict(base, shapes=list(shapes)))

    def sphere(c, r, material="glass", **kw):
        return dict(type="sphere", center=c, radius=r, material=material, **kw)

    def cylinder(b, a, r, h, **kw):
        return dict(type="cylinder", base=b, axis=a, radius=r, height=h, material="glass", **kw)

    def plane(p, n, **kw):
        return dict(type="plane", point=p, normal=n, material="glass", **kw)

    up = [0.0, 1.0, 0.0]
    scene(sphere([0, 0, 0], 1.0), sphere([2.5, 0, 0], 1.0))  # apart
    scene(sphere([0, 0, 0], 1.0), sphere([2.0, 0, 0], 1.0))  # touching
    scene(sphere([0, 0, 0], 1.0), sphere([0.5, 0, 0], 1.0, priority=1))  # ordered
    with pytest.warns(render.SceneWarning, match="reaches 1.5 units into"):  # opaque: undefined, allowed
        scene(sphere([0, 0, 0], 1.0, "white"), sphere([0.5, 0, 0], 1.0, "white"))
    scene(cylinder([0, 0, 0], up, 1.0, 1.0), cylinder([0, 1.5, 0], up, 1.0, 1.0))  # stacked, apart
    scene(cylinder([0, 0, 0], up, 1.0, 1.0), cylinder([0, 0, 0], [1.0, 0, 0], 1.0, 1.0))  # crossing: not checked
    scene(sphere([0, 2.5, 0], 1.0), plane([0, 0, 0], up))  # above the water line
    scene(cylinder([0, 0.01, 0], up, 1.0, 1.0), plane([0, 0, 0], up))
    overlapping = [
        (sphere([0, 0, 0], 1.0), sphere([0.5, 0, 0], 1.0)),
        (sphere([0, 0, 0], 2.0), sphere([0.1, 0, 0], 0.5)),  # nested
        (cylinder([0, 0, 0], up, 1.0, 2.0), cylinder([0, 0.2, 0], up, 0.9, 2.0)),  # the cup without priorities
        (cylinder([0, 0, 0], up, 1.0, 2.0), cylinder([0, 3.0, 0], [0, -1.0, 0], 0.5, 1.5)),  # antiparallel
        (cylinder([0, 0, 0], up, 1.0, 1.0), sphere([1.5, 1.2, 0], 0.8)),  # near the rim
        (sphere([0, 0.5, 0], 1.0), plane([0, 0, 0], up)),
        (cylinder([0, -0.5, 0], [1.0, 1.0, 0], 0.3, 1.0), plane([0, 0, 0], up)),
        (plane([0, 0, 0], up), plane([0, 1, 0], [1.0, 0, 0])),
    ]
    for a, b in overlapping:
        with pytest.raises(render.SceneError, match=r"\[shapes\[0\]\] overlaps \[shapes\[1\]\]"):
            scene(a, b)
    scene(plane([0, 0, 0], up), plane([0, 1, 0], [0, -1.0, 0]))  # opposite half-spaces, apart
    scene(cylinder([0, 0, 0], up, 1.0, 1.0), sphere([1.5, 1.5, 0], 0.6))  # off the rim


# -- Scene.with_material ----------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    data = {"camera": {"eye": [0.0, 0.0, 9.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            "materials": {"glass": {"type": "dielectric", "ior": 1.5},
                          "milk": {"type": "translucent", "preset": "wholemilk"},
                          "stone": {"type": "translucent", "preset": "marble", "ior": 1.5},
                          "floor": {"type": "diffuse", "albedo": 0.5}},
            "shapes": [{"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 1.0, "material": "milk"},
                       {"type": "sphere", "center": [3.0, 0.0, 0.0], "radius": 1.0, "material": "stone"},
                       {"type": "plane", "point": [0.0, -1.01, 0.0], "normal": [0.0, 1.0, 0.0], "material": "floor"}]}
    return render.scene_from_dict(data)


def test_with_material_unknown_material(scene):
    with pytest.raises(ValueError, match=r"unknown material 'milkk'.*glass, milk, stone, floor"):
        scene.with_material("milkk", sigma_a=0.1)


def test_with_material_unknown_parameter(scene):
    with pytest.raises(ValueError, match=r"material 'milk' \(translucent\) has no parameter 'sigma'.*sigma_a"):
        scene.with_material("milk", sigma=0.1)
    with pytest.raises(ValueError, match="has no parameter 'preset'"):
        scene.with_material("milk", preset="skimmilk")


@pytest.mark.parametrize(
    "name, values, fragment",
    [
        ("milk", {"sigma_a": [0.1, -0.1, 0.1]}, "sigma_a must be >= 0"),
        ("milk", {"sigma_s": -1.0}, "sigma_s must be >= 0"),
        ("milk", {"g": 1.0}, "|g| < 1"),
        ("milk", {"ior": 0.0}, "ior must be > 0"),
        ("milk", {"mm_per_unit": -2.0}, "mm_per_unit must be > 0"),
        ("milk", {"sigma_a": float("nan")}, "sigma_a must be finite"),
        ("milk", {"sigma_a": [0.1, 0.2]}, "sigma_a must be a number or 3 numbers"),
        ("milk", {"ior": [1.3, 1.3, 1.3]}, "ior must be a number"),
        ("milk", {"sigma_a": "lots"}, "sigma_a must be a number or 3 numbers"),
        ("glass", {"absorption": -0.5}, "absorption must be >= 0"),
        ("floor", {"albedo": -0.5}, "albedo must be >= 0"),
        ("floor", {"checker_size": 0.0}, "checker size must be > 0"),
    ],
)
def test_with_material_bad_values(scene, name, values, fragment):
    with pytest.raises(render.SceneError) as excinfo:
        scene.with_material(name, **values)
    msg = one_error(excinfo)
    assert f"[materials.{name}]" in msg and fragment in msg, msg


def test_with_material_changes_only_that_leaf(scene):
    new = scene.with_material("stone", sigma_a=[1.0, 2.0, 3.0], g=0.5)
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(scene)
    row = scene.structure.material("stone").index
    assert row == 1
    changed = {("translucent", "sigma_a"), ("translucent", "g")}
    for table in ("camera", "spheres", "planes", "cylinders", "point_lights", "directional_lights", "sphere_lights",
                  "environment", "diffuse", "mirror", "dielectric", "translucent"):
        old_t, new_t = getattr(scene, table), getattr(new, table)
        for field in old_t.__dataclass_fields__:
            a, b = getattr(old_t, field), getattr(new_t, field)
            if not isinstance(a, jax.Array):
                assert a == b
                continue
            assert a.dtype == b.dtype and a.shape == b.shape
            if (table, field) in changed:
                np.testing.assert_array_equal(np.delete(np.asarray(b), row, axis=0), np.delete(np.asarray(a), row, axis=0))
            else:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(new.translucent.sigma_a[row]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(new.translucent.g[row]), [0.5, 0.5, 0.5])
    assert new.material_params("milk")["sigma_a"].tolist() == scene.material_params("milk")["sigma_a"].tolist()


def test_with_material_under_jit(scene):
    """Traced values cannot be checked in Python and pass through."""
    f = eqx.filter_jit(lambda s, v: s.with_material("milk", sigma_s=v).translucent.sigma_s)
    out = f(scene, jnp.asarray([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(out[0]), [1.0, 2.0, 3.0])


def test_checker_size_must_fit_the_dtype():
    data = {"camera": {"eye": [0.0, 0.0, 1.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            "materials": {"f": {"type": "diffuse", "checker": {"albedo": 0.1, "size": 1e-70}}}}
    with pytest.raises(render.SceneError, match=r"<dict>: \[materials.f\] checker.size = 1e-70 rounds to 0 in float32"):
        render.scene_from_dict(data, dtype=jnp.float32)
    assert render.scene_from_dict(data, dtype=jnp.float64).diffuse.checker_size[0] == 1e-70


def _console_script(name: str) -> str:
    """The installed console script beside this interpreter (the venv's bin/), else on PATH."""
    import shutil
    import sys

    beside = pathlib.Path(sys.executable).parent / name
    found = str(beside) if beside.is_file() else shutil.which(name)
    if found is None:
        pytest.fail(f"the console script {name!r} is not installed (pip install -e .)")
    return found


CLI_CASES = ["syntax", "unknown-key", "negative-radius", "unknown-material", "g-one", "spp-zero"]


@pytest.mark.parametrize("case", CLI_CASES)
def test_bad_scene_file_through_the_command_line(tmp_path, case):
    """`glassmilk render BAD.toml -o out.png` as a user runs it (the console script, a
    subprocess): exit status 2, exactly one line on stderr naming the file and what was
    expected, nothing on stdout, and no output file (nor a temporary one) written."""
    import subprocess

    _, old, new, fragments = next(c for c in CASES if c[0] == case)
    path = tmp_path / "bad.toml"
    path.write_text(BASE.replace(old, new, 1))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    res = subprocess.run([_console_script("glassmilk"), "render", str(path), "-o", str(out_dir / "out.png"), "-q"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, (res.returncode, res.stderr)
    lines = res.stderr.strip("\n").split("\n")
    assert len(lines) == 1, res.stderr
    assert "bad.toml" in lines[0] and all(f in lines[0] for f in fragments), lines[0]
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert list(out_dir.iterdir()) == []
