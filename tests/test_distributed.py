"""Two processes on this machine, joined by JAX's distributed runtime (CPU collectives,
gloo), render one image over both processes' devices: it equals, bit for bit, the image
one process renders over as many devices (the same blocks of pixels per device; random
numbers depend only on the pixel and sample index). One process on one device gives the
same image up to float rounding (tests/test_render_aov.py: the sharded program may round
differently, by an ulp in a few pixels)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import render

HERE = os.path.dirname(os.path.abspath(__file__))
WORKER = os.path.join(HERE, "_distributed_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(n: int, out: str, *extra: str) -> list[subprocess.Popen]:
    """`n` worker processes on localhost (one runtime; n = 1: a plain process)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([os.path.join(HERE, ".."), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)  # the worker sets its device count itself (--cpu-devices)
    coordinator = f"127.0.0.1:{_free_port()}"
    return [subprocess.Popen([sys.executable, WORKER, coordinator, str(n), str(i), out, *extra], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(n)]


def wait(procs: list[subprocess.Popen], timeout: float = 600) -> None:
    """Wait for every process; fail with their output if any fails or they do not finish
    within `timeout` seconds."""
    outputs = []
    try:
        for p in procs:
            outputs.append(p.communicate(timeout=timeout)[0])
    except subprocess.TimeoutExpired:
        pytest.fail(f"distributed workers did not finish in {timeout} s")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    codes = [p.returncode for p in procs]
    assert codes == [0] * len(procs), "\n\n".join(
        f"process {i} (exit {c}):\n{o[-3000:]}" for i, (c, o) in enumerate(zip(codes, outputs)))


def check_two_processes(tmp_path, names):
    """The worker's scenes `names` on two processes of one device each, and on one process
    of two devices (both at once): the same images, bit for bit."""
    extra = ["--scenes", ",".join(names)] + (["--x64"] if jax.config.jax_enable_x64 else [])
    two, one = str(tmp_path / "two.npz"), str(tmp_path / "one.npz")
    procs = start(2, two, *extra, "--cpu-devices", "1")
    procs += start(1, one, *extra, "--cpu-devices", "2")
    wait(procs)
    got, ref = np.load(two), np.load(one)
    assert int(got["processes"]) == 2 and int(got["devices"]) == 2
    assert int(ref["processes"]) == 1 and int(ref["devices"]) == 2
    for name in names:
        img, expected = got[name], ref[name]
        assert img.shape == expected.shape and img.dtype == expected.dtype == np.float32
        assert np.all(np.isfinite(expected)) and expected.mean() > 1e-3, f"{name}: a black image proves nothing"
        np.testing.assert_array_equal(img, expected, err_msg=f"{name}: two processes differ from one")


def test_two_processes_render_glass_bit_for_bit(tmp_path):
    check_two_processes(tmp_path, ["glass_sphere"])


@pytest.mark.slow  # three compilations of a translucent scene (~1 min on 2 loaded cores)
def test_two_processes_render_milk_bit_for_bit(tmp_path):
    check_two_processes(tmp_path, ["milk_sphere"])


# -- initialize's errors (no second process needed) ---------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    (dict(coordinator="node001", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="node001:99999", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="node001:1234", num_processes=2, process_id=2), "processes are numbered 0 to 1"),
    (dict(coordinator="node001:1234", num_processes=0, process_id=0), "num_processes must be an integer >= 1"),
    (dict(coordinator="node001:1234", num_processes=2), "missing: process_id"),
    (dict(num_processes=2, process_id=1), "missing: coordinator"),
    (dict(coordinator="node001:1234", num_processes=2, process_id=0, cpu_devices=0), "cpu_devices"),
])
def test_initialize_refuses_bad_arguments(kwargs, match):
    jax.devices()  # whatever the order, the argument is what is refused
    with pytest.raises(render.distributed.DistributedError, match=match):
        render.distributed.initialize(**kwargs)


def test_initialize_refuses_a_coordinator_it_cannot_use():
    """What XLA would end the process for (it aborts when the coordinator is not there)."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(render.distributed.DistributedError, match=f"cannot listen on port {port}"):
            render.distributed.initialize(f"127.0.0.1:{port}", 2, 0)
    with pytest.raises(render.distributed.DistributedError, match=r"nothing listens there after 0\.5 s"):
        render.distributed.initialize(f"127.0.0.1:{port}", 2, 1, timeout_s=0.5)


def test_initialize_after_jax_started_says_so():
    jax.devices()
    with pytest.raises(render.distributed.DistributedError, match="already started"):
        render.distributed.initialize("127.0.0.1:1234", 2, 0)
    assert render.distributed.initialize(num_processes=1) == (0, 1)  # one process: nothing to join
    assert render.distributed.is_main() and render.distributed.process_count() == 1


def test_gather_on_one_process_is_numpy():
    x = jax.numpy.arange(6.0).reshape(2, 3)
    out = render.distributed.gather({"a": x, "b": [x]})
    assert isinstance(out["a"], np.ndarray) and isinstance(out["b"][0], np.ndarray)
    np.testing.assert_array_equal(out["a"], np.arange(6.0).reshape(2, 3))
