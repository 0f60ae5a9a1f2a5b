"""The `glassmilk` package, the command line's one home: what a new user meets on the
first day. Process behaviour (exit status, stderr, tracebacks, warnings, what is
imported, the compilation cache) is checked on real subprocesses; the rest in-process.

Compared against: the scene file and flags given (messages name them), `sys.modules` /
``python -X importtime`` (JAX not imported before the scene is checked), dipole's own
table (presets), NumPy's percentile of the depth layer (the depth PNG's scale), the
images of `render.render` (block rendering, --resolution) and the memory arithmetic of
the refusal itself (following its advice must be accepted).
"""

import ast
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import dipole
import render
from glassmilk import common
from glassmilk import render as render_cmd
from glassmilk.__main__ import main

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
GLASS = os.path.join(ROOT, "examples", "scenes", "glass_sphere.toml")

# a python that cannot import matplotlib (as after `pip install` without it), then runs argv
NO_MPL = """
import sys
class _NoMatplotlib:
    def find_spec(self, name, path=None, target=None):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ModuleNotFoundError(f"No module named {name!r}")
sys.meta_path.insert(0, _NoMatplotlib())
sys.argv = ["glassmilk"] + sys.argv[1:]
from glassmilk.__main__ import entry
entry()
"""


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "GLASSMILK_NO_CACHE", "GLASSMILK_CACHE_DIR")}
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def _run(*args, python_args=(), env=None, timeout=300, no_matplotlib=False):
    cmd = [sys.executable, *python_args]
    cmd += ["-c", NO_MPL, *args] if no_matplotlib else ["-m", "glassmilk", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env or _env(), timeout=timeout, cwd=ROOT)


def _tiny(tmp_path, width=8, height=6) -> str:
    with open(GLASS) as f:
        text = f.read()
    text = text.replace("width = 256", f"width = {width}").replace("height = 192", f"height = {height}")
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return str(path)


def _imported(importtime_stderr: str) -> set[str]:
    """Top-level packages named in `python -X importtime` output."""
    names = set()
    for line in importtime_stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+\d+ \|\s+(\S+)", line)
        if m:
            names.add(m.group(1).split(".")[0])
    return names


