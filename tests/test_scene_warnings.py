"""Opaque overlaps (a solid sunk into a diffuse floor) load with a `render.SceneWarning`
naming the shape and the depth; shape and light indices in messages say they count from 0."""

from __future__ import annotations

import glob
import math
import os
import re
import warnings

import numpy as np
import pytest

import render

SCENES = os.path.join(os.path.dirname(__file__), "..", "examples", "scenes")
MATERIALS = {"glass": {"type": "dielectric", "ior": 1.5}, "water": {"type": "dielectric", "ior": 1.33},
             "floor": {"type": "diffuse", "albedo": 0.5}, "chrome": {"type": "mirror", "reflectance": 0.9}}
UP = [0.0, 1.0, 0.0]


def scene(*shapes):
    return {"camera": {"eye": [0.0, 2.0, 9.0], "look_at": [0.0, 0.0, 0.0], "up": UP},
            "materials": MATERIALS, "shapes": list(shapes)}


def floor(point=(0.0, 0.0, 0.0), normal=UP, material="floor"):
    return {"type": "plane", "point": list(point), "normal": list(normal), "material": material}


def ball(center, radius=1.0, material="glass", priority=0):
    return {"type": "sphere", "center": list(center), "radius": radius, "material": material, "priority": priority}


def can(base, axis=UP, radius=0.5, height=1.0, material="glass", priority=0):
    return {"type": "cylinder", "base": list(base), "axis": list(axis), "radius": radius, "height": height,
            "material": material, "priority": priority}


def sunk(doc) -> list[str]:
    """The SceneWarning messages of loading `doc` (any other warning fails the test)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", render.SceneWarning)
        render.scene_from_dict(doc, source="sunk.toml")
    return [str(w.message) for w in caught if issubclass(w.category, render.SceneWarning)]


def depth_of(message: str) -> float:
    return float(re.search(r"reaches (\S+) units", message).group(1))


def test_sphere_sunk_into_the_floor_warns_with_shape_and_depth():
    (msg,) = sunk(scene(floor(), ball([0.0, 0.75, 0.0])))
    assert issubclass(render.SceneWarning, UserWarning)
    assert msg.startswith("sunk.toml: [shapes[1]] sphere of material 'glass' reaches 0.25 units behind the "
                          "surface of [shapes[0]] plane of opaque material 'floor'")
    assert msg.endswith("(indices count from 0: shapes[1] is the 2nd [[shapes]] table, shapes[0] is the 1st [[shapes]] table)")
    assert depth_of(msg) == pytest.approx(0.25, rel=1e-9)
    with pytest.warns(render.SceneWarning, match=r"reaches 0\.25 units"):
        render.scene_from_dict(scene(floor(), ball([0.0, 0.75, 0.0])))


def _rim_depth(base, axis, radius, height, point, normal, n=200_001):
    """How far a capped cylinder reaches behind a plane, from points on its two rims (the
    deepest point of a convex solid under a plane is on its boundary; for a cylinder, on
    a rim), independent of the loader's closed form."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    phi = np.linspace(0.0, 2 * np.pi, n)[:, None]
    ring = radius * (np.cos(phi) * e1 + np.sin(phi) * e2)
    pts = np.concatenate([np.asarray(base) + ring, np.asarray(base) + height * axis + ring])
    return float(np.max(-(pts - np.asarray(point)) @ normal))


@pytest.mark.parametrize("tilt", [0.0, 0.3, 1.2])
def test_tilted_cylinder_in_a_tilted_floor_depth_matches_its_rims(tilt):
    axis = [math.sin(tilt), math.cos(tilt), 0.2]
    normal = [0.1, 1.0, -0.2]
    base, point = [0.3, 0.1, -0.2], [0.0, 0.05, 0.0]
    (msg,) = sunk(scene(floor(point, normal), can(base, axis, radius=0.6, height=1.5)))
    assert "[shapes[1]]" in msg and "cylinder of material 'glass'" in msg and "plane of opaque material 'floor'" in msg
    expected = _rim_depth(base, axis, 0.6, 1.5, point, normal)
    assert expected > 0
    assert depth_of(msg) == pytest.approx(expected, rel=1e-3)


