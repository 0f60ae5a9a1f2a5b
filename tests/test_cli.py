"""The command line: exit statuses, messages, and no half-written outputs."""

import os

import numpy as np
import pytest

from glassmilk.__main__ import main
from render._image_io import read_image

HERE = os.path.dirname(__file__)
GLASS = os.path.join(HERE, "..", "examples", "scenes", "glass_sphere.toml")


def test_render_writes_png_and_exr(tmp_path, capsys):
    for ext in ("png", "exr"):
        out = tmp_path / f"g.{ext}"
        assert main(["render", GLASS, "-o", str(out), "-q", "--spp", "1", "--max-depth", "2"]) == 0
        img = read_image(str(out))
        assert img.shape == (192, 256, 3) and np.all(np.isfinite(img)) and img.mean() > 0
    assert "wrote" in capsys.readouterr().out
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]


@pytest.mark.parametrize("argv, needle", [
    (["render", "missing.toml", "-o", "x.png"], "missing.toml: scene file not found"),
    (["render", GLASS, "-o", "/nonexistent-dir/x.png"], "does not exist"),
    (["render", GLASS, "-o", "x.tiff"], "extension"),
    (["render", GLASS, "-o", "x.png", "--spp", "0"], "spp must be >= 1"),
    (["render", GLASS, "-o", "x.png", "--aov", "nope"], "unknown view"),
])
def test_bad_input_exits_2_with_a_message(argv, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not os.listdir(tmp_path)  # nothing written


def test_render_too_big_for_memory_is_refused_with_the_estimate(tmp_path, capsys):
    out = tmp_path / "big.png"
    rc = main(["render", GLASS, "-o", str(out), "-q", "--spp", "65536", "--chunk-size", str(2**31 - 1)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "GiB" in err and "--chunk-size" in err
    assert not out.exists()


def test_help_for_each_subcommand(capsys):
    for cmd in ("render",):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
    assert "--spp" in capsys.readouterr().out


def test_render_and_bench_default_to_every_core(tmp_path):
    """A fresh `glassmilk bench` (a subprocess: the host device count is fixed when JAX
    starts) shards over one host device per CPU core unless --devices says otherwise;
    --devices 0 is refused."""
    import json
    import subprocess
    import sys

    scene = os.path.join(os.path.dirname(__file__), "..", "examples", "scenes", "glass_sphere.toml")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    base = [sys.executable, "-m", "glassmilk", "bench", scene, "--resolution", "8x6", "--spp", "1", "--repeat", "1", "--json"]
    out = subprocess.run(base, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["devices"] == (os.cpu_count() or 1)
    out = subprocess.run(base + ["--devices", "1"], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and json.loads(out.stdout)["devices"] == 1
    out = subprocess.run(base + ["--devices", "0"], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 2 and "--devices must be >= 1" in out.stderr
