"""`glassmilk render --coordinator HOST:PORT --num-processes N --process-id I`: two
processes on this machine (one CPU device each, gloo collectives) write one image, equal
bit for bit to the one a single process writes over two devices (the same blocks per
device; random numbers depend only on the pixel and sample index). Only process 0 writes.
The flags are checked before JAX starts: bad combinations exit 2 with one line."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..")
GLASS = os.path.join(ROOT, "examples", "scenes", "glass_sphere.toml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(tmp_path, devices: int | None = None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)
    env["GLASSMILK_CACHE_DIR"] = str(tmp_path / "cache")
    return env


def _cmd(out, *extra) -> list[str]:
    return [sys.executable, "-m", "glassmilk", "render", GLASS, "-o", str(out), "--spp", "3",
            "--resolution", "15x9", "-q", *extra]


def _read(path):
    import render

    return render.read_image(str(path))


def test_two_processes_write_the_one_process_image(tmp_path):
    coordinator = f"127.0.0.1:{_free_port()}"
    two = tmp_path / "two.exr"
    procs = [subprocess.Popen(_cmd(two if i == 0 else tmp_path / f"ignored{i}.exr", "--coordinator", coordinator,
                                   "--num-processes", "2", "--process-id", str(i), "--devices", "1"),
                              env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    one = tmp_path / "one.exr"
    ref = subprocess.Popen(_cmd(one, "--devices", "2"), env=_env(tmp_path), stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    outputs = []
    try:
        for p in procs + [ref]:
            outputs.append(p.communicate(timeout=600)[0])
    finally:
        for p in procs + [ref]:
            if p.poll() is None:
                p.kill()
    codes = [p.returncode for p in procs + [ref]]
    assert codes == [0, 0, 0], "\n\n".join(f"exit {c}:\n{o[-3000:]}" for c, o in zip(codes, outputs))
    assert not (tmp_path / "ignored1.exr").exists(), "only process 0 writes"
    assert "wrote" in outputs[0] and "wrote" not in outputs[1]
    got, expected = _read(two), _read(one)
    assert got.shape == expected.shape == (9, 15, 3)
    assert expected.mean() > 1e-3, "a black image proves nothing"
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("extra, match", [
    (["--coordinator", "127.0.0.1:1234"], "missing: --num-processes, --process-id"),
    (["--num-processes", "2", "--process-id", "0"], "missing: --coordinator"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"], "count from 0 to 1"),
    (["--coordinator", "node001", "--num-processes", "2", "--process-id", "0"], "--coordinator: coordinator must be HOST:PORT"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "0", "--process-id", "0"], "--num-processes must be >= 1"),
    (["--cluster", "--process-id", "0"], "--cluster reads the job's environment"),
])
def test_bad_distributed_flags_exit_2_with_one_line(tmp_path, extra, match):
    out = tmp_path / "x.exr"
    cmd = _cmd(out, *extra)
    r = subprocess.run(cmd[:1] + ["-X", "importtime"] + cmd[1:], env=_env(tmp_path),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-3000:]
    imported = {m.group(1).split(".")[0] for m in
                (re.match(r"import time:\s+\d+ \|\s+\d+ \|\s+(\S+)", l) for l in r.stderr.splitlines()) if m}
    assert "jax" not in imported, "the flags are checked before JAX is imported"
    lines = [l for l in r.stderr.splitlines() if l.strip() and not l.startswith("import time:")]
    assert len(lines) == 1 and match in lines[0], lines
    assert not out.exists()