def test_solids_overlapping_an_opaque_solid_warn():
    # a mirror ball overlapping a glass ball by 0.5: the later shape is named, "into" the other
    (msg,) = sunk(scene(ball([0.0, 1.0, 0.0], material="chrome"), ball([1.5, 1.0, 0.0])))
    assert "[shapes[1]]" in msg and "into [shapes[0]]" in msg and "opaque material 'chrome'" in msg
    assert depth_of(msg) == pytest.approx(0.5)
    # a diffuse ball whose centre is 0.3 from a glass cylinder's side: 1 - 0.3 deep
    (msg,) = sunk(scene(can([0.0, 0.0, 0.0], radius=0.5, height=2.0), ball([0.8, 1.0, 0.0], material="floor")))
    assert depth_of(msg) == pytest.approx(0.7)
    # two parallel cylinders side by side, 0.2 into each other
    (msg,) = sunk(scene(can([0.0, 0.0, 0.0], material="floor"), can([0.8, 0.0, 0.0], material="glass")))
    assert depth_of(msg) == pytest.approx(0.2)


@pytest.mark.parametrize("doc", [
    scene(floor(), ball([0.0, 1.0, 0.0])),  # touching
    scene(floor(), ball([0.0, 1.01, 0.0]), can([3.0, 0.01, 0.0])),  # a hair above, as the examples
    scene(floor(material="water"), ball([0.0, 0.5, 0.0], priority=1)),  # media: priorities decide
    scene(floor(), floor([0.0, 0.0, -5.0], [0.0, 0.0, 1.0])),  # a floor and a wall
    scene(can([0.0, 0.01, 0.0], axis=[1.0, 1.0, 0.0], material="glass"),
          can([0.5, 0.01, 0.0], axis=[0.0, 1.0, 0.0], material="floor")),  # crossed axes: not checked
], ids=["touching", "a-hair-above", "media", "floor-and-wall", "crossed-cylinders"])
def test_no_warning_where_nothing_opaque_overlaps(doc):
    assert sunk(doc) == []


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(SCENES, "*.toml"))), ids=os.path.basename)
def test_example_scenes_load_without_a_scene_warning(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", render.SceneWarning)
        render.load_scene(path)


def test_messages_say_indices_count_from_zero():
    # two shapes in one message: each is named
    doc = scene(ball([0.0, 0.0, 0.0]), ball([0.0, 9.0, 0.0]), ball([0.5, 0.0, 0.0]))
    with pytest.raises(render.SceneError, match=re.escape("shapes[0] is the 1st [[shapes]] table, shapes[2] is the 3rd")):
        render.scene_from_dict(doc)
    shapes = [ball([0.0, 5.0 * i, 0.0], 1.0) for i in range(12)]
    shapes[11]["radius"] = -1.0
    with pytest.raises(render.SceneError, match=re.escape("[shapes[11]] radius must be > 0, got -1.0 (indices count "
                                                          "from 0: shapes[11] is the 12th [[shapes]] table)")):
        render.scene_from_dict(scene(*shapes))
    shapes[11]["radius"] = 1.0
    shapes[2]["material"] = "glas"
    with pytest.raises(render.SceneError, match=r"\[shapes\[2\]\] unknown material .*shapes\[2\] is the 3rd \[\[shapes\]\]"):
        render.scene_from_dict(scene(*shapes))
    doc = scene(ball([0.0, 0.0, 0.0]))
    doc["lights"] = [{"type": "point", "position": [0.0, 5.0, 0.0], "intensity": 1.0}] * 21 + [{"type": "spot"}]
    with pytest.raises(render.SceneError, match=re.escape("(indices count from 0: lights[21] is the 22nd [[lights]] table)")):
        render.scene_from_dict(doc)
