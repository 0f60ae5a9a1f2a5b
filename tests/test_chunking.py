"""chunk_size: the automatic default (from the scene's ray queries per camera ray), explicit
values winning over it, validation, and images that do not depend on the chunk."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _bench
from render._integrator import (AUTO_CHUNK_MAX, AUTO_CHUNK_MIN, AUTO_CHUNK_MIN_WALK, AUTO_CHUNK_MIN_WALK_WHITTED,
                                AUTO_CHUNK_QUERIES, AUTO_CHUNK_QUERIES_OTHER, AUTO_CHUNK_QUERIES_SPECULAR,
                                auto_chunk_size, chunk_budget, chunk_layout, chunk_size, ray_queries_per_ray)

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")
GLASS = os.path.join(SCENES, "glass_sphere.toml")
MILK = os.path.join(SCENES, "milk_sphere.toml")
F32 = jnp.float32

TINY = """\
[camera]
eye = [0.0, 1.0, 5.0]
look_at = [0.0, 0.5, 0.0]
up = [0.0, 1.0, 0.0]
width = 8
height = 6

[render]
spp = 2
{render}

[[lights]]
type = "point"
position = [0.0, 5.0, 0.0]
intensity = 10.0

[materials.floor]
type = "diffuse"
albedo = 0.5

