"""Nested media with priorities (docs/scenes.md, "Nested media and priorities").

A ray is followed surface by surface with the same primitives, in the same order, as
render/_integrator.py's `trace_specular`: `nearest_hit` from the last surface,
`slot_normal`, `_media.is_interface` / `current` / `toggled`. Refraction is off: the ray
always transmits straight on (an ior-1 direction), toggling the inside mask, so the
sequence of surfaces along a straight line, and the (n1, n2) pair at each, can be
asserted exactly.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _geometry as geo
from render import _media

CAMERA = {"eye": [0.0, 5.0, 10.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]}
GLASS, WATER, MILK = 1.5, 1.33, 1.3

# SCENES.md's glass of milk, with water: a glass cylinder (priority 1), an air cylinder
# carving the cavity (priority 2, open at the top: it rises above the glass), and a water
# cylinder slightly wider than the cavity so that it overlaps the glass wall (priority 3),
# filled half-way. The water starts 0.01 below the cavity floor, inside the glass.
CUP = {
    "camera": CAMERA,
    "materials": {"glass": {"type": "dielectric", "ior": GLASS}, "air": {"type": "dielectric", "ior": 1.0},
                  "water": {"type": "dielectric", "ior": WATER}},
    "shapes": [
        {"type": "cylinder", "base": [0.0, 0.0, 0.0], "axis": [0.0, 1.0, 0.0], "radius": 1.0, "height": 2.0,
         "material": "glass", "priority": 1},
        {"type": "cylinder", "base": [0.0, 0.2, 0.0], "axis": [0.0, 1.0, 0.0], "radius": 0.9, "height": 2.0,
         "material": "air", "priority": 2},
        {"type": "cylinder", "base": [0.0, 0.19, 0.0], "axis": [0.0, 1.0, 0.0], "radius": 0.91, "height": 1.0,
         "material": "water", "priority": 3},
    ],
}
CUP_NAMES = ("glass", "air", "water")

# SCENES' milk_in_glass_sphere: a milk ball inside a glass ball.
SPHERES = {
    "camera": CAMERA,
    "materials": {"glass": {"type": "dielectric", "ior": GLASS},
                  "milk": {"type": "translucent", "preset": "skimmilk", "ior": MILK}},
    "shapes": [
        {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 12.0, "material": "glass", "priority": 1},
        {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 8.0, "material": "milk", "priority": 2},
    ],
}


@eqx.filter_jit
def _step(scene, o, d, inside, last, inward):
    """One surface crossing, as in trace_specular (straight transmission)."""
    lay = geo.layout(scene.structure)
    table = _media.media_table(scene)
    hit = geo.nearest_hit(scene, o, d, last, inward)
    t = jnp.where(jnp.isfinite(hit.t), hit.t, jnp.zeros((), hit.t.dtype))
    p = o + t * d
    n = geo.slot_normal(scene, p, hit.slot, hit.part)
    med = jnp.asarray(lay.medium)[jnp.clip(hit.slot, 0, lay.n_slots - 1)]
    iface = _media.is_interface(table, inside, med)
    n1, _ = _media.current(table, inside)
    ins2 = _media.toggled(inside, med)
    n2, _ = _media.current(table, ins2)
    return hit.slot, p, geo.dot(d, n) < 0, med, iface, n1, n2, ins2


@eqx.filter_jit
def _at(scene, p):
    inside = geo.inside_media(scene, p)
    return inside, _media.current(_media.media_table(scene), inside)[0]


def trace(scene, names, o, d, inside=None):
    """[(shape name, True interface?, n1, n2, hit point)] along the straight ray o + t d."""
    lay = geo.layout(scene.structure)
    o = jnp.asarray(o, scene.dtype)
    d = jnp.asarray(d, scene.dtype)
    if inside is None:
        inside = _at(scene, o)[0]
    last, inward = jnp.asarray(-1, jnp.int32), jnp.asarray(False)
    events = []
    for _ in range(4 * lay.n_slots):
        slot, p, entering, med, iface, n1, n2, ins2 = _step(scene, o, d, inside, last, inward)
        if int(slot) < 0:
            break
        assert int(med) >= 0
        events.append((names[lay.file_index[int(slot)]], bool(iface), float(n1), float(n2), np.asarray(p)))
        o, inside, last, inward = p, ins2, slot, entering
    else:
        raise AssertionError("the ray never left the scene")
    assert not np.any(np.asarray(inside)), "after the last surface the ray is outside every solid"
    return events


def interfaces(events):
    return [(name, n1, n2) for name, iface, n1, n2, _ in events if iface]


def passed(events):
    return [name for name, iface, *_ in events if not iface]


@pytest.fixture(scope="module")
def cup():
    return render.scene_from_dict(CUP)


def test_cup_horizontal_ray_through_the_water(cup):
    ev = trace(cup, CUP_NAMES, [-3.0, 0.7, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("water", GLASS, WATER), ("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert [e[0] for e in ev] == ["glass", "water", "air", "air", "water", "glass"]
    assert passed(ev) == ["air", "air"]  # the cavity's wall lies inside the water
    np.testing.assert_allclose([e[4][0] for e in ev], [-1.0, -0.91, -0.9, 0.9, 0.91, 1.0], atol=1e-12)


def test_cup_horizontal_ray_above_the_water(cup):
    ev = trace(cup, CUP_NAMES, [-3.0, 1.6, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("air", GLASS, 1.0), ("air", 1.0, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == []


def test_cup_horizontal_ray_through_the_floor(cup):
    # between the water's bottom (0.19) and the cavity's floor (0.2): water, no air
    ev = trace(cup, CUP_NAMES, [-3.0, 0.195, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("water", GLASS, WATER), ("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == []
    # through the solid glass floor
    ev = trace(cup, CUP_NAMES, [-3.0, 0.1, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("glass", GLASS, 1.0)]


def test_cup_vertical_ray_down_the_axis(cup):
    ev = trace(cup, CUP_NAMES, [0.0, 3.0, 0.0], [0.0, -1.0, 0.0])
    assert [e[0] for e in ev] == ["air", "glass", "water", "air", "water", "glass"]
    np.testing.assert_allclose([e[4][1] for e in ev], [2.2, 2.0, 1.19, 0.2, 0.19, 0.0], atol=1e-12)
    # the open top of the cavity is an index-matched interface (air to air); the glass
    # rim's cap lies inside the cavity and the cavity's floor inside the water
    assert interfaces(ev) == [("air", 1.0, 1.0), ("water", 1.0, WATER), ("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == ["glass", "air"]


def test_cup_vertical_ray_through_the_overlap_ring(cup):
    # 0.9 < r < 0.91: the water that overlaps the glass wall, outside the cavity
    ev = trace(cup, CUP_NAMES, [0.905, 3.0, 0.0], [0.0, -1.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("water", GLASS, WATER), ("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == []
    # inside the wall, outside the water: glass all the way down
    ev = trace(cup, CUP_NAMES, [0.95, 3.0, 0.0], [0.0, -1.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("glass", GLASS, 1.0)]


@pytest.mark.parametrize(
    "point, mask, index",
    [
        ([0.0, 0.5, 0.0], (True, True, True), WATER),  # in the water
        ([0.0, 1.5, 0.0], (True, True, False), 1.0),  # in the cup's air
        ([0.0, 2.1, 0.0], (False, True, False), 1.0),  # above the glass, in the carving
        ([0.95, 0.5, 0.0], (True, False, False), GLASS),  # in the wall
        ([0.905, 0.5, 0.0], (True, False, True), WATER),  # in the water that overlaps the wall
        ([0.0, 0.1, 0.0], (True, False, False), GLASS),  # in the floor
        ([0.0, 0.195, 0.0], (True, False, True), WATER),  # just under the cavity's floor
        ([3.0, 0.5, 0.0], (False, False, False), 1.0),  # outside
    ],
)
def test_cup_media_at_the_camera(cup, point, mask, index):
    inside, n = _at(cup, jnp.asarray(point, cup.dtype))
    assert tuple(np.asarray(inside)) == mask
    assert float(n) == index


def test_cup_camera_inside_the_water(cup):
    ev = trace(cup, CUP_NAMES, [0.0, 0.7, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == ["air"]


def test_media_table_follows_slots(cup):
    lay = geo.layout(cup.structure)
    table = _media.media_table(cup)
    assert [CUP_NAMES[lay.file_index[s]] for s in lay.media] == list(CUP_NAMES)
    np.testing.assert_array_equal(np.asarray(table.ior), [GLASS, 1.0, WATER])
    np.testing.assert_array_equal(np.asarray(table.priority), [1, 2, 3])
    # is_interface: the air's surface is an interface in the glass, not in the water
    ins = jnp.asarray([True, False, True])
    assert not bool(_media.is_interface(table, ins, 1))
    assert bool(_media.is_interface(table, jnp.asarray([True, False, False]), 1))
    assert bool(_media.is_interface(table, ins, -1))  # opaque shapes are always interfaces


def test_cup_order_in_the_file_does_not_matter():
    """Priorities, not the order of [[shapes]], decide the medium."""
    data = dict(CUP, shapes=CUP["shapes"][::-1])
    scene = render.scene_from_dict(data)
    ev = trace(scene, CUP_NAMES[::-1], [-3.0, 0.7, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("water", GLASS, WATER), ("water", WATER, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == ["air", "air"]


def test_milk_in_glass_sphere():
    scene = render.scene_from_dict(SPHERES)
    names = ("glass", "milk")
    ev = trace(scene, names, [0.0, 3.0, 70.0], [0.0, 0.0, -1.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("milk", GLASS, MILK), ("milk", MILK, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == []
    # a ray through the glass shell only
    ev = trace(scene, names, [0.0, 10.0, 70.0], [0.0, 0.0, -1.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("glass", GLASS, 1.0)]
    # the camera in the milk, and in the glass shell
    for point, mask, index in (([0.0, 0.0, 0.0], (True, True), MILK), ([0.0, 10.0, 0.0], (True, False), GLASS)):
        inside, n = _at(scene, jnp.asarray(point, scene.dtype))
        assert tuple(np.asarray(inside)) == mask and float(n) == index
    ev = trace(scene, names, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert interfaces(ev) == [("milk", MILK, GLASS), ("glass", GLASS, 1.0)]


def test_swapped_priorities_hide_the_inner_sphere():
    """With the milk's priority below the glass's, the milk ball is all glass: its
    surface lies inside a higher-priority solid and is passed through."""
    data = {**SPHERES, "shapes": [dict(SPHERES["shapes"][0], priority=2), dict(SPHERES["shapes"][1], priority=1)]}
    scene = render.scene_from_dict(data)
    ev = trace(scene, ("glass", "milk"), [0.0, 3.0, 70.0], [0.0, 0.0, -1.0])
    assert interfaces(ev) == [("glass", 1.0, GLASS), ("glass", GLASS, 1.0)]
    assert passed(ev) == ["milk", "milk"]


# -- the static forms of the per-ray lookups -------------------------------------------------

@pytest.mark.parametrize("prio", [[0], [2, 5, 5, 1], [3, 3, 3], [7, -2, 7, 0, 4]])
def test_static_priority_order_is_the_argmax(prio):
    """`current` and `highest` (a chain of selects over the solids in priority order)
    give the solid that the argmax over the priorities of the solids the point is inside
    picks, ties going to the lowest row, for every inside mask; the outside (ior 1, no
    extinction) where the mask is empty."""
    import itertools

    M = len(prio)
    rng = np.random.default_rng(M)
    ior = rng.uniform(1.1, 2.0, M)
    ext = rng.uniform(0.0, 1.0, (M, 3))
    table = _media.MediaTable(jnp.asarray(ior), jnp.asarray(ext), np.asarray(prio, np.int32))
    for bits in itertools.product([False, True], repeat=M):
        m = jnp.asarray(bits)
        w = [k for k in range(M) if bits[k]]
        want = min((k for k in w if prio[k] == max(prio[j] for j in w)), default=0)
        n, e = _media.current(table, m)
        assert int(_media.highest(table, m)) == want, (bits, want)
        assert float(n) == (ior[want] if w else 1.0), bits
        np.testing.assert_array_equal(np.asarray(e), ext[want] if w else np.zeros(3))


def test_static_picks_equal_the_gathers():
    """`pick` (a static slice or a chain of selects over the slots an index can take),
    `lookup` with `among` and `row` (one row read statically) equal plain indexing."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3)))
    for among in ([3], [0, 2, 4], None):
        for i in (among or range(5)):
            np.testing.assert_array_equal(np.asarray(geo.pick(x, jnp.int32(i), among)), np.asarray(x[i]))
    table = np.asarray([4, 1, 4, 2, 4], np.int32)
    for i in range(5):
        assert int(geo.lookup(table, jnp.int32(i), -1)) == table[i]
    assert int(geo.lookup(table, jnp.int32(2), -1, among=[0, 2, 4])) == 4  # the same at every candidate
    one = jnp.asarray([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(geo.row(one, jnp.zeros((4,), jnp.int32))), np.ones((4, 1)) * [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(geo.row(x, jnp.int32(3))), np.asarray(x[3]))
