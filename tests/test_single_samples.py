"""[render] single_samples: the single-scattering sample count, apart from sss_samples."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render._bench import ray_queries_per_sample

SCENES = os.path.join(os.path.dirname(__file__), "..", "examples", "scenes")
MILK = os.path.join(SCENES, "milk_sphere.toml")


def _milk(**over):
    return render.load_scene(MILK, dtype=jnp.float32, spp=2, light_samples=1, **over).with_camera(width=12, height=12)


def test_default_is_sss_samples_and_an_explicit_count_changes_only_single_scattering():
    """Unset, single_samples follows sss_samples (the same image as naming it); set
    apart, the diffusion and specular AOVs are bit-identical and only the single
    scattering estimate changes (its own random dimensions), with the same mean within
    the noise of 8 keys."""
    base = _milk(sss_samples=4)
    same = _milk(sss_samples=4, single_samples=4)
    fewer = _milk(sss_samples=4, single_samples=1)
    key = jax.random.key(3)
    np.testing.assert_array_equal(np.asarray(render.render(base, key)), np.asarray(render.render(same, key)))
    a = render.render(base, key, aovs=True)
    b = render.render(fewer, key, aovs=True)
    for view in ("diffusion", "specular", "diffuse"):
        np.testing.assert_array_equal(np.asarray(a[view]), np.asarray(b[view]))
    assert not np.array_equal(np.asarray(a["single"]), np.asarray(b["single"]))
    d = np.array([float(jnp.mean(render.render(fewer, jax.random.key(k), aovs=True)["single"])
                        - jnp.mean(render.render(base, jax.random.key(k), aovs=True)["single"])) for k in range(8)])
    mean_single = float(jnp.mean(a["single"]))
    assert mean_single > 0
    assert abs(d.mean()) <= 4 * d.std(ddof=1) / np.sqrt(len(d)) + 1e-3 * mean_single


def test_fewer_single_samples_means_fewer_ray_queries():
    assert ray_queries_per_sample(_milk(sss_samples=8, single_samples=2)) < ray_queries_per_sample(_milk(sss_samples=8))


@pytest.mark.parametrize("bad", [0, -3, 1.5, "4", True])
def test_bad_single_samples_is_refused_naming_the_key(bad):
    with pytest.raises(render.SceneError, match="single_samples"):
        _milk(single_samples=bad)