# -- the package ---------------------------------------------------------------------------
def test_python_m_glassmilk_version_and_help():
    out = _run("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"glassmilk {__import__('glassmilk').__version__}"
    out = _run("--help", python_args=("-X", "importtime"))
    assert out.returncode == 0
    for cmd in ("render", "trace", "bench", "fit", "presets"):
        assert cmd in out.stdout
    imported = _imported(out.stderr)
    assert "jax" not in imported and "colour" not in imported, sorted(imported)
    assert "Matplotlib" not in out.stderr and "Traceback" not in out.stderr


def test_render_and_fit_do_not_import_the_command_line_and_it_uses_no_private_names():
    """Layering: dipole/, render/ and fit/ never import glassmilk; glassmilk imports only
    public names of the other packages (no `render._x`, `fit._x`, `dipole._x`)."""
    def imports(path):
        with open(path) as f:
            tree = ast.parse(f.read())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                yield from (a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                yield node.module

    for pkg in ("dipole", "render", "fit"):
        for name in os.listdir(os.path.join(ROOT, pkg)):
            if name.endswith(".py"):
                mods = list(imports(os.path.join(ROOT, pkg, name)))
                assert not [m for m in mods if m.split(".")[0] == "glassmilk"], (pkg, name, mods)
    for name in os.listdir(os.path.join(ROOT, "glassmilk")):
        if name.endswith(".py"):
            mods = list(imports(os.path.join(ROOT, "glassmilk", name)))
            private = [m for m in mods if m.split(".")[0] in ("dipole", "render", "fit") and "._" in m]
            assert not private, (name, private)


# -- errors before JAX, naming the flag or the file ----------------------------------------
@pytest.mark.parametrize("args, needle", [
    (["render", "{bad}", "-o", "x.png"], "[camera] fov must be in (0, 180) degrees"),
    (["render", "missing.toml", "-o", "x.png"], "missing.toml: scene file not found"),
    (["render", GLASS, "-o", "{dir}"], "is a directory; give a file name"),
    (["render", GLASS, "-o", "x.png", "--spp", "0"], "--spp must be >= 1, got 0"),
    (["render", GLASS, "-o", "x.png", "--max-depth", "-1"], "--max-depth must be >= 0, got -1"),
    (["render", GLASS, "-o", "x.tiff"], "use one of .exr, .png"),
    (["render", GLASS, "-o", "x.png", "--resolution", "70000x70000", "--spp", "1"], "32-bit path ids"),
    (["bench", "{bad}"], "[camera] fov must be in (0, 180) degrees"),
    (["trace", "{bad}", "--pixel", "0", "0"], "[camera] fov must be in (0, 180) degrees"),
])
def test_bad_input_exits_2_before_jax_is_imported(args, needle, tmp_path):
    bad = tmp_path / "bad.toml"
    with open(GLASS) as f:
        bad.write_text(f.read().replace("fov = 40", "fov = 400"))
    args = [a.replace("{bad}", str(bad)).replace("{dir}", str(tmp_path)) for a in args]
    out = _run(*args, python_args=("-X", "importtime"))
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [ln for ln in out.stderr.splitlines() if not ln.startswith("import time:")]
    assert len(lines) == 1 and lines[0].startswith(f"glassmilk {args[0]}: error: ") and needle in lines[0], lines
    if "{bad}" in " ".join(args) or "fov" in needle:
        assert str(bad) in lines[0]  # the scene file is named where it is the file's fault
    if needle.startswith("--"):
        assert "toml" not in lines[0]  # a flag's value is not the scene file's fault
    assert "jax" not in _imported(out.stderr)


def test_one_line_internal_error_without_traceback(capsys):
    """An unexpected exception: status 1, one line naming it, no traceback."""
    import argparse

    parser = argparse.ArgumentParser(prog="glassmilk")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("boom")
    p.set_defaults(func=lambda args: 1 / 0)
    assert common.run(parser, ["boom"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error: ZeroDivisionError" in err and "Traceback" not in err


# -- presets ---------------------------------------------------------------------------------
def test_presets_prints_every_preset_with_its_coefficients_units_and_source():
    out = _run("presets", python_args=("-X", "importtime"))
    assert out.returncode == 0 and "jax" not in _imported(out.stderr)
    text = out.stdout
    assert "1/mm" in text
    blocks = {b.split()[0]: b for b in text.split("\n\n")[1:]}
    assert set(blocks) == set(dipole.presets)
    for name, p in dipole.presets.items():
        b = blocks[name]
        for key, want in (("sigma_a", p.sigma_a), ("sigma_s", p.sigma_s)):
            got = [float(v) for v in re.search(rf"{key} \[1/mm\]\s+(.*)", b).group(1).split()]
            np.testing.assert_allclose(got, want, rtol=1e-4)
        assert f"eta {float(p.eta):g}" in b and f"source: {p.source}" in b
    js = json.loads(_run("presets", "wholemilk", "--json").stdout)
    np.testing.assert_allclose(js["wholemilk"]["sigma_s"], dipole.presets["wholemilk"].sigma_s)
    out = _run("presets", "wholemilck")
    assert out.returncode == 2 and "did you mean wholemilk" in out.stderr


# -- resolution overrides and the devices rule ---------------------------------------------
def test_load_scene_takes_a_resolution_and_refuses_a_bad_one():
    scene = render.load_scene(GLASS, width=32, height=24)
    assert (scene.camera.width, scene.camera.height) == (32, 24)
    assert render.check_scene(GLASS, width=32).width == 32
    with pytest.raises(render.SceneError, match="the width override must be >= 1"):
        render.load_scene(GLASS, width=0)


def test_render_resolution_flag_and_one_devices_rule(tmp_path):
    """`--resolution` renders at that size, and the block-by-block command-line render is
    `render.render`'s image (same key, same devices: every device JAX has)."""
    import jax

    out = tmp_path / "r.exr"
    assert main(["render", GLASS, "-o", str(out), "-q", "--spp", "2", "--resolution", "12x9", "--no-cache"]) == 0
    img = render.read_image(str(out))
    assert img.shape == (9, 12, 3)
    scene = render.load_scene(GLASS, spp=2, width=12, height=9)
    ref = np.asarray(render.render(scene))
    np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-6)
    assert render.resolve_devices(None) == len(jax.devices())
    assert "None (the default) uses\n    every device JAX has" in render.render.__doc__


def test_path_ids_past_32_bits_are_refused_from_python():
    scene = render.load_scene(GLASS, spp=1).with_camera(width=65536, height=65536)
    with pytest.raises(ValueError, match="32-bit path ids"):
        render.render(scene)


# -- memory ----------------------------------------------------------------------------------
def test_an_image_too_big_for_memory_is_refused_with_a_resolution_that_fits(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(common, "available_memory_bytes", lambda: 8 * 2**30)
    rc = main(["render", GLASS, "-o", str(tmp_path / "big.png"), "-q", "--resolution", "30000x30000", "--spp", "1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no chunk size can help" in err and "--chunk-size" not in err and "Traceback" not in err
    w, h = (int(v) for v in re.search(r"--resolution (\d+)x(\d+)", err).groups())
    render_cmd.check_pixels_fit(w, h, 4, [], ".png")  # the advice is accepted
    assert not list(tmp_path.iterdir())


def test_memory_advice_only_suggests_a_chunk_that_helps():
    """The refusal's arithmetic: with the chunk-dependent part dominant it suggests a chunk
    whose estimate fits; where the pixels alone pass the limit, or the chunk is already one
    pixel's rays, it suggests a lower resolution and no chunk."""
    have, chunk = 10 * 2**30, 4096
    pixel_bytes, chunk_part = 1 * 2**30, 20 * 2**30
    msg = render_cmd.memory_advice(pixel_bytes + chunk_part, pixel_bytes, have, chunk, True, 16, 256, 256)
    c = int(re.search(r"--chunk-size (\d+)", msg).group(1))
    assert 16 <= c < chunk and pixel_bytes + chunk_part * c / chunk <= render_cmd.MEMORY_FRACTION * have
    for pb, rays in ((9 * 2**30, 16), (1 * 2**30, 4096)):
        msg = render_cmd.memory_advice(pb + chunk_part, pb, have, chunk, False, rays, 256, 256)
        assert "--chunk-size" not in msg and "--resolution" in msg and "(now 4096" in msg


# -- progress ----------------------------------------------------------------------------------
def test_progress_reports_compilation_apart_and_a_monotone_eta(monkeypatch, capsys):
    clock = iter([100.0, 130.0, 131.0, 140.0, 141.0, 150.0])
    monkeypatch.setattr(render_cmd.time, "perf_counter", lambda: next(clock))
    p = render_cmd.Progress(enabled=True)
    p.tty = False
    p.compiled(29.5, cached=False)  # start of rendering: t = 100 (compilation is not render time)
    p(1, 4)  # t = 130: 30 s per block -> 90 s left
    p(2, 4)  # t = 131: within 5 s of the last line: not printed
    p(4, 4)  # t = 140: done
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "  compiled in 29.5 s"
    assert re.search(r"block 1/4\s+elapsed\s+30.0 s\s+remaining\s+90.0 s", err[1]), err
    assert re.search(r"block 4/4\s+elapsed\s+40.0 s\s+remaining\s+0.0 s", err[2]), err
    assert len(err) == 3


def test_progress_lines_on_two_devices_count_blocks_once(tmp_path):
    out = _run("render", _tiny(tmp_path, 16, 12), "-o", str(tmp_path / "p.png"), "--devices", "2", "--spp", "2",
               "--no-cache")
    assert out.returncode == 0, out.stderr
    lines = out.stderr.splitlines()
    compiled = [i for i, ln in enumerate(lines) if ln.startswith("  compiled in ")]
    blocks = [(i, *map(int, re.search(r"block (\d+)/(\d+)", ln).groups())) for i, ln in enumerate(lines) if "block" in ln]
    assert len(compiled) == 1 and blocks and all(i > compiled[0] for i, _, _ in blocks)
    done = [d for _, d, _ in blocks]
    assert done == sorted(done) and blocks[-1][1] == blocks[-1][2] and all(t == blocks[0][2] for _, _, t in blocks)
    assert "2 device(s)" in out.stderr and "Matplotlib" not in out.stderr


# -- colour-science's warning, matplotlib missing ----------------------------------------------
def test_no_colour_warning_without_matplotlib_and_a_clear_plot_error(tmp_path):
    scene = _tiny(tmp_path)
    out = _run("render", scene, "-o", str(tmp_path / "a.png"), "-q", "--spp", "1", no_matplotlib=True)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    plot = tmp_path / "tree.png"
    out = _run("trace", scene, "--pixel", "4", "3", "--plot", str(plot), no_matplotlib=True)
    assert out.returncode == 2 and "segments" in out.stdout and not plot.exists()
    assert out.stderr.count("\n") == 1 and "matplotlib is not installed" in out.stderr
    assert "Traceback" not in out.stderr and "Matplotlib" not in out.stderr


@pytest.mark.slow
def test_fit_report_without_matplotlib_writes_the_text_report_and_exits_2(tmp_path):
    """`glassmilk fit --report DIR` where matplotlib is missing: the fit, the TOML and the
    text part of the report are written, then one line and status 2. (Slow: a fit's
    compilation in a fresh process.)"""
    milk = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")
    target = tmp_path / "t.exr"
    flags = ["--resolution", "8x8", "--spp", "1", "--sss-samples", "2", "--light-samples", "1"]
    assert _run("render", milk, "-o", str(target), "-q", "--seed", "3", *flags).returncode == 0
    rep = tmp_path / "report"
    out = _run("fit", milk, "--target", str(target), "--material", "milk", "-o", str(tmp_path / "f.toml"),
               "--report", str(rep), "-q", "--max-steps", "1", "--resample", "0", *flags, no_matplotlib=True)
    assert out.returncode == 2, out.stderr[-3000:]
    assert (tmp_path / "f.toml").exists()
    for name in ("summary.txt", "summary.json", "fit_0.exr"):
        assert (rep / name).stat().st_size > 0
    assert not (rep / "loss.png").exists()
    errors = [ln for ln in out.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and "need matplotlib" in errors[0] and "Traceback" not in out.stderr


# -- the depth view --------------------------------------------------------------------------
def test_depth_png_is_scaled_by_a_percentile_recorded_in_the_file(tmp_path):
    import OpenImageIO as oiio

    out = tmp_path / "d.exr"
    assert main(["render", GLASS, "-o", str(out), "-q", "--spp", "1", "--resolution", "64x48", "--aov", "depth",
                 "--no-cache"]) == 0
    depth = render.read_exr_layers(str(tmp_path / "d_aov.exr"))["depth"].reshape(48, 64)
    mask = np.isfinite(depth) & (depth > 0)
    want = float(np.percentile(depth[mask].astype(np.float64), render_cmd.DEPTH_PERCENTILE))
    assert np.median(depth[mask]) < 0.05 * depth[mask].max()  # the horizon: the maximum would blacken the rest
    spec = oiio.ImageInput.open(str(tmp_path / "d_depth.png")).spec()
    assert float(spec.getattribute("glassmilk:depth_scale")) == pytest.approx(want, rel=1e-6)
    assert "depth /" in spec.getattribute("ImageDescription")
    png = render.srgb_encode(render.read_image(str(tmp_path / "d_depth.png"))[..., 0])  # the stored 8-bit values
    # a linear map: each hit pixel stores depth / scale, clipped at white
    np.testing.assert_allclose(png[mask], np.clip(depth[mask] / want, 0, 1), atol=1 / 255)
    assert np.median(png[mask]) > 0.1


# -- the compilation cache -----------------------------------------------------------------------
def test_compilation_cache_cold_then_warm(tmp_path):
    """The first render on an empty cache compiles and stores the program (in the program
    cache, not JAX's: a program read from JAX's cache does not serialize whole); the next
    process loads it without tracing (and says so) and writes the same image."""
    scene = _tiny(tmp_path)
    env = _env(GLASSMILK_CACHE_DIR=str(tmp_path / "cache"))
    cold = _run("render", scene, "-o", str(tmp_path / "c.exr"), "--spp", "1", env=env)
    assert cold.returncode == 0 and "compiled in" in cold.stderr, cold.stderr
    assert "(from the" not in cold.stderr
    entries = os.listdir(tmp_path / "cache" / "programs")
    assert len([e for e in entries if e.endswith(".program")]) == 1 and not [e for e in entries if e.endswith(".tmp")]
    assert not [e for e in os.listdir(tmp_path / "cache") if e.endswith("-cache")]  # JAX's cache unused
    warm = _run("render", scene, "-o", str(tmp_path / "w.exr"), "--spp", "1", env=env)
    assert warm.returncode == 0 and "(from the program cache)" in warm.stderr, warm.stderr
    assert np.array_equal(render.read_image(str(tmp_path / "w.exr")), render.read_image(str(tmp_path / "c.exr")))


def test_program_that_cannot_be_kept_is_reported(tmp_path, monkeypatch, capsys):
    """A cache directory that cannot be written (here: under a plain file) does not stop
    the render; the command line says that the program was not kept and where."""
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.delenv("GLASSMILK_NO_CACHE", raising=False)
    monkeypatch.setenv("GLASSMILK_CACHE_DIR", str(blocker / "cache"))
    out = tmp_path / "u.exr"
    assert main(["render", GLASS, "-o", str(out), "--spp", "1", "--resolution", "8x6"]) == 0
    err = capsys.readouterr().err
    assert "not kept for the next run" in err and str(blocker) in err, err
    assert render.read_image(str(out)).shape == (6, 8, 3)


@pytest.mark.slow
def test_compilation_cache_shared_by_concurrent_processes_and_turned_off(tmp_path):
    """Two renders started at once on an empty cache both succeed with the same image and
    leave whole entries only (no temporary files); --no-cache and GLASSMILK_NO_CACHE=1
    leave a cache directory alone. (Slow: four fresh processes.)"""
    scene = _tiny(tmp_path)
    cache = tmp_path / "cache"
    env = _env(GLASSMILK_CACHE_DIR=str(cache))
    cmds = [[sys.executable, "-m", "glassmilk", "render", scene, "-o", str(tmp_path / f"c{i}.exr"), "--spp", "1"]
            for i in range(2)]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
             for c in cmds]
    results = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), results
    a, b = (render.read_image(str(tmp_path / f"c{i}.exr")) for i in range(2))
    assert np.array_equal(a, b)
    entries = os.listdir(cache / "programs")
    assert any(e.endswith(".program") for e in entries) and not [e for e in entries if e.endswith(".tmp")]
    off = tmp_path / "off"
    for extra, flags in (({}, ["--no-cache"]), ({"GLASSMILK_NO_CACHE": "1"}, [])):
        out = _run("render", scene, "-o", str(tmp_path / "n.exr"), "-q", "--spp", "1", *flags,
                   env=_env(GLASSMILK_CACHE_DIR=str(off), **extra))
        assert out.returncode == 0 and not off.exists()


def test_cache_directory_rules(monkeypatch, tmp_path):
    import argparse

    args = argparse.Namespace(no_cache=False)
    for k in ("GLASSMILK_CACHE_DIR", "GLASSMILK_NO_CACHE"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert common.cache_dir(args) == os.path.join(str(tmp_path), "glassmilk", "jax")
    monkeypatch.setenv("GLASSMILK_CACHE_DIR", "/somewhere")
    assert common.cache_dir(args) == "/somewhere"
    monkeypatch.setenv("GLASSMILK_NO_CACHE", "0")
    assert common.cache_dir(args) == "/somewhere"
    monkeypatch.setenv("GLASSMILK_NO_CACHE", "1")
    assert common.cache_dir(args) is None
    monkeypatch.delenv("GLASSMILK_NO_CACHE")
    assert common.cache_dir(argparse.Namespace(no_cache=True)) is None
    assert set(render_cmd.AOVS) == set(render.AOVS)  # the command line's copy (checked before JAX)


def test_model_and_transport_flags_reach_the_scene_before_jax():
    """--sss-model and --transport override every translucent material's model and the
    [render] transport; their choices are the loader's (checked before JAX starts)."""
    from glassmilk import common
    from glassmilk.__main__ import build_parser
    from render import _scene

    assert common.SSS_MODELS == _scene.TRANSLUCENT_MODELS
    assert common.TRANSPORTS == _scene.TRANSPORTS
    scene = os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml")
    args = build_parser().parse_args(["render", scene, "-o", "x.png", "--sss-model", "pbd", "--transport", "path"])
    checked = common.check_scene(args)
    assert checked.settings.transport == "path"
    built = render.scene_from_dict({"camera": {"eye": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0]},
                                    "materials": {"m": {"type": "translucent", "preset": "skimmilk"}},
                                    "shapes": [{"type": "sphere", "center": [0, 0, 0], "radius": 20, "material": "m"}]},
                                   sss_model=common.overrides(args)["sss_model"])
    assert [m.model for m in built.structure.materials] == ["pbd"]
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["render", scene, "-o", "x.png", "--sss-model", "pdb"])
    assert e.value.code == 2
