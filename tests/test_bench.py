"""`glassmilk bench` and the benchmark helpers in render._bench (tiny scenes only)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render import _bench
from glassmilk.__main__ import main

TINY = """
[camera]
eye = [0.0, 2.2, 6.0]
look_at = [0.0, 0.8, 0.0]
up = [0.0, 1.0, 0.0]
fov = 40
width = 8
height = 6

[render]
spp = 2
max_depth = 3

[[lights]]
type = "point"
position = [3.0, 6.0, 4.0]
intensity = 60.0

[materials.glass]
type = "dielectric"
ior = 1.5

[materials.floor]
type = "diffuse"
albedo = 0.8

[[shapes]]
type = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 1.0, 0.0]
material = "floor"

[[shapes]]
type = "sphere"
center = [0.0, 1.0, 0.0]
radius = 1.0
material = "glass"
"""

TINY_MILK = """
[camera]
eye = [0.0, 0.0, 60.0]
look_at = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 30
width = 40
height = 30

[render]
spp = 1
light_samples = 2
sss_samples = 3

[[lights]]
type = "environment"
radiance = 0.25

[[lights]]
type = "sphere"
center = [30.0, 40.0, 30.0]
radius = 12.0
radiance = 20.0

[materials.milk]
type = "translucent"
preset = "wholemilk"

[[shapes]]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 10.0
material = "milk"
"""

KEYS = ("compile_s", "render_s", "samples_per_s", "peak_rss_mb")


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return str(path)


def test_bench_json_has_positive_numbers(tiny, capsys):
    assert main(["bench", tiny, "--repeat", "2", "--spp", "1", "--json"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out)  # one JSON object and nothing else on stdout
    assert isinstance(data, dict)
    for key in KEYS + ("rays_per_s", "lower_s", "xla_compile_s"):
        assert isinstance(data[key], float) and math.isfinite(data[key]) and data[key] > 0, (key, data[key])
    assert len(data["times"]) == 2
    assert data["spp"] == 1 and data["settings"]["spp"] == 1
    assert data["width"] == 8 and data["height"] == 6
    assert data["samples_per_s"] == pytest.approx(8 * 6 * 1 / data["render_s"])
    assert data["compile_s"] == pytest.approx(data["lower_s"] + data["xla_compile_s"])


def test_bench_table_and_overrides(tiny, capsys):
    assert main(["bench", tiny, "--repeat", "1", "--resolution", "5x4", "--sampler", "independent"]) == 0
    out = capsys.readouterr().out
    assert "5x4" in out and "sampler independent" in out
    for word in ("compile", "median of 1", "camera samples/s", "peak RSS"):
        assert word in out


def test_bench_bad_repeat_exits_2(tiny, capsys):
    assert main(["bench", tiny, "--repeat", "0"]) == 2
    assert "--repeat must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["0x3", "abc", "4x"])
def test_bench_bad_resolution_is_a_usage_error(tiny, value, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", tiny, "--resolution", value])
    assert e.value.code == 2
    assert "--resolution" in capsys.readouterr().err


def test_bench_missing_scene_exits_2(tmp_path, capsys):
    assert main(["bench", str(tmp_path / "nope.toml"), "--json"]) == 2
    assert "error" in capsys.readouterr().err


def test_compiled_render_matches_render(tiny):
    scene = render.load_scene(tiny, dtype=jnp.float32)
    c = _bench.compile_render(scene)
    assert c.lower_s > 0 and c.compile_s > 0
    key = jax.random.key(3)
    np.testing.assert_array_equal(np.asarray(c(scene, key)), np.asarray(render.render(scene, key)))
    # numbers may change without recompiling
    moved = scene.with_material("floor", albedo=0.5)
    np.testing.assert_array_equal(np.asarray(c(moved, key)), np.asarray(render.render(moved, key)))


def test_render_passes_are_independent(tiny):
    scene = render.load_scene(tiny, dtype=jnp.float32)
    images, times = _bench.render_passes(scene, 3)
    assert len(images) == len(times) == 3 and all(t > 0 for t in times)
    assert not np.array_equal(images[0], images[1])
    np.testing.assert_array_equal(images[0], np.asarray(render.render(scene), np.float64))  # pass 0: the scene seed
    images, _ = _bench.render_passes(scene, 50, budget_s=0.0)
    assert len(images) == 1


def test_ray_query_counts(tiny, tmp_path):
    scene = render.load_scene(tiny, dtype=jnp.float32)
    from render._integrator import n_steps

    steps = n_steps(scene)
    assert _bench.ray_queries_per_sample(scene) == steps + 1  # path steps + one shadow ray
    tree = scene.with_settings(branching="tree")
    assert _bench.ray_queries_per_sample(tree) == 2 * (2**steps - 1)
    path = tmp_path / "milk.toml"
    path.write_text(TINY_MILK)
    milk = render.load_scene(str(path), dtype=jnp.float32)
    K = 2 + 2  # sphere light and environment, 2 samples each
    N = 3
    with_ss = n_steps(milk) + N * (1 + K) + 1 + 2 * N * K
    assert _bench.ray_queries_per_sample(milk) == with_ss
    no_ss = _bench.load_variant(str(path), single_scattering=False, dtype=jnp.float32)
    assert _bench.ray_queries_per_sample(no_ss) == n_steps(milk) + N * (1 + K)


def test_load_variant(tmp_path):
    path = tmp_path / "milk.toml"
    path.write_text(TINY_MILK)
    s = _bench.load_variant(str(path), scale=0.5, spp=3, dtype=jnp.float32)
    assert (s.camera.width, s.camera.height, s.settings.spp) == (20, 15, 3)
    s = _bench.load_variant(str(path), width=7, height=5, single_scattering=False, dtype=jnp.float32)
    assert (s.camera.width, s.camera.height) == (7, 5)
    assert not any(m.single_scattering for m in s.structure.materials)


def test_noise_correction_recovers_true_error():
    rng = np.random.default_rng(0)
    truth = 1.0 + rng.random((64, 64, 3))
    sigma_img, sigma_ref = 0.03, 0.02

    def noisy(sigma):
        return truth + sigma * rng.standard_normal(truth.shape)

    a, b = noisy(sigma_ref * np.sqrt(2)), noisy(sigma_ref * np.sqrt(2))
    ref = (a + b) / 2
    noise = _bench.noise_from_halves(a, b)
    m = truth.mean()
    assert noise == pytest.approx(sigma_ref / m, rel=0.05)
    img = noisy(sigma_img)
    e = _bench.corrected_rmse(img, ref, noise)
    assert e == pytest.approx(sigma_img / m, rel=0.05)
    assert _bench.corrected_rmse(ref, ref, noise) == 0.0


def test_memory_helpers():
    assert _bench.peak_rss_mb() > 10
    assert 0 < _bench.current_rss_mb() <= _bench.peak_rss_mb() * 1.01
    stats = _bench.device_memory_mb()
    assert stats is None or all(v >= 0 for v in stats.values())
