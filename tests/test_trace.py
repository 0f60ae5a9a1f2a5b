"""The ray-tree tracer (`glassmilk trace`, render/_trace.py): analytic first segments of a
glass sphere, total internal reflection, the glass of milk's interfaces, the CLI."""

from __future__ import annotations

import os

import numpy as np
import pytest

import dipole
import render
from render import _trace
from glassmilk.__main__ import main

HERE = os.path.dirname(__file__)
GLASS_OF_MILK = os.path.join(HERE, "..", "examples", "scenes", "glass_of_milk.toml")

# a glass sphere of radius 1 at (0, 1, 0), the camera 6 units in front looking at its
# centre; the image has odd sides, so the centre of pixel (16, 16) is the optical axis
SPHERE = {
    "camera": {"eye": [0.0, 1.0, 6.0], "look_at": [0.0, 1.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 40,
               "width": 33, "height": 33},
    "render": {"max_depth": 4},
    "lights": [{"type": "environment", "radiance": 1.0}],
    "materials": {"glass": {"type": "dielectric", "ior": 1.5}},
    "shapes": [{"type": "sphere", "center": [0.0, 1.0, 0.0], "radius": 1.0, "material": "glass"}],
}


@pytest.fixture(scope="module")
def sphere():
    return render.scene_from_dict(SPHERE)


@pytest.fixture(scope="module")
def milk():
    return render.load_scene(GLASS_OF_MILK)


def children(segs, seg):
    return {segs[c].birth: segs[c] for c in seg.children}


def check_weights(segs):
    """Every child's throughput is its parent's arrival times its branch weight."""
    for s in segs[1:]:
        np.testing.assert_allclose(s.throughput, segs[s.parent].arrival * s.weight, rtol=1e-6)


def test_glass_sphere_centre_pixel(sphere):
    segs = _trace.trace_pixel(sphere, 16, 16)
    root = segs[0]
    np.testing.assert_allclose(root.direction, [0.0, 0.0, -1.0], atol=1e-12)
    # the front surface at the analytic distance 6 - 1, at normal incidence
    assert root.event == "interface" and root.shape == 0 and root.kind == "sphere" and root.material == "glass"
    np.testing.assert_allclose(root.t, 5.0, rtol=1e-12)
    np.testing.assert_allclose(root.end, [0.0, 1.0, 1.0], atol=1e-12)
    assert (root.n1, root.n2, root.entering, root.tir) == (1.0, 1.5, True, False)
    np.testing.assert_allclose(root.cos_i, 1.0, rtol=1e-12)
    R0 = float(dipole.fresnel_reflectance(1.0, 1.5))
    np.testing.assert_allclose(R0, 0.04, rtol=1e-9)  # ((1.5 - 1) / (1.5 + 1))^2
    np.testing.assert_allclose([root.R, root.T], [R0, 1 - R0], rtol=1e-9)
    kids = children(segs, root)
    assert set(kids) == {"reflect", "refract"}
    np.testing.assert_allclose(kids["reflect"].direction, [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(kids["reflect"].weight, R0, rtol=1e-9)
    # the refracted child goes straight on through the centre to the back surface
    t = kids["refract"]
    np.testing.assert_allclose(t.direction, [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(t.weight, 1 - R0, rtol=1e-9)
    assert t.medium == "glass" and t.depth == 1
    np.testing.assert_allclose(t.t, 2.0, rtol=1e-12)
    np.testing.assert_allclose(t.end, [0.0, 1.0, -1.0], atol=1e-12)
    assert (t.event, t.shape, t.n1, t.n2, t.entering, t.tir) == ("interface", 0, 1.5, 1.0, False, False)
    np.testing.assert_allclose(t.R, R0, rtol=1e-9)
    # the escaping reflection ends the branch; the whole tree respects max_depth
    assert kids["reflect"].event == "escape" and kids["reflect"].end is None
    assert max(s.depth for s in segs) <= sphere.settings.max_depth
    check_weights(segs)


def test_tir_beyond_the_critical_angle(sphere):
    # from inside the glass at height 0.9 above the centre, horizontally: the surface is
    # met at cos = sqrt(1 - 0.81) = 0.436 < cos(critical) = sqrt(1 - 1/1.5^2) = 0.745
    segs = _trace.trace_ray(sphere, [0.0, 1.9, 0.0], [1.0, 0.0, 0.0])
    root = segs[0]
    assert root.medium == "glass" and root.event == "interface"
    assert (root.n1, root.n2, root.entering, root.tir) == (1.5, 1.0, False, True)
    np.testing.assert_allclose(root.cos_i, np.sqrt(1 - 0.81), rtol=1e-9)
    assert (root.R, root.T) == (1.0, 0.0)
    assert [segs[c].birth for c in root.children] == ["reflect"]
    np.testing.assert_allclose(segs[root.children[0]].weight, 1.0)
    assert "TIR" in _trace.format_tree(segs).splitlines()[2]
    # below the critical angle (cos 0.954): no TIR, both children
    low = _trace.trace_ray(sphere, [0.0, 1.3, 0.0], [1.0, 0.0, 0.0])[0]
    assert not low.tir and 0 < low.R < 1 and len(low.children) == 2
    np.testing.assert_allclose(low.R, float(dipole.fresnel_reflectance(np.sqrt(0.91), 1 / 1.5)), rtol=1e-9)  # seen from inside


def test_depth_limit_and_pruning(sphere):
    # threshold 0: the full tree, to the scene's max_depth 4 (internal reflections)
    segs = _trace.trace_pixel(sphere, 16, 16, threshold=0.0)
    assert max(s.depth for s in segs) == sphere.settings.max_depth == 4
    assert any("max_depth 4 reached" in note for s in segs for note in s.notes)
    check_weights(segs)
    # a high threshold prunes the weak reflection (0.04) at the first surface
    segs = _trace.trace_pixel(sphere, 16, 16, threshold=0.1)
    assert [segs[c].birth for c in segs[0].children] == ["refract"]
    assert any("reflect branch pruned" in note for note in segs[0].notes)
    assert all(np.max(s.throughput) >= 0.1 for s in segs)


def test_glass_of_milk_centre_pixel_interfaces(milk):
    segs = _trace.trace_pixel(milk, milk.camera.width // 2, milk.camera.height // 2)
    root = segs[0]
    names = [s.material for s in milk.structure.shapes]
    assert (root.event, names[root.shape], root.kind, root.part) == ("interface", "glass", "cylinder", "side")
    assert (root.n1, root.n2, root.entering) == (1.0, 1.5, True)
    inner = children(segs, root)["refract"]
    assert inner.medium == "glass"
    # glass -> milk through the milk's overlap of the glass wall: a true interface, no crack
    assert (inner.event, names[inner.shape], inner.part) == ("translucent", "milk", "side")
    np.testing.assert_allclose([inner.n1, inner.n2], [1.5, 1.35], rtol=1e-12)
    assert inner.entering and 0 < inner.R < 0.01
    assert any("enters the BSSRDF" in note for note in inner.notes)
    assert not [s for s in segs if s.event == "pass-through"], "no unexpected pass-through"
    check_weights(segs)


def test_glass_of_milk_down_the_axis(milk):
    # straight down into the open glass: the cavity's top (air, 1 -> 1, R = 0), the glass's
    # top cap (inside the higher-priority cavity: the one expected pass-through), then the
    # milk's top (1 -> 1.35), where the BSSRDF takes over
    segs = _trace.trace_ray(milk, [0.0, 12.0, 0.0], [0.0, -1.0, 0.0])
    names = [s.material for s in milk.structure.shapes]
    chain = [segs[0]]
    while len(chain) < 3:
        chain.append(segs[chain[-1].children[-1]])
    got = [(s.event, names[s.shape], s.part, s.n1, s.n2) for s in chain]
    assert got == [("interface", "air", "top cap", 1.0, 1.0), ("pass-through", "glass", "top cap", 1.0, 1.0),
                   ("translucent", "milk", "top cap", 1.0, 1.35)]
    assert chain[0].R == 0.0 and chain[1].medium == "air" and chain[2].medium == "air"
    np.testing.assert_allclose([s.end[1] for s in chain], [10.6, 10.01, 7.09], rtol=1e-12)
    assert [s.birth for s in chain] == ["camera", "refract", "pass"]
    assert any("reflect branch pruned" in note for note in chain[0].notes)  # R = 0


def test_cli_prints_the_tree_and_plots(capsys, tmp_path):
    plot = tmp_path / "tree.png"
    rc = main(["trace", GLASS_OF_MILK, "--pixel", "120", "160", "--plot", str(plot)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "pixel (120, 160) centre" in out
    assert "shape 1 cylinder 'glass' (dielectric, priority 1) side: interface 1 -> 1.5 (entering" in out
    assert "shape 3 cylinder 'milk' (translucent, priority 3) side: interface 1.5 -> 1.35 (entering" in out
    assert "R 0.0406" in out and "no TIR" in out
    assert plot.is_file() and plot.stat().st_size > 10_000


@pytest.mark.parametrize("argv, message", [
    (["--pixel", "240", "0"], "pixel (240, 0) is outside the 240x320 image"),
    (["--pixel", "0", "-1"], "pixel (0, -1) is outside the 240x320 image"),
    (["--pixel", "3", "3", "--sample", "16"], "sample 16 is out of range: the scene has spp 16"),
    (["--pixel", "3", "3", "--threshold", "nan"], "--threshold must be a finite number >= 0"),
])
def test_cli_bad_input_exits_2(capsys, argv, message):
    rc = main(["trace", GLASS_OF_MILK, *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("glassmilk trace: error: ") and message in err
    assert "Traceback" not in err


def test_cli_sample_follows_the_renderers_jitter(capsys, monkeypatch):
    """`--sample 3 --seed 7` traces the renderer's own camera ray number 3 of the pixel:
    the direction handed to the tracer is the one the renderer builds from its jitter
    (`pixel_jitter`, `camera_ray`, the seed's key), not the pixel centre's, and another
    seed gives another ray."""
    import jax
    import jax.numpy as jnp

    from render._camera import camera_ray
    from render._integrator import pixel_jitter
    from render._sampling import seed_from_key

    seen = []
    real = _trace.trace_ray
    spy = lambda scene, o, d, **kw: seen.append((o, d)) or real(scene, o, d, **kw)
    monkeypatch.setattr(_trace, "trace_ray", spy)
    monkeypatch.setattr(render, "trace_ray", spy)  # the command line takes it from the package

    def expected(seed):
        scene = render.load_scene(GLASS_OF_MILK, seed=seed)
        cam, dt = scene.camera, scene.dtype
        jx, jy = pixel_jitter(scene, seed_from_key(jax.random.key(seed)), jnp.uint32(160 * cam.width + 120),
                              jnp.uint32(3))
        d = np.asarray(camera_ray(cam, jnp.asarray(160, dt), jnp.asarray(120, dt), jx, jy), np.float64)
        return d / np.linalg.norm(d), (float(jx), float(jy))

    for seed in (7, 8):
        rc = main(["trace", GLASS_OF_MILK, "--pixel", "120", "160", "--sample", "3", "--seed", str(seed)])
        assert rc == 0
        assert "pixel (120, 160) sample 3" in capsys.readouterr().out
    d7, d8 = (np.asarray(d, np.float64) / np.linalg.norm(d) for _, d in seen)
    (e7, j7), (e8, _) = expected(7), expected(8)
    assert j7 != (0.5, 0.5)
    np.testing.assert_allclose(d7, e7, atol=1e-6)
    np.testing.assert_allclose(d8, e8, atol=1e-6)
    centre = np.asarray(_trace.camera_sample_ray(render.load_scene(GLASS_OF_MILK), 120, 160)[1], np.float64)
    assert np.abs(d7 - centre / np.linalg.norm(centre)).max() > 1e-5  # jittered: not the centre ray
    assert np.abs(d7 - d8).max() > 1e-5  # the seed is followed
