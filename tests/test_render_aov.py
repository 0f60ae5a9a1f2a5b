"""Debugging views add up to the image; sharding over devices gives the same image."""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import render
from render._image_io import read_exr_layers
from render._integrator import COMPONENTS

HERE = os.path.dirname(__file__)
SCENES = os.path.join(HERE, "..", "examples", "scenes")


@pytest.mark.parametrize("name, branching", [
    ("glass_sphere", "random"), ("glass_sphere", "tree"), ("milk_in_glass_sphere", "random"),
    pytest.param("milk_in_glass_sphere", "tree", marks=pytest.mark.slow),
])
def test_components_add_up_to_the_image(name, branching):
    scene = render.load_scene(os.path.join(SCENES, name + ".toml"), spp=2, sss_samples=2, light_samples=1,
                              branching=branching, max_depth=3, dtype=jnp.float32)
    scene = scene.with_camera(width=16, height=16)
    img = np.asarray(render.render(scene))
    views = {k: np.asarray(v) for k, v in render.render(scene, aovs=True).items()}
    total = sum(views[k] for k in COMPONENTS)
    np.testing.assert_allclose(total, img, rtol=1e-5, atol=1e-6)
    assert np.all(views["fresnel"] >= 0) and np.all(views["fresnel"] <= 1)
    n = views["normal"]
    hit = views["shape"][..., 0] >= 0
    assert hit.any() and np.all(np.linalg.norm(n[hit], axis=-1) <= 1 + 1e-5)
    if name == "milk_in_glass_sphere":
        assert views["diffusion"].mean() > 0 and views["single"].mean() > 0 and views["irradiance"].mean() > 0


def test_cli_writes_multilayer_exr_and_pngs(tmp_path):
    from glassmilk.__main__ import main

    out = tmp_path / "m.png"
    rc = main(["render", os.path.join(SCENES, "milk_sphere.toml"), "-o", str(out), "-q", "--spp", "1",
               "--sss-samples", "2", "--aov", "normal,depth,diffusion,single,specular"])
    assert rc == 0 and out.exists()
    layers = read_exr_layers(str(tmp_path / "m_aov.exr"))
    assert {"beauty", "normal", "depth", "diffusion", "single", "specular"} <= set(layers)
    for v in ("normal", "depth", "diffusion", "single", "specular"):
        assert (tmp_path / f"m_{v}.png").exists()


@pytest.mark.parametrize("name", ["glass_sphere", "milk_in_glass_sphere"])
def test_sharded_render_equals_unsharded(name):
    """Two host devices (a subprocess, since the device count is fixed at start-up) give
    the same image as one, bit for bit, on a glass and a translucent scene: every random
    number is a function of the pixel and sample index, not of the device or chunk."""
    code = textwrap.dedent(f"""
        import numpy as np, jax, jax.numpy as jnp, render
        assert len(jax.devices()) == 2
        s = render.load_scene({os.path.join(SCENES, name + ".toml")!r}, spp=2, sss_samples=2, light_samples=1,
                              dtype=jnp.float32)
        s = s.with_camera(width=30, height=20)
        a = np.asarray(render.render(s, devices=1))
        b = np.asarray(render.render(s, devices=2))
        assert a.mean() > 0
        print(int(np.sum(a != b)), float(np.abs(a - b).max()))
    """)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    differing, worst = res.stdout.strip().splitlines()[-1].split()
    assert int(differing) == 0, f"{differing} values differ (largest difference {worst})"