[[shapes]]
type = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 1.0, 0.0]
material = "floor"
"""


def _tiny(tmp_path, render_lines=""):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(render=render_lines))
    return str(path)


# -- the rule --------------------------------------------------------------------------
def test_auto_is_the_default_and_smaller_for_translucent_scenes():
    glass, milk = render.load_scene(GLASS), render.load_scene(MILK)
    assert glass.settings.chunk_size is None and milk.settings.chunk_size is None  # "auto"
    assert auto_chunk_size(milk) < auto_chunk_size(glass)
    # on the CPU (measured, docs/benchmarks.md "Chunk size") and elsewhere (not measured)
    assert auto_chunk_size(glass, "cpu") == 512 and auto_chunk_size(milk, "cpu") == 16
    # the budget: larger where no material is translucent (on the CPU; one elsewhere)
    assert chunk_budget(glass, "cpu") == AUTO_CHUNK_QUERIES_SPECULAR["cpu"]
    assert chunk_budget(milk, "cpu") == AUTO_CHUNK_QUERIES["cpu"] < AUTO_CHUNK_QUERIES_SPECULAR["cpu"]
    assert chunk_budget(glass, "gpu") == chunk_budget(milk, "gpu") == AUTO_CHUNK_QUERIES_OTHER
    assert auto_chunk_size(glass, "gpu") == AUTO_CHUNK_MAX and auto_chunk_size(milk, "gpu") == 8192
    assert chunk_size(glass) == auto_chunk_size(glass, jax.default_backend())


@pytest.mark.parametrize("name", sorted(os.listdir(SCENES)))
@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_auto_bounds_the_ray_queries_of_a_chunk(name, backend):
    scene = render.load_scene(os.path.join(SCENES, name))
    c = auto_chunk_size(scene, backend)
    assert AUTO_CHUNK_MIN <= c <= AUTO_CHUNK_MAX and c & (c - 1) == 0  # a power of two
    q = ray_queries_per_ray(scene)
    budget = chunk_budget(scene, backend)
    assert c == AUTO_CHUNK_MIN or c * q <= budget
    assert c == AUTO_CHUNK_MAX or 2 * c * q > budget  # the largest such power of two
    if scene.structure.has("translucent") and backend == "cpu":  # measured on the CPU only
        assert c <= 16
    # the integrator's count agrees with the benchmark helper's (per camera sample)
    assert ray_queries_per_ray(scene) == _bench.ray_queries_per_sample(scene)


def test_auto_follows_the_per_ray_work():
    milk = render.load_scene(MILK)
    lighter = render.load_scene(MILK, sss_samples=4, light_samples=1)
    heavier = render.load_scene(MILK, sss_samples=256, light_samples=16)
    assert auto_chunk_size(lighter, "cpu") == 32 > auto_chunk_size(milk, "cpu") == AUTO_CHUNK_MIN
    assert auto_chunk_size(lighter, "gpu") > auto_chunk_size(milk, "gpu") > auto_chunk_size(heavier, "gpu")
    assert auto_chunk_size(heavier, "cpu") == AUTO_CHUNK_MIN  # never below the minimum
    # less work per ray, a larger chunk
    shallow = render.load_scene(GLASS, max_depth=0)
    assert auto_chunk_size(shallow, "cpu") > auto_chunk_size(render.load_scene(GLASS), "cpu")
    assert auto_chunk_size(shallow, "gpu") == AUTO_CHUNK_MAX


def test_auto_leaves_the_random_walk_room_to_compact():
    """The rule's 16 rays for the glass of milk would leave its walks one batch too narrow
    to compact (`_random_walk.compaction_widths`); with the random walk the automatic
    chunk is at least AUTO_CHUNK_MIN_WALK, which compaction narrows."""
    import render._random_walk as rw

    gom = os.path.join(SCENES, "glass_of_milk.toml")
    dipole = render.load_scene(gom, transport="path")
    walk = render.load_scene(gom, transport="path", sss_model="random_walk")
    assert auto_chunk_size(dipole, "cpu") == AUTO_CHUNK_MIN
    assert ray_queries_per_ray(walk) * AUTO_CHUNK_MIN_WALK > AUTO_CHUNK_QUERIES["cpu"]  # the floor, not the budget
    assert auto_chunk_size(walk, "cpu") == AUTO_CHUNK_MIN_WALK
    assert len(rw.compaction_widths(AUTO_CHUNK_MIN_WALK)) == 2 and len(rw.compaction_widths(AUTO_CHUNK_MIN)) == 1
    assert rw.auto_compaction(walk) == "narrow"


def test_auto_gives_whitted_random_walks_large_chunks():
    """Under Whitted transport the walks are compacted in tiles, which large chunks suit
    (AUTO_CHUNK_MIN_WALK_WHITTED rays at least), unless the scene also has a material
    shaded by a BSSRDF at its surface (its shading wants the rule's small chunks)."""
    import render._random_walk as rw

    milk = render.load_scene(MILK, sss_model="random_walk")
    assert auto_chunk_size(milk, "cpu") == AUTO_CHUNK_MIN_WALK_WHITTED > AUTO_CHUNK_MIN_WALK
    assert rw.auto_compaction(milk) == "tiles" and AUTO_CHUNK_MIN_WALK_WHITTED > 16 * rw.tile_width(milk, 65536)
    assert auto_chunk_size(milk, "gpu") == auto_chunk_size(render.load_scene(MILK, sss_model="random_walk",
                                                                             transport="path"), "gpu")
    import tomllib

    with open(MILK, "rb") as f:
        d = tomllib.load(f)
    d["materials"]["milk"]["model"] = "random_walk"
    d["materials"]["skim"] = dict(d["materials"]["milk"], preset="skimmilk", model="dipole")
    d["shapes"].append(dict(d["shapes"][0], center=[25.0, 0.0, 0.0], material="skim"))
    mixed = render.scene_from_dict(d)  # a random walk and a dipole: the rule's own, at least 64
    assert AUTO_CHUNK_MIN_WALK == auto_chunk_size(mixed, "cpu") < AUTO_CHUNK_MIN_WALK_WHITTED


# -- explicit values win -----------------------------------------------------------------
def test_explicit_chunk_size_wins(tmp_path):
    milk = render.load_scene(MILK, chunk_size=65536)
    assert milk.settings.chunk_size == 65536 and chunk_size(milk) == 65536
    path = _tiny(tmp_path, "chunk_size = 7")
    assert chunk_size(render.load_scene(path)) == 7  # the file's value
    assert chunk_size(render.load_scene(path, chunk_size=9)) == 9  # an override beats the file
    assert chunk_size(render.load_scene(path, chunk_size=None)) == 7  # None: no override
    auto = render.load_scene(path, chunk_size="auto")
    assert auto.settings.chunk_size is None and chunk_size(auto) == auto_chunk_size(auto)
    assert chunk_size(auto.with_settings(chunk_size=5)) == 5
    assert auto.with_settings(chunk_size=5).with_settings(chunk_size="auto").settings.chunk_size is None
    assert chunk_layout(render.load_scene(path, chunk_size=4)) == (2, 24)  # 2 pixels of 2 spp per chunk


def test_auto_in_a_scene_file(tmp_path):
    scene = render.load_scene(_tiny(tmp_path, 'chunk_size = "auto"'))
    assert scene.settings.chunk_size is None
    assert chunk_size(scene) == auto_chunk_size(scene)


@pytest.mark.parametrize("value, shown", [
    ("0", "0"), ("-4", "-4"), ("1.5", "1.5"), ("true", "true"), ('"big"', '"big"'), ('"AUTO"', '"AUTO"'),
    ("[256]", "[256]"),
])
def test_invalid_chunk_size_is_refused(tmp_path, value, shown):
    path = _tiny(tmp_path, f"chunk_size = {value}")
    with pytest.raises(render.SceneError) as e:
        render.load_scene(path)
    msg = str(e.value)
    assert "[render]" in msg and "chunk_size" in msg and '"auto"' in msg and shown in msg
    assert msg.startswith(path)


@pytest.mark.parametrize("value", [0, -1, 2.0, "", False])
def test_invalid_chunk_size_override_is_refused(value):
    with pytest.raises(render.SceneError, match="chunk_size"):
        render.load_scene(GLASS, chunk_size=value)
    with pytest.raises(render.SceneError, match="chunk_size"):
        render.load_scene(GLASS).with_settings(chunk_size=value)


# -- the image does not depend on the chunk ------------------------------------------------
def test_auto_chunk_image_equals_explicit_chunk_image():
    # full milk settings (auto chunk 16 on the CPU), 12x12 at 2 spp = 288 camera rays
    auto = render.load_scene(MILK, dtype=F32, spp=2)
    auto = auto.with_camera(width=12, height=12)
    c = auto_chunk_size(auto)
    assert chunk_layout(auto)[1] > 1
    key = jax.random.key(3)
    a = np.asarray(render.render(auto, key))
    same = np.asarray(render.render(auto.with_settings(chunk_size=c), key))
    assert np.array_equal(a, same)  # the same layout: the same program
    one = np.asarray(render.render(auto.with_settings(chunk_size=100000), key))  # one chunk
    # the same random numbers (counter-based); XLA may vectorise another batch size
    # differently: equal to a few float32 ulps
    np.testing.assert_allclose(a, one, rtol=1e-5, atol=1e-6)
    assert a.dtype == np.float32 and a.mean() > 0


# -- the command line ----------------------------------------------------------------------
def test_cli_memory_refusal_names_the_chunk(tmp_path, capsys, monkeypatch):
    from glassmilk.__main__ import main
    from glassmilk import common as _cli

    monkeypatch.setattr(_cli, "available_memory_bytes", lambda: 1000)  # nothing fits
    path = _tiny(tmp_path)
    out = tmp_path / "x.png"
    assert main(["render", path, "-o", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    auto = auto_chunk_size(render.load_scene(path))
    # no chunk size can help here: the refusal names the chunk and suggests none
    assert "--chunk-size" not in err and f"(now auto: {auto};" in err and "Traceback" not in err
    assert main(["render", path, "-o", str(out), "-q", "--chunk-size", "12"]) == 2  # --chunk-size wins
    err = capsys.readouterr().err
    assert "(now 12;" in err
    assert not out.exists()
